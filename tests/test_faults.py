"""Faults a run meets on a real machine: a full disk, an empty database file.

Each was found in a hostile trial (a traceback, or a study blocked for ever)
and is reproduced here with the real thing: a small tmpfs that fills up, a
0-byte file as optuna-dashboard leaves it.
"""

import contextlib
import os
import sqlite3
import subprocess

import pytest
from optuna.trial import TrialState
from test_run import FINISHED, load, tuner, write_study


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs (root only: CI runs as root)."""
    mount = tmp_path / "small"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    yield mount
    subprocess.run(["umount", "--lazy", str(mount)], check=True)


@pytest.mark.slow
def test_disk_full_is_one_line_exit_2_and_keeps_the_trials(small_disk):
    filler = small_disk / "filler"
    filler.write_bytes(b"\0" * 2_200_000)   # leave room for the tables and a few trials
    study_file = write_study(small_disk, n_trials=100_000)
    ran = tuner(small_disk, "run", study_file, timeout=600)
    assert ran.returncode == 2, ran.stderr
    assert "Traceback" not in ran.stderr and "Logging error" not in ran.stderr
    errors = [line for line in ran.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "the study's storage failed" in errors[0], ran.stderr
    assert "full" in errors[0]
    filler.unlink()   # room again: the file is intact and the study continues
    with contextlib.closing(sqlite3.connect(small_disk / "tiny.db")) as db:
        assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    before = [(t.number, t.values) for t in load(small_disk).get_trials(states=(TrialState.COMPLETE,))]
    assert len(before) >= 2
    write_study(small_disk, n_trials=len(load(small_disk).get_trials(states=FINISHED)) + 2)
    resumed = tuner(small_disk, "run", study_file)
    assert resumed.returncode == 0, resumed.stderr
    after = load(small_disk).get_trials(states=(TrialState.COMPLETE,))
    assert [(t.number, t.values) for t in after[:len(before)]] == before


@pytest.mark.parametrize("left", ["empty file", "database without tables", "tables without a version"])
def test_a_database_file_left_empty_is_created_in(tmp_path, left):
    # optuna-dashboard started first leaves a 0-byte file; a run killed in its
    # first ~100 ms a database with some of the tables: each blocked the study
    # for ever ("exceeding max length"). An empty file is an empty database.
    database = tmp_path / "tiny.db"
    if left == "empty file":
        database.write_bytes(b"")
    else:
        with sqlite3.connect(database) as db:
            db.execute("PRAGMA journal_mode=WAL")
            if left == "tables without a version":
                db.execute("CREATE TABLE studies (study_id INTEGER NOT NULL, study_name VARCHAR(512) "
                           "NOT NULL, PRIMARY KEY (study_id), UNIQUE (study_name))")
    study_file = write_study(tmp_path, n_trials=3)
    ran = tuner(tmp_path, "run", study_file)
    assert ran.returncode == 0, ran.stderr
    assert len(load(tmp_path).get_trials(states=FINISHED)) == 3


def test_an_error_raised_while_handling_a_storage_failure_is_that_failure():
    """The disk filled during a trial's final write: Optuna then raised its own
    AssertionError("Should not reach.") over the storage error (a traceback
    instead of one line, seen under load)."""
    import optuna
    import sqlalchemy.exc

    from tuner.errors import storage_failure

    try:
        try:
            try:
                raise sqlalchemy.exc.OperationalError("COMMIT", {}, Exception("database or disk is full"))
            except sqlalchemy.exc.OperationalError as exc:
                raise optuna.exceptions.StorageInternalError("commit failed") from exc
        except optuna.exceptions.StorageInternalError:
            raise AssertionError("Should not reach.")  # noqa: B904 - as Optuna raises it: the context is the point
    except AssertionError as exc:
        message = storage_failure(exc)
    assert message is not None and "database or disk is full" in message
    assert storage_failure(AssertionError("a bug of ours")) is None


def test_a_storage_failure_in_a_background_thread_is_one_warning_line(capsys):
    """Optuna's heartbeat thread meets a full disk before the main thread
    does (seen in CI): one warning line, no traceback; other errors in a
    thread keep Python's traceback."""
    import threading

    import optuna

    from tuner import cli

    def heartbeat():
        try:
            raise sqlite3.OperationalError("database or disk is full")
        except sqlite3.OperationalError as exc:
            raise optuna.exceptions.StorageInternalError("commit failed") from exc

    def bug():
        raise ZeroDivisionError("a bug")

    previous = threading.excepthook
    threading.excepthook = cli._quiet_storage_failures
    try:
        for target in (heartbeat, bug):
            thread = threading.Thread(target=target)
            thread.start()
            thread.join()
    finally:
        threading.excepthook = previous
    err = capsys.readouterr().err
    first, *rest = err.splitlines()
    assert first == "warning: a background write failed: the study's storage failed: database or disk is full"
    assert "Traceback" in rest[1] and "ZeroDivisionError: a bug" in err
