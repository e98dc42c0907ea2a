"""Search spaces: every sample is a real, proper, stable controller of the
declared order, faithful to its continuous prototype; bad spaces are one
clear SpaceError naming the key."""

import functools
import json
import math

import numpy as np
import optuna
import pytest
import scipy.optimize
from conftest import ROOT

from objectives import benchmark as bm
from objectives.controller import from_dict, load
from tuner.spaces import NYQUIST_HZ, SpaceError, get_structure, structure_help, suggest

optuna.logging.set_verbosity(optuna.logging.WARNING)

TS = bm.SAMPLE_TIME
N_SAMPLES = 200
SEED = 2008
REFERENCE_PID = {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}
SAMPLED = ("pid", "leadlag", "order1", "order2", "order3", "order5", "order8", "order13")
TF_STRUCTURES = SAMPLED[1:]
ORDERS = SAMPLED[2:]


@functools.cache
def sampled(name: str, discretization: str = "tustin", integrator: bool = True):
    """``(structure, space, [(params, controller), ..])``: N_SAMPLES random
    trials of an Optuna RandomSampler, drawn through :func:`suggest`."""
    structure = get_structure(name)
    settings = {}
    if name != "pid":
        settings["discretization"] = discretization
    if name.startswith("order"):
        settings["integrator"] = integrator
    space = structure.validate_space(settings)
    distributions = structure.distributions(space)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=SEED))
    samples = []
    for _ in range(N_SAMPLES):
        trial = study.ask()
        params = suggest(trial, distributions)
        samples.append((params, structure.controller(params, space)))
        study.tell(trial, 0.0)
    return structure, space, samples


def has_integrator(structure, space) -> bool:
    return space.get("integrator", True)  # pid and leadlag always integrate


def response(controller, z: complex) -> complex:
    """``C (zI - A)^-1 B + D`` of the realized controller."""
    if controller.order == 0:
        return complex(controller.D)
    resolvent = np.linalg.solve(z * np.eye(controller.order) - controller.A, controller.B)
    return complex(controller.C @ resolvent + controller.D)


def prototype_response(name: str, params: dict, integrator: bool, s: complex) -> complex:
    """The continuous prototype at ``s``, written out from the parameter names."""
    if name == "leadlag":
        w_i, w_z, w_p = (2 * math.pi * params[k] for k in ("integral_hz", "zero_hz", "pole_hz"))
        return params["gain"] * (1 + w_i / s) * (s / w_z + 1) / (s / w_p + 1)
    value = params["gain"] / s if integrator else complex(params["gain"])
    for key, frequency in params.items():
        if not key.endswith("_hz"):
            continue
        w = 2 * math.pi * frequency
        if key.endswith("_real_hz"):
            factor = s / w + 1
        else:
            zeta = params[key.replace("_hz", "_damping")]
            factor = (s / w) ** 2 + 2 * zeta * s / w + 1
        value = value * factor if key.startswith("zero") else value / factor
    return value


def prototype_poles(name: str, params: dict, integrator: bool) -> np.ndarray:
    """Continuous poles of the prototype, from the parameter names."""
    if name == "leadlag":
        return np.array([0.0, -2 * math.pi * params["pole_hz"]])
    poles = [0.0] if integrator else []
    for key, frequency in params.items():
        w = 2 * math.pi * frequency
        if key == "pole_real_hz":
            poles.append(-w)
        elif key.startswith("pole") and key.endswith("_hz"):
            poles += list(np.roots([1 / w**2, 2 * params[key.replace("_hz", "_damping")] / w, 1]))
    return np.array(poles, dtype=complex)


def max_matched_distance(a: np.ndarray, b: np.ndarray) -> float:
    assert a.size == b.size
    distance = np.abs(a[:, None] - b[None, :])
    rows, cols = scipy.optimize.linear_sum_assignment(distance)
    return float(np.max(distance[rows, cols], initial=0.0))


# --- Every sample is a real, proper, stable controller ------------------------

def check_samples(name: str, discretization: str = "tustin", integrator: bool = True) -> None:
    structure, space, samples = sampled(name, discretization, integrator)
    integrates = has_integrator(structure, space)
    for params, controller in samples:
        assert controller.order == structure.order, params
        for matrix in (controller.A, controller.B, controller.C, controller.D):
            assert np.all(np.isfinite(matrix)), params
        if controller.structure == "tf":
            num, den = (np.array(controller.spec[k]) for k in ("num", "den"))
            assert np.all(np.isfinite(num)) and np.all(np.isfinite(den))
            assert len(num) <= len(den) and den[0] == 1.0, params
        else:
            # pid: Tf > 0 keeps it proper; ss: proper by form.
            assert controller.structure == ("pid" if name == "pid" else "ss"), controller.spec
        assert name in controller.spec["description"]
        poles = np.linalg.eigvals(controller.A)
        assert np.all(np.abs(poles) <= 1 + 1e-9), (params, poles)
        at_one = np.abs(poles - 1) <= 1e-9
        assert at_one.sum() == (1 if integrates else 0), (params, poles)
        assert np.all(np.abs(poles[~at_one]) < 1), (params, poles)


@pytest.mark.parametrize("name", SAMPLED)
def test_samples_are_stable_proper_controllers(name):
    check_samples(name)


@pytest.mark.parametrize("name", TF_STRUCTURES)
def test_matched_samples_are_stable_proper_controllers(name):
    check_samples(name, "matched")


@pytest.mark.parametrize("name", ORDERS)
def test_samples_without_integrator_are_strictly_stable(name):
    check_samples(name, integrator=False)


def test_samples_span_the_space():
    # Random samples reach both ends of every range (none stuck in a corner).
    structure, space, samples = sampled("order5")
    for key, d in structure.distributions(space).items():
        values = np.array([params[key] for params, _ in samples])
        assert np.all((values >= d.low) & (values <= d.high)), key
        position = (np.log(values / d.low) / np.log(d.high / d.low) if d.log
                    else (values - d.low) / (d.high - d.low))
        assert position.min() < 0.1 and position.max() > 0.9, key


def test_high_orders_fall_back_to_a_cascade_state_space():
    """The float coefficients of a high-order polynomial with roots near z = 1
    have other, unstable roots: such samples are written as ss controllers."""
    structure, space, samples = sampled("order13")
    params, controller = samples[0]
    assert controller.structure == "ss"
    num, den = controller.transfer_function()
    assert np.max(np.abs(np.roots(den))) > 1.0  # what a tf file would have held
    assert np.max(np.abs(np.linalg.eigvals(controller.A))) <= 1.0
    # Low orders stay transfer functions, as in the controller file format.
    assert {c.structure for _, c in sampled("order2")[2]} == {"tf"}
    assert {c.structure for _, c in sampled("leadlag")[2]} == {"tf"}


# --- Faithful to the continuous prototype -------------------------------------

@pytest.mark.parametrize("name, integrator",
                         [("leadlag", True)] + [(n, i) for n in ORDERS for i in (True, False)])
def test_tustin_response_is_the_prototype_at_prewarped_frequency(name, integrator):
    frequencies = (0.1, 1.0, 10.0, 100.0, 400.0)
    _, _, samples = sampled(name, "tustin", integrator)
    for params, controller in samples:
        # Tustin: C(exp(j w Ts)) = C_c(j (2/Ts) tan(w Ts/2)), exactly.
        expected = np.array([prototype_response(name, params, integrator,
                                                1j * (2 / TS) * math.tan(math.pi * f * TS))
                             for f in frequencies])
        actual = np.array([response(controller, np.exp(2j * math.pi * f * TS))
                           for f in frequencies])
        # Errors scale with the controller's largest gain (D is its gain at Nyquist).
        scale = max(np.max(np.abs(expected)), abs(controller.D))
        assert np.max(np.abs(actual - expected)) <= 1e-4 * scale, params


@pytest.mark.parametrize("name", TF_STRUCTURES)
@pytest.mark.parametrize("discretization", ["tustin", "matched"])
def test_poles_are_the_mapped_prototype_poles(name, discretization):
    structure, space, samples = sampled(name, discretization)
    integrates = has_integrator(structure, space)
    for params, controller in samples:
        s = prototype_poles(name, params, integrates)
        if discretization == "matched":
            mapped = np.exp(s * TS)
        else:
            mapped = (1 + s * TS / 2) / (1 - s * TS / 2)
        assert max_matched_distance(mapped, np.linalg.eigvals(controller.A)) < 1e-6, params


def test_order2_gain_is_the_dc_gain_without_integrator():
    structure = get_structure("order2")
    params = {"gain": 37.0, "pole1_hz": 80.0, "pole1_damping": 0.3,
              "zero1_hz": 5.0, "zero1_damping": 0.7}
    for discretization in ("tustin", "matched"):
        space = structure.validate_space({"integrator": False, "discretization": discretization})
        controller = structure.controller(params, space)
        assert controller.structure == "tf"
        num, den = (np.array(controller.spec[k]) for k in ("num", "den"))
        assert num.sum() / den.sum() == pytest.approx(37.0, rel=1e-9)


def test_order2_gain_is_the_integral_gain_with_integrator():
    # C(s) ~ K/s well below every break frequency.
    structure = get_structure("order2")
    params = {"gain": 97.7, "pole_real_hz": 37.9, "zero1_hz": 1.02, "zero1_damping": 0.75}
    f = 0.01
    for discretization in ("tustin", "matched"):
        controller = structure.controller(params, {"discretization": discretization})
        value = response(controller, np.exp(2j * math.pi * f * TS))
        assert value == pytest.approx(97.7 / (2j * math.pi * f), rel=0.02)


def test_leadlag_high_frequency_gain():
    # K (1 + w_i/s)(s/w_z + 1)/(s/w_p + 1) -> K w_p/w_z as s -> inf; Tustin maps it to z = -1.
    structure = get_structure("leadlag")
    params = {"gain": 20.0, "integral_hz": 2.0, "zero_hz": 10.0, "pole_hz": 50.0}
    controller = structure.controller(params, {})
    num, den = (np.array(controller.spec[k]) for k in ("num", "den"))
    alternating = (-1.0) ** np.arange(len(num))
    assert (num @ alternating) / (den @ alternating) == pytest.approx(20.0 * 50.0 / 10.0, rel=1e-9)
    # and near the mid band it is about K times the lead.
    mid = response(controller, np.exp(2j * math.pi * 10.0 * TS))
    assert abs(mid) == pytest.approx(abs(prototype_response("leadlag", params, True,
                                                             2j * math.pi * 10.0)), rel=0.01)


# --- The pid structure and controller files -----------------------------------

def test_pid_samples_are_benchmark_pids():
    _, _, samples = sampled("pid")
    for params, controller in samples:
        assert controller.structure == "pid"
        assert {k: controller.spec[k] for k in REFERENCE_PID} == params


def test_params_of_round_trips_the_reference_pid():
    structure = get_structure("pid")
    reference = load(ROOT / "studies" / "reference_pid.json")
    params = structure.params_of(reference)
    assert params == REFERENCE_PID
    assert structure.controller(params).key() == reference.key()
    # As an enqueued trial: the sampler hands the same values back.
    distributions = structure.distributions()
    for key, distribution in distributions.items():
        assert distribution.low < params[key] < distribution.high, key
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=SEED))
    study.enqueue_trial(params)
    assert suggest(study.ask(), distributions) == params


def test_params_of_is_none_outside_the_structure():
    pid = from_dict({"type": "pid", **REFERENCE_PID})
    tf = from_dict({"type": "tf", "num": [1.0, -0.5], "den": [1.0, -0.9]})
    assert get_structure("pid").params_of(tf) is None
    assert get_structure("leadlag").params_of(pid) is None
    assert get_structure("order2").params_of(pid) is None
    # A PI (Kd = 0) has no point in log-uniform ranges.
    pi = from_dict({"type": "pid", **REFERENCE_PID, "Kd": 0})
    assert get_structure("pid").params_of(pi) is None


# --- Spaces and distributions -------------------------------------------------

def test_structure_names():
    for name in ("pid", "leadlag", *(f"order{n}" for n in range(1, 14)),
                 "pid+notch+lowpass", "pid+acc", "pid+notch+acc+lowpass"):
        assert get_structure(name).name == name
    assert [get_structure(f"order{n}").order for n in range(1, 14)] == list(range(1, 14))


@pytest.mark.parametrize("name", ["pid", "leadlag", "order1", "order6", "order13"])
def test_validated_space_is_plain_and_idempotent(name):
    structure = get_structure(name)
    space = structure.validate_space()
    assert space == structure.default_space()
    assert json.loads(json.dumps(space)) == space
    assert structure.validate_space(space) == space
    assert structure.validate_space({}) == space


def test_validate_space_merges_over_defaults_and_normalizes():
    structure = get_structure("order5")
    space = structure.validate_space({"frequency_hz": (1, 300), "integrator": False})
    assert space["frequency_hz"] == [1.0, 300.0]
    assert all(isinstance(v, float) for v in space["frequency_hz"])
    assert space["integrator"] is False
    assert space["gain"] == structure.default_space()["gain"]
    assert space["discretization"] == "tustin"
    below_nyquist = structure.validate_space({"frequency_hz": [1, NYQUIST_HZ - 1]})
    assert below_nyquist["frequency_hz"] == [1.0, 999.0]


def test_default_pid_space_holds_the_reference_pid_comfortably():
    distributions = get_structure("pid").distributions()
    for key, value in REFERENCE_PID.items():
        d = distributions[key]
        assert isinstance(d, optuna.distributions.FloatDistribution) and d.log
        # At least a factor 5 from either bound.
        assert d.low * 5 <= value <= d.high / 5, key


def test_order_parameter_names_and_distributions():
    structure = get_structure("order5")
    distributions = structure.distributions()
    assert list(distributions) == ["gain", "pole1_hz", "pole1_damping", "pole2_hz",
                                   "pole2_damping", "zero1_hz", "zero1_damping", "zero2_hz",
                                   "zero2_damping", "zero_real_hz"]
    assert list(structure.distributions({"integrator": False})) == [
        "gain", "pole1_hz", "pole1_damping", "pole2_hz", "pole2_damping", "pole_real_hz",
        "zero1_hz", "zero1_damping", "zero2_hz", "zero2_damping", "zero_real_hz"]
    for key, d in distributions.items():
        assert isinstance(d, optuna.distributions.FloatDistribution)
        assert d.log == (not key.endswith("_damping")), key
    assert list(get_structure("order1").distributions()) == ["gain", "zero_real_hz"]
    assert list(get_structure("leadlag").distributions()) == ["gain", "integral_hz", "zero_hz",
                                                              "pole_hz"]
    # Each pole and zero of order n: n poles (integrator included), n zeros.
    for n in range(1, 14):
        names = get_structure(f"order{n}").distributions()
        poles = sum(2 if k.endswith("_hz") and k[4].isdigit() else 1
                    for k in names if k.startswith("pole") and k.endswith("_hz"))
        zeros = sum(2 if k[4].isdigit() else 1
                    for k in names if k.startswith("zero") and k.endswith("_hz"))
        assert (poles + 1, zeros) == (n, n)


def test_suggest_records_every_distribution_in_the_trial():
    distributions = {
        "x": optuna.distributions.FloatDistribution(1.0, 10.0, log=True),
        "y": optuna.distributions.FloatDistribution(0.0, 1.0),
        "n": optuna.distributions.IntDistribution(1, 5),
        "kind": optuna.distributions.CategoricalDistribution(["a", "b"]),
    }
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=SEED))
    trial = study.ask()
    params = suggest(trial, distributions)
    assert params == trial.params and list(params) == list(distributions)
    assert trial.distributions == distributions


def test_controller_names_a_missing_parameter():
    with pytest.raises(SpaceError) as info:
        get_structure("order3").controller({"gain": 1.0, "pole1_hz": 10.0}, {})
    assert info.value.field == "pole1_damping"
    assert "'pole1_damping'" in str(info.value)


# --- Every bad space is one SpaceError naming the key -------------------------

BAD_SPACES = {
    "unknown_key": ("pid", {"Kq": [1, 2]}, "Kq", "unknown key 'Kq'"),
    "unknown_key_order": ("order5", {"gains": [1, 2]}, "gains", "unknown key 'gains'"),
    "leadlag_damping": ("leadlag", {"damping": [0.1, 1.0]}, "damping", "unknown key"),
    "leadlag_integrator": ("leadlag", {"integrator": False}, "integrator", "unknown key"),
    "string_range": ("pid", {"Kp": "fast"}, "Kp", "must be a range [low, high]"),
    "number_range": ("pid", {"Kp": 5}, "Kp", "must be a range [low, high]"),
    "three_bounds": ("pid", {"Kp": [1, 2, 3]}, "Kp", "two numbers"),
    "string_bound": ("order2", {"gain": [1, "10"]}, "gain", "two numbers"),
    "bool_bound": ("order2", {"gain": [True, 10]}, "gain", "two numbers"),
    "inf_bound": ("pid", {"Ki": [1, math.inf]}, "Ki", "finite"),
    "inverted": ("pid", {"Kd": [20, 0.1]}, "Kd", "inverted"),
    "inverted_damping": ("order4", {"damping": [1.5, 0.05]}, "damping", "inverted"),
    "empty": ("pid", {"Tf": [0.01, 0.01]}, "Tf", "empty"),
    "zero_log_bound": ("pid", {"Ki": [0, 10]}, "Ki", "must be > 0"),
    "negative_gain": ("order3", {"gain": [-1, 10]}, "gain", "must be > 0"),
    "zero_frequency": ("leadlag", {"frequency_hz": [0, 100]}, "frequency_hz", "must be > 0"),
    "zero_damping": ("order2", {"damping": [0, 1]}, "damping", "must be > 0"),
    "nyquist": ("order3", {"frequency_hz": [1, 1000]}, "frequency_hz", "Nyquist"),
    "above_nyquist": ("leadlag", {"frequency_hz": [1, 1500]}, "frequency_hz", "Nyquist"),
    "integrator_text": ("order3", {"integrator": "yes"}, "integrator", "true or false"),
    "integrator_int": ("order3", {"integrator": 1}, "integrator", "true or false"),
    "discretization": ("order3", {"discretization": "zoh"}, "discretization",
                       '"tustin" or "matched"'),
    "discretization_case": ("leadlag", {"discretization": "Tustin"}, "discretization", "tustin"),
    "discretization_type": ("order1", {"discretization": 1}, "discretization", "tustin"),
    "not_a_table": ("pid", [1, 2], "space", "must be a table"),
}


@pytest.mark.parametrize("case", BAD_SPACES)
def test_bad_space_is_a_space_error_naming_the_key(case):
    name, space, field, fragment = BAD_SPACES[case]
    structure = get_structure(name)
    with pytest.raises(SpaceError) as info:
        structure.validate_space(space)
    message = str(info.value)
    assert info.value.field == field
    assert field in message and fragment in message
    assert "\n" not in message
    assert isinstance(info.value, ValueError)
    # distributions() validates too.
    with pytest.raises(SpaceError):
        structure.distributions(space)


@pytest.mark.parametrize("name", ["order0", "foo", "PID", "order", "order05", "pid+", "pid+foo",
                                  "pid++notch", "notch"])
def test_unknown_structure(name):
    with pytest.raises(SpaceError) as info:
        get_structure(name)
    assert info.value.field == "structure"
    # The message lists the families from the registry, one line.
    assert str(info.value) == f"unknown structure '{name}' (use {structure_help()})"
    assert "pid+<section>" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("name, fragment", [("order14", "order must be 1..13, got 14"),
                                            ("pid+notch+notch+notch+notch+notch+notch",
                                             "order 14 is above 13")])
def test_structure_too_high_order(name, fragment):
    with pytest.raises(SpaceError) as info:
        get_structure(name)
    assert str(info.value) == f"structure '{name}': {fragment}"
