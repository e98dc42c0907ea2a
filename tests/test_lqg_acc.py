"""The two-sensor LQG design (``objectives.lqg.lqg_acc_realization``) and its
structure ``lqg+acc``: the augmented model's delay structure by hand, the
motor-only design in the limit of a useless accelerometer, stable loops at the
default middle, and a study that runs, exports and re-evaluates."""

import json
import math

import numpy as np
import pytest
from conftest import ROOT
from test_run import tuner

from objectives import benchmark as bm
from objectives import lqg
from objectives.constraints import linear_output, spectral_radii
from objectives.controller import MultiInputController, from_dict, load, state_space_controller
from objectives.models import NOMINAL
from tuner.spaces import get_structure

#: The best motor-only design of studies/lqg.toml (docs/lqg.md).
BEST = (3.366, 1.148, 0.4443, 4.181, 0.04285)


def middle(structure, space):
    return {key: math.sqrt(space[key][0] * space[key][1]) for key in structure.PARAMETERS}


@pytest.mark.parametrize("d", [1, 2])
@pytest.mark.parametrize("torque_feedthrough", [None, 0.7])
def test_augmented_model_by_hand(d, torque_feedthrough, monkeypatch):
    """The benchmark's acceleration has a direct term from the tool torque only
    (the motor torque acts through the springs); a plant with one from the
    motor torque (here patched in, 0.7) gets it in ``Ga``: the measurement read
    at k depends on u(k - d), which the filter knows."""
    if torque_feedthrough is not None:
        def patched(params, output, k1="high", _original=lqg.linearize_output):
            Cy, Dy, Dyv = _original(params, output, k1)
            return Cy, Dy + (torque_feedthrough if output == "tool_acceleration" else 0.0), Dyv

        monkeypatch.setattr(lqg, "linearize_output", patched)
    model = lqg.augmented_model(NOMINAL.parameters, "mid", lqg.BOTH_SENSORS, d)
    n = 8 + 2 * d + 1
    assert model.Fa.shape == (n, n) and model.H.shape == (2, n) and model.Ga.shape == (n,)
    line_m, line_a, w = slice(8, 8 + d), slice(8 + d, 8 + 2 * d), n - 1
    Cq, Dq = linear_output(NOMINAL.parameters, "motor_angle", "mid")
    Ca, Da, Dav = (np.ravel(m) for m in lqg.linearize_output(np.array(NOMINAL.parameters),
                                                             "tool_acceleration", "mid"))
    assert Dq == 0 and Dav[0] != 0 and Da[0] == (torque_feedthrough or 0.0)
    # Each line's first tap takes its output at t_k: u(k) (known) and the
    # disturbance w enter the acceleration's directly.
    np.testing.assert_array_equal(model.Fa[8, :8], Cq)
    np.testing.assert_array_equal(model.Fa[8 + d, :8], Ca)
    assert model.Fa[8, w] == model.Ga[8] == 0.0
    assert model.Fa[8 + d, w] == model.Ga[8 + d] == Da[0]
    assert model.Gv[8 + d] == Dav[0] and model.Gv[8] == 0.0
    # The lines shift and nothing else reads them; the controller reads their ends.
    for line in (line_m, line_a):
        block = model.Fa[line, line]
        np.testing.assert_array_equal(block, np.eye(d, k=-1))
    assert not np.any(model.Fa[:, 8 + d - 1]) and not np.any(model.Fa[:, 8 + 2 * d - 1])
    expected_H = np.zeros((2, n))
    expected_H[0, 8 + d - 1] = expected_H[1, 8 + 2 * d - 1] = 1.0
    np.testing.assert_array_equal(model.H, expected_H)
    assert model.Fa[w, w] == 1.0 and np.count_nonzero(model.Fa[w]) == 1
    np.testing.assert_array_equal(model.Fa[:8, w], model.Ga[:8])   # w acts like u


def test_realization_shapes_and_integrator():
    A, B, C, D = lqg.lqg_acc_realization(*BEST)
    assert A.shape == (lqg.ACC_ORDER, lqg.ACC_ORDER) == (11, 11)
    assert B.shape == (11, 2) and C.shape == (11,) and D.shape == (2,)
    assert np.min(np.abs(np.linalg.eigvals(A) - 1)) < 1e-6   # the disturbance estimate


@pytest.mark.parametrize("point", [BEST, "middle"])
def test_a_useless_accelerometer_gives_the_motor_only_design(point):
    """With the acceleration's noise 1e6 times the benchmark's the filter
    ignores it: the acceleration input's gains vanish, the motor input's
    response and the closed loops are those of the motor-only LQG."""
    if point == "middle":
        structure = get_structure("lqg")
        point = tuple(middle(structure, structure.validate_space({})).values())
    motor_only = state_space_controller(*lqg.lqg_realization(*point))
    A, B, C, D = lqg.lqg_acc_realization(*point, 1e6)
    both = from_dict({"type": "ss_multi", "sensors": list(lqg.BOTH_SENSORS), "A": A.tolist(),
                      "B": B.tolist(), "C": C.tolist(), "D": D.tolist()})
    assert abs(D[1]) < 1e-9 * abs(D[0]) and np.max(np.abs(B[:, 1])) < 1e-9 * np.max(np.abs(B[:, 0]))
    for hz in (0.1, 3.0, 30.0, 300.0):
        z = np.exp(2j * np.pi * hz * bm.SAMPLE_TIME)

        def response(A, B, C, D):
            return C @ np.linalg.solve(z * np.eye(len(A)) - A, B) + D

        assert response(A, B[:, 0], C, D[0]) == pytest.approx(
            response(motor_only.A, motor_only.B, motor_only.C, motor_only.D), rel=1e-6)
    want, got = spectral_radii(NOMINAL.parameters, motor_only), spectral_radii(NOMINAL.parameters, both)
    for slope in want:
        assert got[slope] == pytest.approx(want[slope], abs=1e-7)


def test_trusting_the_accelerometer_changes_the_design():
    _, B, _, D = lqg.lqg_acc_realization(*BEST, 1.0)
    assert abs(D[1]) > 1e-3 and np.max(np.abs(B[:, 1])) > 1e-3


def test_default_middle_is_stable_at_every_slope():
    structure = get_structure("lqg+acc")
    space = structure.validate_space({})
    controller = structure.controller(middle(structure, space), space)
    assert isinstance(controller, MultiInputController)
    assert controller.sensors == lqg.BOTH_SENSORS and controller.order == structure.order == 11
    radii = spectral_radii(NOMINAL.parameters, controller)
    assert max(radii.values()) < bm.SPECTRAL_RADIUS_LIMIT, radii


def test_structure_file_round_trip_params_of_and_a_failed_design(tmp_path):
    structure = get_structure("lqg+acc")
    space = structure.validate_space({})
    params = {**dict(zip(structure.PARAMETERS[:5], BEST)), "acceleration_noise": 3.0}
    assert list(structure.distributions(space)) == list(structure.PARAMETERS)
    assert structure.distributions(space)["acceleration_noise"].log
    controller = structure.controller(params, space)
    path = tmp_path / "c.json"
    path.write_text(json.dumps({**controller.to_dict(), "provenance": {
        "structure": "lqg+acc", "parameters": params, "space": space}}))
    loaded = load(path)
    assert loaded.key() == controller.key()
    assert structure.params_of(loaded, space) == params
    assert structure.params_of(load(ROOT / "studies" / "reference_pid.json"), space) is None
    # The motor-only structure does not take it for one of its own.
    assert get_structure("lqg").params_of(loaded) is None
    with pytest.raises(ValueError, match="'acceleration_noise' of structure 'lqg\\+acc' must be > 0"):
        structure.controller({**params, "acceleration_noise": 0.0}, space)


def test_lqg_plus_acc_is_not_lqg_with_a_tool_acceleration_filter():
    # "lqg+acc" is this structure, "lqg+acc+lowpass" still the lqg with Ka/(s + w0) sections.
    assert type(get_structure("lqg+acc")).__name__ == "LQGAccStructure"
    assert type(get_structure("lqg+acc+lowpass")).__name__ == "ToolAccelerationStructure"


def test_a_study_runs_exports_and_its_export_re_evaluates_exactly(tmp_path):
    """The enqueued PID is the baseline; two sampled designs are ss_multi
    controllers; the exported best evaluates to what the study stored."""
    study = tmp_path / "lqg_acc.toml"
    study.write_text(
        f'name = "lqg_acc"\nstorage = "sqlite:///{tmp_path}/lqg_acc.db"\ntarget = "c2"\n'
        'objectives = ["V"]\nstructure = "lqg+acc"\nsampler = "random"\nseed = 2\n'
        f'n_trials = 3\nn_jobs = 1\nearly_stopping = false\n'
        f'enqueue = ["{ROOT / "studies" / "reference_pid.json"}"]\n'
        "[space]\ntool_weight = [3.0, 3.5]\nvelocity_weight = [1.0, 1.2]\n"
        "motor_noise = [0.4, 0.5]\ntool_noise = [4.0, 4.4]\ndrift_noise = [0.04, 0.045]\n"
        "acceleration_noise = [30.0, 100.0]\n")
    run = tuner(tmp_path, "run", study)
    assert run.returncode == 0, run.stderr
    exported = tuner(tmp_path, "export", study)
    assert exported.returncode == 0, exported.stderr
    best = tmp_path / "results" / "lqg_acc" / "best_controller.json"
    controller = load(best)
    assert isinstance(controller, MultiInputController)
    assert controller.spec["provenance"]["structure"] == "lqg+acc"
    evaluated = tuner(tmp_path, "evaluate", best, "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    V = json.loads(evaluated.stdout)["V"]
    assert f"V = {V:.4f}" in controller.spec["description"]
    assert V < 151.4   # better than the enqueued reference PID
