"""Many workers on one study, on SQLite and on a real PostgreSQL server.

``--workers N`` processes, and N separate runs started at the same moment,
end with exactly ``n_trials`` trials: none lost, none repeated, the enqueued
controller evaluated once, no error output.
"""

import subprocess
import sys
import time
from collections import Counter

import optuna
import pytest
from conftest import new_database
from optuna.trial import TrialState
from test_run import ENV, REFERENCE

optuna.logging.set_verbosity(optuna.logging.WARNING)


def write_study(folder, storage_url, sampler, n_trials, extra=""):
    path = folder / "tiny.toml"
    path.write_text(
        f'name = "tiny"\nstorage = "{storage_url}"\ntarget = "c2"\nstructure = "pid"\n'
        f'sampler = "{sampler}"\nseed = 3\nn_trials = {n_trials}\nn_jobs = 1\n'
        f'enqueue = ["{REFERENCE}"]\n{extra}\n'
        "[space]\nKp = [5.0, 100.0]\nKi = [5.0, 1000.0]\nKd = [0.3, 10.0]\nTf = [0.001, 0.02]\n")
    return path


def start(folder, *args):
    return subprocess.Popen([sys.executable, "-m", "tuner", "run", *map(str, args)], cwd=folder,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def check_exact(storage_url, n_trials):
    trials = optuna.load_study(study_name="tiny", storage=storage_url).trials
    states = Counter(t.state for t in trials)
    assert states[TrialState.COMPLETE] + states[TrialState.PRUNED] == n_trials == len(trials), states
    assert len({tuple(sorted(t.params.items())) for t in trials}) == n_trials   # none repeated
    assert sum(t.user_attrs.get("source", "").startswith("enqueued") for t in trials) == 1


def no_errors(process):
    out, err = process.communicate(timeout=600)
    assert process.returncode == 0, err
    assert "Traceback" not in err and "error" not in err.lower() and "warning" not in err.lower(), err
    return out


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["cmaes", "tpe"])
def test_three_workers_finish_exactly_n_trials(tmp_path, storage_url, sampler):
    study_file = write_study(tmp_path, storage_url, sampler, n_trials=24)
    out = no_errors(start(tmp_path, study_file, "--workers", "3"))
    assert "3 workers on this machine, 1 thread each" in out
    check_exact(storage_url, 24)
    # Each trial is logged once, under its stored number, by the worker that ran it.
    logged = [int(line.split(": trial ")[1].split(":")[0])
              for line in (tmp_path / "results" / "tiny" / "run.log").read_text().splitlines()
              if "(worker " in line and ": trial " in line]
    # (the enqueued trial 0: by the run for cmaes, by a worker for tpe)
    assert len(logged) == len(set(logged)) and set(range(1, 24)) <= set(logged) <= set(range(24))
    # Running again: the study is complete, nothing more is evaluated.
    again = start(tmp_path, study_file, "--workers", "3")
    assert "already has 24 trials" in no_errors(again)
    check_exact(storage_url, 24)


def test_many_runs_open_a_new_database_at_once(tmp_path, storage_url):
    """Each creates Optuna's tables if missing; the losers of the race see them."""
    import threading

    from tuner.orchestration import existing_definitions
    from tuner.study import load_study_file

    loaded = load_study_file(write_study(tmp_path, storage_url, "tpe", n_trials=2))
    start_together = threading.Barrier(8)
    errors = []

    def open_new():
        start_together.wait()
        try:
            existing_definitions(loaded)
            loaded.study.open_storage().engine.dispose()
        except Exception as exc:  # noqa: BLE001 - collected for the assertion
            errors.append(exc)

    threads = [threading.Thread(target=open_new) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors, errors


def test_a_new_study_is_never_seen_without_its_definition(tmp_path, storage_url):
    """What a run started at the same moment reads, after each commit of the
    run creating the study: no study, or the study with its definition
    (CI once saw 'made with target = None' on PostgreSQL)."""
    import sqlalchemy.orm

    from objectives.evaluate import Evaluator
    from tuner.orchestration import check_resumable, existing_definitions
    from tuner.search import open_role
    from tuner.study import load_study_file

    loaded = load_study_file(write_study(tmp_path, storage_url, "tpe", n_trials=2))
    storage = loaded.study.open_storage()
    seen = []

    def read_after_commit(session):
        if session.bind is not storage.engine:
            return   # the reader's own sessions
        stored = existing_definitions(loaded)["C2"]
        seen.append(None if stored is None else stored.get("target"))
        check_resumable(loaded)

    sqlalchemy.event.listen(sqlalchemy.orm.Session, "after_commit", read_after_commit)
    try:
        study, seed = open_role(loaded, "C2", storage, Evaluator(n_jobs=1))
    finally:
        sqlalchemy.event.remove(sqlalchemy.orm.Session, "after_commit", read_after_commit)
    assert seed == 3 and len(study.trials) == 1   # this run created it and ran the enqueued trial
    assert seen and set(seen) == {"c2"}, seen
    assert study.metric_names == ["V_C2"]   # the dashboard's axis label


@pytest.mark.slow
def test_three_runs_started_at_once_on_a_new_study(tmp_path, storage_url):
    study_file = write_study(tmp_path, storage_url, "tpe", n_trials=24)
    runs = [start(tmp_path, study_file) for _ in range(3)]
    for run in runs:
        no_errors(run)
    check_exact(storage_url, 24)


@pytest.mark.slow
def test_a_study_runs_on_a_dask_cluster_against_postgresql(tmp_path, postgres_server):
    from distributed import LocalCluster

    storage_url = new_database(postgres_server)
    study_file = write_study(tmp_path, storage_url, "cmaes", n_trials=16)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        out = no_errors(start(tmp_path, study_file, "--workers", "2",
                              "--cluster", cluster.scheduler_address))
    assert f"2 workers on {cluster.scheduler_address}" in out
    check_exact(storage_url, 16)


def refused(folder, *args, timeout=120):
    """``run``'s stderr line and seconds taken, for a run that must exit 2
    (asserted) with one line on stderr and nothing written beside the study file."""
    started = time.monotonic()
    process = start(folder, *args)
    out, err = process.communicate(timeout=timeout)
    seconds = time.monotonic() - started
    assert process.returncode == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert sorted(p.name for p in folder.iterdir()) == ["tiny.toml"], err   # no database, no results
    return lines[0], seconds


@pytest.mark.parametrize("where", ["option", "file"])
def test_an_unreachable_cluster_is_one_line_exit_2(tmp_path, where):
    """Refused before the storage is opened and the start evaluated (was
    24-47 s in, the last after Dask's 20 s connect timeout, with the study
    created): here a TCP connect, refused at once (the run's imports are
    the seconds it takes; the limit is generous for a busy machine)."""
    address = "tcp://127.0.0.1:1"   # nothing listens on port 1
    study_file = write_study(tmp_path, f"sqlite:///{tmp_path}/study.db", "cmaes", n_trials=4,
                             extra=f'cluster = "{address}"' if where == "file" else "")
    args = ("--workers", "2", "--cluster", address) if where == "option" else ()
    line, seconds = refused(tmp_path, study_file, *args)
    assert f"cannot reach the Dask scheduler at {address}" in line
    assert ("--cluster:" if where == "option" else "field 'cluster'") in line
    assert seconds < 15, seconds


@pytest.mark.parametrize("address, reason", [
    ("tcp://", "no host"), ("tcp://host:99999", "port must be a number from 1 to 65535")])
@pytest.mark.parametrize("where", ["option", "file"])
def test_a_malformed_cluster_address_is_one_line_exit_2(tmp_path, address, reason, where):
    study_file = write_study(tmp_path, f"sqlite:///{tmp_path}/study.db", "cmaes", n_trials=4,
                             extra=f'cluster = "{address}"' if where == "file" else "")
    line, _ = refused(tmp_path, study_file, *(("--cluster", address) if where == "option" else ()))
    assert reason in line and ("--cluster:" if where == "option" else "field 'cluster'") in line, line


def test_cluster_addresses_are_parsed_without_a_connection():
    from tuner.cluster_url import cluster_problem, unreachable

    for address in ("tcp://127.0.0.1:8786", "tls://scheduler.example:8786", "tcp://[::1]:8786",
                    "ucx://10.0.0.1:13337", "inproc://10.0.0.1/123/1"):
        assert cluster_problem(address) is None, address
    for address, reason in [("tcp://host:0", "port must be a number from 1 to 65535"),
                            ("tcp://host", "port"), ("tcp://host:x", "port"),
                            ("http://host:8786", "not a Dask scheduler address"),
                            ("tcp://host:8786/x", "only scheme://host:port"),
                            ("inproc://", "no address"), ("tcp://a..b:1", "not a valid name"),
                            ("tcp://h:1\n", "only scheme://host:port"),
                            ("tcp://" + "a" * 300 + ":1", "not a valid name")]:
        assert reason in cluster_problem(address), address
    assert cluster_problem(8786).startswith("must be a text address")
    assert unreachable("ucx://10.0.0.1:13337") is None   # not tried: its own transports
    assert unreachable("tcp://127.0.0.1:1")   # refused


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used")
def test_a_trial_killed_before_its_first_heartbeat_is_failed_and_retried(tmp_path, storage_url):
    """Optuna's stale-trial check needs a heartbeat; fail_orphaned_trials finds
    RUNNING trials without one, past the grace period, on both databases."""
    import time

    from tuner.storage import fail_orphaned_trials
    from tuner.study import load_study_file

    loaded = load_study_file(write_study(tmp_path, storage_url, "tpe", n_trials=2))
    storage = loaded.study.open_storage()
    study = optuna.create_study(study_name="tiny", storage=storage)
    done = study.ask()
    study.tell(done, 1.0)
    orphan = study.ask({"x": optuna.distributions.FloatDistribution(0, 1)})   # no heartbeat
    beating = study.ask()
    storage.record_heartbeat(beating._trial_id)   # alive: Optuna's own check's business
    assert fail_orphaned_trials(study, storage, grace_period_s=60) == []   # too young
    time.sleep(1.1)
    assert fail_orphaned_trials(study, storage, grace_period_s=1) == [orphan.number]
    states = {t.number: t.state for t in study.get_trials(deepcopy=False)}
    assert states[orphan.number] == TrialState.FAIL and states[done.number] == TrialState.COMPLETE
    assert states[beating.number] == TrialState.RUNNING
    retried = [t for t in study.get_trials(deepcopy=False)
               if t.system_attrs.get("failed_trial") == orphan.number]
    assert len(retried) == 1 and retried[0].state == TrialState.WAITING
    assert retried[0].params == orphan.params


@pytest.mark.slow
def test_sigterm_stops_every_worker_after_its_current_trial(tmp_path):
    """This process is worker 1: on SIGTERM it ends its trial, asks the others
    through the storage, and exits with 128 + 15 once they ended theirs."""
    import signal
    import time

    from test_run import _Peek, _wait_for

    storage_url = f"sqlite:///{tmp_path}/tiny.db"
    study_file = write_study(tmp_path, storage_url, "tpe", n_trials=100_000,
                             extra="early_stopping = false")
    process = start(tmp_path, study_file, "--workers", "2")
    peek = _Peek(storage_url)
    log = tmp_path / "results" / "tiny" / "run.log"
    # both workers have finished trials
    _wait_for(lambda: log.exists() and "(worker 2/2): trial" in log.read_text()
              and "(worker 1/2): trial" in log.read_text())
    process.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    out, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, err
    assert time.monotonic() - sent < 30   # a trial or two, not the search's end
    assert "SIGTERM: stopping after the current trial" in out and "Traceback" not in err
    states = peek.states()
    assert states.get("RUNNING", 0) == 0 and states.get("FAIL", 0) == 0, states
    assert states["COMPLETE"] >= 2


@pytest.mark.slow
def test_run_prestarts_its_workers_and_both_searches_share_them(tmp_path):
    """`run --workers 2` starts worker 2's process before it sets the study up
    (it imports meanwhile); target both searches C2, then C1, on that same
    process, and no worker process outlives the run."""
    import os
    import re

    storage_url = f"sqlite:///{tmp_path}/tiny.db"
    study_file = write_study(tmp_path, storage_url, "cmaes", n_trials=6)
    study_file.write_text(study_file.read_text().replace('target = "c2"', 'target = "both"'))
    out = no_errors(start(tmp_path, study_file, "--workers", "2"))
    assert "total V = 0.6 V_nom(C1, trial" in out
    for name in ("tiny.c1", "tiny.c2"):
        trials = optuna.load_study(study_name=name, storage=storage_url).trials
        # and C1 evaluates C2's best after its search (if not one of its trials)
        trials = [t for t in trials if "best of" not in t.user_attrs.get("source", "")]
        assert len(trials) == 6 and all(t.state in (TrialState.COMPLETE, TrialState.PRUNED)
                                        for t in trials)
    log = (tmp_path / "results" / "tiny" / "run.log").read_text()
    pids = [int(p) for p in re.findall(r"\(worker 2/2\): process (\d+): searching ", log)]
    assert len(pids) == 2 and pids[0] == pids[1], log   # one process, both searches
    with pytest.raises(ProcessLookupError):
        os.kill(pids[0], 0)


def test_a_bad_study_file_with_workers_is_still_one_line_exit_2(tmp_path):
    """The prestarted worker process is ended; the error is the same one line."""
    study_file = write_study(tmp_path, f"sqlite:///{tmp_path}/tiny.db", "cmaes", n_trials=6,
                             extra="workers = 2\nn_jobs_typo = 1")
    ran = subprocess.run([sys.executable, "-m", "tuner", "run", str(study_file)], cwd=tmp_path,
                         env=ENV, capture_output=True, text=True, timeout=120)
    assert ran.returncode == 2, ran.stderr
    lines = ran.stderr.splitlines()
    assert len(lines) == 1, ran.stderr
    [line] = lines
    assert line.startswith(f"python -m tuner run: error: {study_file}: field 'n_jobs_typo': "
                           "unknown key (allowed: name, "), line
