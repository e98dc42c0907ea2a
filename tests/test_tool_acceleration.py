"""The tool-acceleration variant (BENCHMARK.md §9): two_sensor controllers on the
loop with the motor angle and the tool acceleration as sensors."""

import json

import control
import numpy as np
import pytest

from objectives import benchmark as bm
from objectives import constraints
from objectives.adaptive import simulate_adaptive
from objectives.controller import MultiSensorController, from_dict
from objectives.evaluate import Evaluator
from objectives.loop import benchmark_inputs, loop_parameters, rollout
from objectives.models import model_sets
from objectives.plant import linearize_output
from objectives.sensors import MOTOR_ONLY, WITH_TOOL_ACCELERATION
from tuner.cli import main
from tuner.spaces import get_structure

NOMINAL = model_sets()["nom"][0]
W0 = 30.0   # rad/s


def acceleration_part(Ka: float) -> dict:
    """``Ka/(s + w0)`` by Tustin, as a tf controller."""
    a0, a1 = 2 / bm.SAMPLE_TIME + W0, W0 - 2 / bm.SAMPLE_TIME
    return {"type": "tf", "num": [Ka / a0, Ka / a0], "den": [1.0, a1 / a0]}


def two_sensor(reference, Ka: float) -> MultiSensorController:
    motor = {k: v for k, v in reference["controller"].items() if k not in ("Ts", "name")}
    return from_dict({"type": "two_sensor", "motor": motor,
                      "tool_acceleration": acceleration_part(Ka)})


@pytest.fixture(scope="module")
def evaluator():
    return Evaluator()


def test_zero_acceleration_part_reproduces_the_motor_only_evaluation_exactly(
        reference, reference_controller, evaluator):
    zero = from_dict({"type": "two_sensor", "motor": reference_controller.spec,
                      "tool_acceleration": {"type": "tf", "num": [0.0], "den": [1.0]}})
    motor_only = evaluator.evaluate(reference_controller)
    with_zero = evaluator.evaluate(zero)
    assert with_zero.to_dict() == motor_only.to_dict()     # every number, bit for bit
    for a, b in zip(motor_only.runs, with_zero.runs):
        assert a.spectral_radii == b.spectral_radii and a.limit_cycle_um == b.limit_cycle_um
    for key in ("V_nom", "V1", "V2", "V"):
        assert motor_only.to_dict()[key] == pytest.approx(reference[key], rel=5e-3)


def test_zero_acceleration_of_a_structure_gives_the_same_rollout(reference_controller):
    # The pid+acc structure at acc_gain = 0 has an acceleration state with C = 0:
    # the torque and tool position are those of the motor-only loop exactly.
    structure = get_structure("pid+acc")
    controller = structure.controller(structure.params_of(reference_controller))
    assert controller.order == 3 and controller.sensors == ("motor", "tool_acceleration")
    params = loop_parameters(NOMINAL.parameter_vector, controller)
    z, u = rollout(3, sensors=WITH_TOOL_ACCELERATION).run(
        params, benchmark_inputs(6000, WITH_TOOL_ACCELERATION))
    z0, u0 = rollout(2).run(loop_parameters(NOMINAL.parameter_vector, reference_controller),
                            benchmark_inputs(6000))
    assert np.array_equal(z, z0) and np.array_equal(u, u0)


def test_section_9_check_values(reference, evaluator):
    # The independent implementation's values (BENCHMARK.md §9), to 0.5 %.
    result = evaluator.evaluate(two_sensor(reference, 40.0))
    expected = {"V_nom": 73.40, "V1": 76.45, "V2": 75.97, "V": 143.28}
    for key, value in expected.items():
        assert getattr(result, key) == pytest.approx(value, rel=5e-3), key
    assert result.feasible
    assert result.V < reference["V"]       # the acceleration path helps


def test_section_9_high_gain_limit_cycles(reference, evaluator):
    result = evaluator.evaluate(two_sensor(reference, 100.0))
    assert not result.feasible
    nominal = next(r for r in result.runs if r.spec.model.name == "Mnom" and r.spec.regular)
    assert nominal.limit_cycle_um == pytest.approx(13.7, rel=5e-3)
    assert any(v.constraint.startswith("limit cycle") and v.model == "Mnom"
               for v in result.violations)


def test_compiled_loop_matches_the_adaptive_loop_with_two_sensors(reference):
    # Two independent loops (the generated one, exact ZOH; the adaptive one,
    # per-sample solve_ivp on the plant with its own delay lines) agree.
    controller = two_sensor(reference, 40.0)
    n = 1600
    inputs = benchmark_inputs(n, WITH_TOOL_ACCELERATION).copy()
    inputs[:, 1] += 10.0 * (np.arange(n) >= 100)   # a tool step: the arm accelerates
    params = loop_parameters(NOMINAL.parameter_vector, controller)
    z, u = rollout(controller.order, sensors=WITH_TOOL_ACCELERATION).run(params, inputs)
    adaptive = simulate_adaptive(NOMINAL.parameter_vector, controller, inputs,
                                 method="DOP853", rtol=1e-10, atol=1e-12)
    # the tolerances of the motor-only check (test_integrator): RK4 at the kinks
    assert np.max(np.abs(z - adaptive.tool_position)) <= 1e-5 * np.ptp(z)
    assert np.max(np.abs(u - adaptive.torque)) <= 1e-5 * np.ptp(u)
    # and the acceleration path matters here: the motor part alone differs
    motor = controller.parts["motor"]
    z_motor, _ = rollout(motor.order).run(
        loop_parameters(NOMINAL.parameter_vector, motor), inputs[:, :3])
    assert np.max(np.abs(z - z_motor)) > 1e-2 * np.ptp(z)


@pytest.mark.parametrize("slope", constraints.GEAR_SLOPES)
@pytest.mark.parametrize("delay", [bm.DELAY_SAMPLES, bm.ROBUST_DELAY_SAMPLES])
def test_linear_check_against_a_direct_construction(reference, slope, delay):
    # The closed loop built by python-control from its blocks: the ZOH plant
    # with outputs [qm, a], a delay z^-d on each, and the two-input controller.
    controller = two_sensor(reference, 40.0)
    parameters = NOMINAL.parameters
    phi, gamma = constraints.discrete_plant(parameters, slope)
    Ca, Da, _ = linearize_output(np.array(parameters), "tool_acceleration", slope)
    C = np.vstack([np.eye(8)[0], Ca.ravel()])
    plant = control.ss(phi, gamma[:, None], C, np.array([[0.0], [Da.item()]]), bm.SAMPLE_TIME)
    shift = control.ss(np.eye(delay, k=-1), np.eye(delay)[:, :1], np.eye(delay)[-1:], [[0.0]],
                       bm.SAMPLE_TIME)   # z^-d
    delays = control.append(shift, shift)
    A, B, Cc, D = controller.realization()
    gain = 2.5
    regulator = control.ss(A, B, gain * Cc[None, :], gain * D[None, :], bm.SAMPLE_TIME)
    loop = control.feedback(delays * plant, regulator, sign=-1)   # u = -K y
    direct = np.sort_complex(np.linalg.eigvals(loop.A))
    ours = np.sort_complex(np.linalg.eigvals(
        constraints.closed_loop_matrix(parameters, controller, slope, gain, delay)))
    assert ours.shape == direct.shape
    assert np.max(np.abs(ours - direct)) < 1e-8
    assert constraints.spectral_radius(parameters, controller, slope, gain, delay) == \
        pytest.approx(np.max(np.abs(direct)), rel=1e-10)


def test_linear_check_with_zero_acceleration_part_equals_the_motor_only_one(
        reference_controller):
    zero = from_dict({"type": "two_sensor", "motor": reference_controller.spec,
                      "tool_acceleration": {"type": "tf", "num": [0.0], "den": [1.0]}})
    for slope in constraints.GEAR_SLOPES:
        assert (constraints.spectral_radius(NOMINAL.parameters, zero, slope)
                == constraints.spectral_radius(NOMINAL.parameters, reference_controller, slope))


def test_two_sensor_file_round_trip(tmp_path, reference):
    controller = two_sensor(reference, 40.0)
    path = tmp_path / "c.json"
    path.write_text(json.dumps(controller.to_dict()))
    again = from_dict(json.loads(path.read_text()))
    assert again.key() == controller.key() and again.sensors == controller.sensors
    A, B, C, D = again.realization()
    assert A.shape == (3, 3) and B.shape == (3, 2) and D.shape == (2,)
    assert np.all(B[:2, 1] == 0) and np.all(B[2:, 0] == 0)   # each part reads its own sensor


def test_evaluate_command_on_a_two_sensor_file(tmp_path, capsys, reference):
    path = tmp_path / "acc.json"
    path.write_text(json.dumps(two_sensor(reference, 40.0).to_dict()))
    assert main(["evaluate", str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["V"] == pytest.approx(143.28, rel=5e-3) and result["feasible"]


def test_motor_only_loop_keeps_its_layout():
    # The benchmark's loop is the one-sensor case: 3 step inputs, one delay line.
    step = rollout(2).step
    assert step.size1_in(1) == 3 and step.size1_in(0) == 8 + 2 + 4 and step.name() == "tuner_loop_step_n2"
    two = rollout(3, sensors=WITH_TOOL_ACCELERATION).step
    assert two.size1_in(1) == 4 and two.size1_in(0) == 8 + 3 + 8
    assert MOTOR_ONLY[0].name == "motor"


# --- Structures ---------------------------------------------------------------

def test_pid_acc_at_the_check_point_is_the_section_9_controller(reference_controller):
    structure = get_structure("pid+acc")
    params = structure.params_of(reference_controller)
    params.update(acc_gain=40.0, acc_hz=W0 / (2 * np.pi))
    part = structure.controller(params).parts["tool_acceleration"]
    num, den = part.transfer_function()
    expected = acceleration_part(40.0)
    assert np.allclose(num, expected["num"], rtol=1e-12) and np.allclose(den, expected["den"], rtol=1e-12)


def test_acc_sections_belong_to_the_acceleration_part(reference_controller):
    structure = get_structure("pid+notch+acc+lowpass")
    assert structure.order == 2 + 2 + 1 + 2
    names = list(structure.distributions())
    assert names[:7] == ["Kp", "Ki", "Kd", "Tf", "notch1_hz", "notch1_zeta_zero", "notch1_zeta_pole"]
    assert names[7:] == ["acc_gain", "acc_hz", "acc_lowpass1_hz", "acc_lowpass1_ratio",
                         "acc_lowpass1_zeta"]
    controller = structure.controller(structure.params_of(reference_controller))
    assert controller.parts["motor"].order == 4 and controller.parts["tool_acceleration"].order == 3
    silent = controller.parts["tool_acceleration"]
    assert silent.D == 0 and not np.any(silent.C)       # acc_gain = 0: no acceleration feedback


@pytest.mark.parametrize("space, message", [
    ({"acc_gain": [1.0, 100.0]}, "'acc_gain' must hold 0"),
    ({"acc_hz": [1.0, 1500.0]}, "'acc_hz' high bound 1500 Hz is not below the Nyquist"),
    ({"acc_hz": [0.0, 10.0]}, "'acc_hz' is searched on a log scale"),
    ({"acc_lowpass_hz": [20.0, 900.0]}, "unknown key 'acc_lowpass_hz'"),
    ({"Kq": [1.0, 2.0]}, "unknown key 'Kq'"),
])
def test_bad_acceleration_space_is_named(space, message):
    from tuner.spaces import SpaceError

    with pytest.raises(SpaceError, match=message):
        get_structure("pid+acc").validate_space(space)


# --- The band-pass head (accband) ----------------------------------------------

def test_band_pass_head_at_zero_gain_gives_the_motor_only_loop(reference_controller):
    # acc_gain = 0: the head's C and D are 0, whatever acc_hz and acc_zeta.
    structure = get_structure("pid+accband+lowpass")
    controller = structure.controller(structure.params_of(reference_controller))
    assert controller.parts["tool_acceleration"].silent
    params = loop_parameters(NOMINAL.parameter_vector, controller)
    z, u = rollout(controller.order, sensors=WITH_TOOL_ACCELERATION).run(
        params, benchmark_inputs(6000, WITH_TOOL_ACCELERATION))
    z0, u0 = rollout(2).run(loop_parameters(NOMINAL.parameter_vector, reference_controller),
                            benchmark_inputs(6000))
    assert np.array_equal(z, z0) and np.array_equal(u, u0)


def test_band_pass_head_order_parameters_and_response(reference_controller):
    structure = get_structure("pid+notch+accband+lowpass")
    assert type(structure).__name__ == "ToolAccelerationBandStructure"
    assert structure.order == 2 + 2 + 2 + 2 and structure.acceleration_order == 4
    names = list(structure.distributions())
    assert names[7:] == ["acc_gain", "acc_hz", "acc_zeta", "acc_lowpass1_hz",
                         "acc_lowpass1_ratio", "acc_lowpass1_zeta"]
    params = structure.params_of(reference_controller)
    assert params["acc_gain"] == 0.0 and params["acc_lowpass1_ratio"] == 1.0
    Ka, f, zeta = 80.0, 10.0, 0.3
    params.update(acc_gain=Ka, acc_hz=f, acc_zeta=zeta)
    part = structure.controller(params).parts["tool_acceleration"]
    assert part.order == 4
    # The section at its identity is 1: the part is the head, Ka (s/w^2)/(..) by Tustin.
    w = 2 * np.pi * f
    for hz in (0.0, 1.0, 10.0, 60.0, 900.0):
        z = np.exp(2j * np.pi * hz * bm.SAMPLE_TIME)
        s = 2 / bm.SAMPLE_TIME * (z - 1) / (z + 1)
        expected = Ka * (s / w**2) / (s**2 / w**2 + 2 * zeta * s / w + 1)
        got = (part.C @ np.linalg.solve(z * np.eye(part.order) - part.A, part.B) + part.D).item()
        assert abs(got - expected) <= 1e-12 * max(1.0, abs(expected))
    assert np.all(np.abs(np.linalg.eigvals(part.A)) < 1)


@pytest.mark.parametrize("structure, space, message", [
    ("pid+accband", {"acc_zeta": [0.0, 1.0]}, "'acc_zeta' is searched on a log scale"),
    ("pid+accband", {"acc_gain": [1.0, 100.0]}, "'acc_gain' must hold 0"),
    ("pid+acc", {"acc_zeta": [0.1, 1.0]}, "unknown key 'acc_zeta'"),
])
def test_bad_band_pass_space_is_one_line(structure, space, message):
    from tuner.spaces import SpaceError

    with pytest.raises(SpaceError, match=message) as caught:
        get_structure(structure).validate_space(space)
    assert "\n" not in str(caught.value)
