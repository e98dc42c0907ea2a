"""The typed trial record (:class:`tuner.records.TrialRecord`) and the one
place where trial-attribute keys and objective names are spelled.

A tiny real study is run (``tuner run``, a subprocess as in tests/test_run.py)
and every attribute of every trial it stored goes through the record and back.
The source of tuner/ and objectives/ is read with ``ast``: no module but
tuner/records.py spells a trial-attribute key where a key is used, and none but
objectives/benchmark.py (the table of objectives) spells an objective name.
"""

from __future__ import annotations

import ast
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
from conftest import ROOT
from optuna.trial import TrialState

from objectives import benchmark as bm
from tuner import records
from tuner.records import TRIAL_KEYS, StoredTrial, TrialRecord, read_sqlite

REFERENCE = ROOT / "studies" / "reference_pid.json"
ENV = {"PYTHONPATH": str(ROOT)}

#: The trial-attribute keys the source check looks for.
KEYS = {records.FEASIBLE, records.N_VIOLATIONS, records.VIOLATIONS, records.CONTROLLER,
        records.ROLE, records.VIOLATION, records.SIMULATED_RUNS, records.WORST_MODELS,
        records.STOPPED, records.RANKED_AS, records.SOURCE, records.REFINED_FROM,
        records.SURROGATE_BEFORE, records.SURROGATE_AFTER, records.SURROGATE_EVALUATIONS,
        records.NESTED_MEASURES}
#: Where the same word is a key of another object than a trial's attributes.
OTHER_SCHEMAS = {
    # a study definition's role (tuner.study.Study.definition)
    ("tuner/study.py", records.ROLE), ("tuner/orchestration.py", records.ROLE),
    # the ``evaluate --json`` object (objectives.runs.Evaluation.to_dict)
    ("objectives/runs.py", records.FEASIBLE), ("objectives/runs.py", records.VIOLATIONS),
    ("objectives/runs.py", records.NESTED_MEASURES),
    ("objectives/runs.py", records.WORST_MODELS),
}
#: The modules that define the keys and the objective names.
DEFINED_IN = {"tuner/records.py", "objectives/benchmark.py"}


#: Two tiny C2 studies: CMA-ES with early stopping (the enqueued reference, then
#: trials stopped early), and TPE without (sampled trials evaluated in full).
STUDIES = {"stopping": ('sampler = "cmaes"', "10", "true"), "full": ('sampler = "tpe"', "3", "false")}


@pytest.fixture(scope="module")
def real_studies(tmp_path_factory):
    """The :data:`STUDIES`, run by ``tuner run``: name -> (storage, study)."""
    folder = tmp_path_factory.mktemp("records")
    studies = {}
    for name, (sampler, n_trials, early_stopping) in STUDIES.items():
        study_file = folder / f"{name}.toml"
        storage = f"sqlite:///{folder}/{name}.db"
        study_file.write_text(
            f'name = "{name}"\nstorage = "{storage}"\ntarget = "c2"\nstructure = "pid"\n'
            f'{sampler}\nseed = 3\nn_trials = {n_trials}\nn_jobs = 1\n'
            f'early_stopping = {early_stopping}\nenqueue = ["{REFERENCE}"]\n'
            "[space]\nKp = [5.0, 100.0]\nKi = [5.0, 1000.0]\nKd = [0.3, 10.0]\nTf = [0.001, 0.02]\n")
        run = subprocess.run([sys.executable, "-m", "tuner", "run", str(study_file)], cwd=folder,
                             env={**os.environ, **ENV}, capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr
        studies[name] = storage, optuna.load_study(study_name=name, storage=storage)
    return studies


def test_the_record_round_trips_every_attribute_of_real_trials(real_studies):
    trials = [t for _, study in real_studies.values() for t in study.get_trials(deepcopy=False)]
    assert {t.state for t in trials} == {TrialState.COMPLETE, TrialState.PRUNED}
    for trial in trials:
        record = TrialRecord.from_trial(trial)
        assert record.to_attrs() == trial.user_attrs, trial.number
        # Every attribute a trial stores is one of the record's (none left to ``extra``).
        assert record.extra == {}, (trial.number, sorted(record.extra))
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    first = TrialRecord.from_trial(complete[0])
    assert first.is_enqueued and first.role == "C2" and first.feasible is not None
    assert first.V == pytest.approx(151.4218, abs=1e-3) and first.V_C2 is not None
    assert len(first.measures) == len(records.MEASURE_SETS) * len(bm.MEASURE_NAMES)
    assert isinstance(first.violations, tuple) and isinstance(first.controller, dict)
    assert first.worst_models and first.violation is not None and first.simulated_runs > 0
    sampled = [r for r in map(TrialRecord.from_trial, complete) if not r.is_enqueued]
    assert sampled and all(r.source == "sampled" and not r.is_enqueued for r in sampled)
    pruned = [t for t in trials if t.state == TrialState.PRUNED]
    assert any(TrialRecord.from_trial(t).ranked_as is not None for t in pruned)
    for trial in pruned:
        record = TrialRecord.from_trial(trial)
        assert record.stopped and record.simulated_runs is not None
        assert record.is_diverged == records.is_diverged(trial)


def test_the_record_reads_stored_records_as_optuna_trials(real_studies):
    for name, (storage, study) in real_studies.items():
        stored = read_sqlite(storage, {"C2": name})["C2"]
        by_number = {t.number: t for t in study.get_trials(deepcopy=False)}
        assert stored.complete
        for trial in stored.complete:
            assert isinstance(trial, StoredTrial)
            assert TrialRecord.from_trial(trial) == TrialRecord.from_trial(by_number[trial.number])


def test_the_record_keeps_attributes_it_does_not_know():
    attrs = {bm.V_C2: 1.0, records.FEASIBLE: False, "M1_e1": 2.0, records.VIOLATIONS: [],
             "from_elsewhere": {"a": 1}}
    record = TrialRecord.from_attrs(attrs)
    assert record.extra == {"from_elsewhere": {"a": 1}} and record.measures == {"M1_e1": 2.0}
    assert record.to_attrs() == attrs and record.violations == ()
    assert TrialRecord().to_attrs() == {}
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.feasible = True   # type: ignore[misc]


def test_the_record_fields_are_the_keys():
    names = [f.name for f in dataclasses.fields(TrialRecord) if f.name not in ("measures", "extra")]
    assert names == list(TRIAL_KEYS)
    assert set(bm.COSTS) <= set(TRIAL_KEYS) and KEYS - {records.NESTED_MEASURES} <= set(TRIAL_KEYS)


def test_the_table_of_objectives():
    assert bm.COSTS == (bm.V_NOM, bm.V1, bm.V2, bm.V, bm.V_C2)
    assert set(bm.OBJECTIVE_SETS) == set(bm.COSTS)
    assert all(set(costs) <= set(bm.COSTS) for costs in bm.ROLE_COSTS.values())
    assert {role: names[0] for role, names in bm.OBJECTIVES.items()} == dict(bm.DEFAULT_OBJECTIVE)


# --- Where keys and names are spelled ------------------------------------------------------


def _sources() -> dict[str, ast.Module]:
    return {str(p.relative_to(ROOT)): ast.parse(p.read_text(), str(p))
            for package in ("tuner", "objectives") for p in sorted((ROOT / package).rglob("*.py"))}


def _string(node: ast.AST) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def _docstrings(tree: ast.Module) -> set[int]:
    return {id(node.body[0].value) for node in ast.walk(tree)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and node.body and isinstance(node.body[0], ast.Expr)}


def _keys_used(tree: ast.Module) -> list[tuple[int, str]]:
    """The string constants of ``tree`` used as a key: subscripted, looked up
    (``get``, ``pop``, ``setdefault``, ``set_user_attr``), a dict literal's key,
    compared, assigned to a name, or a keyword of ``update``/``dict``/``assign``."""
    found = []
    for node in ast.walk(tree):
        candidates: list[ast.AST] = []
        if isinstance(node, ast.Subscript):
            candidates.append(node.slice)
        elif isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in ("get", "pop", "setdefault", "set_user_attr") and node.args:
                candidates.append(node.args[0])
            if name in ("update", "dict", "assign"):
                found += [(node.lineno, kw.arg) for kw in node.keywords if kw.arg is not None]
        elif isinstance(node, ast.Dict):
            candidates += [key for key in node.keys if key is not None]
        elif isinstance(node, ast.Compare):
            candidates += [node.left, *node.comparators]
        elif isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
            candidates.append(node.value)
        found += [(c.lineno, _string(c)) for c in candidates if _string(c) is not None]
    return found


def test_only_records_spells_a_trial_attribute_key():
    spelled = sorted((module, line, key) for module, tree in _sources().items()
                     if module not in DEFINED_IN for line, key in _keys_used(tree)
                     if key in KEYS and (module, key) not in OTHER_SCHEMAS)
    assert spelled == []


def test_only_the_table_spells_an_objective_name():
    spelled = []
    for module, tree in _sources().items():
        if module in DEFINED_IN:
            continue
        docstrings = _docstrings(tree)
        spelled += [(module, node.lineno, node.value) for node in ast.walk(tree)
                    if _string(node) in bm.COSTS and id(node) not in docstrings]
    assert sorted(spelled) == []


def test_the_checks_see_a_key_and_a_name():
    tree = ast.parse('x = t.user_attrs.get("feasible")\ny = {"stopped": 1}\nz = ("V1", "V2")\n'
                     'w = frame["source"]\nattrs.update(controller=1)\nq = a.key == "role"\n')
    assert sorted(key for _, key in _keys_used(tree)) == ["controller", "feasible", "role",
                                                          "source", "stopped"]
    assert [n.value for n in ast.walk(tree) if _string(n) in bm.COSTS] == ["V1", "V2"]
    assert Path(records.__file__).resolve() == ROOT / "tuner" / "records.py"
