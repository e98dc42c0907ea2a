"""The study storage: the database behind a URL, opened.

Any Optuna RDB URL (SQLite, PostgreSQL, MySQL); SQLite files get WAL
journaling, a busy timeout and ``synchronous=NORMAL``, so a dashboard reads
the live file and a trial's writes cost little. :class:`TunerStorage` writes
a trial's many rows at once, creates a study with its definition in one
transaction, and refuses trials past a study's ``n_trials`` (exact with many
workers). Also here: reading stored definitions without writing, and
failing the trials a killed run left RUNNING. A storage URL's checks before
anything is written are :mod:`tuner.storage_url`'s (imported here too).
"""

from __future__ import annotations

import copy
import datetime
import json
import math
import os
import random
import sqlite3
import time
import warnings
from collections.abc import Callable, Sequence
from contextlib import closing
from json.encoder import encode_basestring_ascii as _encode_string
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy
import sqlalchemy.orm
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial, TrialState

# The URL checks, which need no database package, are tuner.storage_url's; here
# for the modules that open storages.
from tuner.errors import DatabaseFileGone
from tuner.records import FEASIBLE, STOPPED
from tuner.storage_url import SQLITE_TIMEOUT_S, resolve_sqlite_url, sqlite_path, storage_problem

__all__ = ["TrialLimitReached", "TunerStorage", "fail_orphaned_trials", "has_optuna_tables",
           "open_storage", "read_definitions", "resolve_sqlite_url", "sqlite_path",
           "storage_backend", "storage_problem", "trial_counts", "trials_in_states"]


# --- Opening -----------------------------------------------------------------------

def storage_backend(storage: optuna.storages.BaseStorage) -> RDBStorage:
    """The RDB storage under a study's or trial's storage (Optuna wraps it in a cache)."""
    return getattr(storage, "_backend", storage)


def count_in_state(study: optuna.Study, state: TrialState) -> int:
    """How many of the study's trials are in ``state``, counted in the
    database where it is Optuna's RDB (Optuna's own count loads them all)."""
    backend = storage_backend(study._storage)
    if isinstance(backend, RDBStorage):
        from optuna.storages._rdb.storage import _create_scoped_session

        with _create_scoped_session(backend.scoped_session) as session:
            return TunerStorage._count_trials(session, study._study_id, (state,))
    return len(study.get_trials(deepcopy=False, states=(state,)))


def trials_in_states(study: optuna.Study, states: tuple[TrialState, ...]) -> list[FrozenTrial]:
    """The study's trials in ``states``, filtered in the database: through
    Optuna's cache a first read loads every trial (measured: 12 s for the
    130 complete of 18,500 trials on SQLite, 0.2 s filtered)."""
    backend = storage_backend(study._storage)
    if isinstance(backend, RDBStorage):
        return backend.get_all_trials(study._study_id, deepcopy=False, states=states)
    return study.get_trials(deepcopy=False, states=states)


def trial_counts(study: optuna.Study) -> tuple[dict[TrialState, int], int]:
    """The number of trials in each state of a study on an RDB storage, and
    how many of the PRUNED ones diverged (user attribute ``stopped`` =
    "diverged..."), counted in the database without loading the trials."""
    backend = storage_backend(study._storage)
    from optuna.storages._rdb import models

    trials, attrs = models.TrialModel, models.TrialUserAttributeModel
    with sqlalchemy.orm.Session(backend.engine) as session:
        rows = dict(session.query(trials.state, sqlalchemy.func.count())
                    .filter(trials.study_id == study._study_id).group_by(trials.state))
        diverged = (session.query(sqlalchemy.func.count()).select_from(attrs)
                    .join(trials, trials.trial_id == attrs.trial_id)
                    .filter(trials.study_id == study._study_id, trials.state == TrialState.PRUNED,
                            attrs.key == STOPPED, attrs.value_json.like('"diverged%'))
                    .scalar())
    return {state: rows.get(state, 0) for state in TrialState}, int(diverged)


class TrialLimitReached(Exception):
    """A new trial would take the study past its ``n_trials`` (other
    workers finished it); nothing was stored."""


class TunerStorage(RDBStorage):
    """Optuna's RDB storage, writing a trial's many rows at once.

    A trial stores ~60 attributes (the V's, 45 measures, ..); one commit each
    took 80 ms a trial on SQLite, more than the trial's evaluation. Here they
    go in one transaction, through the statements ``set_trial_user_attr``
    runs. A finished trial (``Study.add_trial``) is written in one
    transaction of plain SQL statements on SQLite and PostgreSQL (elsewhere
    in one ORM flush): Optuna's own path queries the study's earlier
    parameters once per parameter (52 ms for a stopped trial of 11
    parameters, four times its evaluation), and its ORM objects and deepcopy
    of the trial cost more than the write (``bench/trial_writes.py``). All
    use Optuna's internals (its table models); ``tests/test_dashboard.py``
    and ``tests/test_storage_writes.py`` read what they write back through
    Optuna, row for row as Optuna writes them.
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._checked: dict[tuple[int, str], optuna.distributions.BaseDistribution] = {}
        #: The fast write's statements for this database (None: not prepared
        #: yet; False: a dialect it does not know, Optuna's models are used).
        self._statements: _Statements | bool | None = None
        #: id(distribution) -> (distribution, its JSON, its attributes), for
        #: distributions met before.
        self._distribution_json: dict[int, tuple[Any, str, dict]] = {}
        #: study_id -> the most trials (running, complete or pruned) it may have.
        self.trial_limits: dict[int, int] = {}
        #: The number of the trial this process created last (``add_trial``
        #: returns none; with several workers it is not the local count).
        self.last_number: int | None = None
        #: An SQLite database's file and its identity (device, inode) once
        #: opened: a file removed under a run would otherwise take its
        #: trials into the unlinked inode, or into a new empty file.
        self._file = sqlite_path(self.url)
        self._file_id = self._identity()

    def _identity(self) -> tuple[int, int] | None:
        try:
            stat = os.stat(self._file) if self._file is not None else None
        except FileNotFoundError:
            return None
        return None if stat is None else (stat.st_dev, stat.st_ino)

    def _check_file(self) -> None:
        """Raise Optuna's storage error if the database file is gone or replaced."""
        if self._file is not None and self._file_id is not None \
                and self._identity() != self._file_id:
            raise optuna.exceptions.StorageInternalError(
                f"{self._file}: removed or replaced during the run") from DatabaseFileGone(self._file)

    def _create_new_trial(self, study_id: int, template_trial: FrozenTrial | None = None
                          ) -> FrozenTrial:
        """A trial from ``template_trial`` (``Study.add_trial``) in one
        transaction of plain SQL statements, one executemany per table.

        What Optuna's own path does, without its ORM objects, its per-parameter
        queries and its deepcopy of the template: the study's row locked, the
        trial's row and rows, its number counted as Optuna counts it, the
        trial limit checked; retried as Optuna retries a deadlock. The rows are
        Optuna's, read back by any Optuna reader as if Optuna wrote them.
        Without a template (``ask``), or on a database other than SQLite and
        PostgreSQL, Optuna's path (with the limit check).
        """
        self._check_file()
        statements = self._fast_statements()
        if template_trial is None or not statements:
            return super()._create_new_trial(study_id, template_trial)
        from optuna.storages._rdb.storage import _create_scoped_session

        max_retries = 5   # as Optuna's _create_new_trial: deadlocks in distributed setups
        for n_retries in range(1, max_retries + 1):
            checked: dict[tuple[int, str], optuna.distributions.BaseDistribution] = {}
            try:
                with _create_scoped_session(self.scoped_session) as session:
                    trial_id, number, start = self._write_trial(
                        session.connection(), statements, study_id, template_trial, checked)
                break
            except optuna.exceptions.StorageInternalError:
                if n_retries == max_retries:
                    raise
                time.sleep(random.random() * 2.0)
        self._checked.update(checked)   # only distributions now stored (or checked)
        self.last_number = number
        return _frozen_copy(template_trial, trial_id, number, start)

    def _fast_statements(self) -> _Statements | None:
        if self._statements is None:
            dialect = self.engine.dialect
            known = dialect.name in ("sqlite", "postgresql") and dialect.paramstyle in (
                "qmark", "format", "pyformat")
            self._statements = _Statements(dialect) if known else False
        return self._statements or None

    def _write_trial(self, connection: sqlalchemy.engine.Connection, statements: _Statements,
                     study_id: int, template: FrozenTrial,
                     checked: dict[tuple[int, str], optuna.distributions.BaseDistribution]
                     ) -> tuple[int, int, datetime.datetime | None]:
        """Write one trial's rows in the caller's transaction; its trial_id,
        number and start (as Optuna's trial model gives it back)."""
        from optuna.storages._rdb import models

        run = statements.run
        # Optuna locks the study's row: trial numbers (and here the limit)
        # are counted by one writer at a time.
        if run(connection, "lock", {"b_study": study_id}).first() is None:
            raise KeyError(models.NOT_FOUND_MSG)
        # Parameters first: a distribution that changed raises before any write.
        params = []
        for name, value in template.params.items():
            distribution = template.distributions[name]
            self._check_distribution_fast(connection, statements, study_id, name, distribution,
                                          checked)
            params.append((name, distribution.to_internal_repr(value),
                           self._json_of(distribution)))
        start_utc = _utc(template.datetime_start)
        trial_id = statements.insert_trial(connection, {
            "number": None, "study_id": study_id, "state": template.state,
            "datetime_start": start_utc, "datetime_complete": _utc(template.datetime_complete)})
        rows: dict[str, list[tuple]] = {
            "values": [(trial_id, objective, *models.TrialValueModel.value_to_stored_repr(value))
                       for objective, value in enumerate(template.values or ())],
            "params": [(trial_id, *param) for param in params],
            "user_attrs": [(trial_id, key, _json(value)) for key, value in template.user_attrs.items()],
            "system_attrs": [(trial_id, key, _json(value))
                             for key, value in template.system_attrs.items()],
            "intermediate_values": [
                (trial_id, step,
                 *models.TrialIntermediateValueModel.intermediate_value_to_stored_repr(value))
                for step, value in template.intermediate_values.items()]}
        for table, values in rows.items():
            if values:
                statements.insert_many(connection, table, values)
        number = run(connection, "count_before", {"b_study": study_id, "b_trial": trial_id}).scalar()
        run(connection, "set_number", {"b_number": number, "b_trial": trial_id})
        limit = self.trial_limits.get(study_id)
        if limit is not None and template.state != TrialState.WAITING:
            counted = run(connection, "count_others", {
                "b_study": study_id, "b_trial": trial_id,
                **statements.states((TrialState.RUNNING, TrialState.COMPLETE, TrialState.PRUNED))
            }).scalar()
            if counted >= limit:
                raise TrialLimitReached(f"the study has its n_trials = {limit} trials")
        start = None if start_utc is None else (
            start_utc.replace(tzinfo=datetime.timezone.utc).astimezone().replace(tzinfo=None))
        return trial_id, number, start

    def _check_distribution_fast(self, connection: sqlalchemy.engine.Connection,
                                 statements: _Statements, study_id: int, name: str,
                                 distribution: optuna.distributions.BaseDistribution,
                                 checked: dict) -> None:
        """:meth:`_check_distribution` with plain SQL; what it learns goes to
        ``checked`` (kept once the trial is stored)."""
        key = (study_id, name)
        known = self._checked.get(key) or checked.get(key)
        if known is None:
            stored = statements.run(connection, "param_distribution",
                                    {"b_study": study_id, "b_name": name}).first()
            known = (distribution if stored is None else
                     optuna.distributions.json_to_distribution(stored[0]))
            checked[key] = known
        if known is not distribution:
            optuna.distributions.check_distribution_compatibility(known, distribution)

    def _json_of(self, distribution: optuna.distributions.BaseDistribution) -> str:
        """``distribution_to_json(distribution)``, kept per distribution object
        (which holds its id while kept; its attributes are checked equal)."""
        cached = self._distribution_json.get(id(distribution))
        if cached is not None and cached[0] is distribution and cached[2] == distribution.__dict__:
            return cached[1]
        text = optuna.distributions.distribution_to_json(distribution)
        if len(self._distribution_json) > 1024:
            self._distribution_json.clear()
        self._distribution_json[id(distribution)] = (distribution, text, dict(distribution.__dict__))
        return text

    def _get_prepared_new_trial(self, study_id: int, template_trial: FrozenTrial | None,
                                session: sqlalchemy.orm.Session):
        trial = self._prepare(study_id, template_trial, session)
        limit = self.trial_limits.get(study_id)
        if limit is not None and trial.state != TrialState.WAITING:
            self._check_limit(session, study_id, trial.trial_id, limit)
        self.last_number = trial.number
        return trial

    def create_study_with_attrs(self, study_name: str, directions: Sequence[StudyDirection],
                                user_attrs: dict[str, Any], system_attrs: dict[str, Any]) -> int:
        """Create a study with its attributes in one transaction; its id.

        Runs started at once on a new study must never see it without its
        definition (the check against the study file would fail). Raises
        ``optuna.exceptions.DuplicatedStudyError`` if the name is taken.
        """
        from optuna.storages._rdb import models
        from optuna.storages._rdb.storage import _create_scoped_session

        try:
            with _create_scoped_session(self.scoped_session) as session:
                session.add(models.StudyModel(
                    study_name=study_name,
                    directions=[models.StudyDirectionModel(objective=i, direction=d)
                                for i, d in enumerate(directions)],
                    user_attributes=[models.StudyUserAttributeModel(key=k, value_json=json.dumps(v))
                                     for k, v in user_attrs.items()],
                    system_attributes=[models.StudySystemAttributeModel(key=k, value_json=json.dumps(v))
                                       for k, v in system_attrs.items()]))
        except sqlalchemy.exc.IntegrityError:
            raise optuna.exceptions.DuplicatedStudyError(study_name) from None
        return self.get_study_id_from_name(study_name)

    def progress(self, study_id: int) -> tuple[int, float | None]:
        """The study's finished trials (complete or pruned) and its best
        feasible first objective, in two queries (for a live display)."""
        from optuna.storages._rdb import models
        from optuna.storages._rdb.storage import _create_scoped_session

        trials, values, attrs = models.TrialModel, models.TrialValueModel, models.TrialUserAttributeModel
        with _create_scoped_session(self.scoped_session) as session:
            finished = self._count_trials(session, study_id, (TrialState.COMPLETE, TrialState.PRUNED))
            best = (session.query(sqlalchemy.func.min(values.value))
                    .join(trials, trials.trial_id == values.trial_id)
                    .join(attrs, sqlalchemy.and_(attrs.trial_id == trials.trial_id,
                                                 attrs.key == FEASIBLE))
                    .filter(trials.study_id == study_id, trials.state == TrialState.COMPLETE,
                            values.objective == 0, attrs.value_json == "true").scalar())
        return finished, best

    @staticmethod
    def _count_trials(session: sqlalchemy.orm.Session, study_id: int,
                      states: Sequence[TrialState], but: int | None = None) -> int:
        """The study's trials in ``states``, leaving out trial_id ``but``."""
        from optuna.storages._rdb import models

        trials = models.TrialModel
        query = session.query(sqlalchemy.func.count(trials.trial_id)).filter(
            trials.study_id == study_id, trials.state.in_(list(states)))
        if but is not None:
            query = query.filter(trials.trial_id != but)
        return query.scalar()

    def _check_limit(self, session: sqlalchemy.orm.Session, study_id: int, trial_id: int,
                     limit: int) -> None:
        """Refuse the trial being created if the study has ``limit`` trials.

        Counted after the trial's insert, inside its transaction: SQLite has
        granted this writer the database, PostgreSQL this study's row (Optuna
        locks it for the trial's number), so concurrent workers count one
        after another and the total is exact.
        """
        counted = self._count_trials(
            session, study_id, (TrialState.RUNNING, TrialState.COMPLETE, TrialState.PRUNED),
            but=trial_id)
        if counted >= limit:
            raise TrialLimitReached(f"the study has its n_trials = {limit} trials")

    def _prepare(self, study_id: int, template_trial: FrozenTrial | None,
                 session: sqlalchemy.orm.Session):
        if template_trial is None:
            return super()._get_prepared_new_trial(study_id, template_trial, session)
        from optuna.storages._rdb import models

        trial = models.TrialModel(study_id=study_id, number=None, state=template_trial.state,
                                  datetime_start=template_trial.datetime_start,
                                  datetime_complete=template_trial.datetime_complete)
        session.add(trial)
        session.flush()   # its trial_id, for the rows below
        tid = trial.trial_id
        rows: dict[type, list[dict[str, Any]]] = {
            models.TrialValueModel: [], models.TrialParamModel: [],
            models.TrialUserAttributeModel: [], models.TrialSystemAttributeModel: [],
            models.TrialIntermediateValueModel: []}
        for objective, value in enumerate(template_trial.values or ()):
            stored, kind = models.TrialValueModel.value_to_stored_repr(value)
            rows[models.TrialValueModel].append(dict(
                trial_id=tid, objective=objective, value=stored, value_type=kind))
        for name, value in template_trial.params.items():
            distribution = template_trial.distributions[name]
            self._check_distribution(session, study_id, name, distribution)
            rows[models.TrialParamModel].append(dict(
                trial_id=tid, param_name=name, param_value=distribution.to_internal_repr(value),
                distribution_json=optuna.distributions.distribution_to_json(distribution)))
        for model, attrs in ((models.TrialUserAttributeModel, template_trial.user_attrs),
                             (models.TrialSystemAttributeModel, template_trial.system_attrs)):
            rows[model].extend(dict(trial_id=tid, key=key, value_json=json.dumps(value))
                               for key, value in attrs.items())
        for step, value in template_trial.intermediate_values.items():
            stored, kind = models.TrialIntermediateValueModel.intermediate_value_to_stored_repr(value)
            rows[models.TrialIntermediateValueModel].append(dict(
                trial_id=tid, step=step, intermediate_value=stored, intermediate_value_type=kind))
        for model, values in rows.items():
            if values:   # one executemany per table, not an ORM object per row
                session.execute(sqlalchemy.insert(model), values)
        trial.number = trial.count_past_trials(session)
        return trial

    def _check_distribution(self, session: sqlalchemy.orm.Session, study_id: int, name: str,
                            distribution: optuna.distributions.BaseDistribution) -> None:
        """Optuna's check that a parameter keeps its distribution within a
        study, against the study's stored parameter once per process."""
        from optuna.storages._rdb import models

        key = (study_id, name)
        if key not in self._checked:
            stored = (session.query(models.TrialParamModel).join(models.TrialModel)
                      .filter(models.TrialModel.study_id == study_id)
                      .filter(models.TrialParamModel.param_name == name).first())
            self._checked[key] = (distribution if stored is None else
                                  optuna.distributions.json_to_distribution(stored.distribution_json))
        optuna.distributions.check_distribution_compatibility(self._checked[key], distribution)

    def set_trial_attrs(self, trial_id: int, user_attrs: dict[str, Any],
                        system_attrs: dict[str, Any]) -> None:
        """``set_trial_user_attr`` and ``set_trial_system_attr`` for every
        item, committed together."""
        from optuna.storages._rdb import models
        from optuna.storages._rdb.storage import _create_scoped_session
        from sqlalchemy.dialects import postgresql, sqlite

        dialect = {"sqlite": sqlite, "postgresql": postgresql}.get(self.engine.name)
        with _create_scoped_session(self.scoped_session, True) as session:
            trial = models.TrialModel.find_or_raise_by_id(trial_id, session)
            self.check_trial_is_updatable(trial_id, trial.state)
            for model, attrs in ((models.TrialUserAttributeModel, user_attrs),
                                 (models.TrialSystemAttributeModel, system_attrs)):
                if not attrs:
                    continue
                if dialect is None:  # e.g. MySQL: Optuna's own statement per attribute
                    for key, value in attrs.items():
                        self._set_trial_attr_without_commit(session, model, trial_id, key, value)
                    continue
                # One upsert of every row, as Optuna's per-attribute upsert does each.
                insert = dialect.insert(model).values(
                    [{"trial_id": trial_id, "key": key, "value_json": json.dumps(value)}
                     for key, value in attrs.items()])
                session.execute(insert.on_conflict_do_update(
                    index_elements=[model.trial_id, model.key],
                    set_={"value_json": insert.excluded.value_json}))


class _Statements:
    """The fast trial write's SQL for one database dialect: Optuna's tables,
    compiled once by SQLAlchemy (so each database gets its own syntax and
    casts) and run as driver SQL, with the columns' own bind processing
    (Optuna's enums as their names, as SQLAlchemy stores them)."""

    #: The columns written per table, in row order (the ids come from the database).
    COLUMNS = {"values": ("trial_id", "objective", "value", "value_type"),
               "params": ("trial_id", "param_name", "param_value", "distribution_json"),
               "user_attrs": ("trial_id", "key", "value_json"),
               "system_attrs": ("trial_id", "key", "value_json"),
               "intermediate_values": ("trial_id", "step", "intermediate_value",
                                       "intermediate_value_type")}

    def __init__(self, dialect: sqlalchemy.engine.Dialect):
        from optuna.storages._rdb import models

        self.dialect = dialect
        self.positional = dialect.positional
        tables = {"values": models.TrialValueModel, "params": models.TrialParamModel,
                  "user_attrs": models.TrialUserAttributeModel,
                  "system_attrs": models.TrialSystemAttributeModel,
                  "intermediate_values": models.TrialIntermediateValueModel}
        self.inserts: dict[str, tuple[str, tuple[str, ...], list]] = {}
        for name, model in tables.items():
            table, columns = model.__table__, self.COLUMNS[name]
            compiled = table.insert().inline().compile(dialect=dialect, column_keys=list(columns))
            order = tuple(compiled.positiontup) if self.positional else columns
            assert set(order) == set(columns), (name, order)
            self.inserts[name] = (str(compiled), columns, self._processors(table, columns))
        trials, studies = models.TrialModel.__table__, models.StudyModel.__table__
        self.trial_columns = ("number", "study_id", "state", "datetime_start", "datetime_complete")
        insert = trials.insert().compile(dialect=dialect, column_keys=list(self.trial_columns))
        self.trial_sql = str(insert)
        self.trial_order = tuple(insert.positiontup) if self.positional else None
        self.trial_processors = dict(zip(self.trial_columns,
                                         self._processors(trials, self.trial_columns)))
        self.returning = " RETURNING " in self.trial_sql
        self.state_processor = self.trial_processors["state"]
        b = sqlalchemy.bindparam
        queries = {
            "lock": sqlalchemy.select(studies.c.study_id)
                    .where(studies.c.study_id == b("b_study")).with_for_update(),
            "count_before": sqlalchemy.select(sqlalchemy.func.count(trials.c.trial_id))
                            .where(trials.c.study_id == b("b_study"), trials.c.trial_id < b("b_trial")),
            "set_number": trials.update().where(trials.c.trial_id == b("b_trial"))
                          .values(number=b("b_number")),
            "count_others": sqlalchemy.select(sqlalchemy.func.count(trials.c.trial_id)).where(
                trials.c.study_id == b("b_study"),
                trials.c.state.in_([b("b_s0"), b("b_s1"), b("b_s2")]),
                trials.c.trial_id != b("b_trial")),
            "param_distribution": sqlalchemy.select(models.TrialParamModel.__table__.c.distribution_json)
                                  .select_from(models.TrialParamModel.__table__.join(trials))
                                  .where(trials.c.study_id == b("b_study"),
                                         models.TrialParamModel.__table__.c.param_name == b("b_name"))
                                  .limit(1)}
        #: name -> (SQL, positional order or None, the compiled defaults: a LIMIT's value)
        self.queries: dict[str, tuple[str, tuple[str, ...] | None, dict[str, Any]]] = {}
        for name, query in queries.items():
            compiled = query.compile(dialect=dialect)
            self.queries[name] = (str(compiled),
                                  tuple(compiled.positiontup) if self.positional else None,
                                  {k: v for k, v in compiled.params.items() if v is not None})

    def _processors(self, table: sqlalchemy.Table, columns: Sequence[str]) -> list:
        return [table.c[c].type.dialect_impl(self.dialect).bind_processor(self.dialect)
                for c in columns]

    def _driver_params(self, order: tuple[str, ...] | None, values: dict[str, Any]):
        return tuple(values[k] for k in order) if order is not None else values

    def run(self, connection: sqlalchemy.engine.Connection, name: str, values: dict[str, Any]):
        sql, order, defaults = self.queries[name]
        if defaults:
            values = {**defaults, **values}
        return connection.exec_driver_sql(sql, self._driver_params(order, values))

    def states(self, states: Sequence[TrialState]) -> dict[str, Any]:
        process = self.state_processor or (lambda state: state)
        return {f"b_s{i}": process(state) for i, state in enumerate(states)}

    def insert_trial(self, connection: sqlalchemy.engine.Connection, values: dict[str, Any]) -> int:
        processed = {k: (v if p is None else p(v)) for (k, v), p in
                     zip(values.items(), (self.trial_processors[k] for k in values))}
        result = connection.exec_driver_sql(self.trial_sql,
                                            self._driver_params(self.trial_order, processed))
        if self.returning:
            return int(result.scalar())
        return int(result.lastrowid)

    def insert_many(self, connection: sqlalchemy.engine.Connection, table: str,
                    rows: list[tuple]) -> None:
        sql, columns, processors = self.inserts[table]
        if any(processors):
            rows = [tuple(v if p is None else p(v) for v, p in zip(row, processors)) for row in rows]
        if not self.positional:
            rows = [dict(zip(columns, row)) for row in rows]
        connection.exec_driver_sql(sql, rows)


def _utc(moment: datetime.datetime | None) -> datetime.datetime | None:
    """A datetime as Optuna's trial model stores it: naive UTC."""
    return None if moment is None else moment.astimezone(datetime.timezone.utc).replace(tzinfo=None)


_IMMUTABLE = (str, int, float, bool, type(None))


def _json(value: Any) -> str:
    """``json.dumps(value)``, with the common scalars written directly (the same text)."""
    kind = type(value)
    if kind is float:
        return float.__repr__(value) if math.isfinite(value) else json.dumps(value)
    if kind is str:
        return _encode_string(value)
    if kind is bool:
        return "true" if value else "false"
    if kind is int:
        return int.__repr__(value)
    return json.dumps(value)


def _frozen_copy(template: FrozenTrial, trial_id: int, number: int,
                 start: datetime.datetime | None) -> FrozenTrial:
    """The template as Optuna's storage returns it for its cache (its deepcopy
    with the stored number, start and id): fresh containers, mutable
    attribute values copied deeply, immutable ones shared."""
    frozen = copy.copy(template)
    frozen._params = dict(template._params)
    frozen._distributions = dict(template._distributions)
    frozen._values = None if template._values is None else list(template._values)
    frozen.intermediate_values = dict(template.intermediate_values)
    frozen._user_attrs = {k: v if type(v) in _IMMUTABLE else copy.deepcopy(v)
                          for k, v in template._user_attrs.items()}
    frozen._system_attrs = {k: v if type(v) in _IMMUTABLE else copy.deepcopy(v)
                            for k, v in template._system_attrs.items()}
    frozen.number = number
    frozen.datetime_start = start
    frozen._trial_id = trial_id
    return frozen


def _lost_creation_race(error: Exception) -> bool:
    """Whether ``error`` is another process creating the same database at the
    same moment: SQLite says "already exists" or "locked" (it refuses a
    journal-mode change at once instead of waiting), PostgreSQL a unique
    violation or a duplicate table."""
    text = str(getattr(error, "orig", error))
    return (isinstance(error, (sqlalchemy.exc.IntegrityError, sqlite3.IntegrityError))
            or "already exists" in text or "locked" in text)


def _retrying_lost_races(action: Callable[[], Any]) -> Any:
    """``action()``, tried again while it loses a creation race to another
    process, for up to the busy timeout; any other database error (a wrong
    password, a full disk) is raised at once."""
    deadline = time.monotonic() + SQLITE_TIMEOUT_S
    while True:
        try:
            return action()
        except (sqlite3.DatabaseError, sqlalchemy.exc.DatabaseError) as exc:
            if not _lost_creation_race(exc) or time.monotonic() > deadline:
                raise
            time.sleep(random.uniform(0.05, 0.3))


def _set_wal(database: Path) -> None:
    """Put the SQLite file in WAL mode (once per file; it keeps it)."""
    with closing(sqlite3.connect(database, timeout=SQLITE_TIMEOUT_S)) as connection:
        if connection.execute("PRAGMA journal_mode").fetchone()[0] != "wal":
            connection.execute("PRAGMA journal_mode=WAL")


def _new_storage(url: str, engine_kwargs: dict[str, Any], heartbeat_interval: int | None,
                 grace_period_s: int | None) -> TunerStorage:
    # Heartbeats and the retry callback are flagged experimental; they are
    # Optuna's documented way to recover killed trials.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return TunerStorage(url, engine_kwargs=engine_kwargs, heartbeat_interval=heartbeat_interval,
                            grace_period=grace_period_s,
                            heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(max_retry=3))


def open_storage(url: str, heartbeat_interval: int | None = None,
                 grace_period_s: int | None = None) -> TunerStorage:
    """The RDB storage at ``url``, creating Optuna's tables if missing and
    SQLite files in WAL mode; trials beat every ``heartbeat_interval`` s and
    one silent for ``grace_period_s`` is failed and retried."""
    engine_kwargs: dict[str, Any] = {}
    database = sqlite_path(url)
    if database is not None:
        database.parent.mkdir(parents=True, exist_ok=True)
        # WAL is a property of the file, kept across connections: readers
        # (the dashboard) no longer block the writer. The busy timeout makes
        # a writer wait for a lock instead of failing at once.
        _retrying_lost_races(lambda: _set_wal(database))
        engine_kwargs = {"connect_args": {"timeout": SQLITE_TIMEOUT_S}}
    # Another process (a second run, a dashboard) may create the tables or
    # their version rows at the same moment: then they exist, try again.
    storage = _retrying_lost_races(
        lambda: _new_storage(url, engine_kwargs, heartbeat_interval, grace_period_s))
    if database is not None:
        # Optuna commits every attribute on its own; with WAL, synchronous=NORMAL
        # syncs at checkpoints instead of every commit: a killed process loses
        # nothing (only a power cut may lose the last commits), and a trial's
        # writes no longer cost as much as its evaluation.
        sqlalchemy.event.listen(storage.engine, "connect",
                                lambda connection, _: connection.execute("PRAGMA synchronous=NORMAL"))
        storage.engine.dispose()  # reconnect with the setting
    return storage


def read_definitions(url: str, study_names: Sequence[str]) -> dict[str, dict | None]:
    """The stored ``definition`` user attribute of each named study ({} if it
    has none, None if there is no such study), read without writing anything.

    Read straight from Optuna's tables: opening an ``RDBStorage`` would
    write (its schema version), and race another run creating the database.
    A database error is raised as it is.
    """
    from optuna.storages._rdb import models

    result: dict[str, dict | None] = {name: None for name in study_names}
    database = sqlite_path(url)
    if database is not None and not database.exists():
        return result
    studies, attrs = models.StudyModel, models.StudyUserAttributeModel
    engine_kwargs = {"connect_args": {"timeout": SQLITE_TIMEOUT_S}} if database else {}
    engine = sqlalchemy.create_engine(url, **engine_kwargs)
    try:
        if not has_optuna_tables(engine):
            # An empty database or file (a dashboard started first), or a
            # creation killed or still under way in another process.
            return result
        with sqlalchemy.orm.Session(engine) as session:
            rows = (session.query(studies.study_name, attrs.value_json)
                    .outerjoin(attrs, sqlalchemy.and_(attrs.study_id == studies.study_id,
                                                      attrs.key == "definition"))
                    .filter(studies.study_name.in_(list(study_names))).all())
    finally:
        engine.dispose()
    for name, definition in rows:
        result[name] = {} if definition is None else json.loads(definition)
    return result


def has_optuna_tables(engine: sqlalchemy.engine.Engine) -> bool:
    """Whether the database holds all of Optuna's tables (read only)."""
    from optuna.storages._rdb import models

    return set(models.BaseModel.metadata.tables) <= set(sqlalchemy.inspect(engine).get_table_names())


# --- Killed runs ---------------------------------------------------------------------

def fail_orphaned_trials(study: optuna.Study, storage: RDBStorage, grace_period_s: float) -> list[int]:
    """Fail (and retry) RUNNING trials killed before their first heartbeat.

    Optuna's stale-trial check only sees trials with a heartbeat; a run
    killed between creating a trial and its first heartbeat would leave the
    trial RUNNING for ever. Such a trial older than the grace period has no
    live process behind it (a live trial beats at once).
    """
    from optuna.storages._rdb import models

    cutoff = datetime.datetime.now() - datetime.timedelta(seconds=grace_period_s)
    trials, beats = models.TrialModel, models.TrialHeartbeatModel
    with sqlalchemy.orm.Session(storage.engine) as session:
        ids = {trial_id for trial_id, in session.query(trials.trial_id)
               .outerjoin(beats, beats.trial_id == trials.trial_id)
               .filter(trials.study_id == study._study_id, trials.state == TrialState.RUNNING,
                       beats.trial_id.is_(None))}
    failed = []
    callback = storage.get_heartbeat_stale_trial_callback()
    for trial in trials_in_states(study, (TrialState.RUNNING,)):
        if trial._trial_id in ids and trial.datetime_start and trial.datetime_start < cutoff:
            if storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL):
                failed.append(trial.number)
                if callback is not None:
                    callback(study, storage.get_trial(trial._trial_id))
    return failed
