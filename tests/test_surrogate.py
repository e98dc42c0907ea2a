"""The differentiable surrogate: exact gradients, convergence to the true measures,
consistency of its entry points, divergence without exceptions."""

import math

import numpy as np
import pytest
import scipy.linalg

from objectives import benchmark as bm
from objectives import loop
from objectives import surrogate as S
from objectives.controller import from_dict
from objectives.disturbances import disturbances
from objectives.evaluate import Evaluator
from objectives.measures import limit_cycle_um, measures
from objectives.models import NOMINAL, model_sets

REFERENCE_PID = {"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}


@pytest.fixture(scope="module")
def pid():
    return from_dict(REFERENCE_PID)


def dense(controller, extra_pole=None, seed=0):
    """The same transfer function in a dense realization (random similarity),
    optionally with an extra stable, unobservable state."""
    A, B, C, D = controller.A, controller.B, controller.C, controller.D
    if extra_pole is not None:
        A = scipy.linalg.block_diag(A, [[extra_pole]])
        B, C = np.append(B, 0.1), np.append(C, 0.0)
    T = np.eye(A.shape[0]) + 0.3 * np.random.default_rng(seed).standard_normal(A.shape)
    Ti = np.linalg.inv(T)
    return S.controller_from_realization(
        np.concatenate([(T @ A @ Ti).ravel(order="F"), T @ B, C @ Ti, [D]]), A.shape[0])


def test_realization_round_trip_and_layout(pid):
    c = dense(pid, extra_pole=0.5)
    r = S.realization(c)
    assert r.size == S.realization_size(3) == 16
    back = S.controller_from_realization(r, 3, spec={"name": "x"})
    assert back.structure == "ss" and back.spec["name"] == "x"
    assert np.array_equal(back.A, c.A) and np.array_equal(S.realization(back), r)
    # the realization is the controller's slice of loop_parameters
    params = loop.loop_parameters(NOMINAL.parameter_vector, c)
    assert np.array_equal(params[len(bm.PARAMETER_NAMES):][:r.size], r)
    with pytest.raises(ValueError):
        S.controller_from_realization(r[:-1], 3)


def test_step_equals_the_loop_step_with_the_smooth_gear():
    rng = np.random.default_rng(1)
    ours, theirs = S.step_function(2), loop.step_function(2, 1e-3)
    for _ in range(5):
        state = rng.standard_normal(ours.size1_in(0)) * 0.05
        inputs = rng.standard_normal(3)
        params = loop.loop_parameters(NOMINAL.parameter_vector, from_dict(REFERENCE_PID))
        a, b = ours(state, inputs, params, 1e-3), theirs(state, inputs, params)
        for x, y in zip(a, b):
            assert np.allclose(np.array(x), np.array(y), rtol=1e-13, atol=1e-15)


def directional_check(surrogate, controller, n_directions, rng, h=3e-8):
    """Relative errors of the gradient along random directions against central
    differences with one Richardson step (error O(h^4))."""
    value, gradient = surrogate.value_and_gradient(controller)
    assert math.isfinite(value) and np.all(np.isfinite(gradient))
    assert value == surrogate.value(controller)
    r0 = S.realization(controller)

    def central(d, step):
        plus = surrogate.value(S.controller_from_realization(r0 + step * d, controller.order))
        minus = surrogate.value(S.controller_from_realization(r0 - step * d, controller.order))
        return (plus - minus) / (2 * step)

    errors = []
    for _ in range(n_directions):
        d = rng.standard_normal(r0.size) * (np.abs(r0) + 1e-3 * np.abs(r0).max())
        fd = (4 * central(d, h / 2) - central(d, h)) / 3
        errors.append(abs(fd - gradient @ d) / abs(gradient @ d))
    return value, errors


@pytest.mark.parametrize("penalized, settings", [
    (("settling time", "T_NOISE"), S.SurrogateSettings(constraint_margin=0.8,
                                                      spectral_margin_per_s=None)),
    (("spectral radius",), S.SurrogateSettings(spectral_margin_per_s=3.0)),
], ids=["rollout-penalties", "spectral-penalty"])
def test_gradient_matches_central_differences_with_penalties(pid, penalized, settings):
    # role C2 (23 runs), 6000 samples; the margins put penalties in play (the
    # two kinds apart: together they nearly cancel, which would only test
    # the finite differences)
    surrogate = S.Surrogate("C2", settings=settings, n_samples=6000)
    controller = dense(pid)
    penalties = surrogate.evaluate(controller).penalties
    assert all(penalties[k] > 0 for k in penalized), penalties
    _, errors = directional_check(surrogate, controller, 4, np.random.default_rng(2))
    assert max(errors) < 1e-4, errors


def test_gradient_of_a_third_order_dense_realization(pid):
    surrogate = S.Surrogate("C1", n_samples=8000)
    _, errors = directional_check(surrogate, dense(pid, extra_pole=0.5, seed=3), 3,
                                  np.random.default_rng(4))
    assert max(errors) < 1e-4, errors


def test_spectral_radius_gradient(pid):
    from objectives.constraints import spectral_radius

    controller = dense(pid, extra_pole=0.5, seed=5)
    r0 = S.realization(controller)
    parameters = model_sets()["M1"][2].parameters
    for slope, gain, delay in (("low", 1.0, 1), ("high", 2.5, 1), ("mid", 1.0, 4)):
        rho, gradient = S.spectral_radius_and_gradient(parameters, controller, slope, gain, delay)
        assert rho == pytest.approx(spectral_radius(parameters, controller, slope, gain, delay),
                                    rel=1e-12)
        h = 1e-7
        for i in range(r0.size):
            e = np.zeros(r0.size)
            e[i] = h
            fd = (spectral_radius(parameters, S.controller_from_realization(r0 + e, 3), slope, gain, delay)
                  - spectral_radius(parameters, S.controller_from_realization(r0 - e, 3), slope, gain,
                                    delay)) / (2 * h)
            assert fd == pytest.approx(gradient[i], rel=1e-4, abs=1e-7), (slope, i)


def test_recomputing_the_states_gives_the_same_gradient(pid):
    kept = S.Surrogate("C2", n_samples=3000).value_and_gradient(pid)
    recomputed = S.Surrogate("C2", n_samples=3000, store_states=False).value_and_gradient(pid)
    assert kept[0] == recomputed[0] and np.array_equal(kept[1], recomputed[1])


def test_virtual_machine_fallback_matches_the_compiled_code(pid):
    import os
    import shutil

    if shutil.which(os.environ.get("CC") or "cc") is None:
        pytest.skip("no C compiler: both would be the VM")
    assert S.engine(2).compiled   # with a compiler, the surrogate is built and loaded
    controller = dense(pid)
    compiled = S.Surrogate("C1", n_samples=2500).value_and_gradient(controller)
    vm = S.Surrogate("C1", n_samples=2500, compiled=False).value_and_gradient(controller)
    assert vm[0] == pytest.approx(compiled[0], rel=1e-12)
    assert np.allclose(vm[1], compiled[1], rtol=1e-9, atol=0)


def true_measures(controller, model):
    response = loop.simulate(model.parameter_vector, controller)
    result = measures(response, disturbances().static_torque, bm.SETTLING_BAND_MM[model.set_name])
    return {**result, "limit_cycle_um": limit_cycle_um(response)}


FACTORS = (1.0, 0.03, 0.001)


@pytest.mark.parametrize("model", [NOMINAL, model_sets()["M2"][3]], ids=["Mnom", "M2[3]"])
def test_soft_measures_converge_to_the_true_ones(pid, model):
    """Gear width and every temperature scaled by 1, 0.03, 0.001: the largest
    relative error over the 16 measures (against the exact piecewise-linear
    evaluator) shrinks at every step, and every measure ends closer than it
    started. (A single settling time moves in whole samples and its biases
    can cancel at one setting, so it need not shrink at every step.)"""
    true = true_measures(pid, model)
    scale = {k: max(abs(v), 1e-3) for k, v in true.items()}
    errors = []
    for factor in FACTORS:
        soft = S.Surrogate("C2", settings=S.SurrogateSettings().scaled(factor)).soft_measures(pid, model)
        assert set(soft) == set(S.SOFT_MEASURE_NAMES)
        errors.append({k: abs(soft[k] - true[k]) / scale[k] for k in true})
    worst = [max(e.values()) for e in errors]
    assert worst[0] > worst[1] > worst[2] and worst[2] < 1e-4, worst
    for name in true:   # the floor ~1e-9 is RK4 against the exact discretization
        assert errors[-1][name] <= errors[0][name] + 1e-8, (name, errors)


def test_the_surrogate_cost_converges_to_the_true_cost(pid):
    true = Evaluator().evaluate_role(pid, "C1").V_nom
    gaps = [abs(S.Surrogate("C1", settings=S.SurrogateSettings().scaled(f)).value(pid) - true)
            for f in FACTORS]
    assert gaps[0] > gaps[1] > gaps[2] and gaps[2] < 1e-6 * true, gaps


def test_value_is_value_and_gradient_value_and_parts_add_up(pid):
    surrogate = S.Surrogate("C2", n_samples=N_SHORT)
    result = surrogate.evaluate(pid)
    assert surrogate.value(pid) == surrogate.value_and_gradient(pid)[0] == result.value
    assert result.value == result.objective + result.penalty
    assert result.V["V_C2"] == pytest.approx(result.V["V1"] + 0.3 * result.V["V2"])
    assert result.objective == result.V["V_C2"] and len(result.measures) == 23
    assert result.penalty == sum(result.penalties.values())


N_SHORT = 4000


def test_objective_choices(pid):
    c2 = S.Surrogate("C2", "T_RMS", n_samples=N_SHORT).evaluate(pid)
    worst = max(m["T_RMS"] for name, m in c2.measures.items())
    assert c2.objective == pytest.approx(worst, abs=0.05)
    with pytest.raises(ValueError):
        S.Surrogate("C1", "V_C2")
    with pytest.raises(ValueError):
        S.Surrogate("C3")


@pytest.mark.parametrize("spec", [
    {"type": "pid", "Kp": -30.0, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042},   # positive feedback
    {"type": "ss", "A": [[1.05]], "B": [1.0], "C": [1e3], "D": 1e3},       # unstable, huge gain
])
def test_a_diverging_controller_gives_inf_and_nan_without_raising(spec):
    controller = from_dict(spec)
    surrogate = S.Surrogate("C2", n_samples=N_SHORT)
    value, gradient = surrogate.value_and_gradient(controller)
    assert value == math.inf and gradient.shape == (S.realization_size(controller.order),)
    assert np.all(np.isnan(gradient))
    assert surrogate.value(controller) == math.inf
    assert surrogate.evaluate(controller).diverged
    assert all(math.isnan(v) for v in surrogate.soft_measures(controller, NOMINAL).values())
