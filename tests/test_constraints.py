"""Infeasible designs are results with the right violations, never exceptions."""

import json

import numpy as np
import pytest

from objectives.constraints import closed_loop_matrix, spectral_radius
from objectives.controller import from_dict
from objectives.evaluate import Evaluator, run_specs
from objectives.models import NOMINAL

REFERENCE = {"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}


@pytest.fixture(scope="module")
def evaluator():
    return Evaluator()


def constraints_of(result):
    return {v.constraint.split(" ")[0] for v in result.violations}


def test_unstable_controller(evaluator):
    result = evaluator.evaluate(from_dict({**REFERENCE, "Kp": -22.9}))
    assert not result.feasible
    kinds = {v.constraint for v in result.violations}
    assert "bounded (|z| < 0.1 m, finite)" in kinds
    assert "spectral radius < 1 (k1_low)" in kinds
    diverged = [v for v in result.violations if v.constraint.startswith("bounded")]
    assert {v.model for v in diverged} >= {"Mnom", "M1[0]", "M2[9]"}
    # diverged runs have no measures, so no V; the JSON stays valid
    assert result.V is None and result.V_nom is None and result.measures["M1"] is None
    json.dumps(result.to_dict(), allow_nan=False)


def test_noisy_controller_violates_t_noise_only(evaluator):
    # The reference PID with a derivative filter of one sample: stable, too noisy.
    result = evaluator.evaluate(from_dict({**REFERENCE, "Tf": 0.0005}))
    assert not result.feasible
    assert constraints_of(result) == {"T_NOISE"}
    offenders = [v for v in result.violations if v.constraint == "T_NOISE < 5 Nm"]
    for v in offenders:
        assert v.value > 5 and v.amount == pytest.approx(v.value - 5) and v.limit == 5
    assert result.measures["nom"]["T_NOISE"] > 5
    assert result.V is not None  # infeasible but scored


def test_limit_cycling_controller(evaluator):
    # A pure gain of 60 Nm/rad: linearly unstable, held bounded by the
    # saturation, so the runs oscillate for ever.
    result = evaluator.evaluate(from_dict({"type": "tf", "num": [60.0], "den": [1.0]}))
    cycles = [v for v in result.violations if v.constraint == "limit cycle <= 10 um"]
    assert {v.model for v in cycles} >= {"Mnom", "M1[0]", "M2[0]"}
    assert all(v.value > 10 and v.amount > 0 for v in cycles)
    assert {r.bounded for r in result.runs} == {True}
    assert result.V is not None and not result.feasible


def test_gain_margin_case_is_checked(evaluator):
    # Doubling the reference Kp survives the regular runs but the gain x2.5
    # run then limit-cycles: the robustness runs decide feasibility.
    result = evaluator.evaluate(from_dict({**REFERENCE, "Kp": 45.8}))
    cases = {(v.constraint, v.case) for v in result.violations if v.model == "Mnom"}
    assert ("limit cycle <= 10 um", "gain x2.5") in cases


def test_c1_differs_from_c2_adds_its_own_runs(evaluator):
    c2 = from_dict(REFERENCE)
    c1 = from_dict({**REFERENCE, "Tf": 0.0005})
    assert len(run_specs(True)) == 23 and len(run_specs(False)) == 26
    result = evaluator.evaluate(c2, c1)
    noisy = {(v.model, v.controller) for v in result.violations}
    assert noisy == {("Mnom", "C1")}  # only C1's nominal run is too noisy
    alone = evaluator.evaluate(c2)
    assert result.V1 == alone.V1 and result.V2 == alone.V2 and result.V_nom != alone.V_nom


def test_closed_loop_matrix_shift_register():
    c = from_dict(REFERENCE)
    M = closed_loop_matrix(NOMINAL.parameters, c, "high", delay_samples=4)
    assert M.shape == (8 + 4 + 2, 8 + 4 + 2)
    assert M[8, 0] == 1 and M[9, 8] == 1 and M[10, 9] == 1 and M[11, 10] == 1
    assert spectral_radius(NOMINAL.parameters, c, "high") < 1
    assert spectral_radius(NOMINAL.parameters, from_dict({**REFERENCE, "Kp": -1.0}), "low") > 1
    assert np.isinf(spectral_radius(NOMINAL.parameters, c, "low", gain=np.inf))
