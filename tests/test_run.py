"""Tuning studies end to end: run, resume, export, evaluate; kill -9; live readers."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time

import optuna
import pytest
from conftest import ROOT
from optuna.trial import TrialState

REFERENCE = ROOT / "studies" / "reference_pid.json"
#: The trials n_trials counts: evaluated in full, stopped early, or diverged.
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def write_study(folder, name="tiny", n_trials=8, extra="", storage=None):
    path = folder / f"{name}.toml"
    storage = storage or f"sqlite:///{folder}/{name}.db"
    path.write_text(
        f'name = "{name}"\nstorage = "{storage}"\ntarget = "c2"\n'
        f'structure = "pid"\nsampler = "tpe"\nseed = 3\nn_trials = {n_trials}\nn_jobs = 1\n'
        f'heartbeat_interval = 1\ngrace_period = 2\nenqueue = ["{REFERENCE}"]\n{extra}\n'
        "[space]\nKp = [5.0, 100.0]\nKi = [5.0, 1000.0]\nKd = [0.3, 10.0]\nTf = [0.001, 0.02]\n")
    return path


def tuner(folder, *args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tuner", *map(str, args)], cwd=folder, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def load(folder, name="tiny", database=None, storage=None):
    return optuna.load_study(study_name=name,
                             storage=storage or f"sqlite:///{folder}/{database or name}.db")


def test_run_resume_export_evaluate(tmp_path, storage_url):
    study_file = write_study(tmp_path, n_trials=8, storage=storage_url)
    first = tuner(tmp_path, "run", study_file)
    assert first.returncode == 0, first.stderr
    assert "Warning" not in first.stderr  # stderr holds the progress line only
    study = load(tmp_path, storage=storage_url)
    assert len(study.get_trials(states=FINISHED)) == 8 == len(study.trials)
    trials = study.get_trials(states=(TrialState.COMPLETE,))
    # A diverged design is a result without a V: pruned, infeasible, the reason stored.
    for t in study.get_trials(states=(TrialState.PRUNED,)):
        assert t.values is None and t.user_attrs["stopped"].startswith("diverged: ")
        assert t.user_attrs["feasible"] is False and "V_C2" not in t.user_attrs
    assert trials[0].user_attrs["source"].startswith("enqueued")
    assert trials[0].params == {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}
    assert trials[0].user_attrs["V"] == pytest.approx(151.4218, abs=1e-3)
    for t in trials:
        assert set(t.user_attrs) >= {"V_nom", "V1", "V2", "V", "V_C2", "feasible", "violations",
                                     "controller", "role", "source", "nom_e1", "M1_T_MAX", "M2_Ts4"}
        assert t.system_attrs["constraints"][0] == t.user_attrs["violation"]
        assert t.values[0] == pytest.approx(t.user_attrs["V_C2"]) or not t.user_attrs["feasible"]
    assert (tmp_path / "results" / "tiny" / "run.log").read_text().count("trial ") >= 8

    # Running the same file again continues: nothing re-run, nothing lost.
    again = tuner(tmp_path, "run", study_file)
    assert again.returncode == 0 and "already has" in again.stdout
    assert "(n_trials = 8)" in again.stdout
    assert len(load(tmp_path, storage=storage_url).trials) == 8
    # A larger n_trials continues the same study.
    write_study(tmp_path, n_trials=11, storage=storage_url)
    more = tuner(tmp_path, "run", study_file)
    assert more.returncode == 0, more.stderr
    assert "tiny: continuing with" in more.stdout and "continuing" not in first.stdout
    assert len(load(tmp_path, storage=storage_url).get_trials(states=FINISHED)) == 11
    after = load(tmp_path, storage=storage_url).get_trials(states=(TrialState.COMPLETE,))
    assert [(t.number, t.values) for t in after[:len(trials)]] == [(t.number, t.values) for t in trials]

    exported = tuner(tmp_path, "export", study_file)
    assert exported.returncode == 0, exported.stderr
    out = tmp_path / "results" / "tiny"
    for name in ("best_controller.json", "pareto.csv", "trials.csv", "coefficients.txt"):
        assert (out / name).stat().st_size > 0
    best = min((t for t in after if t.user_attrs.get("feasible")), key=lambda t: t.values[0])
    written = json.loads((out / "best_controller.json").read_text())
    assert "trial" in written.pop("description")
    assert written.pop("name") == best.user_attrs["controller"].get("name", f"tiny trial {best.number}")
    assert written.pop("provenance") == {"structure": "pid", "parameters": best.params,
                                         "space": study.user_attrs["definition"]["space"]}
    assert written == {k: v for k, v in best.user_attrs["controller"].items()
                       if k not in ("name", "description")}

    # evaluate reproduces the stored V's exactly
    evaluated = tuner(tmp_path, "evaluate", out / "best_controller.json", "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    result = json.loads(evaluated.stdout)
    for key in ("V_nom", "V1", "V2", "V"):
        assert result[key] == best.user_attrs[key], key
    for set_name, table in result["measures"].items():
        for name, value in table.items():
            assert value == best.user_attrs[f"{set_name}_{name}"], (set_name, name)

    shown = tuner(tmp_path, "show", study_file)
    assert shown.returncode == 0, shown.stderr
    assert f"11 trials: {len(after)} evaluated in full" in shown.stdout and f"trial {best.number}" in shown.stdout
    assert "last run   reached n_trials at " in shown.stdout
    assert "start      V_C2 = 104.815 (trial 0, enqueued" in shown.stdout
    assert f"python -m tuner export {study_file}" in shown.stdout
    # the last export's verdicts on the deployable forms, as its deploy.md has them
    verdicts = shown.stdout.split("last export's deployable forms (", 1)[1].splitlines()[1:]
    assert verdicts and verdicts[0].strip().startswith(("forms: every form", "WARNING: C2"))


def test_target_both_runs_two_searches_and_exports_both(tmp_path):
    study_file = write_study(tmp_path, name="pair", n_trials=3)
    study_file.write_text(study_file.read_text().replace('target = "c2"', 'target = "both"'))
    ran = tuner(tmp_path, "run", study_file)
    assert ran.returncode == 0, ran.stderr
    assert "total V = 0.6 V_nom(C1, trial" in ran.stdout
    c1, c2 = load(tmp_path, "pair.c1", "pair"), load(tmp_path, "pair.c2", "pair")
    assert c1.metric_names == ["V_nom"] and c2.metric_names == ["V_C2"]
    assert {t.user_attrs["role"] for t in c1.get_trials(states=(TrialState.COMPLETE,))} == {"C1"}
    # C2 runs first; C1 searches from the enqueued PID, then evaluates C2's best
    # in full as its last trial (unless that is the enqueued PID itself).
    assert c2.trials[0].datetime_start < c1.trials[0].datetime_start
    first_c2 = min((t for t in c2.trials if t.user_attrs.get("feasible")), key=lambda t: t.values[0])
    assert c1.trials[0].user_attrs["source"].startswith("enqueued: ")
    assert "best of" not in c1.trials[0].user_attrs["source"]
    if first_c2.params != c1.trials[0].params:
        last = c1.trials[-1]
        assert last.user_attrs["source"] == f"enqueued: best of pair.c2, trial {first_c2.number}"
        assert last.params == first_c2.params and last.state == TrialState.COMPLETE
        # Run again: nothing is evaluated twice.
        assert tuner(tmp_path, "run", study_file).returncode == 0
        again = load(tmp_path, "pair.c1", "pair")
        assert [t.user_attrs.get("source") for t in again.trials].count(last.user_attrs["source"]) == 1
    # What the C1 search gets after it: a start evaluated in full, once.
    from objectives.evaluate import Evaluator
    from tuner.search import add_starts_after
    from tuner.study import load_study_file

    loaded = load_study_file(study_file)
    other = {"Kp": 30.0, "Ki": 120.0, "Kd": 2.0, "Tf": 0.004}
    add_starts_after(c1, loaded, "C1", Evaluator(n_jobs=1), [("another PID", other)])
    add_starts_after(c1, loaded, "C1", Evaluator(n_jobs=1), [("another PID", other)])
    added = [t for t in c1.get_trials() if t.user_attrs.get("source") == "enqueued: another PID"]
    assert len(added) == 1 and added[0].params == other and added[0].state == TrialState.COMPLETE
    pid = {"type": "pid", "Kp": 30.0, "Ki": 120.0, "Kd": 2.0, "Tf": 0.004}
    (tmp_path / "other.json").write_text(json.dumps(pid))
    alone = json.loads(tuner(tmp_path, "evaluate", tmp_path / "other.json", "--json").stdout)
    assert added[0].user_attrs["V_nom"] == alone["V_nom"]
    assert tuner(tmp_path, "export", study_file).returncode == 0
    out = tmp_path / "results" / "pair"
    evaluated = tuner(tmp_path, "evaluate", out / "best_controller_c2.json", "--c1",
                      out / "best_controller_c1.json", "--json")
    result = json.loads(evaluated.stdout)
    best_c1 = min((t for t in c1.trials if t.user_attrs.get("feasible")), key=lambda t: t.values[0])
    best_c2 = min((t for t in c2.trials if t.user_attrs.get("feasible")), key=lambda t: t.values[0])
    assert result["V_nom"] == best_c1.user_attrs["V_nom"]
    assert result["V1"] == best_c2.user_attrs["V1"] and result["V2"] == best_c2.user_attrs["V2"]


def test_changed_search_space_is_refused_without_writing(tmp_path):
    study_file = write_study(tmp_path, n_trials=2)
    assert tuner(tmp_path, "run", study_file).returncode == 0
    database = tmp_path / "tiny.db"
    before = {p.name: p.read_bytes() for p in tmp_path.glob("tiny.db*")}
    study_file.write_text(study_file.read_text().replace("Kp = [5.0, 100.0]", "Kp = [1.0, 100.0]"))
    changed = tuner(tmp_path, "run", study_file)
    assert changed.returncode == 2
    assert "field 'space'" in changed.stderr and str(study_file) in changed.stderr
    assert len(changed.stderr.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in tmp_path.glob("tiny.db*")} == before
    assert database.exists()


def _wait_for(predicate, timeout=120.0, interval=0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError("timed out waiting")


class _Peek:
    """Reads a live study's tables (SQLite read-only, or PostgreSQL) without Optuna."""

    def __init__(self, url):
        import sqlalchemy

        if url.startswith("sqlite:///"):   # read-only: never create the file
            url = f"sqlite:///file:{url[len('sqlite:///'):]}?mode=ro&uri=true"
        self.engine = sqlalchemy.create_engine(url)
        self.text = sqlalchemy.text

    def _query(self, sql):
        import sqlalchemy

        try:
            with self.engine.connect() as connection:
                return connection.execute(self.text(sql)).fetchall()
        except sqlalchemy.exc.DBAPIError:   # no file or no tables yet
            return None

    def states(self):
        rows = self._query("SELECT state, COUNT(*) FROM trials GROUP BY state")
        return {} if rows is None else {str(state).split(".")[-1]: n for state, n in rows}

    def running_with_heartbeat(self):
        rows = self._query("SELECT COUNT(*) FROM trials t JOIN trial_heartbeats h ON "
                           "h.trial_id = t.trial_id WHERE t.state = 'RUNNING'")
        return 0 if rows is None else rows[0][0]


@pytest.mark.parametrize("moment", ["evaluating", "just_created"])
def test_sigkill_mid_trial_loses_nothing_and_retries(tmp_path, moment, storage_url):
    """kill -9 while a trial evaluates (it has a heartbeat: Optuna's stale-trial
    check), or right after it was created (no heartbeat yet: our own check)."""
    study_file = write_study(tmp_path, n_trials=1000, storage=storage_url)
    peek = _Peek(storage_url)
    process = subprocess.Popen([sys.executable, "-m", "tuner", "run", str(study_file)], cwd=tmp_path,
                               env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: peek.states().get("COMPLETE", 0) >= 4)
        if moment == "evaluating":
            _wait_for(lambda: peek.running_with_heartbeat() == 1, interval=0.001)
        else:
            _wait_for(lambda: peek.states().get("RUNNING", 0) == 1, interval=0.0002)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    killed = load(tmp_path, storage=storage_url)
    running = [t for t in killed.trials if t.state == TrialState.RUNNING]
    complete = {t.number: t.values for t in killed.trials if t.state == TrialState.COMPLETE}
    finished = [t for t in killed.trials if t.state in FINISHED]
    assert len(running) == 1 and len(complete) >= 4
    stale = running[0].number

    time.sleep(2.5)  # past the grace period: the killed trial's heartbeat is stale
    write_study(tmp_path, n_trials=len(finished) + 3, storage=storage_url)
    resumed = tuner(tmp_path, "run", study_file)
    assert resumed.returncode == 0, resumed.stderr
    trials = load(tmp_path, storage=storage_url).trials
    by_number = {t.number: t for t in trials}
    assert by_number[stale].state == TrialState.FAIL
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    retried = [t for t in trials if t.system_attrs.get("failed_trial") == stale]
    assert len(retried) == 1 and retried[0].state in FINISHED
    # the retry re-runs whatever parameters the killed trial had sampled
    assert {k: retried[0].params[k] for k in running[0].params} == running[0].params
    for number, values in complete.items():  # completed trials untouched
        assert by_number[number].state == TrialState.COMPLETE and by_number[number].values == values


def test_dashboard_style_readers_do_not_fail_the_run(tmp_path):
    """Readers holding read transactions on the live file, as optuna-dashboard does."""
    study_file = write_study(tmp_path, n_trials=25)
    process = subprocess.Popen([sys.executable, "-m", "tuner", "run", str(study_file)], cwd=tmp_path,
                               env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    reads = []
    errors = []

    def reader():
        storage = None
        while not stop.is_set():
            try:
                if storage is None and (tmp_path / "tiny.db").exists():
                    storage = optuna.storages.RDBStorage(f"sqlite:///{tmp_path}/tiny.db",
                                                         skip_table_creation=True)
                if storage is not None:
                    for summary in optuna.get_all_study_summaries(storage):
                        _ = optuna.load_study(study_name=summary.study_name, storage=storage).trials
                    with sqlite3.connect(tmp_path / "tiny.db", timeout=30) as db:
                        db.execute("BEGIN")
                        db.execute("SELECT * FROM trial_user_attributes").fetchall()
                        time.sleep(0.2)  # a long-held read transaction
                        db.rollback()
                    reads.append(1)
            except Exception as exc:  # noqa: BLE001 - any failure fails the test below
                if reads:  # before the first read the run may still be creating its tables
                    errors.append(repr(exc))
            time.sleep(0.01)

    threads = [threading.Thread(target=reader) for _ in range(2)]
    for t in threads:
        t.start()
    try:
        out, err = process.communicate(timeout=300)
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert process.returncode == 0, err
    assert "locked" not in err
    assert len(reads) >= 10 and not errors, errors[:3]
    assert len(load(tmp_path).get_trials(states=FINISHED)) == 25
    with sqlite3.connect(tmp_path / "tiny.db") as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


@pytest.mark.parametrize("sent", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_ctrl_c_sigterm_and_sighup_stop_after_the_current_trial(tmp_path, sent):
    # SIGTERM and SIGHUP killed the run at once, silently, leaving a RUNNING trial.
    study_file = write_study(tmp_path, n_trials=1000)
    process = subprocess.Popen([sys.executable, "-m", "tuner", "run", str(study_file)], cwd=tmp_path,
                               env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peek = _Peek(f"sqlite:///{tmp_path}/tiny.db")
    _wait_for(lambda: peek.states().get("COMPLETE", 0) >= 3)
    number = getattr(signal, sent)
    process.send_signal(number)
    out, err = process.communicate(timeout=120)
    assert process.returncode == 128 + number, err
    name = "Ctrl-C" if sent == "SIGINT" else sent
    assert f"{name}: stopping after the current trial" in out and "Traceback" not in err
    assert "every completed trial is saved" in out
    states = peek.states()
    assert states.get("RUNNING", 0) == 0 and states.get("FAIL", 0) == 0 and states["COMPLETE"] >= 3


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "studies").glob("*.toml")))
def test_shipped_studies_run(tmp_path, name):
    """Each shipped study, cut to three trials, runs and exports; its first
    trial is the reference PID, feasible on the benchmark's plant."""
    import tomllib

    settings = tomllib.loads((ROOT / "studies" / f"{name}.toml").read_text())
    settings.update(storage=f"sqlite:///{tmp_path}/{name}.db", n_trials=3, n_jobs=1,
                    enqueue=[str(REFERENCE)])
    settings.pop("timeout", None)
    settings.pop("results", None)
    for key in ("plant", "sets"):   # relative to the shipped file's folder
        if key in settings and settings[key] != "benchmark":
            settings[key] = str(ROOT / "studies" / settings[key])
    lines = [f"{k} = {json.dumps(v)}" for k, v in settings.items() if k != "space"]
    lines += ["[space]"] + [f"{k} = {json.dumps(v)}" for k, v in settings.get("space", {}).items()]
    study_file = tmp_path / f"{name}.toml"
    study_file.write_text("\n".join(lines) + "\n")
    ran = tuner(tmp_path, "run", study_file)
    assert ran.returncode == 0, ran.stderr
    roles = [f"{name}.c1", f"{name}.c2"] if settings.get("target") == "both" else [name]
    for role in roles:
        trials = load(tmp_path, role, database=name).get_trials()
        if role.endswith(".c1") and len(trials) == 4:   # C2's best, evaluated after the search
            assert trials[-1].user_attrs["source"].startswith(f"enqueued: best of {name}.c2")
            trials = trials[:3]
        # n_trials counts trials completed and stopped early.
        assert len(trials) == 3
        assert all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials)
        assert trials[0].user_attrs["source"].startswith("enqueued")
        # the reference PID is feasible on the benchmark's plant (not on stiff_axis)
        assert trials[0].user_attrs["feasible"] == ("plant" not in settings)
    assert tuner(tmp_path, "export", study_file).returncode == 0
    assert any((tmp_path / "results" / name).glob("best_controller*.json"))


@pytest.mark.parametrize("sampler", ["cmaes", "tpe", "gp", "nsga2", "random"])
def test_every_sampler_runs_from_the_embedded_pid(tmp_path, sampler):
    """Each sampler of the registry runs a few trials of a pid+notch study, whose
    first trial is the enqueued reference PID as parameters of the structure."""
    from tuner.samplers import SAMPLERS

    if SAMPLERS[sampler].missing():
        # Without its package the study file is refused in one line instead.
        path = tmp_path / "tiny.toml"
        path.write_text(f'name = "tiny"\nsampler = "{sampler}"\nn_trials = 3\n')
        refused = tuner(tmp_path, "run", path)
        assert refused.returncode == 2 and "Traceback" not in refused.stderr
        assert f"sampler {sampler} needs the package {SAMPLERS[sampler].missing()}" in refused.stderr
        pytest.skip(f"{SAMPLERS[sampler].missing()} is not installed (pip install '.[{sampler}]')")
    path = tmp_path / "tiny.toml"
    path.write_text(
        f'name = "tiny"\nstorage = "sqlite:///{tmp_path}/tiny.db"\nstructure = "pid+notch"\n'
        f'sampler = "{sampler}"\nseed = 3\nn_trials = 12\nn_jobs = 1\nenqueue = ["{REFERENCE}"]\n')
    result = tuner(tmp_path, "run", path)
    assert result.returncode == 0, result.stderr
    trials = load(tmp_path).get_trials()
    assert len(trials) == 12
    assert all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials)
    first = trials[0]
    assert first.user_attrs["source"].startswith("enqueued") and first.user_attrs["feasible"]
    assert first.params["Kp"] == 22.9 and first.params["notch1_zeta_zero"] == first.params["notch1_zeta_pole"]
    assert first.user_attrs["V_C2"] == pytest.approx(104.81535365, abs=1e-6)
    stopped = [t for t in trials if t.state == TrialState.PRUNED]
    # Early stopping is CMA-ES's default only, and a stopped trial says why.
    assert all(t.user_attrs["stopped"].startswith(("stopped after", "diverged: ")) for t in stopped)
    if sampler != "cmaes":   # only diverged designs, which have no V
        assert all(t.user_attrs["stopped"].startswith("diverged: ") for t in stopped)


def test_show_and_bench_from_another_folder_on_the_installed_package(tmp_path):
    """A study file's relative paths are its own: show finds the study from any
    folder. bench needs nothing beside the installed package."""
    study_file = write_study(tmp_path, n_trials=2)
    study_file.write_text(study_file.read_text().replace(f'sqlite:///{tmp_path}/tiny.db',
                                                         'sqlite:///tiny.db'))
    assert tuner(tmp_path, "run", study_file).returncode == 0
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    installed = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    probe = subprocess.run([sys.executable, "-c", "import tuner, sys; print(tuner.__file__)"],
                           cwd=elsewhere, env=installed, capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.fail("the package is not installed: run the README's test command "
                    "(python -m pip install '.[test]') first")
    shown = subprocess.run([sys.executable, "-m", "tuner", "show", str(study_file)], cwd=elsewhere,
                           env=installed, capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr
    assert "2 trials" in shown.stdout and f"run log: {tmp_path / 'results' / 'tiny' / 'run.log'}" in shown.stdout
    assert not list(elsewhere.iterdir())   # nothing written where it ran
    bench = subprocess.run([sys.executable, "-m", "tuner", "bench", "--repeats", "1",
                            "--naive-samples", "20"], cwd=elsewhere, env=installed,
                           capture_output=True, text=True, timeout=600)
    assert bench.returncode == 0, bench.stderr
    assert "naive solve_ivp loop" in bench.stdout


def test_reference_pid_file_is_the_benchmark_reference():
    from objectives import benchmark as bm

    stored = json.loads(REFERENCE.read_text())
    assert {k: stored[k] for k in bm.REFERENCE_PID} == dict(bm.REFERENCE_PID)
