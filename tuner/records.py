"""A stored study as plain records, and what its stored attributes mean.

:class:`StoredStudy` and :class:`StoredTrial` hold what ``show`` and the end
of ``run`` print (:func:`tuner.export.summary`, which formats records only):
the study's directions, attributes and trial counts, and its COMPLETE trials.
Two readers make them:

* :func:`read_sqlite` reads an SQLite file's Optuna tables with the standard
  library's ``sqlite3``, never importing Optuna, SQLAlchemy or alembic (most
  of a second to import). The file is opened read-only: nothing is written
  and no write lock taken, so a run writing at the same time goes on (SQLite
  may leave its two WAL side files, an empty ``-wal`` and the ``-shm``, beside
  a WAL database that no other process has open). Every figure comes from
  one read transaction, and a writer's lock is waited for (the busy
  timeout). A schema it does not know (another Optuna version's) raises
  :class:`UnknownSchema`, and the caller reads through Optuna instead.
* :func:`tuner.export.from_optuna` reads an ``optuna.Study`` on any RDB storage
  (PostgreSQL, MySQL, SQLite of another schema), counting in the database as
  :func:`tuner.storage.trial_counts` and :func:`tuner.budget.spent` do.

Both give equal records for the same study (``tests/test_show_records.py``),
so the summary's text is the same whichever read it.

The helpers below (feasible, diverged, the best trial, the start, the Pareto
set's size, the objectives' names, the study's role) read a trial's
``number``, ``values``, ``params`` and ``user_attrs``: records and Optuna's
``FrozenTrial`` alike, so :mod:`tuner.export`'s functions on Optuna studies
and the summary count the same way.
"""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import closing
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np

from objectives import benchmark as bm
from tuner.errors import InputError
from tuner.storage_url import SQLITE_TIMEOUT_S, sqlite_path

__all__ = ["CONTROLLER", "DIVERGED_VALUE", "FEASIBLE", "MEASURE_SETS", "NESTED_MEASURES",
           "N_VIOLATIONS", "RANKED_AS", "REFINED_FROM", "ROLE", "ROLES", "SIMULATED_RUNS",
           "SINGLE_OBJECTIVE_CRITERIA", "SOURCE", "STATES", "STOPPED", "SURROGATE_AFTER",
           "SURROGATE_BEFORE", "SURROGATE_EVALUATIONS", "TRIAL_KEYS", "VIOLATION", "VIOLATIONS",
           "WORST_MODELS", "WRITTEN_COSTS", "ExportError", "StoredStudy", "StoredTrial",
           "TrialRecord", "UnknownSchema", "as_float", "best_of", "cannot_open", "criteria_from",
           "is_diverged", "is_feasible", "measure_key", "missing_study", "no_storage",
           "non_dominated", "objective_names_from", "pareto_count", "read_sqlite", "role_from",
           "start_of"]

ROLES = ("C1", "C2")
#: The trial states, as Optuna names them (``optuna.trial.TrialState``), in its order.
STATES = ("RUNNING", "COMPLETE", "PRUNED", "FAIL", "WAITING")
#: Pareto criteria of a single-objective study, per role (all minimized).
SINGLE_OBJECTIVE_CRITERIA = {"C2": (bm.V_NOM, bm.V1, bm.V2)}
#: The stand-in value of a diverged design, which has no V: what the tuner's
#: in-memory CMA-ES is told for one (so it ranks last, :func:`tuner.search.add_finished`).
#: Studies written before commit e769642 stored it as a diverged trial's value
#: (and capped lower bounds at it); none does now (:func:`is_diverged` reads
#: the ``stopped`` attribute), and a report's history panel leaves out values
#: at or above it. Not refine's penalty of a diverged step (``tuner.refine``).
DIVERGED_VALUE = 1e4

# --- A trial's user attributes ----------------------------------------------------------
# The only place their keys are spelled (tests/test_records.py checks it); the
# costs' keys are their names (objectives.benchmark.COSTS). Stored studies
# hold these names: never rename one.

#: True when the design meets every constraint (its constraint value is <= 0).
FEASIBLE = "feasible"
#: How many constraints the design violates.
N_VIOLATIONS = "n_violations"
#: The first 50 violations, as ``Violation.to_dict()`` objects.
VIOLATIONS = "violations"
#: The controller, in the controller-file form.
CONTROLLER = "controller"
#: ``"C1"`` or ``"C2"``.
ROLE = "role"
#: The trial's constraint value (<= 0 when feasible).
VIOLATION = "violation"
#: Simulated run-equivalents of a trial (simulated seconds / 27 s; :mod:`tuner.budget`).
SIMULATED_RUNS = "simulated_runs"
#: The models that gave the objective's worst measures, most costly first.
WORST_MODELS = "worst_models"
#: Why a PRUNED trial stopped: ``"diverged ..."`` or ``"stopped after ..."``.
STOPPED = "stopped"
#: What CMA-ES ranked a stopped trial by (never a value; :class:`objectives.evaluate.Profile`).
RANKED_AS = "ranked_as"
#: Where the parameters came from: ``"sampled"``, ``"enqueued ..."``.
SOURCE = "source"
#: A refined trial's (:mod:`tuner.refine`): the trial it was refined from, the
#: surrogate's objective before and after, and its evaluations.
REFINED_FROM = "refined_from"
SURROGATE_BEFORE = "surrogate_before"
SURROGATE_AFTER = "surrogate_after"
SURROGATE_EVALUATIONS = "surrogate_evaluations"
#: The measures as one object per set, as studies stored before the flat attributes have them.
NESTED_MEASURES = "measures"
#: The model sets whose measures a trial stores, in their stored order.
MEASURE_SETS = ("nom", "M1", "M2")


def measure_key(set_name: str, measure: str) -> str:
    """A measure's flat name, as trial attribute and column: ``nom_e1``, ``M2_T_RMS``."""
    return f"{set_name}_{measure}"


_MEASURE_KEYS = frozenset(measure_key(s, m) for s in MEASURE_SETS for m in bm.MEASURE_NAMES)
#: The costs in the order a trial writes them (and a controller's description names them).
WRITTEN_COSTS = (bm.V_C2, bm.V_NOM, bm.V1, bm.V2, bm.V)


@dataclass(frozen=True)
class TrialRecord:
    """The user attributes a tuner trial stores, typed (:func:`tuner.objective.trial_attributes`
    and the search write them). An attribute a trial does not store is None
    (``measures`` and ``extra``: empty); :meth:`to_attrs` leaves it out.

    A complete trial stores the costs it has, ``feasible``, ``n_violations``,
    the measures, ``violations``, ``controller``, ``role``, ``violation``,
    ``simulated_runs``, ``worst_models`` (single cost objective) and
    ``source``; a diverged one the same and ``stopped``, no ``source``; a
    trial stopped early ``stopped``, ``simulated_runs`` and ``ranked_as``; a
    refined one also ``refined_from`` and the surrogate's figures.
    ``extra`` keeps any other attribute (a stored study's own), so that
    ``TrialRecord.from_trial(t).to_attrs() == t.user_attrs`` for every trial.
    """

    V_C2: float | None = None
    V_nom: float | None = None
    V1: float | None = None
    V2: float | None = None
    V: float | None = None
    feasible: bool | None = None
    n_violations: int | None = None
    #: The measures by :func:`measure_key`, in their stored order.
    measures: Mapping[str, float] = field(default_factory=dict)
    violations: tuple[Mapping[str, Any], ...] | None = None
    controller: Mapping[str, Any] | None = None
    role: str | None = None
    violation: float | None = None
    simulated_runs: float | None = None
    worst_models: tuple[str, ...] | None = None
    stopped: str | None = None
    ranked_as: float | None = None
    source: str | None = None
    refined_from: int | None = None
    surrogate_before: float | None = None
    surrogate_after: float | None = None
    surrogate_evaluations: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> TrialRecord:
        """The record of a trial's user attributes."""
        known = {key: attrs[key] for key in _FIELDS if key in attrs}
        for key in (VIOLATIONS, WORST_MODELS):
            if isinstance(known.get(key), list):
                known[key] = tuple(known[key])
        return cls(**known,
                   measures={k: v for k, v in attrs.items() if k in _MEASURE_KEYS},
                   extra={k: v for k, v in attrs.items()
                          if k not in _FIELDS and k not in _MEASURE_KEYS})

    @classmethod
    def from_trial(cls, trial: Trial) -> TrialRecord:
        """The record of a trial's ``user_attrs`` (a :class:`StoredTrial` or an Optuna trial)."""
        return cls.from_attrs(trial.user_attrs)

    def to_attrs(self) -> dict[str, Any]:
        """The user attributes, as the trial stores them (lists as lists), in
        the order a complete trial writes them; ``extra`` last."""
        attrs: dict[str, Any] = {}
        for key in _FIELDS:
            value = getattr(self, key)
            if key == VIOLATIONS:
                attrs.update(self.measures)
            if value is not None:
                attrs[key] = list(value) if key in (VIOLATIONS, WORST_MODELS) else value
        attrs.update(self.extra)
        return attrs

    @property
    def is_feasible(self) -> bool:
        return self.feasible is True

    @property
    def is_diverged(self) -> bool:
        """A design that diverged (no V), not one stopped early."""
        return _diverged(self.stopped)

    @property
    def is_enqueued(self) -> bool:
        """Parameters enqueued (the search's start, a warm start), not sampled."""
        return _enqueued(self.source)


def _diverged(stopped: Any) -> bool:
    return str(stopped if stopped is not None else "").startswith("diverged")


def _enqueued(source: Any) -> bool:
    return str(source if source is not None else "").startswith("enqueued")


#: The record's single attributes, in the order a complete trial writes them
#: (the measures come after ``n_violations``).
_FIELDS = (*WRITTEN_COSTS, FEASIBLE, N_VIOLATIONS, VIOLATIONS, CONTROLLER, ROLE, VIOLATION,
           SIMULATED_RUNS, WORST_MODELS, STOPPED, RANKED_AS, SOURCE, REFINED_FROM, SURROGATE_BEFORE,
           SURROGATE_AFTER, SURROGATE_EVALUATIONS)
#: Every key of a trial's attributes but the measures'.
TRIAL_KEYS = _FIELDS


class ExportError(InputError):
    """A study that cannot be read or exported; the message is one line."""


# --- The records ----------------------------------------------------------------------


class Trial(Protocol):
    """What the helpers read of a trial: a :class:`StoredTrial` or an Optuna ``FrozenTrial``."""

    # Read-only (properties), so that a frozen dataclass's fields satisfy them.
    @property
    def number(self) -> int: ...
    @property
    def values(self) -> Sequence[float] | None: ...
    @property
    def params(self) -> Mapping[str, Any]: ...
    @property
    def user_attrs(self) -> Mapping[str, Any]: ...


TrialT = TypeVar("TrialT", bound=Trial)


@dataclass(frozen=True)
class StoredTrial:
    """One stored trial: its number, state (an Optuna state's name, e.g.
    ``"COMPLETE"``), objective values (None without), parameters (as the
    sampler gave them) and user attributes."""

    number: int
    state: str
    values: tuple[float, ...] | None
    params: Mapping[str, Any]
    user_attrs: Mapping[str, Any]


@dataclass(frozen=True)
class StoredStudy:
    """One stored study, as ``show`` reads it.

    Attributes
    ----------
    name : str
        The study's name in the storage.
    directions : tuple[str, ...]
        ``"MINIMIZE"`` or ``"MAXIMIZE"`` per objective.
    user_attrs : Mapping
        The study's user attributes (``definition``, ``last_run``).
    metric_names : tuple[str, ...] or None
        Optuna's metric names, if set.
    counts : Mapping[str, int]
        The number of trials in each state of :data:`STATES`.
    diverged : int
        How many of the PRUNED trials diverged (their ``stopped`` starts with
        "diverged"; the others were stopped early).
    simulated_trials, simulated_runs : int, float
        How many trials store :data:`SIMULATED_RUNS`, and its sum over them.
    role : str or None
        ``"C1"`` or ``"C2"`` (:func:`role_from`).
    complete : tuple[StoredTrial, ...]
        The COMPLETE trials, in the order they were created.
    """

    name: str
    directions: tuple[str, ...]
    user_attrs: Mapping[str, Any]
    metric_names: tuple[str, ...] | None
    counts: Mapping[str, int]
    diverged: int
    simulated_trials: int
    simulated_runs: float
    role: str | None
    complete: tuple[StoredTrial, ...]

    @property
    def definition(self) -> dict[str, Any]:
        return definition_of(self.user_attrs)

    @property
    def objectives(self) -> list[str]:
        return objective_names_from(self.definition, len(self.directions), self.metric_names)

    @property
    def criteria(self) -> tuple[list[str], list[float]]:
        return criteria_from(self.objectives, self.directions, self.role)

    @property
    def best(self) -> StoredTrial | None:
        return best_of(self.complete, self.directions[0])

    @property
    def start(self) -> StoredTrial | None:
        return start_of(self.complete)

    @property
    def pareto_size(self) -> int:
        criteria, signs = self.criteria
        return pareto_count(self.complete, self.objectives, criteria, signs)


# --- What the stored attributes mean ------------------------------------------------------


def as_float(value: Any) -> float:
    """A stored number as float, NaN for ``None`` or anything not a number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return math.nan
    return float(value)


def definition_of(user_attrs: Mapping[str, Any]) -> dict[str, Any]:
    """A study's ``definition`` user attribute, ``{}`` if it has none."""
    definition = user_attrs.get("definition")
    return definition if isinstance(definition, dict) else {}


def objective_names_from(definition: Mapping[str, Any], n_objectives: int,
                         metric_names: Sequence[str] | None) -> list[str]:
    """Names of a study's objectives, in ``trial.values`` order.

    From the definition's ``objectives``; else Optuna's metric names; else
    ``objective_0``, ``objective_1``, ...
    """
    names = definition.get("objectives")
    if isinstance(names, list) and len(names) == n_objectives:
        return [str(n) for n in names]
    if metric_names is not None:
        return list(metric_names)
    return [f"objective_{i}" for i in range(n_objectives)]


def role_from(definition: Mapping[str, Any], trial_roles: Iterable[Any]) -> str | None:
    """``"C1"`` or ``"C2"``: from the definition, else the first of the trials'
    ``role`` attributes (in trial order) that is one; None if none is."""
    role = definition.get("role")
    if role in ROLES:
        return role
    return next((role for role in trial_roles if role in ROLES), None)


def is_feasible(trial: Trial) -> bool:
    return trial.user_attrs.get(FEASIBLE) is True


def is_diverged(trial: Trial) -> bool:
    """A pruned trial whose design diverged (no V), not one stopped early."""
    return _diverged(trial.user_attrs.get(STOPPED))


def best_of(trials: Iterable[TrialT], direction: str) -> TrialT | None:
    """The best FEASIBLE trial by the first objective (``direction``:
    ``"MINIMIZE"`` or ``"MAXIMIZE"``), ``None`` if there is none.

    Infeasible trials are ignored whatever their values; ties go to the lowest
    trial number.
    """
    sign = 1.0 if direction == "MINIMIZE" else -1.0
    best, best_value = None, math.inf
    for trial in sorted(trials, key=lambda t: t.number):
        value = as_float(trial.values[0]) if trial.values else math.nan
        if is_feasible(trial) and math.isfinite(value) and sign * value < best_value:
            best, best_value = trial, sign * value
    return best


def start_of(trials: Iterable[TrialT]) -> TrialT | None:
    """The first enqueued trial of ``trials`` (the search's start)."""
    for trial in trials:
        if _enqueued(trial.user_attrs.get(SOURCE)):
            return trial
    return None


def criteria_from(objectives: Sequence[str], directions: Sequence[str],
                  role: str | None) -> tuple[list[str], list[float]]:
    """The trials-frame columns a study's Pareto set is taken over, and their signs.

    Several objectives: all ``value_<objective>`` columns. One objective:
    ``V_nom``, ``V1``, ``V2`` for a C2-role study, else the objective itself
    (so the set is the best trial and its ties). The sign is +1 for a
    minimized column, -1 for a maximized one (``directions``: ``"MINIMIZE"``
    or ``"MAXIMIZE"`` per objective).
    """
    if len(objectives) == 1 and role in SINGLE_OBJECTIVE_CRITERIA:
        criteria = list(SINGLE_OBJECTIVE_CRITERIA[role])
        return criteria, [1.0] * len(criteria)
    signs = [1.0 if d == "MINIMIZE" else -1.0 for d in directions]
    return [f"value_{o}" for o in objectives], signs


def non_dominated(points: np.ndarray) -> np.ndarray:
    """Mask of the rows of ``points`` that no other row dominates (all minimized).

    Row ``j`` dominates row ``i`` if it is ``<=`` in every column and ``<`` in
    at least one; equal rows do not dominate each other, so ties are all kept.

    Parameters
    ----------
    points : numpy.ndarray
        Shape ``(n, k)``, finite.

    Returns
    -------
    numpy.ndarray
        Boolean, shape ``(n,)``.
    """
    points = np.asarray(points, dtype=float)
    keep = np.ones(len(points), dtype=bool)
    for i, point in enumerate(points):
        no_worse = np.all(points <= point, axis=1)
        better = np.any(points < point, axis=1)
        keep[i] = not np.any(no_worse & better)
    return keep


def pareto_count(trials: Iterable[Trial], objectives: Sequence[str], criteria: Sequence[str],
                 signs: Sequence[float]) -> int:
    """How many of the FEASIBLE ``trials`` no other dominates in ``criteria``
    (:func:`criteria_from`), without a trials frame; trials with a missing
    (NaN) criterion are left out, as :func:`tuner.export.pareto_frame` does."""
    index = {f"value_{o}": i for i, o in enumerate(objectives)}
    points = []
    for trial in trials:
        if not is_feasible(trial):
            continue
        values = trial.values or []
        point = [as_float(values[index[c]]) if c in index and index[c] < len(values)
                 else math.nan if c in index else as_float(trial.user_attrs.get(c))
                 for c in criteria]
        if not any(math.isnan(v) for v in point):
            points.append(point)
    if not points:
        return 0
    return int(non_dominated(np.array(points) * np.array(signs)).sum())


# --- Messages (both readers) ---------------------------------------------------------------

_HINT = "run the study first (python -m tuner run <study file>)"


def no_storage(storage: str, path: object) -> str:
    """A storage whose SQLite file does not exist (it is not created)."""
    return f"no study storage {storage} (file {path} does not exist); {_HINT}"


def missing_study(study_name: str, storage: str, found: Sequence[str]) -> str:
    """A study the storage does not hold, with the names it holds."""
    listing = f" (it holds: {', '.join(found)})" if found else " (it holds no studies)"
    return f"no study named {study_name!r} in {storage}{listing}; {_HINT}"


def cannot_open(study_name: str, storage: str, exc: BaseException) -> str:
    """A storage that cannot be read: a bad URL, an unreadable or foreign file, ...

    A database error is named as SQLAlchemy names it, ``(sqlite3.DatabaseError)
    file is not a database``, without SQLAlchemy's statement and link.
    """
    cause = getattr(exc, "orig", None)   # SQLAlchemy's DBAPIError wraps the driver's
    if not isinstance(cause, BaseException):
        cause = exc if isinstance(exc, sqlite3.Error) else None
    if cause is not None:
        text = " ".join(str(cause).split())
        problem = f"({type(cause).__module__}.{type(cause).__name__}) {text}".rstrip()
    else:
        problem = " ".join(str(exc).split()) or type(exc).__name__
    return f"cannot open study {study_name!r} in {storage}: {problem}"


# --- Reading SQLite without Optuna ------------------------------------------------------------

#: Optuna's tables (optuna/storages/_rdb/models.py), alembic's version table aside.
OPTUNA_TABLES = frozenset({
    "studies", "version_info", "study_directions", "study_user_attributes",
    "study_system_attributes", "trials", "trial_user_attributes", "trial_system_attributes",
    "trial_params", "trial_values", "trial_intermediate_values", "trial_heartbeats"})
#: The schema :func:`read_sqlite` knows: alembic's revision and version_info's
#: schema_version, those of Optuna 3.2 to 5.1 (the latest revision
#: there is, ``v3.2.0.a``). What TunerStorage writes are Optuna's rows.
SCHEMA = ("v3.2.0.a", 12)
#: Optuna's study system attribute of the metric names.
METRIC_NAMES = "study:metric_names"
_FLOAT_DISTRIBUTIONS = {"FloatDistribution", "UniformDistribution", "LogUniformDistribution",
                        "DiscreteUniformDistribution"}
_INT_DISTRIBUTIONS = {"IntDistribution", "IntUniformDistribution", "IntLogUniformDistribution"}


class UnknownSchema(Exception):
    """An SQLite database whose tables are not those :func:`read_sqlite`
    knows (another Optuna's, or tables half made): read it through Optuna."""


def read_sqlite(storage: str, study_names: Mapping[str, str]) -> dict[str, StoredStudy]:
    """The named studies (role -> study name) of the SQLite file of ``storage``,
    read without Optuna; by role, in the order given.

    Raises
    ------
    ExportError
        A study the file does not hold (an empty file or another program's
        database holds none), or a file that cannot be read (not a database,
        locked past the busy timeout).
    UnknownSchema
        Tables of a schema other than :data:`SCHEMA`'s.
    """
    path = sqlite_path(storage)
    if path is None:
        raise ValueError(f"not an SQLite file URL: {storage}")
    reading = next(iter(study_names.values()))
    uri = f"{path.resolve().as_uri()}?mode=ro"
    try:
        with closing(sqlite3.connect(uri, uri=True, timeout=SQLITE_TIMEOUT_S)) as db:
            db.execute("BEGIN")   # one read transaction: every figure of one moment
            _check_schema(db, storage, reading)
            studies = {}
            for role, reading in study_names.items():
                studies[role] = _read_study(db, storage, reading)
            db.rollback()
            return studies
    except (sqlite3.Error, ValueError) as exc:   # not a database, locked, a row not JSON
        raise ExportError(cannot_open(reading, storage, exc)) from None


def _check_schema(db: sqlite3.Connection, storage: str, study_name: str) -> None:
    tables = {name for name, in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if not tables & OPTUNA_TABLES:
        # An empty file (optuna-dashboard started first) or another program's
        # database: Optuna would create its tables in it, and hold no study.
        raise ExportError(missing_study(study_name, storage, []))
    if not OPTUNA_TABLES <= tables or "alembic_version" not in tables:
        raise UnknownSchema("Optuna's tables half made")
    revisions = [r for r, in db.execute("SELECT version_num FROM alembic_version")]
    versions = [v for v, in db.execute("SELECT schema_version FROM version_info")]
    if revisions != [SCHEMA[0]] or versions != [SCHEMA[1]]:
        raise UnknownSchema(f"schema {revisions} {versions}, not {SCHEMA}")


def _read_study(db: sqlite3.Connection, storage: str, study_name: str) -> StoredStudy:
    row = db.execute("SELECT study_id FROM studies WHERE study_name = ?", (study_name,)).fetchone()
    if row is None:
        found = [name for name, in db.execute("SELECT study_name FROM studies ORDER BY study_id")]
        raise ExportError(missing_study(study_name, storage, found))
    study = (row[0],)
    directions = tuple(d for d, in db.execute(
        "SELECT direction FROM study_directions WHERE study_id = ? ORDER BY objective", study))
    user_attrs = {key: json.loads(value) for key, value in db.execute(
        "SELECT key, value_json FROM study_user_attributes WHERE study_id = ?"
        " ORDER BY study_user_attribute_id", study)}
    metric = db.execute("SELECT value_json FROM study_system_attributes WHERE study_id = ?"
                        " AND key = ?", (*study, METRIC_NAMES)).fetchone()
    metric_names = None if metric is None else json.loads(metric[0])
    stored = dict(db.execute("SELECT state, COUNT(*) FROM trials WHERE study_id = ?"
                             " GROUP BY state", study).fetchall())
    # As tuner.storage.trial_counts and tuner.budget.spent count, in the database.
    diverged, = db.execute(
        "SELECT COUNT(*) FROM trial_user_attributes AS a JOIN trials AS t"
        " ON t.trial_id = a.trial_id WHERE t.study_id = ? AND t.state = 'PRUNED'"
        " AND a.key = ? AND a.value_json LIKE '\"diverged%'", (*study, STOPPED)).fetchone()
    simulated_trials, simulated_runs = db.execute(
        "SELECT COUNT(*), SUM(CAST(a.value_json AS FLOAT)) FROM trial_user_attributes AS a"
        " JOIN trials AS t ON t.trial_id = a.trial_id WHERE t.study_id = ? AND a.key = ?",
        (*study, SIMULATED_RUNS)).fetchone()
    definition = definition_of(user_attrs)
    return StoredStudy(
        name=study_name, directions=directions, user_attrs=user_attrs,
        metric_names=None if metric_names is None else tuple(metric_names),
        counts={state: stored.get(state, 0) for state in STATES}, diverged=int(diverged),
        simulated_trials=int(simulated_trials), simulated_runs=float(simulated_runs or 0.0),
        role=role_from(definition, _trial_roles(db, study)), complete=_complete_trials(db, study))


def _trial_roles(db: sqlite3.Connection, study: tuple[int]) -> Iterator[Any]:
    """The trials' ``role`` attributes in trial order, read only if asked for
    (a study defined with its role reads none)."""
    for value, in db.execute(
            "SELECT a.value_json FROM trial_user_attributes AS a JOIN trials AS t"
            " ON t.trial_id = a.trial_id WHERE t.study_id = ? AND a.key = ?"
            " ORDER BY t.trial_id", (*study, ROLE)):
        yield json.loads(value)


def _complete_trials(db: sqlite3.Connection, study: tuple[int]) -> tuple[StoredTrial, ...]:
    """The study's COMPLETE trials, by trial_id (Optuna's order), as Optuna
    builds its FrozenTrials from the same rows."""
    complete = "FROM trials AS t WHERE t.study_id = ? AND t.state = 'COMPLETE'"
    numbers = dict(db.execute(f"SELECT t.trial_id, t.number {complete} ORDER BY t.trial_id", study))
    values: dict[int, list[tuple[int, float]]] = {trial_id: [] for trial_id in numbers}
    for trial_id, objective, value, kind in db.execute(
            "SELECT v.trial_id, v.objective, v.value, v.value_type FROM trial_values AS v"
            f" WHERE v.trial_id IN (SELECT t.trial_id {complete})", study):
        values[trial_id].append((objective, _stored_value(value, kind)))
    params: dict[int, dict[str, Any]] = {trial_id: {} for trial_id in numbers}
    distributions: dict[str, dict] = {}
    for trial_id, name, value, distribution in db.execute(
            "SELECT p.trial_id, p.param_name, p.param_value, p.distribution_json FROM trial_params"
            f" AS p WHERE p.trial_id IN (SELECT t.trial_id {complete}) ORDER BY p.param_id", study):
        if distribution not in distributions:
            distributions[distribution] = json.loads(distribution)
        params[trial_id][name] = _external(value, distributions[distribution])
    attrs: dict[int, dict[str, Any]] = {trial_id: {} for trial_id in numbers}
    for trial_id, key, value in db.execute(
            "SELECT a.trial_id, a.key, a.value_json FROM trial_user_attributes AS a"
            f" WHERE a.trial_id IN (SELECT t.trial_id {complete})"
            " ORDER BY a.trial_user_attribute_id", study):
        attrs[trial_id][key] = json.loads(value)
    trials = []
    for trial_id, number in numbers.items():
        stored = values[trial_id]
        trial_values: list[float] | None = None
        if stored:   # indexed by objective, as Optuna does
            trial_values = [0.0] * len(stored)
            for objective, value in stored:
                trial_values[objective] = value
        trials.append(StoredTrial(number=number, state="COMPLETE",
                                  values=None if trial_values is None else tuple(trial_values),
                                  params=params[trial_id], user_attrs=attrs[trial_id]))
    return tuple(trials)


def _stored_value(value: float | None, kind: str) -> float:
    """An objective value from its row (Optuna's TrialValueModel.stored_repr_to_value)."""
    if kind == "INF_POS":
        return math.inf
    if kind == "INF_NEG":
        return -math.inf
    if kind != "FINITE" or value is None:
        raise UnknownSchema(f"objective value {value!r} of type {kind!r}")
    return value


def _external(value: float, distribution: dict) -> Any:
    """A parameter as the sampler gave it, from its stored (internal) value:
    Optuna's ``json_to_distribution(...).to_external_repr(value)``."""
    if "name" in distribution:
        name, attributes = distribution["name"], distribution.get("attributes", {})
        kind = ("float" if name in _FLOAT_DISTRIBUTIONS else "int" if name in _INT_DISTRIBUTIONS
                else "categorical" if name == "CategoricalDistribution" else name)
    else:   # Optuna's abbreviated form
        kind, attributes = distribution.get("type"), distribution
    if kind == "float":
        return value
    if kind == "int":
        return int(value)
    if kind == "categorical":
        return attributes["choices"][int(value)]
    raise UnknownSchema(f"parameter distribution {kind!r}")
