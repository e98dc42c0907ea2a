"""bench/lockstep.py: runs advanced in lockstep give today's rollout bit for bit."""

import importlib.util
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from objectives.controller import load
from objectives.loop import benchmark_inputs, loop_parameters, rollout
from objectives.models import model_sets

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def lockstep():
    spec = importlib.util.spec_from_file_location("lockstep", ROOT / "bench" / "lockstep.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.skipif(bool(os.environ.get("TUNER_NO_COMPILE"))
                    or shutil.which(os.environ.get("CC") or "cc") is None,
                    reason="the lockstep rollout is compiled C only")
@pytest.mark.parametrize("lanes", [3, 4])
def test_simd_lanes_equal_one_run_at_a_time(lockstep, lanes):
    controller = load(ROOT / "studies" / "reference_pid.json")
    n = 6000   # the first 6 s: the RK4 fallbacks at the kinks included
    inputs = np.ascontiguousarray(benchmark_inputs(n))
    # robustness runs (gain, delay) and an unstable, saturated loop among the lanes
    runs = lockstep.evaluation_runs(controller)[:lanes - 1] + [
        loop_parameters(model_sets()["M2"][3].parameter_vector, controller, gain=60.0)]
    engine = lockstep.Lockstep("simd", controller.order, lanes, lockstep.NATIVE)
    params, tables = lockstep.stacked(runs)
    z, u, fallbacks = engine.run(params, tables, inputs)
    today = rollout(controller.order)
    for lane, p in enumerate(params):
        z0, u0, f0 = today.run(p, inputs, count_fallbacks=True)
        assert np.array_equal(z[lane], z0) and np.array_equal(u[lane], u0)
        assert fallbacks[lane] == f0
    assert fallbacks.sum() > 0


def test_groups_fill_the_last_group_from_the_start(lockstep):
    assert lockstep.groups(list(range(5)), 2) == [[0, 1], [2, 3], [4, 0]]
    assert lockstep.groups(list(range(4)), 4) == [[0, 1, 2, 3]]
    assert lockstep.groups(list(range(2)), 8) == [[0, 1, 0, 1, 0, 1, 0, 1]]
