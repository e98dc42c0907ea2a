"""Per-parameter [space] keys (notch1_hz, notch2_zeta_pole, acc_lowpass1_hz, pole1_hz, ..)
over the shared keys of a kind (notch_hz, notch_damping, ..), and studies stored
with the shared keys only, which must still resume."""

import json

import numpy as np
import optuna
import pytest
from conftest import ROOT
from optuna.distributions import FloatDistribution
from test_run import FINISHED, tuner
from test_run import load as load_study

from objectives.controller import load
from tuner.spaces import SpaceError, get_structure
from tuner.study import StudyFileError, load_study_file

REFERENCE = ROOT / "studies" / "reference_pid.json"
TWO_BANDS = {"notch_hz": [3.0, 300.0], "notch1_hz": [5.0, 50.0], "notch2_hz": [80.0, 300.0],
             "notch2_zeta_zero": [0.005, 0.1]}
#: The space that a pid+notch+notch study with the file's shared keys stored in its
#: definition before per-parameter keys existed (tuner/spaces.py of commit 54f8638).
STORED_BEFORE = {"Kp": [5.0, 100.0], "Ki": [1.0, 2000.0], "Kd": [0.1, 20.0], "Tf": [0.0005, 0.05],
                 "notch_hz": [3.0, 300.0], "notch_damping": [0.005, 2.0], "discretization": "tustin"}


def log_range(low, high):
    return FloatDistribution(low, high, log=True)


def response(controller, points=(0.01, 0.3, 1.0, 2.5)):
    """C(z) at a few points of the unit circle (rad/sample)."""
    n = controller.A.shape[0]
    return np.array([(controller.C @ np.linalg.solve(np.exp(1j * w) * np.eye(n) - controller.A,
                                                     controller.B) + controller.D).item()
                     for w in points])


def test_two_notches_get_their_own_ranges_and_samples_respect_them():
    structure = get_structure("pid+notch+notch")
    distributions = structure.distributions(TWO_BANDS)
    assert distributions["notch1_hz"] == log_range(5.0, 50.0)
    assert distributions["notch2_hz"] == log_range(80.0, 300.0)
    assert distributions["notch2_zeta_zero"] == log_range(0.005, 0.1)
    # The parameters without a key of their own keep the shared (default) range.
    for name in ("notch1_zeta_zero", "notch1_zeta_pole", "notch2_zeta_pole"):
        assert distributions[name] == log_range(0.01, 1.0)

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    samples = {name: [] for name in distributions}
    for _ in range(300):
        trial = study.ask(distributions)
        for name, value in trial.params.items():
            samples[name].append(value)
        study.tell(trial, 0.0)
    for name, distribution in distributions.items():
        assert distribution.low <= min(samples[name]) and max(samples[name]) <= distribution.high
    # Each notch covers its own band: its samples fill it, end to end.
    assert min(samples["notch1_hz"]) < 6.0 and max(samples["notch1_hz"]) > 40.0
    assert min(samples["notch2_hz"]) < 90.0 and max(samples["notch2_hz"]) > 250.0


def test_shared_keys_are_the_default_of_every_section_of_their_kind():
    structure = get_structure("pid+notch+notch+lowpass")
    shared = structure.distributions({"notch_hz": [10.0, 200.0], "notch_damping": [0.02, 0.5]})
    for i in (1, 2):
        assert shared[f"notch{i}_hz"] == log_range(10.0, 200.0)
        assert shared[f"notch{i}_zeta_zero"] == shared[f"notch{i}_zeta_pole"] == log_range(0.02, 0.5)
    # A key of one section overrides the shared one for that parameter alone.
    one = structure.distributions({"notch_hz": [10.0, 200.0], "notch2_hz": [100.0, 400.0],
                                   "lowpass1_zeta": [0.3, 0.9]})
    assert one["notch1_hz"] == log_range(10.0, 200.0) and one["notch2_hz"] == log_range(100.0, 400.0)
    assert one["lowpass1_zeta"] == log_range(0.3, 0.9)
    assert one["lowpass1_ratio"] == log_range(0.3, 30.0)


def test_every_parameter_name_is_a_space_key():
    cases = {"pid+notch+lead+lowpass": ("notch1_zeta_pole", "lead1_ratio", "lowpass1_hz"),
             "pid+notch+acc+lowpass": ("notch1_hz", "acc_lowpass1_hz", "acc_lowpass1_zeta"),
             "order5": ("pole1_hz", "zero2_damping", "zero_real_hz"),
             "leadlag": ("integral_hz", "zero_hz", "pole_hz")}
    for name, keys in cases.items():
        structure = get_structure(name)
        assert set(keys) <= set(structure.distributions())
        for key in keys:
            bounds = ([0.2, 0.8] if key.endswith(("damping", "zeta", "zeta_pole"))
                      else [0.5, 4.0] if key.endswith("ratio") else [2.0, 9.0])
            distribution = structure.distributions({key: bounds})[key]
            assert [distribution.low, distribution.high] == bounds
    # order<n>'s dampings stay linear with a range of their own; its parameters
    # follow the integrator.
    order5 = get_structure("order5")
    assert not order5.distributions({"pole1_damping": [0.2, 0.8]})["pole1_damping"].log
    real = order5.distributions({"integrator": False, "pole_real_hz": [2.0, 9.0]})["pole_real_hz"]
    assert real == log_range(2.0, 9.0)


def test_old_shared_keys_normalize_as_before():
    """A study's stored definition holds the normalized space: with the shared keys
    only, it is what it was before per-parameter keys, so the study resumes."""
    structure = get_structure("pid+notch+notch")
    space = structure.validate_space({"Kp": [5.0, 100.0], "notch_hz": [3.0, 300.0],
                                      "notch_damping": [0.005, 2.0]})
    assert json.dumps(space) == json.dumps(STORED_BEFORE)
    assert structure.validate_space(space) == space
    # The per-parameter keys given are kept beside the shared ones.
    assert structure.validate_space(TWO_BANDS) == {**structure.validate_space({}), **TWO_BANDS}


@pytest.mark.parametrize("name, space, field, fragment", [
    ("pid+notch+notch", {"notch3_hz": [1.0, 2.0]}, "notch3_hz", "unknown key 'notch3_hz'"),
    ("pid+notch", {"notch1_damping": [0.1, 1.0]}, "notch1_damping", "notch1_zeta_pole"),
    ("pid+notch+acc", {"acc_notch1_hz": [1.0, 2.0]}, "acc_notch1_hz", "unknown key"),
    ("order5", {"pole_real_hz": [1.0, 2.0]}, "pole_real_hz", "unknown key"),   # the integrator
    ("pid+notch+notch", {"notch2_hz": [0.0, 10.0]}, "notch2_hz", "log scale"),
    ("pid+lowpass", {"lowpass1_ratio": [2.0, 30.0]}, "lowpass1_ratio", "must hold 1"),
    ("pid+lead", {"lead1_ratio": [1.0, 0.1]}, "lead1_ratio", "inverted"),
    ("order3", {"pole1_hz": [1.0, 1500.0]}, "pole1_hz", "Nyquist"),
    ("order3", {"zero1_damping": [0.0, 1.0]}, "zero1_damping", "must be > 0"),
    ("pid+notch+notch", {"notch2_zeta_zero": [0.01, 0.1], "notch2_zeta_pole": [0.2, 1.0]},
     "notch2_zeta_zero", "must overlap"),
    ("pid+notch", {"notch_damping": [0.01, 0.1], "notch1_zeta_pole": [0.2, 1.0]},
     "notch1_zeta_pole", "notch1_zeta_zero [0.01, 0.1] (from 'notch_damping')"),
])
def test_bad_section_key_is_one_line_naming_it(name, space, field, fragment):
    with pytest.raises(SpaceError) as info:
        get_structure(name).validate_space(space)
    assert info.value.field == field and field in str(info.value)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_unknown_key_in_a_study_file_lists_the_valid_ones(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "bad"\nstructure = "pid+notch+notch"\nn_trials = 2\n'
                    "[space]\nnotch3_hz = [80.0, 300.0]\n")
    with pytest.raises(StudyFileError) as info:
        load_study_file(path)
    message = str(info.value)
    assert message.startswith(f"{path}: field 'space.notch3_hz': unknown key 'notch3_hz'")
    for valid in ("notch_hz", "notch_damping", "notch1_hz", "notch2_zeta_zero", "notch2_zeta_pole"):
        assert valid in message
    assert "\n" not in message
    done = tuner(tmp_path, "run", path)
    assert done.returncode == 2 and done.stderr.strip().endswith(f"error: {message}")
    assert len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "results").exists()


def test_enqueued_pid_sits_inside_per_section_ranges():
    """The sections of an embedded PID are at their identity inside each
    section's own range, and the controller is the PID's (issue 23 item 1, a
    PID gain outside its range, is another matter)."""
    structure = get_structure("pid+notch+notch")
    space = structure.validate_space({**TWO_BANDS, "notch1_zeta_zero": [0.001, 0.05],
                                      "notch1_zeta_pole": [0.03, 0.9]})
    pid = load(REFERENCE)
    params = structure.params_of(pid, space)
    for name, distribution in structure.distributions(space).items():
        assert distribution.low <= params[name] <= distribution.high, name
    # Equal dampings, inside both ranges: the section equals 1.
    assert params["notch1_zeta_zero"] == params["notch1_zeta_pole"]
    assert 0.03 <= params["notch1_zeta_zero"] <= 0.05
    assert np.allclose(response(structure.controller(params, space)), response(pid), rtol=1e-9)


def write(folder, space, n_trials):
    path = folder / "bands.toml"
    path.write_text(
        f'name = "bands"\nstorage = "sqlite:///{folder}/bands.db"\nstructure = "pid+notch+notch"\n'
        f'sampler = "random"\nseed = 5\nn_trials = {n_trials}\nn_jobs = 1\nenqueue = ["{REFERENCE}"]\n'
        "[space]\n" + "".join(f"{key} = {json.dumps(value)}\n" for key, value in space.items()))
    return path


def finished_trials(folder):
    return [t for t in load_study(folder, "bands").get_trials() if t.state in FINISHED]


def test_a_run_samples_each_notch_in_its_band(tmp_path):
    path = write(tmp_path, {"Kp": [5.0, 100.0], **TWO_BANDS}, n_trials=4)
    done = tuner(tmp_path, "run", path)
    assert done.returncode == 0, done.stderr
    trials = finished_trials(tmp_path)
    assert len(trials) == 4
    for trial in trials:
        assert 5.0 <= trial.params["notch1_hz"] <= 50.0
        assert 80.0 <= trial.params["notch2_hz"] <= 300.0
        assert 0.005 <= trial.params["notch2_zeta_zero"] <= 0.1
        assert trial.distributions["notch2_hz"] == log_range(80.0, 300.0)
    assert trials[0].user_attrs["source"].startswith("enqueued")


def test_a_study_stored_with_shared_keys_resumes(tmp_path):
    shared = {"Kp": [5.0, 100.0], "notch_hz": [3.0, 300.0], "notch_damping": [0.005, 2.0]}
    path = write(tmp_path, shared, n_trials=2)
    assert tuner(tmp_path, "run", path).returncode == 0
    stored = load_study(tmp_path, "bands").user_attrs["definition"]
    assert stored["space"] == STORED_BEFORE   # what the code before this change stored

    path = write(tmp_path, shared, n_trials=4)
    again = tuner(tmp_path, "run", path)
    assert again.returncode == 0, again.stderr
    assert len(finished_trials(tmp_path)) == 4

    # A range of one section's own is a changed space: refused, the study as it was.
    path = write(tmp_path, {**shared, "notch2_hz": [80.0, 300.0]}, n_trials=6)
    changed = tuner(tmp_path, "run", path)
    assert changed.returncode == 2 and "field 'space'" in changed.stderr
    assert len(changed.stderr.strip().splitlines()) == 1
    assert len(load_study(tmp_path, "bands").get_trials()) == 4
    assert load_study(tmp_path, "bands").user_attrs["definition"] == stored
