"""The committed designs of results/designs/ evaluate to the numbers stored beside them.

Each design folder holds its controller file(s) and ``evaluate.json``, the
``python -m tuner evaluate --json`` output it was committed with. A change of
the evaluator that moves any of these numbers fails here, loudly.
"""

import json
import math
from pathlib import Path

import pytest

from objectives.controller import load
from objectives.evaluate import Evaluator

DESIGNS = Path(__file__).resolve().parent.parent / "results" / "designs"
FOLDERS = sorted(p for p in DESIGNS.iterdir() if p.is_dir()) if DESIGNS.is_dir() else []


def controllers(folder: Path):
    """``(c2, c1)`` of a design folder: ``controller.json`` (C1 = C2), or
    ``controller_c2.json`` and ``controller_c1.json``."""
    if (folder / "controller.json").exists():
        return load(folder / "controller.json"), None
    return load(folder / "controller_c2.json"), load(folder / "controller_c1.json")


def test_the_designs_are_there():
    names = {p.name for p in FOLDERS}
    assert {"reference_pid", "c2_pid", "c2_best", "both_best", "acc_best", "acc_cascade"} <= names, names


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_committed_design_evaluates_to_its_stored_numbers(folder):
    stored = json.loads((folder / "evaluate.json").read_text())
    c2, c1 = controllers(folder)
    result = Evaluator().evaluate(c2, c1).to_dict()
    assert result["feasible"] == stored["feasible"] and stored["feasible"], folder.name
    for key in ("V_nom", "V1", "V2", "V", "V_C2"):
        assert math.isclose(result[key], stored[key], rel_tol=1e-9), (folder.name, key)
    for set_name in ("nom", "M1", "M2"):
        for measure, value in stored["measures"][set_name].items():
            assert math.isclose(result["measures"][set_name][measure], value,
                                rel_tol=1e-9, abs_tol=1e-12), (folder.name, set_name, measure)
