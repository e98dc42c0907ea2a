"""`show` reads SQLite without Optuna: the same records, and so the same text, as through Optuna.

Each study is written as the tuner writes it (TunerStorage, its one-upsert
attributes and plain-SQL trials) or by plain Optuna, then read both ways:
:func:`tuner.records.read_sqlite` (the standard library's sqlite3) and
:func:`tuner.export.from_optuna` (an ``optuna.Study``); the records must be
equal and :func:`tuner.export.summary` (the SQLite path) must print what
:func:`tuner.export.summary_text` prints of the Optuna records. Also the
errors, the fallback for another schema, PostgreSQL (through Optuna), a
writer holding the database, and that ``python -m tuner show`` imports no
Optuna.
"""

import dataclasses
import math
import sqlite3
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Mapping

import optuna
import pytest
from conftest import new_database
from optuna.trial import TrialState, create_trial
from test_export import PID_DISTRIBUTIONS, add, make_study, multi, pid, storage  # noqa: F401 (fixtures)
from test_run import ENV, write_study
from test_storage_writes import trials

from tuner.export import ExportError, from_optuna, load_studies, read_studies, summary, summary_text
from tuner.records import StoredStudy, read_sqlite
from tuner.storage import open_storage, storage_backend
from tuner.study import load_study_file, study_names

optuna.logging.set_verbosity(optuna.logging.WARNING)

HEAVY = ("optuna", "sqlalchemy", "alembic", "pandas")


def url_of(tmp_path, name="studies"):
    return f"sqlite:///{tmp_path / name}.db"


def canonical(value):
    """``value`` compared with its types (1 is not 1.0), NaN equal to NaN, and
    attributes in any order (the database returns them in its own)."""
    if dataclasses.is_dataclass(value):
        return type(value).__name__, [canonical(getattr(value, f.name)) for f in dataclasses.fields(value)]
    if isinstance(value, float) and math.isnan(value):
        return "NaN"
    if isinstance(value, Mapping):
        return sorted(((key, canonical(item)) for key, item in value.items()), key=lambda kv: kv[0])
    if isinstance(value, (list, tuple)):
        return type(value).__name__, [canonical(item) for item in value]
    return type(value).__name__, value


def records_both_ways(storage, name, target):
    """The records read without Optuna and through it, checked equal."""
    fast = read_sqlite(storage, study_names(name, target))
    slow = {role: from_optuna(study) for role, study in load_studies(storage, name, target).items()}
    assert list(fast) == list(slow)
    for role in fast:
        assert isinstance(fast[role], StoredStudy)
        assert canonical(fast[role]) == canonical(slow[role]), role
        # The parameters in Optuna's order (the summary prints them so).
        assert [list(t.params) for t in fast[role].complete] == \
            [list(t.params) for t in slow[role].complete]
    return fast, slow


def shown_both_ways(storage, name, target):
    """:func:`summary`'s text (the SQLite path), checked equal to that of the Optuna records."""
    _, slow = records_both_ways(storage, name, target)
    text = summary(storage, name, target)
    assert text == summary_text(slow, storage, name, target)
    return text


def tuner_study(storage, name, role="C2", objectives=("V_C2",), target="c2"):
    """A study on the tuner's own storage (TunerStorage), with its definition."""
    study = optuna.create_study(storage=open_storage(storage), study_name=name,
                                directions=["minimize"] * len(objectives),
                                sampler=optuna.samplers.RandomSampler(seed=1))
    study.set_user_attr("definition", {
        "name": name.split(".")[0], "target": target, "role": role, "structure": "pid",
        "space": {}, "objectives": list(objectives),
        "directions": ["minimize"] * len(objectives)})
    return study


def test_a_c2_study_as_the_tuner_writes_it(tmp_path):
    storage = url_of(tmp_path)
    study = tuner_study(storage, "c2")
    add(study, ["V_C2"], 70.0, 80.0, 90.0, source="enqueued: reference_pid.json")   # the start
    add(study, ["V_C2"], 60.0, 70.0, 85.0)
    add(study, ["V_C2"], 50.0, 60.0, 95.0)   # not dominated in V_nom, V1, V2 by the best
    add(study, ["V_C2"], 1.0, 1.0, 1.0, feasible=False)
    # A trial whose attributes go in the one upsert of TunerStorage.set_trial_attrs.
    trial = study.ask(PID_DISTRIBUTIONS)
    storage_backend(study._storage).set_trial_attrs(trial._trial_id, {
        "feasible": True, "V_nom": 55.0, "V1": 65.0, "V2": 50.0, "V": 113.0, "V_C2": 80.0,
        "controller": pid(Kp=trial.params["Kp"]), "role": "C2", "source": "sampled",
        "simulated_runs": 23.0}, {})
    study.tell(trial, 80.0)
    study.set_user_attr("last_run", {"stopped_by": "budget", "trials": 5, "seconds": 2.4,
                                     "ended": "2026-12-19T18:33:33+00:00"})
    text = shown_both_ways(storage, "c2", "c2")
    assert "5 trials: 5 evaluated in full (4 feasible, 80 %)" in text
    assert "last run   used its budget at 2026-12-19 18:33:33+00:00: 5 trials in 2 s" in text
    assert "simulation 23.00 run-equivalents per trial (mean over 1 trial; 23 in all)" in text
    assert "start      V_C2 = 107.000 (trial 0, enqueued: reference_pid.json, feasible)" in text
    assert "best       V_C2 = 80.000 (trial 4, sampled), 25.23 % below the start" in text
    assert "V_nom = 55.000, V1 = 65.000, V2 = 50.000, V = 113.000" in text
    assert "parameters Kp = " in text and "controller pid of order 2" in text
    assert "pareto     2 feasible designs not dominated in V_nom, V1, V2" in text


def test_a_multi_objective_study(multi, storage):
    text = shown_both_ways(storage, "multi", "c2")
    assert "objectives V_nom, V2" in text
    assert "pareto     4 feasible designs not dominated in V_nom, V2" in text


def test_target_both_with_the_total_v(tmp_path):
    storage = url_of(tmp_path)
    c1 = tuner_study(storage, "pair.c1", role="C1", objectives=("V_nom",), target="both")
    add(c1, ["V_nom"], 4.0, 9.0, 9.0, role="C1")
    add(c1, ["V_nom"], 2.0, 9.0, 9.0, feasible=False, role="C1")
    c2 = tuner_study(storage, "pair.c2", target="both")
    add(c2, ["V_C2"], 9.0, 3.0, 10.0, source="enqueued: studies/x.json")
    add(c2, ["V_C2"], 9.0, 4.0, 10.0)
    text = shown_both_ways(storage, "pair", "both")
    assert "C1 study pair.c1" in text and "C2 study pair.c2" in text
    assert "total V = 0.6 V_nom(C1, trial 0) + V_C2(C2, trial 0) = 8.400" in text
    # Without a feasible C1 trial there is no total.
    add(tuner_study(storage, "lone.c1", role="C1", objectives=("V_nom",), target="both"),
        ["V_nom"], 2.0, 9.0, 9.0, feasible=False, role="C1")
    add(tuner_study(storage, "lone.c2", target="both"), ["V_C2"], 9.0, 3.0, 10.0)
    assert "total V: - (needs a feasible trial in both studies)" in shown_both_ways(
        storage, "lone", "both")


def test_running_failed_waiting_stopped_and_diverged_trials(tmp_path):
    storage = url_of(tmp_path)
    study = tuner_study(storage, "mixed")
    add(study, ["V_C2"], 9.0, 3.0, 10.0)
    for reason, runs in (("diverged: M1[1] (after 4 of 23 runs)", 2.0),
                         ("stopped after 4 of 23 runs", 4.0), ("diverged: Mnom", 0.0),
                         ("stopped after 20 of 23 runs: diverged later", 20.5)):
        study.add_trial(create_trial(state=TrialState.PRUNED, intermediate_values={4: 99.0},
                                     user_attrs={"stopped": reason, "simulated_runs": runs}))
    study.add_trial(create_trial(state=TrialState.FAIL))
    study.ask()                          # running
    study.enqueue_trial({"Kp": 20.0})    # waiting
    text = shown_both_ways(storage, "mixed", "c2")
    assert ("8 trials: 1 evaluated in full (1 feasible, 100 %), 2 stopped early, "
            "2 diverged (no V), 1 failed, 1 running, 1 waiting") in text
    assert "simulation 6.62 run-equivalents per trial (mean over 4 trials; 26 in all)" in text


def test_odd_values_parameters_and_attributes(tmp_path):
    """Every kind of trial the storage tests write (infinite values, int, stepped and
    categorical parameters, odd JSON), in the tuner's storage: the same records."""
    storage = url_of(tmp_path)
    study = optuna.create_study(storage=open_storage(storage), study_name="odd")
    for trial in trials():
        study.add_trial(trial)
    study.add_trial(create_trial(value=3.0, params={"kind": 2.5, "n": 33},
                                 distributions={k: trials()[1].distributions[k] for k in ("kind", "n")},
                                 user_attrs={"feasible": True, "role": "C2"}))
    fast, _ = records_both_ways(storage, "odd", "c2")
    params = [t.params for t in fast["C2"].complete]
    assert params[-1] == {"kind": 2.5, "n": 33} and type(params[-1]["n"]) is int
    assert [t.values for t in fast["C2"].complete][1:3] == [(math.inf,), (-math.inf,)]
    shown_both_ways(storage, "odd", "c2")


def test_a_study_without_definition_or_last_run(tmp_path):
    storage = url_of(tmp_path)
    bare = optuna.create_study(storage=storage, study_name="bare")   # plain Optuna
    bare.add_trial(create_trial(state=TrialState.PRUNED, user_attrs={"role": "nobody"}))
    add(bare, ["V_C2"], 9.0, 3.0, 10.0)
    add(bare, ["V_C2"], 8.0, 4.0, 10.0)
    text = shown_both_ways(storage, "bare", "c2")
    assert "structure ?, objective objective_0" in text and "last run" not in text
    # The role from the first trial that has one: a C2 study's Pareto line.
    assert "pareto     2 feasible designs not dominated in V_nom, V1, V2" in text
    named = optuna.create_study(storage=storage, study_name="named", directions=["maximize"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        named.set_metric_names(["score"])
    add(named, ["V_C2"], 9.0, 3.0, 10.0, role="C1")
    add(named, ["V_C2"], 8.0, 4.0, 10.0, role="C1")
    text = shown_both_ways(storage, "named", "c2")
    assert "objective score" in text and "best       score = 7.000 (trial 1" in text
    assert "pareto" not in text   # a C1 study of one objective: the best is all there is


def test_an_empty_study(tmp_path):
    storage = url_of(tmp_path)
    tuner_study(storage, "empty")
    text = shown_both_ways(storage, "empty", "c2")
    assert "0 trials: 0 evaluated in full (0 feasible)" in text
    assert "best       no feasible trial yet" in text


def test_other_databases_are_read_through_optuna(postgres_server):
    storage = new_database(postgres_server)
    study = tuner_study(storage, "pg")
    add(study, ["V_C2"], 9.0, 3.0, 10.0, source="enqueued: reference_pid.json")
    add(study, ["V_C2"], 8.0, 2.0, 10.0)
    study.add_trial(create_trial(state=TrialState.PRUNED, user_attrs={"stopped": "diverged: M2"}))
    records = read_studies(storage, "pg", "c2")
    assert records == {"C2": from_optuna(load_studies(storage, "pg", "c2")["C2"])}
    text = summary(storage, "pg", "c2")
    assert text == summary_text(records, storage, "pg", "c2")
    assert "3 trials: 2 evaluated in full (2 feasible, 100 %), 1 diverged (no V)" in text
    assert "best       V_C2 = 5.000 (trial 1, sampled), 16.67 % below the start" in text


def test_the_errors_are_those_of_the_optuna_path(tmp_path):
    storage = url_of(tmp_path)
    tuner_study(storage, "there")
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(bytes(range(256)) * 20)
    cases = [(storage, "other", "c2"), (storage, "other", "both"), (storage, "there", "c3"),
             (url_of(tmp_path, "missing"), "there", "c2"), (f"sqlite:///{garbage}", "there", "c2")]
    for case in cases:
        with pytest.raises(ExportError) as fast:
            read_studies(*case)
        with pytest.raises(ExportError) as slow:
            load_studies(*case)
        assert str(fast.value) == str(slow.value), case
        assert "\n" not in str(fast.value)
    assert str(fast.value) == (f"cannot open study 'there' in sqlite:///{garbage}: "
                               "(sqlite3.DatabaseError) file is not a database")
    assert not (tmp_path / "missing.db").exists()


def test_empty_or_foreign_files_hold_no_study_and_are_left_as_they_are(tmp_path):
    """Optuna would create its tables in them; the SQLite path writes nothing."""
    empty, tiny, foreign = (tmp_path / f"{name}.db" for name in ("empty", "tiny", "foreign"))
    empty.write_bytes(b"")
    tiny.write_bytes(b"x")
    with sqlite3.connect(foreign) as connection:
        connection.execute("CREATE TABLE t (x)")
    before = {path: path.read_bytes() for path in (empty, tiny, foreign)}
    for path in before:
        with pytest.raises(ExportError, match=r"no study named 'c2' in sqlite:.* \(it holds no "
                                              r"studies\); run the study first"):
            read_studies(f"sqlite:///{path}", "c2", "c2")
        assert path.read_bytes() == before[path]


def test_another_schema_is_read_through_optuna(tmp_path):
    storage = url_of(tmp_path)
    add(tuner_study(storage, "old"), ["V_C2"], 9.0, 3.0, 10.0)
    with sqlite3.connect(tmp_path / "studies.db") as connection:
        connection.execute("UPDATE alembic_version SET version_num = 'v3.0.0.d'")
    with pytest.raises(ExportError) as fast:
        read_studies(storage, "old", "c2")
    with pytest.raises(ExportError) as slow:
        load_studies(storage, "old", "c2")
    assert str(fast.value) == str(slow.value)
    assert "optuna storage upgrade" in str(fast.value)


def test_a_writer_holding_the_database_is_waited_for(tmp_path):
    """A database in rollback-journal mode (plain Optuna's) that a writer holds
    locked: show waits (the busy timeout) instead of failing."""
    storage = url_of(tmp_path)
    add(make_study(storage, "busy", "C2", ["V_C2"], "c2"), ["V_C2"], 9.0, 3.0, 10.0)
    writer = sqlite3.connect(tmp_path / "studies.db", isolation_level=None,
                             check_same_thread=False)
    assert writer.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    writer.execute("BEGIN EXCLUSIVE")
    locked = threading.Event()

    def release():
        locked.wait()
        time.sleep(0.3)
        writer.execute("COMMIT")

    releasing = threading.Thread(target=release)
    releasing.start()
    try:
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            sqlite3.connect(tmp_path / "studies.db", timeout=0).execute(
                "SELECT COUNT(*) FROM trials").fetchone()
        locked.set()
        assert "1 evaluated in full" in summary(storage, "busy", "c2")
    finally:
        locked.set()
        releasing.join()
        writer.close()


def test_show_imports_no_optuna(tmp_path):
    """``python -m tuner show`` on SQLite: no Optuna, SQLAlchemy, alembic or
    pandas imported, and the text of the Optuna path."""
    storage = url_of(tmp_path, "tiny")
    study = tuner_study(storage, "tiny")
    add(study, ["V_C2"], 9.0, 3.0, 10.0, source="enqueued: reference_pid.json")
    add(study, ["V_C2"], 8.0, 2.0, 10.0)
    study_file = write_study(tmp_path, storage=storage)
    shown = subprocess.run([sys.executable, "-X", "importtime", "-m", "tuner", "show", str(study_file)],
                           cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr
    imported = {line.rpartition("|")[2].strip().split(".")[0]
                for line in shown.stderr.splitlines() if line.startswith("import time:")}
    assert "tuner" in imported and not imported & set(HEAVY), sorted(imported & set(HEAVY))
    settings = load_study_file(study_file).study
    slow = {role: from_optuna(s) for role, s in load_studies(storage, "tiny", "c2").items()}
    assert shown.stdout == summary_text(slow, storage, "tiny", "c2", str(study_file),
                                        settings.results_dir) + "\n"
