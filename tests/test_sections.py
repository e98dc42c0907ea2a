"""PID + sections structures: the PID is a point of every one of them, and
every sample is a real, proper, stable cascade of the declared order."""

import numpy as np
import optuna
import pytest
from conftest import ROOT

from objectives.controller import from_dict, load
from objectives.evaluate import Evaluator
from tuner.spaces import SECTION_KINDS, SpaceError, get_structure, suggest

optuna.logging.set_verbosity(optuna.logging.WARNING)

STRUCTURES = ("pid+notch", "pid+lowpass", "pid+lead", "pid+notch+notch+lowpass",
              "pid+lead+notch+lowpass")


def frequency_response(controller, points=64):
    z = np.exp(1j * np.linspace(1e-3, np.pi, points))
    A, B, C, D = controller.A, controller.B, controller.C, controller.D
    eye = np.eye(controller.order)
    return np.array([C @ np.linalg.solve(zk * eye - A, B) + D for zk in z])


@pytest.mark.parametrize("name", STRUCTURES)
def test_pid_embedding_is_the_same_controller(name):
    """reference PID -> parameters -> a controller with the PID's response, and
    outputs bit for bit: the sections at identity pass u through."""
    structure = get_structure(name)
    space = structure.validate_space({})
    pid = load(ROOT / "studies" / "reference_pid.json")
    params = structure.params_of(pid, space)
    assert set(params) == set(structure.distributions(space))
    for key, distribution in structure.distributions(space).items():
        assert distribution.low < params[key] < distribution.high, key
    controller = structure.controller(params, space)
    assert controller.order == structure.order
    assert np.allclose(frequency_response(controller), frequency_response(pid), rtol=1e-12)
    # The sections' states do not reach the output: C is zero on them, D is the PID's.
    assert np.all(controller.C[:structure.order - 2] == 0.0)
    assert controller.D == pid.D


def test_pid_embedding_scores_identically():
    evaluator = Evaluator()
    pid = load(ROOT / "studies" / "reference_pid.json")
    structure = get_structure("pid+notch+notch+lowpass")
    space = structure.validate_space({})
    embedded = structure.controller(structure.params_of(pid, space), space)
    assert evaluator.evaluate_role(embedded, "C2").V_C2 == evaluator.evaluate_role(pid, "C2").V_C2


def test_not_a_pid_has_no_parameters():
    structure = get_structure("pid+notch")
    tf = from_dict({"type": "tf", "num": [1.0, -0.5], "den": [1.0, -0.9]})
    assert structure.params_of(tf) is None
    assert structure.params_of(from_dict({"type": "pid", "Kp": 1, "Ki": 1, "Kd": 0, "Tf": 0})) is None


@pytest.mark.parametrize("name", STRUCTURES)
@pytest.mark.parametrize("discretization", ["tustin", "matched"])
def test_samples_are_stable_proper_and_of_the_order(name, discretization):
    structure = get_structure(name)
    space = structure.validate_space({"discretization": discretization})
    distributions = structure.distributions(space)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=3))
    for _ in range(60):
        trial = study.ask()
        params = suggest(trial, distributions)
        controller = structure.controller(params, space)
        study.tell(trial, 0.0)
        assert controller.structure == "ss" and controller.order == structure.order
        radii = np.sort(np.abs(np.linalg.eigvals(controller.A)))
        # One integrator at exactly 1; every other pole strictly inside.
        assert radii[-1] == pytest.approx(1.0, abs=1e-12) and radii[-2] < 1.0
        assert np.all(np.isfinite(frequency_response(controller, points=8)))


def test_section_names_and_order():
    structure = get_structure("pid+notch+lead+notch")
    assert structure.order == 2 + 2 + 1 + 2
    assert list(structure.distributions()) == [
        "Kp", "Ki", "Kd", "Tf", "notch1_hz", "notch1_zeta_zero", "notch1_zeta_pole",
        "lead1_hz", "lead1_ratio", "notch2_hz", "notch2_zeta_zero", "notch2_zeta_pole"]
    assert set(structure.default_space()) == {"Kp", "Ki", "Kd", "Tf", "notch_hz", "notch_damping",
                                              "lead_hz", "lead_ratio", "discretization"}
    assert set(SECTION_KINDS) == {"notch", "lowpass", "lead"}


def test_notch_is_a_notch():
    structure = get_structure("pid+notch")
    space = structure.validate_space({})
    pid = load(ROOT / "studies" / "reference_pid.json")
    params = structure.params_of(pid, space) | {"notch1_hz": 30.0, "notch1_zeta_zero": 0.02,
                                                "notch1_zeta_pole": 0.5}
    controller = structure.controller(params, space)
    w = 2 * np.pi * 30.0 * 5e-4
    # Tustin warps 30 Hz only slightly at 2 kHz sampling: the gain dips there.
    z = np.exp(1j * np.array([w * 0.5, w, w * 2]))
    ratio = [abs((controller.C @ np.linalg.solve(zk * np.eye(4) - controller.A, controller.B)
                  + controller.D) / (pid.C @ np.linalg.solve(zk * np.eye(2) - pid.A, pid.B) + pid.D))
             for zk in z]
    assert ratio[1] < 0.1 < ratio[0] and ratio[1] < ratio[2]


@pytest.mark.parametrize("space, field", [({"lowpass_ratio": [2.0, 30.0]}, "lowpass_ratio"),
                                          ({"notch_hz": [0.0, 10.0]}, "notch_hz"),
                                          ({"notch_damping": [1.0, 0.5]}, "notch_damping"),
                                          ({"zero_hz": [1.0, 2.0]}, "zero_hz")])
def test_bad_section_spaces(space, field):
    structure = get_structure("pid+notch+lowpass")
    with pytest.raises(SpaceError) as info:
        structure.params_of(load(ROOT / "studies" / "reference_pid.json"),
                            structure.validate_space(space))
    assert info.value.field == field and "\n" not in str(info.value)
