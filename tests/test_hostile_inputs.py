"""Hostile inputs (issue 23): each is a result, or one line naming the file,
field or value and exit 2 -- never a traceback, and nothing written on a
refused input."""

import json

import pytest
from conftest import cli_in_process
from optuna.trial import TrialState
from test_run import load, tuner, write_study

from objectives.controller import ControllerFileError
from objectives.controller import load as load_controller
from tuner.study import StudyFileError, load_study_file

PID = {"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}
PID_TEXT = '"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042'


def refused(done, *parts: str) -> str:
    """The one stderr line of a command that refused its input (exit 2)."""
    assert done.returncode == 2, (done.returncode, done.stderr)
    assert "Traceback" not in done.stderr and done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    for part in parts:
        assert part in lines[0], lines[0]
    return lines[0]


def with_seed(folder, seed, name="tiny"):
    path = write_study(folder, name=name)
    path.write_text(path.read_text().replace("seed = 3\n", f"seed = {seed}\n"))
    return path


# --- 1. an enqueued controller outside [space] ----------------------------------------

@pytest.mark.parametrize("sampler", ["cmaes", "tpe"])
def test_enqueued_controller_outside_the_space_is_evaluated_and_stored(tmp_path, sampler):
    # The reference PID has Kp 22.9, below the narrowed range: evaluated, stored without
    # parameters (it crashed run with "isn't contained in the distribution", 0 trials).
    study_file = write_study(tmp_path, n_trials=2)
    study_file.write_text(study_file.read_text().replace("Kp = [5.0, 100.0]", "Kp = [30.0, 100.0]")
                          .replace('sampler = "tpe"', f'sampler = "{sampler}"'))
    done = tuner(tmp_path, "run", study_file)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    notes = [line for line in done.stderr.splitlines() if line.startswith("note: enqueued ")]
    assert len(notes) == 1 and "Kp = 22.9 lies outside the space's [30, 100]" in notes[0], \
        done.stderr
    trials = load(tmp_path).trials
    start = trials[0]
    assert start.state == TrialState.COMPLETE and start.params == {}
    assert start.user_attrs["source"].startswith("enqueued: ")
    assert start.values[0] == pytest.approx(104.815, abs=1e-3)
    assert len(trials) == 2
    assert all(30.0 <= t.params["Kp"] <= 100.0 for t in trials[1:])


# --- 2. seeds ------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [-1, 2**32, 1099511627776, 12345678901234567890123])
def test_seed_out_of_range_is_one_line(tmp_path, seed):
    with pytest.raises(StudyFileError) as exc:
        load_study_file(with_seed(tmp_path, seed))
    assert str(exc.value).endswith(f"field 'seed': must be from 0 to 4294967295 (2**32 - 1), "
                                   f"got {seed}")


@pytest.mark.parametrize("seed", [0, 2**32 - 1])
def test_seed_range_ends_are_accepted(tmp_path, seed):
    assert load_study_file(with_seed(tmp_path, seed)).study.seed == seed


def test_bad_seed_through_run_writes_nothing(tmp_path):
    study_file = with_seed(tmp_path, -1)
    refused(tuner(tmp_path, "run", study_file), str(study_file), "field 'seed'", "got -1")
    assert not (tmp_path / "tiny.db").exists() and not (tmp_path / "results").exists()


# --- 3. and 7. controller files ------------------------------------------------------

BAD_CONTROLLERS = {
    "type_list": ('{"type": ["pid"]}', "'type' must be a string, one of pid, tf, ss"),
    "type_object": ('{"type": {"a": 1}}', "'type' must be a string"),
    "two_sensor_part_type": ('{"type": "two_sensor", "motor": {"type": ["pid"]}, '
                             '"tool_acceleration": ' + json.dumps(PID) + '}',
                             "'motor': 'type' must be a string"),
    "duplicate_key": ('{"type": "pid", "Kp": "oops", ' + PID_TEXT + '}',
                      'key "Kp" appears twice in one object'),
    "duplicate_key_in_part": ('{"type": "two_sensor", "motor": ' + json.dumps(PID)
                              + ', "tool_acceleration": ' + json.dumps(PID)
                              + ', "motor": ' + json.dumps(PID) + '}',
                              'key "motor" appears twice'),
    "name_number": ('{"type": "pid", ' + PID_TEXT + ', "name": 3}', "'name' must be a string"),
    "name_nan": ('{"type": "pid", ' + PID_TEXT + ', "name": NaN}', "'name' must be a string, got NaN"),
    "description_list": ('{"type": "pid", ' + PID_TEXT + ', "description": ["a"]}',
                         "'description' must be a string"),
    "description_900kB": ('{"type": "pid", ' + PID_TEXT + ', "description": "' + "x" * 900_000 + '"}',
                          "'description' has 900,000 characters; at most 10,000"),
    "name_lone_surrogate": ('{"type": "pid", ' + PID_TEXT + ', "name": "a\\ud800"}',
                            "'name' holds a lone surrogate"),
    "two_sensor_name": ('{"type": "two_sensor", "motor": ' + json.dumps(PID)
                        + ', "tool_acceleration": ' + json.dumps(PID) + ', "name": 1}',
                        "'name' must be a string"),
    "ss_B_matrix": ('{"type": "ss", "A": [[0.5, 0], [0, 0.5]], "B": [[1, 2], [3, 4]], '
                    '"C": [1, 1, 1, 1], "D": 0}', "'B' must be a list of numbers (one per state), "
                    "got shape 2x2"),
    "ss_C_column": ('{"type": "ss", "A": [[0.5, 0], [0, 0.5]], "B": [1, 2], "C": [[1], [1]], '
                    '"D": 0}', "'C' must be a list of numbers (one per state), got shape 2x1"),
    "tf_past_the_cap": ('{"type": "tf", "num": [1e50, 0.5], "den": [1e-258, 1]}',
                        "'den[0]' = 1e-258 is too small to divide the coefficients by: they "
                        "would exceed 1e+50"),
}


@pytest.mark.parametrize("case", sorted(BAD_CONTROLLERS))
def test_bad_controller_file_is_one_clear_line(tmp_path, case):
    text, message = BAD_CONTROLLERS[case]
    path = tmp_path / f"{case}.json"
    path.write_text(text)
    with pytest.raises(ControllerFileError) as exc:
        load_controller(path)
    assert str(exc.value).startswith(f"{path}: ") and message in str(exc.value)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("case", ["type_list", "duplicate_key", "name_lone_surrogate"])
def test_bad_controller_file_through_evaluate(tmp_path, case):
    text, message = BAD_CONTROLLERS[case]
    path = tmp_path / f"{case}.json"
    path.write_text(text)
    refused(tuner(tmp_path, "evaluate", path), str(path), message)


def test_good_controller_texts_and_shapes_still_load(tmp_path):
    path = tmp_path / "good.json"
    path.write_text(json.dumps({**PID, "name": "réf ✓", "description": "d" * 10_000}))
    assert load_controller(path).spec["name"] == "réf ✓"
    path.write_text('{"type": "ss", "A": [[0.5]], "B": 1, "C": [2], "D": 0}')
    assert load_controller(path).order == 1
    path.write_text('{"type": "tf", "num": [2e49, 0.5], "den": [0.5, 0.25]}')
    assert load_controller(path).spec["num"] == [4e49, 1.0]


def test_bad_enqueued_controller_type_names_the_study_field(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"type": ["pid"]}')
    study_file = write_study(tmp_path)
    study_file.write_text(study_file.read_text().replace(
        'enqueue = ["', f'enqueue = ["{bad}", "'))
    refused(tuner(tmp_path, "run", study_file), str(study_file), "field 'enqueue[0]'",
            "'type' must be a string")
    assert not (tmp_path / "tiny.db").exists()


# --- 5. dashboard port ---------------------------------------------------------------

@pytest.mark.parametrize("port", ["99999", "65536", "-1"])
def test_dashboard_port_out_of_range_is_a_usage_error(tmp_path, port):
    study_file = write_study(tmp_path)
    refused(tuner(tmp_path, "dashboard", study_file, "--port", port),
            "argument --port: must be a port from 0 to 65535", f"got {port}")


# --- 8. storage URLs and targets -----------------------------------------------------

@pytest.mark.parametrize("storage", ["sqlite:///file:memdb1?mode=memory&uri=true",
                                     "sqlite:///tiny.db?timeout=5", "sqlite:///file:tiny.db"])
def test_sqlite_uri_tricks_are_refused_before_anything_is_written(tmp_path, storage):
    study_file = write_study(tmp_path, storage=storage)
    refused(tuner(tmp_path, "run", study_file), str(study_file), "field 'storage'",
            "without '?' options or a 'file:' URI")
    assert [p.name for p in tmp_path.iterdir()] == [study_file.name]


def test_storage_that_is_not_sqlite_is_refused(tmp_path):
    other = tmp_path / "notes.json"
    other.write_text('{"keep": "me"}\n')
    study_file = write_study(tmp_path, storage=f"sqlite:///{other}")
    refused(tuner(tmp_path, "run", study_file), str(study_file), "field 'storage'",
            f"{other} exists and is not an SQLite database")
    assert other.read_text() == '{"keep": "me"}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.json", study_file.name]


def test_empty_storage_file_is_an_empty_database(tmp_path):
    # optuna-dashboard started first leaves a 0-byte file (tests/test_faults.py).
    (tmp_path / "tiny.db").write_bytes(b"")
    assert load_study_file(write_study(tmp_path)).study.storage_url.endswith("tiny.db")


# --- NUL bytes (found by tests/test_fuzz.py: ValueError from open and os.stat) -----


def test_a_nul_byte_in_a_command_line_path_is_one_line(tmp_path):
    for argv in (["show", "\x00"], ["compare", "a.json", "b\x00.json"], ["evaluate", "a\x00b"]):
        code, err = cli_in_process(argv)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and "NUL byte" in lines[0], (argv, lines)


@pytest.mark.parametrize("line, field", [('enqueue = ["a\\u0000b"]', "enqueue.0"),
                                         ('storage = "sqlite:///a\\u0000b.db"', "storage"),
                                         ('results = "a\\u0000b"', "results"),
                                         ('[space]\n"K\\u0000p" = [1.0, 2.0]', "space.K\\x00p")])
def test_a_nul_byte_in_a_study_file_names_the_field(tmp_path, line, field):
    study = tmp_path / "nul.toml"
    study.write_text(f'name = "nul"\nbudget = 5\n{line}\n')
    code, err = cli_in_process(["show", str(study)])
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, lines
    assert f"field '{field}': holds a NUL byte" in lines[0], lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nul.toml"]

