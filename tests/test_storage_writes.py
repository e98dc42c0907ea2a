"""TunerStorage's plain-SQL trial write stores what Optuna's RDBStorage stores.

Every kind of finished (and waiting) trial a study meets, written by each
storage into its own database (SQLite and PostgreSQL), read back by a fresh
Optuna reader: the same numbers, states, values, parameters, distributions,
attributes (the same JSON text), intermediate values and datetimes. Also the
distribution check, the trial limit, ``last_number`` and the cache copy.
"""

import datetime
import math

import numpy as np
import optuna
import pytest
import sqlalchemy
from conftest import new_database
from optuna.trial import TrialState

from tuner.storage import TrialLimitReached, TunerStorage, _Statements, open_storage

optuna.logging.set_verbosity(optuna.logging.WARNING)

LOG = optuna.distributions.FloatDistribution(0.1, 10.0, log=True)
DISTRIBUTIONS = {f"p{i}": LOG for i in range(12)}
DISTRIBUTIONS.update({"lin": optuna.distributions.FloatDistribution(-1.0, 1.0),
                      "step": optuna.distributions.FloatDistribution(0.0, 1.0, step=0.25),
                      "n": optuna.distributions.IntDistribution(1, 64, log=True),
                      "kind": optuna.distributions.CategoricalDistribution(["a", None, 2.5, True])})
PARAMS = {**{f"p{i}": 0.1 * (i + 1) for i in range(12)}, "lin": -0.25, "step": 0.75, "n": 8,
          "kind": None}
START = datetime.datetime(2026, 12, 16, 17, 48, 41, 123456)
ODD_ATTRS = {"text": 'a "quoted" \\ line\nwith ünïcode ✓ and \u0000', "empty": "", "yes": True,
             "no": False, "none": None, "int": 12, "big": 2**70, "neg": -3, "float": 0.1,
             "tiny": 5e-324, "nan": math.nan, "inf": math.inf, "-inf": -math.inf,
             "numpy": np.float64(2.5), "list": [1, 2.5, "x", None], "nested": {"a": [{"b": 1}]},
             "violations": [{"model": "M1[3]", "value": None, "amount": 1.5}]}


def trials():
    """The finished trials a study meets (stopped, complete, diverged, odd values)."""
    later = START + datetime.timedelta(seconds=2, microseconds=5)
    made = [
        optuna.trial.create_trial(params=PARAMS, distributions=DISTRIBUTIONS, state=TrialState.PRUNED,
                                  intermediate_values={4: 99.0},
                                  user_attrs={"stopped": "stopped after 4 of 23 runs: bound 99 > 95",
                                              "ranked_as": 99.5}),
        optuna.trial.create_trial(params=PARAMS, distributions=DISTRIBUTIONS, value=95.0,
                                  user_attrs={**{f"m{i}": i / 7 for i in range(60)}, "feasible": True},
                                  system_attrs={"constraints": [0.0, -1.5]}),
        optuna.trial.create_trial(params=PARAMS, distributions=DISTRIBUTIONS, value=math.inf,
                                  intermediate_values={1: math.nan, 2: math.inf, 3: -math.inf},
                                  user_attrs=ODD_ATTRS, system_attrs=ODD_ATTRS),
        optuna.trial.create_trial(params=PARAMS, distributions=DISTRIBUTIONS, value=-math.inf),
        optuna.trial.create_trial(state=TrialState.PRUNED, user_attrs={"stopped": "diverged"}),
        optuna.trial.create_trial(state=TrialState.FAIL, params={"p0": 2.0}, distributions={"p0": LOG}),
        optuna.trial.create_trial(params={}, distributions={}, value=0.0),
        optuna.trial.create_trial(state=TrialState.RUNNING, params={"p1": 3.0},
                                  distributions={"p1": LOG}),
    ]
    for i, trial in enumerate(made):
        trial.datetime_start = START + datetime.timedelta(minutes=i)
        if trial.state.is_finished():
            trial.datetime_complete = later + datetime.timedelta(minutes=i)
    made[1].datetime_start = START.replace(microsecond=0)   # no fraction of a second
    return made


@pytest.fixture(params=["sqlite", "postgresql"])
def two_urls(request, tmp_path):
    if request.param == "sqlite":
        return [f"sqlite:///{tmp_path}/{name}.db" for name in ("optuna", "tuner")]
    server = request.getfixturevalue("postgres_server")
    return [new_database(server), new_database(server)]


def fields(trial):
    return (trial.number, trial.state, trial.values, trial.params, trial.distributions,
            trial.user_attrs, trial.system_attrs, trial.intermediate_values,
            trial.datetime_start, trial.datetime_complete)


def same(a, b) -> bool:
    """Equality with NaN equal to NaN (JSON NaN and a NaN intermediate value)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    return type(a) is type(b) and a == b


def raw_rows(url):
    """Every stored row but the database's own ids, as text (the JSON as written)."""
    engine = sqlalchemy.create_engine(url)
    queries = {
        "trials": "SELECT number, state, datetime_start, datetime_complete FROM trials ORDER BY trial_id",
        "values": "SELECT t.number, objective, value, value_type FROM trial_values v "
                  "JOIN trials t ON t.trial_id = v.trial_id ORDER BY t.number, objective",
        "params": "SELECT t.number, param_name, param_value, distribution_json FROM trial_params p "
                  "JOIN trials t ON t.trial_id = p.trial_id ORDER BY t.number, param_name",
        "user": "SELECT t.number, a.key, value_json FROM trial_user_attributes a "
                "JOIN trials t ON t.trial_id = a.trial_id ORDER BY t.number, a.key",
        "system": "SELECT t.number, a.key, value_json FROM trial_system_attributes a "
                  "JOIN trials t ON t.trial_id = a.trial_id ORDER BY t.number, a.key",
        "intermediate": "SELECT t.number, step, intermediate_value, intermediate_value_type "
                        "FROM trial_intermediate_values i JOIN trials t ON t.trial_id = i.trial_id "
                        "ORDER BY t.number, step"}
    try:
        with engine.connect() as connection:
            return {name: [tuple(map(repr, row)) for row in connection.exec_driver_sql(sql)]
                    for name, sql in queries.items()}
    finally:
        engine.dispose()


@pytest.mark.parametrize("directions", [["minimize"], ["minimize", "maximize"]])
def test_trials_read_back_as_optuna_writes_them(two_urls, directions):
    stored, cached = {}, {}
    for kind, url in zip((optuna.storages.RDBStorage, TunerStorage), two_urls):
        storage = kind(url)
        study = optuna.create_study(study_name="s", storage=storage, directions=directions)
        made = trials()
        if len(directions) == 2:
            for trial in made:
                if trial.values is not None:
                    trial.values = [trial.values[0], 1.5]
        for trial in made:
            study.add_trial(trial)
        study.enqueue_trial({"p0": 1.5, "lin": 0.5}, user_attrs={"source": "enqueued: x.json"})
        if kind is TunerStorage:
            assert isinstance(storage._statements, _Statements)   # the plain-SQL path wrote them
        # The writer's cached trials are what a fresh reader reads.
        cached[kind] = [fields(t) for t in study.get_trials(deepcopy=False)]
        reader = optuna.load_study(study_name="s", storage=url)
        stored[kind] = [fields(t) for t in reader.get_trials(deepcopy=False)]
        assert same(cached[kind], stored[kind])
        storage.engine.dispose()
    assert same(stored[TunerStorage], stored[optuna.storages.RDBStorage])
    assert len(stored[TunerStorage]) == len(trials()) + 1
    rows = raw_rows(two_urls[1])
    assert rows == raw_rows(two_urls[0])
    assert len(rows["user"]) > 80 and len(rows["params"]) > 40 and rows["intermediate"]


def test_the_cache_keeps_a_copy(tmp_path):
    storage = TunerStorage(f"sqlite:///{tmp_path}/copy.db")
    study = optuna.create_study(storage=storage)
    trial = trials()[2]
    study.add_trial(trial)
    assert storage.last_number == 0
    trial.user_attrs["list"].append("later")          # the caller's template changes later
    trial.user_attrs["nested"]["a"][0]["b"] = 2
    trial.params["p0"] = 5.0
    trial.number = 7
    kept = study.get_trials(deepcopy=False)[0]
    assert kept.user_attrs["list"] == [1, 2.5, "x", None] and kept.user_attrs["nested"] == {"a": [{"b": 1}]}
    assert kept.params["p0"] == pytest.approx(0.1) and kept.number == 0
    study.add_trial(trials()[0])
    assert storage.last_number == 1


def test_a_changed_distribution_stores_nothing(two_urls):
    for kind, url in zip((optuna.storages.RDBStorage, TunerStorage), two_urls):
        storage = kind(url)
        study = optuna.create_study(study_name="s", storage=storage)
        study.add_trial(trials()[1])
        changed = optuna.trial.create_trial(
            params={"p3": 2.0, "p0": 2}, value=1.0,
            distributions={"p3": LOG, "p0": optuna.distributions.IntDistribution(1, 9)})
        with pytest.raises(ValueError):
            study.add_trial(changed)
        # A new storage object (another process) checks against the stored rows.
        if kind is TunerStorage:
            fresh = optuna.load_study(study_name="s", storage=TunerStorage(url))
            with pytest.raises(ValueError):
                fresh.add_trial(changed)
            fresh.add_trial(trials()[0])   # compatible: stored
        reader = optuna.load_study(study_name="s", storage=url)
        assert len(reader.trials) == (2 if kind is TunerStorage else 1)
        assert sqlalchemy.inspect(storage.engine) is not None
        storage.engine.dispose()


def test_trial_limit_and_numbers(two_urls):
    url = two_urls[1]
    storage = open_storage(url)
    study = optuna.create_study(study_name="limited", storage=storage)
    storage.trial_limits[study._study_id] = 3
    study.enqueue_trial({"p0": 1.5})   # waiting trials do not count
    for i in range(2):
        study.add_trial(trials()[i])
        assert storage.last_number == i + 1
    study.add_trial(trials()[4])
    with pytest.raises(TrialLimitReached):
        study.add_trial(trials()[1])
    assert storage.last_number == 3
    reader = optuna.load_study(study_name="limited", storage=url)
    assert [t.number for t in reader.trials] == [0, 1, 2, 3]
    assert [t.state for t in reader.trials] == [TrialState.WAITING, TrialState.PRUNED,
                                                TrialState.COMPLETE, TrialState.PRUNED]
    # A second storage object (another worker) counts the same.
    other = TunerStorage(url)
    other.trial_limits[study._study_id] = 4
    again = optuna.load_study(study_name="limited", storage=other)
    again.add_trial(trials()[1])
    with pytest.raises(TrialLimitReached):
        again.add_trial(trials()[1])
    assert len(optuna.load_study(study_name="limited", storage=url).trials) == 5
    with pytest.raises(KeyError):
        storage.create_new_trial(study._study_id + 99, template_trial=trials()[0])
    storage.engine.dispose()
    other.engine.dispose()
