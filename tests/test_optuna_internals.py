"""The Optuna internals tuner/storage.py and tuner/records.py rely on.

``TunerStorage`` overrides ``RDBStorage._create_new_trial`` and
``_get_prepared_new_trial``, writes Optuna's table models directly and
calls ``_create_scoped_session``; ``read_sqlite`` reads the tables of one
schema revision without Optuna. pyproject.toml bounds optuna below the next
major version; this test fails first if a minor version moves any of them.
"""

import inspect

import optuna
import sqlalchemy
from optuna.storages import RDBStorage
from optuna.storages._rdb import models
from optuna.storages._rdb.storage import _create_scoped_session

from tuner.records import OPTUNA_TABLES, SCHEMA


def columns(model) -> set[str]:
    return {column.name for column in sqlalchemy.inspect(model).columns}


def test_the_overridden_methods_keep_their_signatures():
    assert list(inspect.signature(RDBStorage._create_new_trial).parameters) == [
        "self", "study_id", "template_trial"]
    assert list(inspect.signature(RDBStorage._get_prepared_new_trial).parameters) == [
        "self", "study_id", "template_trial", "session"]
    assert list(inspect.signature(_create_scoped_session).parameters)[:2] == [
        "scoped_session", "ignore_integrity_error"]


def test_the_table_models_hold_the_columns_written():
    assert {"trial_id", "number", "study_id", "state", "datetime_start",
            "datetime_complete"} <= columns(models.TrialModel)
    assert {"trial_id", "objective", "value", "value_type"} <= columns(models.TrialValueModel)
    assert {"trial_id", "param_name", "param_value", "distribution_json"} <= columns(
        models.TrialParamModel)
    for model in (models.TrialUserAttributeModel, models.TrialSystemAttributeModel,
                  models.StudyUserAttributeModel, models.StudySystemAttributeModel):
        assert {"key", "value_json"} <= columns(model)
    assert {"trial_id", "step", "intermediate_value", "intermediate_value_type"} <= columns(
        models.TrialIntermediateValueModel)
    assert {"study_id", "objective", "direction"} <= columns(models.StudyDirectionModel)
    assert {"study_id", "study_name"} <= columns(models.StudyModel)
    assert isinstance(models.NOT_FOUND_MSG, str)
    assert callable(models.TrialModel.count_past_trials)
    # The stored representation of values, inf included.
    assert models.TrialValueModel.value_to_stored_repr(float("inf"))[1] == \
        models.TrialValueModel.TrialValueType.INF_POS
    assert models.TrialIntermediateValueModel.intermediate_value_to_stored_repr(1.5)[0] == 1.5


def test_a_new_database_has_the_schema_read_sqlite_knows(tmp_path):
    storage = RDBStorage(f"sqlite:///{tmp_path / 'new.db'}")
    tables = set(sqlalchemy.inspect(storage.engine).get_table_names())
    assert OPTUNA_TABLES | {"alembic_version"} == tables
    with storage.engine.connect() as connection:
        revision = connection.execute(sqlalchemy.text("SELECT version_num FROM alembic_version")).scalar()
        version = connection.execute(sqlalchemy.text("SELECT schema_version FROM version_info")).scalar()
    assert (revision, version) == SCHEMA, f"Optuna {optuna.__version__}: update tuner.records.SCHEMA"
    storage.engine.dispose()
