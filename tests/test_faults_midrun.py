"""Faults met in the middle of a run, with the real thing: the database file
removed, its folder or the results folder made read-only (a read-only bind
mount: CI runs as root, which chmod does not stop), a PostgreSQL server
stopped under a run and started again, three workers sent SIGTERM.

The PostgreSQL server is the test's own (``bench/own_postgres.py``: pgserver's
binaries, its own data folder, socket folder and port), not the session's:
stopping the session's server broke the later tests' connections, and a second
``pgserver.get_server`` shares the session's socket folder and port.

Each ends with one line and exit code 2 (or a clean exit), the trials stored
before kept, and the same command continuing once the cause is gone.
"""

import importlib.util
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager

import psutil
import pytest
from conftest import ROOT
from optuna.trial import TrialState
from test_run import ENV, write_study

pytestmark = pytest.mark.slow


def _own_postgres_class():
    spec = importlib.util.spec_from_file_location("own_postgres", ROOT / "bench" / "own_postgres.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.OwnPostgres


@pytest.fixture
def own_postgres():
    server = _own_postgres_class()()
    yield server
    server.remove()


def start(folder, study_file, *args):
    return subprocess.Popen([sys.executable, "-m", "tuner", "run", str(study_file), *args],
                            cwd=folder, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def complete(storage):
    """number -> value of the study's complete trials (a reader beside the run)."""
    import optuna

    try:
        study = optuna.load_study(study_name="tiny", storage=storage)
    except Exception:   # noqa: BLE001 - not created yet
        return {}
    return {t.number: t.values[0] for t in study.get_trials(deepcopy=False,
                                                            states=(TrialState.COMPLETE,))}


def wait_for(condition, timeout=300):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def one_error_line(err):
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    return errors[0]


def stored(storage):
    """How many trials the study holds (any state; 0 before it exists)."""
    import optuna

    try:
        return len(optuna.load_study(study_name="tiny", storage=storage).trials)
    except Exception:   # noqa: BLE001 - not created yet
        return 0


def continues(folder, study_file, before, storage, more=5):
    """The same command, ``more`` trials further, exits 0, adds them and keeps ``before``."""
    total = stored(storage)
    write_study(folder, n_trials=total + more, storage=storage)
    again = start(folder, study_file)
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert stored(storage) > total, err
    after = complete(storage)
    assert {n: after.get(n) for n in before} == before


@contextmanager
def read_only(folder):
    """``folder`` read-only for everyone, root included, until the block ends."""
    if os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs root (CI runs as root)")
    subprocess.run(["mount", "--bind", str(folder), str(folder)], check=True)
    try:
        subprocess.run(["mount", "-o", "remount,ro,bind", str(folder)], check=True)
        yield
    finally:
        subprocess.run(["umount", "--lazy", str(folder)], check=True)


def test_the_database_file_removed_mid_run_is_one_line_exit_2(tmp_path):
    storage = f"sqlite:///{tmp_path}/tiny.db"
    study_file = write_study(tmp_path, n_trials=100_000)
    process = start(tmp_path, study_file)
    wait_for(lambda: len(complete(storage)) >= 3)
    for suffix in ("", "-wal", "-shm"):
        (tmp_path / f"tiny.db{suffix}").unlink(missing_ok=True)
    _, err = process.communicate(timeout=300)
    assert process.returncode == 2, err
    line = one_error_line(err)
    assert "removed" in line, line
    # The cause gone (the file is the user's to restore): the same command starts anew.
    write_study(tmp_path, n_trials=3)
    again = start(tmp_path, study_file)
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert len(complete(storage)) >= 1


def test_a_read_only_database_folder_mid_run_keeps_the_trials(tmp_path):
    """The run's open database stays writable (a read-only remount stops new
    opens only), so the run may end normally; a new write fails in one line."""
    folder = tmp_path / "db"
    folder.mkdir()
    storage = f"sqlite:///{folder}/tiny.db"
    study_file = write_study(tmp_path, n_trials=60, storage=storage)
    process = start(tmp_path, study_file)
    wait_for(lambda: len(complete(storage)) >= 3)
    with read_only(folder):
        _, err = process.communicate(timeout=300)
        before = complete(storage)
        assert "Traceback" not in err, err
        assert process.returncode in (0, 2), err
        if process.returncode == 2:
            assert "storage failed" in one_error_line(err)
        write_study(tmp_path, n_trials=stored(storage) + 10, storage=storage)
        refused = start(tmp_path, study_file)
        _, err = refused.communicate(timeout=300)
        assert refused.returncode == 2, err
        one_error_line(err)
    assert len(before) >= 3
    continues(tmp_path, study_file, before, storage, more=10)


def test_a_read_only_results_folder_mid_run_ends_cleanly(tmp_path, storage_url):
    storage = storage_url   # SQLite and PostgreSQL
    study_file = write_study(tmp_path, n_trials=40, storage=storage)
    process = start(tmp_path, study_file)
    results = tmp_path / "results"
    wait_for(lambda: len(complete(storage)) >= 3 and (results / "tiny" / "run.log").exists())
    with read_only(results):
        _, err = process.communicate(timeout=300)
    assert "Traceback" not in err, err
    assert process.returncode in (0, 2), err
    if process.returncode == 2:
        one_error_line(err)
    continues(tmp_path, study_file, complete(storage), storage)


def test_postgresql_stopped_mid_run_then_started_again(tmp_path, own_postgres):
    storage = own_postgres.new_database()
    study_file = write_study(tmp_path, n_trials=100_000, storage=storage)
    process = start(tmp_path, study_file)
    try:
        wait_for(lambda: len(complete(storage)) >= 3)
        own_postgres.stop()
        _, err = process.communicate(timeout=300)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 2, err
    assert "storage failed" in one_error_line(err)
    own_postgres.start()
    before = complete(storage)
    assert len(before) >= 3
    continues(tmp_path, study_file, before, storage)


def test_three_workers_sent_sigterm_leave_no_process(tmp_path, storage_url):
    storage = storage_url   # SQLite and PostgreSQL
    study_file = write_study(tmp_path, n_trials=100_000, storage=storage)
    process = start(tmp_path, study_file, "--workers", "3")
    log = tmp_path / "results" / "tiny" / "run.log"
    wait_for(lambda: log.exists() and all(f"(worker {k}/3): process " in log.read_text()
                                          for k in (2, 3)) and len(complete(storage)) >= 3)
    family = psutil.Process(process.pid).children(recursive=True)
    assert len(family) >= 2
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err, err
    gone, alive = psutil.wait_procs(family, timeout=30)
    assert not alive, [p.cmdline() for p in alive]
    continues(tmp_path, study_file, complete(storage), storage)
