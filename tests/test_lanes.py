"""The lockstep rollout (objectives.lanes.LaneRollout) gives each run's numbers bit for bit,
and a full evaluation through it is the one-run-at-a-time evaluation exactly."""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_early_stopping import neighbours  # random designs around the reference PID

import objectives.evaluate as evaluate_module
from objectives.controller import load
from objectives.evaluate import Evaluator, run_result, run_specs, summarize
from objectives.lanes import LANES, lane_rollout
from objectives.loop import loop_parameters, rollout, run_inputs, simulate
from objectives.models import model_sets
from objectives.sensors import loop_of

ROOT = Path(__file__).resolve().parent.parent
DESIGNS = {"reference PID": ROOT / "studies" / "reference_pid.json",
           "order 9": ROOT / "results" / "designs" / "c2_best" / "controller.json",
           "two sensors": ROOT / "results" / "designs" / "acc_cascade" / "controller.json"}

compiled_only = pytest.mark.skipif(
    bool(os.environ.get("TUNER_NO_COMPILE")) or shutil.which(os.environ.get("CC") or "cc") is None,
    reason="the lockstep rollout is compiled C only (without a compiler runs go one at a time)")


@compiled_only
@pytest.mark.parametrize("design", DESIGNS)
def test_each_lane_is_the_one_run_driver_bit_for_bit(design):
    controller = load(DESIGNS[design])
    sensors = loop_of(controller.sensors)
    lanes = lane_rollout(controller.order, sensors)
    assert lanes is not None and lanes.lanes == LANES
    inputs = run_inputs(sensors)[:8000]   # the first 8 s: RK4 fallbacks at the kinks included
    models = [m.parameter_vector for name in ("M1", "M2") for m in model_sets()[name]]
    # a robustness gain, a delayed measurement and a saturated, unstable loop among the lanes
    runs = [loop_parameters(models[0], controller, gain=2.5),
            loop_parameters(models[5], controller, delay_samples=4),
            loop_parameters(models[13], controller),
            loop_parameters(models[3], controller, gain=60.0)]
    one = rollout(controller.order, sensors=sensors)
    results = lanes.run(runs, inputs)
    fallbacks = 0
    for p, (z, u, f) in zip(runs, results):
        z0, u0, f0 = one.run(p, inputs, count_fallbacks=True)
        assert np.array_equal(z, z0) and np.array_equal(u, u0) and f == f0
        fallbacks += f
    assert fallbacks > 0
    # fewer runs than lanes: only those come back, the same numbers
    (z, u, f), = lanes.run(runs[2:3], inputs)
    assert np.array_equal(z, results[2][0]) and np.array_equal(u, results[2][1])
    with pytest.raises(ValueError, match="runs per call"):
        lanes.run(runs + runs, inputs)


@compiled_only
@pytest.mark.parametrize("design", ["reference PID", "two sensors"])
@pytest.mark.parametrize("n_jobs", [1, 2])
def test_a_full_evaluation_in_lanes_is_the_one_run_at_a_time_evaluation(design, n_jobs):
    controller = load(DESIGNS[design])
    specs = run_specs(same_controller=True)
    # One run at a time, spelled out: each spec simulated alone, then summarized.
    one_at_a_time = summarize([
        run_result(s, controller, simulate(s.model.parameter_vector, controller, s.gain,
                                           s.delay_samples)) for s in specs])
    in_lanes = Evaluator(n_jobs=n_jobs).evaluate(controller)
    assert Evaluator(n_jobs=n_jobs).lanes == LANES
    assert in_lanes.to_dict() == one_at_a_time.to_dict()
    assert Evaluator(n_jobs=n_jobs, lanes=1).evaluate(controller).to_dict() == one_at_a_time.to_dict()


def test_lanes_are_one_or_the_built_width():
    with pytest.raises(ValueError, match="lanes must be 1 or"):
        Evaluator(n_jobs=1, lanes=3)
    assert Evaluator(n_jobs=1, method="rk4").lanes == 1


@compiled_only
@pytest.mark.parametrize("n_jobs, ahead", [(1, 0), (2, 1), (2, 0)])
def test_a_staged_evaluation_in_lanes_stops_where_one_at_a_time_stops(n_jobs, ahead,
                                                                     monkeypatch):
    """In groups of lanes (one thread, none ahead), with a thread ahead, or one run at a
    time: the same schedule, so every stop, bound, ranking and simulated count, and
    every completed evaluation, identical."""
    groups = []

    class CountedGroups(evaluate_module.LaneSimulation):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            groups.append(self)

    monkeypatch.setattr(evaluate_module, "LaneSimulation", CountedGroups)
    reference = load(DESIGNS["reference PID"])
    lanes, one = Evaluator(n_jobs=n_jobs), Evaluator(n_jobs=n_jobs, lanes=1)
    full = one.evaluate_role(reference, "C2")
    first = ("M2[4]", "M1[7]")
    outcomes = set()
    for controller in [reference] + neighbours(10, seed=3):
        for stop_above in (full.V_C2 - 2.0, full.V_C2 + 3.0):
            a = lanes.evaluate_role_until(controller, "C2", "V_C2", stop_above, first,
                                          profile=full.profile, ahead=ahead)
            b = one.evaluate_role_until(controller, "C2", "V_C2", stop_above, first,
                                        profile=full.profile, ahead=0)
            assert type(a) is type(b)
            if hasattr(a, "to_dict"):
                assert a.to_dict() == b.to_dict() and a.simulated_runs == b.simulated_runs
            else:
                assert a == b
            outcomes.add(type(a).__name__)
    assert outcomes == {"Stopped", "Evaluation"}
    assert bool(groups) == (n_jobs == 1)   # groups only in a one-thread evaluator
