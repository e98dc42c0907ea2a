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


def true_measures(controller, model, method="exact"):
    response = loop.simulate(model.parameter_vector, controller, method=method)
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


@pytest.mark.parametrize("name", ["pid", "acc_pid"])
def test_the_surrogate_cost_converges_to_the_true_cost(name, request):
    """Two-sensor (acc_pid) gaps measured 6.4e-3, 1.4e-4, 6.7e-8 relative."""
    controller = request.getfixturevalue(name)
    true = Evaluator().evaluate_role(controller, "C1").V_nom
    gaps = [abs(S.Surrogate("C1", settings=S.SurrogateSettings().scaled(f)).value(controller) - true)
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


def test_soft_measure_columns_follow_the_names():
    """The columns soft_measures_of fills and the penalties read are the named
    measures' (e1.. and Ts1.. consecutive, one per window)."""
    names = S.SOFT_MEASURE_NAMES
    assert [names[S.E1_COLUMN + i] for i in range(len(bm.WINDOW_STARTS))] == [
        f"e{i + 1}" for i in range(len(bm.WINDOW_STARTS))]
    assert [names[S.TS1_COLUMN + i] for i in range(bm.SETTLING_WINDOWS)] == [
        f"Ts{i + 1}" for i in range(bm.SETTLING_WINDOWS)]
    columns = (S.T_NOISE_COLUMN, S.T_MAX_COLUMN, S.T_RMS_COLUMN, S.LIMIT_CYCLE_COLUMN)
    assert [names[j] for j in columns] == ["T_NOISE", "T_MAX", "T_RMS", "limit_cycle_um"]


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


# --- Two sensors: the tool-acceleration loop of BENCHMARK.md section 9 ----------------

from objectives import constraints  # noqa: E402
from objectives.plant import N_STATES  # noqa: E402
from objectives.sensors import MOTOR_ONLY, WITH_TOOL_ACCELERATION  # noqa: E402

#: The reference PID on the motor angle plus 40/(s + 30) by Tustin on the tool
#: acceleration (BENCHMARK.md section 9's check controller, V = 143.28).
ACC_PID = {"type": "two_sensor", "motor": REFERENCE_PID,
           "tool_acceleration": {"type": "tf", "num": [0.009925558312655087, 0.009925558312655087],
                                 "den": [1.0, -0.9851116625310173]}}
#: Realization entries of ACC_PID (order 3: motor states 0, 1, acceleration state 2;
#: inputs 0 motor, 1 acceleration): [vec(A) 0..8, vec(B) 9..14, C 15..17, D 18, 19].
ACC_ENTRIES = {"A[2,2]": 8, "B[2,1]": 14, "C[2]": 17, "D[1]": 19,     # the acceleration part
               "A[1,0]": 1, "B[1,0]": 10, "D[0]": 18,                 # the motor part
               "A[0,2]": 6, "A[2,0]": 2, "B[2,0]": 11}                # between the parts


@pytest.fixture(scope="module")
def acc_pid():
    return from_dict(ACC_PID)


class Realized:
    """A loop's controller given by nothing but its realization vector (any
    entries, coupled parts too): what the loop, the surrogate and the linear
    check read of a controller (``order``, ``sensors``, ``realization()``)."""

    def __init__(self, vector, order, sensors=WITH_TOOL_ACCELERATION):
        k, n2 = len(sensors), order * order
        self.order, self.sensors = order, tuple(s.name for s in sensors)
        self._realization = (vector[:n2].reshape(order, order, order="F"),
                             vector[n2:n2 + order * k].reshape(order, k, order="F"),
                             vector[n2 + order * k:n2 + order * k + order], vector[-k:])

    def realization(self):
        return self._realization


def test_two_sensor_realization_layout_and_round_trip(acc_pid):
    r = S.realization(acc_pid)
    assert acc_pid.order == 3 and r.size == S.realization_size(3, 2) == 20
    params = loop.loop_parameters(NOMINAL.parameter_vector, acc_pid)
    assert np.array_equal(params[len(bm.PARAMETER_NAMES):][:r.size], r)
    assert r[ACC_ENTRIES["A[2,2]"]] == pytest.approx(0.9851116625310173)
    assert r[ACC_ENTRIES["B[2,1]"]] != 0
    assert r[ACC_ENTRIES["D[1]"]] == pytest.approx(0.009925558312655087)
    assert r[ACC_ENTRIES["B[2,0]"]] == r[ACC_ENTRIES["A[0,2]"]] == 0
    assert S.realization_blocks(acc_pid).sum() == 20 - 7   # 4 entries of A, 3 of B couple the parts
    back = S.controller_from_realization(r, 3, spec={"name": "x"}, template=acc_pid)
    assert back.structure == "two_sensor" and back.spec["name"] == "x"
    assert [p.structure for p in back.parts.values()] == ["ss", "ss"]
    assert [p.order for p in back.parts.values()] == [2, 1]
    assert np.array_equal(S.realization(back), r)
    for i in (ACC_ENTRIES["A[0,2]"], ACC_ENTRIES["B[2,0]"]):     # coupling: not a two_sensor file
        coupled = r.copy()
        coupled[i] = 0.1
        with pytest.raises(ValueError, match="no coupling"):
            S.controller_from_realization(coupled, 3, template=acc_pid)
    with pytest.raises(ValueError):
        S.controller_from_realization(r[:-1], 3, template=acc_pid)
    with pytest.raises(ValueError):
        S.controller_from_realization(S.realization(from_dict(REFERENCE_PID)), 2, template=acc_pid)


def test_two_sensor_step_equals_the_loop_step_with_the_smooth_gear(acc_pid):
    """The acceleration's delay line takes the smooth gear too."""
    rng = np.random.default_rng(6)
    ours = S.step_function(3, WITH_TOOL_ACCELERATION)
    theirs = loop.step_function(3, 1e-3, WITH_TOOL_ACCELERATION)
    assert ours.size1_in(1) == 4 and ours.name() != S.step_function(3).name()
    params = loop.loop_parameters(NOMINAL.parameter_vector, acc_pid)
    for _ in range(5):
        state = rng.standard_normal(ours.size1_in(0)) * 0.05
        inputs = rng.standard_normal(4)
        a, b = ours(state, inputs, params, 1e-3), theirs(state, inputs, params)
        for x, y in zip(a, b):
            assert np.allclose(np.array(x), np.array(y), rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("model", [NOMINAL, model_sets()["M2"][3]], ids=["Mnom", "M2[3]"])
def test_two_sensor_smooth_loop_converges_to_the_rk4_loop(acc_pid, model):
    """The surrogate's rollout against the RK4 loop of the true (piecewise-linear)
    gear over the whole sequence. The softplus is above the ramp by at most
    width log 2 at a kink and by a vanishing amount a few widths away, so the
    gap shrinks with the width: measured max |dz| / range(z) 2.3e-4, 2.7e-6,
    3.1e-8, 8.8e-10 on Mnom and 8.5e-4, 1.8e-5, 1.9e-7, 2.7e-9 on M2[3] for widths
    1e-3 .. 1e-6 (max |du| 2.8e-7 and 8.2e-7 Nm at 1e-6). The bounds at 1e-6,
    1e-8 of the range and 5e-6 Nm, are 4x and 6x the worst measured."""
    sensors = WITH_TOOL_ACCELERATION
    inputs = np.ascontiguousarray(loop.benchmark_inputs(sensors=sensors))
    params = loop.loop_parameters(model.parameter_vector, acc_pid)
    z_rk4, u_rk4 = loop.rollout(3, method="rk4", sensors=sensors).run(params, inputs)
    engine = S.engine(3, sensors=sensors)
    gaps = []
    for width in (1e-4, 1e-5, 1e-6):
        z, u, bounded, _ = engine.forward(params, width, inputs)
        assert bounded
        gaps.append((np.abs(z - z_rk4).max() / np.ptp(z_rk4), np.abs(u - u_rk4).max()))
    assert gaps[0][0] > gaps[1][0] > gaps[2][0], gaps
    assert gaps[-1][0] < 1e-8 and gaps[-1][1] < 5e-6, gaps


@pytest.mark.parametrize("model", [NOMINAL, model_sets()["M2"][3]], ids=["Mnom", "M2[3]"])
def test_two_sensor_soft_measures_converge_to_the_rk4_measures(acc_pid, model):
    """Every smoothing scaled by 1, 0.03, 0.001 (gear width down to 2 um): the
    largest relative error of the 16 soft measures against those of the RK4
    loop's response shrinks at each step; measured 0.22, 1.9e-3, 3.7e-6 (Mnom)
    and 0.065, 9.5e-4, 3.8e-6 (M2[3]): the bound 1e-4 is the one the motor-only
    test uses, 27x the worst measured."""
    true = true_measures(acc_pid, model, method="rk4")
    scale = {k: max(abs(v), 1e-3) for k, v in true.items()}
    worst = []
    for factor in FACTORS:
        soft = S.Surrogate("C2", settings=S.SurrogateSettings().scaled(factor)).soft_measures(
            acc_pid, model)
        worst.append(max(abs(soft[k] - true[k]) / scale[k] for k in true))
    assert worst[0] > worst[1] > worst[2] and worst[2] < 1e-4, worst


def test_two_sensor_gradient_matches_central_differences(acc_pid):
    """Every one of the 20 realization entries, the acceleration part's and those
    coupling the parts included, against central differences with one
    Richardson step (role C1, 8000 samples, the settling and T_NOISE
    penalties in play). Steps of 3e-7 of each entry's scale: measured worst
    relative error 7e-6 (A[0,1], whose gradient is 6e7); smaller steps meet
    rounding (D[1], gradient -13 against a value of 143: 8.7e-4 at 3e-8),
    larger ones truncation (A[0,1]: 1.6e-3 at 3e-6). The bound is the
    motor-only tests' 1e-4."""
    surrogate = S.Surrogate("C1", settings=S.SurrogateSettings(constraint_margin=0.8,
                                                               spectral_margin_per_s=None),
                            n_samples=8000)
    result = surrogate.evaluate(acc_pid, gradient=True)
    assert result.penalties["settling time"] > 0 and result.penalties["T_NOISE"] > 0
    r0, gradient = S.realization(acc_pid), result.gradient
    assert gradient.shape == (20,) and surrogate.value(Realized(r0, 3)) == result.value

    def central(i, step):
        e = np.zeros(r0.size)
        e[i] = step
        plus, minus = surrogate.value(Realized(r0 + e, 3)), surrogate.value(Realized(r0 - e, 3))
        return (plus - minus) / (2 * step)

    errors = {}
    for i in range(r0.size):
        h = 3e-7 * (abs(r0[i]) + 1e-3 * np.abs(r0).max())
        fd = (4 * central(i, h / 2) - central(i, h)) / 3
        errors[i] = abs(fd - gradient[i]) / abs(gradient[i])
    assert max(errors.values()) < 1e-4, errors
    # the acceleration part moves the cost: refinement can use that channel
    assert all(abs(gradient[ACC_ENTRIES[k]]) > 0.1 for k in ("A[2,2]", "B[2,1]", "C[2]", "D[1]"))


@pytest.mark.parametrize("feedthrough", [0.0, 2e-3], ids=["tool-acceleration", "feedthrough"])
def test_two_sensor_spectral_radius_gradient(acc_pid, feedthrough, monkeypatch):
    """Every entry, the coupling ones included, against central differences of
    the true check's spectral radius. The tool acceleration has no direct
    feedthrough from u (u drives the motor alone); a made-up one of 2e-3
    (m/s^2)/Nm, set in the linear check itself, puts the terms a sensor with
    feedthrough adds to the gradient of C and D (its line's row holds
    ``Dy u``) to work too."""
    from objectives.constraints import spectral_radius

    if feedthrough:
        true_output = constraints.linear_output

        def with_feedthrough(parameters, output, slope):
            Cy, Dy = true_output(parameters, output, slope)
            return (Cy, Dy + feedthrough) if output == "tool_acceleration" else (Cy, Dy)

        monkeypatch.setattr(constraints, "linear_output", with_feedthrough)
        M = constraints.closed_loop_matrix(model_sets()["M1"][2].parameters, acc_pid, "low")
        assert M[N_STATES + 1, N_STATES + 1] != 0     # its line: Dy u holds -D[1] y_a
    r0 = S.realization(acc_pid)
    parameters = model_sets()["M1"][2].parameters
    for slope, gain, delay in (("low", 1.0, 1), ("high", 2.5, 1), ("mid", 1.0, 4)):
        rho, gradient = S.spectral_radius_and_gradient(parameters, acc_pid, slope, gain, delay)
        assert rho == pytest.approx(spectral_radius(parameters, acc_pid, slope, gain, delay),
                                    rel=1e-12)
        assert gradient.shape == (20,)
        h = 1e-7
        for i in range(r0.size):
            e = np.zeros(r0.size)
            e[i] = h
            fd = (spectral_radius(parameters, Realized(r0 + e, 3), slope, gain, delay)
                  - spectral_radius(parameters, Realized(r0 - e, 3), slope, gain, delay)) / (2 * h)
            assert fd == pytest.approx(gradient[i], rel=1e-4, abs=1e-7), (slope, i)


@pytest.mark.parametrize("part", [
    {"type": "ss", "A": [[0.985]], "B": [1.0], "C": [0.0], "D": 0.0},   # a state, zero output
    {"type": "tf", "num": [0.0], "den": [1.0]},                         # order 0
], ids=["zero-state", "zero-gain"])
def test_a_zero_acceleration_part_is_the_motor_only_surrogate_exactly(pid, part):
    """Same z and u bit for bit, so the same soft measures, penalties and value;
    the gradient's motor entries are the motor-only gradient exactly, and the
    acceleration's feedthrough has a gradient of its own (refinement from
    acc_gain = 0 can leave it)."""
    two = from_dict({"type": "two_sensor", "motor": REFERENCE_PID, "tool_acceleration": part})
    inputs_two = loop.benchmark_inputs(sensors=WITH_TOOL_ACCELERATION)
    z, u, _, _ = S.engine(two.order, sensors=WITH_TOOL_ACCELERATION).forward(
        loop.loop_parameters(NOMINAL.parameter_vector, two), 2e-3, inputs_two)
    z0, u0, _, _ = S.engine(2).forward(loop.loop_parameters(NOMINAL.parameter_vector, pid),
                                       2e-3, loop.benchmark_inputs(sensors=MOTOR_ONLY))
    assert np.array_equal(z, z0) and np.array_equal(u, u0)
    surrogate = S.Surrogate("C2", n_samples=N_SHORT)
    a, b = surrogate.evaluate(pid, gradient=True), surrogate.evaluate(two, gradient=True)
    assert b.value == a.value and b.objective == a.objective and b.V == a.V
    assert b.measures == a.measures and b.penalties == a.penalties
    n = two.order
    g = b.gradient
    assert g.size == S.realization_size(n, 2)
    A = g[:n * n].reshape(n, n, order="F")[:2, :2]
    B = g[n * n:n * n + 2 * n].reshape(n, 2, order="F")[:2, 0]
    C, D = g[n * n + 2 * n:n * n + 3 * n][:2], g[-2]
    assert np.array_equal(np.concatenate([A.ravel(order="F"), B, C, [D]]), a.gradient)
    assert math.isfinite(g[-1]) and g[-1] != 0


def test_two_sensor_virtual_machine_fallback_matches_the_compiled_code(acc_pid):
    import os
    import shutil

    if shutil.which(os.environ.get("CC") or "cc") is None:
        pytest.skip("no C compiler: both would be the VM")
    engine = S.engine(3, sensors=WITH_TOOL_ACCELERATION)
    assert engine.compiled and engine.n_inputs == 4 and engine.name.endswith("_tool_acceleration")
    assert S.engine(3).name == "tuner_surrogate_n3"          # the motor-only library keeps its name
    compiled = S.Surrogate("C1", n_samples=2500).value_and_gradient(acc_pid)
    vm = S.Surrogate("C1", n_samples=2500, compiled=False).value_and_gradient(acc_pid)
    assert vm[0] == pytest.approx(compiled[0], rel=1e-12)
    assert np.allclose(vm[1], compiled[1], rtol=1e-9, atol=0)


def test_a_diverging_two_sensor_controller_gives_inf_and_nan():
    controller = from_dict({**ACC_PID, "tool_acceleration": {"type": "tf", "num": [-1e4],
                                                             "den": [1.0]}})
    value, gradient = S.Surrogate("C2", n_samples=N_SHORT).value_and_gradient(controller)
    assert value == math.inf and gradient.shape == (S.realization_size(2, 2),)
    assert np.all(np.isnan(gradient))


def test_objective_V_is_the_weighted_total(acc_pid):
    result = S.Surrogate("C2", "V", n_samples=N_SHORT).evaluate(acc_pid)
    assert result.objective == result.V["V"] == pytest.approx(
        bm.BETA_NOM * result.V["V_nom"] + result.V["V_C2"])
    with pytest.raises(ValueError):
        S.Surrogate("C1", "V")
