"""The compiled rollouts (exact per-segment and RK4) against a tight adaptive
solution and against each other (BENCHMARK.md §2)."""

import numpy as np
import pytest

from objectives import benchmark as bm
from objectives.adaptive import simulate_adaptive
from objectives.loop import benchmark_inputs, loop_parameters, rollout
from objectives.models import NOMINAL, model_sets
from objectives.plant import gear_segment, gear_torque
from objectives.sensors import MOTOR

STEP_AT = 100
N = 700


def step_inputs():
    """A 10 Nm tool step at sample 100, with the benchmark's noise."""
    inputs = np.zeros((N, 3))
    inputs[STEP_AT:, 1] = 10.0
    inputs[:, 2] = MOTOR.noise(N)
    return inputs


def test_window_crosses_both_gear_kinks():
    # The static gear deflection under 10 Nm lies beyond k1_pos, and the loop
    # starts at rest: the response passes both kinks of the gear.
    p = bm.NOMINAL_PARAMETERS
    assert float(gear_torque(p["k1_pos"], p["k1_low"], p["k1_high"], p["k1_pos"])) < 10.0


@pytest.mark.parametrize("method", ["exact", "rk4"])
@pytest.mark.parametrize("model", [NOMINAL, model_sets()["M2"][7]], ids=lambda m: m.name)
def test_rollout_matches_tight_adaptive_solver(model, method, reference_controller):
    inputs = step_inputs()
    params = loop_parameters(model.parameter_vector, reference_controller)
    z, u, fallbacks = rollout(reference_controller.order, method=method).run(
        params, inputs, count_fallbacks=True)
    if method == "exact":
        assert fallbacks >= 2  # both kinks were crossed, each sample redone by RK4
    exact = simulate_adaptive(model.parameter_vector, reference_controller, inputs,
                              method="DOP853", rtol=1e-11, atol=1e-14)
    z_range = np.ptp(exact.tool_position[STEP_AT:])
    assert z_range > 1e-3  # the step really moved the tool (> 1 mm)
    assert np.max(np.abs(z - exact.tool_position)) <= 1e-5 * z_range
    assert np.max(np.abs(u - exact.torque)) <= 1e-5 * np.ptp(exact.torque)
    # the benchmark's own accuracy demand: 1e-3 relative on the measures
    peak_to_peak = np.ptp(z[STEP_AT:]), np.ptp(exact.tool_position[STEP_AT:])
    assert peak_to_peak[0] == pytest.approx(peak_to_peak[1], rel=1e-3)


@pytest.mark.parametrize("gain, delay", [(1.0, 1), (2.5, 1), (1.0, 4)])
def test_exact_discretization_agrees_with_rk4_over_the_whole_run(reference_controller, gain, delay):
    params = loop_parameters(NOMINAL.parameter_vector, reference_controller, gain, delay)
    inputs = benchmark_inputs()
    z_exact, u_exact = rollout(reference_controller.order, method="exact").run(params, inputs)
    z_rk4, u_rk4 = rollout(reference_controller.order, method="rk4").run(params, inputs)
    assert np.max(np.abs(z_exact - z_rk4)) <= 1e-7 * np.ptp(z_rk4)
    assert np.max(np.abs(u_exact - u_rk4)) <= 1e-5 * np.ptp(u_rk4)


def test_segment_index_matches_the_gear_kinks():
    k1_pos = bm.NOMINAL_PARAMETERS["k1_pos"]
    deflections = [-1.0, -0.05, -0.02, 0.0, 0.02, 0.05, 1.0]
    assert [int(gear_segment(d, k1_pos)) for d in deflections] == [0, 1, 2, 2, 2, 3, 4]
    assert int(gear_segment(k1_pos / 2, k1_pos)) == 2 and int(gear_segment(k1_pos, k1_pos)) == 3
