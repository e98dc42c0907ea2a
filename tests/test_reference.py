"""``reference_pid.json`` reproduced: every measure and every V (BENCHMARK.md §8)."""

import json
import subprocess
import sys

import pytest
from conftest import ROOT

from objectives import benchmark as bm


def close(value, expected):
    if abs(expected) < 2:
        return abs(value - expected) <= 0.01
    return abs(value - expected) <= 0.005 * abs(expected)


@pytest.fixture(scope="module")
def evaluated():
    """``evaluate --json`` on the reference controller, as a user runs it."""
    done = subprocess.run(
        [sys.executable, "-m", "tuner", "evaluate", "studies/reference_pid.json", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_json_has_the_documented_keys(evaluated):
    assert set(evaluated) == {"V_nom", "V1", "V2", "V", "V_C2", "feasible", "violations",
                              "measures", "worst_models", "units"}
    assert evaluated["units"]["e1"] == "mm" and evaluated["units"]["T_MAX"] == "Nm"
    assert evaluated["V_C2"] == pytest.approx(evaluated["V1"] + bm.BETA_2 * evaluated["V2"],
                                              rel=1e-12)
    assert set(evaluated["worst_models"]) == {"M1", "M2"}
    for set_name, worst in evaluated["worst_models"].items():
        assert set(worst) == set(bm.MEASURE_NAMES)
        assert all(model.startswith(set_name + "[") for model in worst.values())
    assert set(evaluated["measures"]) == {"nom", "M1", "M2"}
    for table in evaluated["measures"].values():
        assert list(table) == list(bm.MEASURE_NAMES)


def test_costs_match(evaluated, reference):
    for key in ("V_nom", "V1", "V2", "V"):
        assert close(evaluated[key], reference[key]), (key, evaluated[key], reference[key])


@pytest.mark.parametrize("set_name", ["nom", "M1", "M2"])
def test_every_measure_matches(evaluated, reference, set_name):
    for name, expected in zip(bm.MEASURE_NAMES, reference[set_name]):
        value = evaluated["measures"][set_name][name]
        assert close(value, expected), (set_name, name, value, expected)


def test_reference_design_is_feasible(evaluated):
    assert evaluated["feasible"] is True
    assert evaluated["violations"] == []


def test_bundled_controller_file_is_the_test_vector(reference):
    bundled = json.loads((ROOT / "studies" / "reference_pid.json").read_text())
    for key, value in reference["controller"].items():
        assert bundled[key] == value
