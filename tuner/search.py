"""Running a study: Optuna search over a structure's parameters.

Each trial samples a controller, scores it with the full evaluation of its
role (C1 or C2; the runs in parallel threads, the compiled rollout reused
for every trial), and stores every measure, V, the violations and the
controller as flat user attributes (``V_C2``, ``M1_e1``, .., numeric, so
optuna-dashboard sorts them). Infeasible trials are kept with their
constraint in the trial's system attribute ``constraints`` (the list form:
Optuna's samplers and ``best_trial`` read it, and so does optuna-dashboard,
which marks such trials infeasible). A design whose run diverged has no V:
it is a PRUNED trial without a value, its reason stored, so it neither wins
nor squashes the dashboard's plots.

Storage is any Optuna RDB URL, opened by :mod:`tuner.storage`; SQLite files
get WAL journaling and a busy timeout so a dashboard can read the live file.
Trials send heartbeats: a run killed mid-trial leaves a RUNNING trial that a
later run marks failed and retries (Optuna's stale-trial handling with
``RetryHeartbeatStaleTrialCallback``, and
:func:`tuner.storage.fail_orphaned_trials` for a trial killed before its
first heartbeat).
"""

from __future__ import annotations

import collections
import datetime
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import optuna
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial, TrialState

from objectives.controller import Controller, ControllerError, from_dict
from objectives.evaluate import (OBJECTIVE_SETS, Evaluation, Evaluator, Penalty, Profile, Stopped,
                                 worst_models)
from tuner import ahead
from tuner.budget import SIMULATED_RUNS, Budget
from tuner.errors import InputError
from tuner.export import best_trial, measure_key, plural, summary
from tuner.records import DIVERGED_VALUE, is_diverged
from tuner.samplers import SAMPLERS, WarmStartCmaEs, make_sampler
from tuner.spaces import suggest
from tuner.storage import (TrialLimitReached, TunerStorage, fail_orphaned_trials,
                           read_definitions, storage_backend, trial_counts)
from tuner.study import LoadedStudy, Study, StudyFileError

log = logging.getLogger("tuner.run")

#: What a sampler without constraints (CMA-ES) sees for an infeasible design:
#: V + this penalty of its violations, so the ranking prefers the nearly feasible.
PENALTY = Penalty(base=50.0, per_violation=10.0, per_excess=0.0)
_CONSTRAINT_ATTR = "violation"  # user attribute: the constraint value
#: User attribute of a stopped trial: what CMA-ES ranked it by (never a value;
#: see :class:`objectives.evaluate.Profile`).
RANKED_AS = "ranked_as"
#: Optuna's system attribute of a trial's constraints, in the list form that
#: optuna-dashboard reads too (``Trial.set_constraint``'s keyed form it does not).
CONSTRAINTS_KEY = "constraints"


def existing_definitions(loaded: LoadedStudy) -> dict[str, dict | None]:
    """Stored definitions of the file's studies by role (None: not stored yet),
    read without writing anything."""
    study = loaded.study
    names = {role: study.study_name(role) for role in study.roles}
    try:
        stored = read_definitions(study.storage_url, list(names.values()))
    except Exception as exc:  # noqa: BLE001 - any database failure is the user's storage
        raise StudyFileError(f"{loaded.path}: field 'storage': cannot open "
                             f"{study.storage_url} ({type(exc).__name__}: {exc})".splitlines()[0]) from None
    return {role: stored[name] for role, name in names.items()}


def check_resumable(loaded: LoadedStudy) -> None:
    """A stored study must have been made by an equivalent study file."""
    for role, stored in existing_definitions(loaded).items():
        if stored is None:
            continue
        wanted = loaded.study.definition(role, loaded.space)
        for key in ("target", "role", "structure", "space", "objectives"):
            if stored.get(key) != wanted[key]:
                field = "space" if key == "space" else ("target" if key == "role" else key)
                raise StudyFileError(
                    f"{loaded.path}: field '{field}': the stored study "
                    f"'{loaded.study.study_name(role)}' in {loaded.study.storage_url} was made with "
                    f"{key} = {stored.get(key)!r}, this file says {wanted[key]!r} (use another "
                    "name or storage, or restore the file)")


# --- Objective -------------------------------------------------------------------

def objective_value(evaluation: Evaluation, name: str) -> float | None:
    """One objective of an evaluation: a V, or a measure's worst over the scored sets."""
    if name in ("V_nom", "V1", "V2", "V", "V_C2"):
        return getattr(evaluation, name)
    values = [m[name] for m in evaluation.measures.values() if m is not None]
    scored_sets = [r.spec.model.set_name for r in evaluation.runs if r.spec.scored]
    complete = len(values) == len({s for s in scored_sets})
    return max(values) if values and complete else None


def constraint_value(evaluation: Evaluation) -> float:
    """<= 0 when feasible; else the summed relative excess of the violations."""
    if evaluation.feasible:
        return 0.0
    return max(PENALTY.excess(evaluation.violations), 1e-9)


def measure_attributes(measures: dict[str, dict[str, float] | None]) -> dict[str, float]:
    """The measures as flat numbers: ``nom_e1``, .., ``M1_T_MAX``, .., ``M2_T_RMS``."""
    return {measure_key(set_name, name): value for set_name, table in measures.items()
            if table is not None for name, value in table.items()}


def constraint_attrs(value: float) -> dict[str, list[float]]:
    """A trial's system attributes for its constraint value (<= 0 when feasible)."""
    return {CONSTRAINTS_KEY: [value]}


def trial_attributes(evaluation: Evaluation, controller: Controller, role: str) -> dict[str, Any]:
    """Everything a trial stores for the dashboard and ``export``: numbers as
    flat attributes (a V that does not exist is left out, so every column
    stays numeric and sortable), the violations and the controller as JSON."""
    Vs = {"V_C2": evaluation.V_C2, "V_nom": evaluation.V_nom, "V1": evaluation.V1,
          "V2": evaluation.V2, "V": evaluation.V}
    return {**{k: v for k, v in Vs.items() if v is not None},
            "feasible": evaluation.feasible, "n_violations": len(evaluation.violations),
            **measure_attributes(evaluation.measures),
            "violations": [v.to_dict() for v in evaluation.violations[:50]],
            "controller": controller.to_dict(), "role": role}


class Objective:
    """The Optuna objective of one role: sample, evaluate, store.

    With ``early_stopping`` (single objective V_*), a trial whose objective
    is surely above the incumbent (the best feasible value stored) is
    stopped as soon as its runs so far prove it, and recorded as PRUNED with
    the lower bound as its intermediate value and the reason as user
    attributes: never a made-up V. Completed trials are full evaluations.
    """

    def __init__(self, loaded: LoadedStudy, role: str, evaluator: Evaluator,
                 study: optuna.Study | None = None):
        self.loaded = loaded
        self.role = role
        self.evaluator = evaluator
        self.names = loaded.study.objective_names(role)
        self.distributions = loaded.structure.distributions(loaded.space)
        self.penalize = SAMPLERS[loaded.study.sampler_name].penalized
        self.early_stopping = (loaded.study.early_stopping_on and len(self.names) == 1
                               and self.names[0] in OBJECTIVE_SETS)
        self.incumbent: float | None = None
        #: A higher value to stop above instead (a CMA-ES run's own best), or None.
        self.threshold: float | None = None
        self.first: tuple[str, ...] = ()  # the incumbent's worst models, run first
        self.profile: Profile | None = None    # how the incumbent's bound grew
        self._stored_best: dict | None = None  # its controller, for the profile
        if study is not None:
            best = best_trial(study)
            if best is not None and best.user_attrs.get(self.names[0]) is not None:
                self.incumbent = best.user_attrs[self.names[0]]
                self.first = tuple(best.user_attrs.get("worst_models", ()))
                self._stored_best = best.user_attrs.get("controller")

    def values(self, controller: Controller) -> tuple[list[float] | None, dict]:
        """Objective values (None if a run diverged) and trial attributes of
        one controller (full evaluation)."""
        return self._values(self.evaluator.evaluate_role(controller, self.role), controller)

    def _values(self, evaluation: Evaluation, controller: Controller) -> tuple[list[float], dict]:
        attrs = trial_attributes(evaluation, controller, self.role)
        attrs[_CONSTRAINT_ATTR] = constraint_value(evaluation)
        attrs[SIMULATED_RUNS] = evaluation.simulated_runs
        if self.names[0] in OBJECTIVE_SETS:
            attrs["worst_models"] = list(worst_models(evaluation, self.names[0])[:8])
        values = []
        for name in self.names:
            value = objective_value(evaluation, name)
            if value is None or not math.isfinite(value):
                return None, attrs   # diverged: no value exists
            if self.penalize and not evaluation.feasible:
                value += PENALTY(evaluation.violations)
            values.append(value)
        return values, attrs

    def against(self) -> Against | None:
        """What the next trial is evaluated against (None without early
        stopping): the incumbent, or this CMA-ES run's own higher best
        (:attr:`threshold`), its worst models and its profile."""
        if not self.early_stopping:
            return None
        if self.incumbent is not None and self.profile is None and self._stored_best:
            self._profile_stored_best()
        # Above the incumbent nothing can be the new best; above a higher
        # threshold the same holds, and fewer trials stop.
        limit = (math.inf if self.incumbent is None else self.incumbent
                 if self.threshold is None else max(self.incumbent, self.threshold))
        return Against(limit, self.first, self.profile)

    def evaluate(self, params: dict[str, float], against: Against | None,
                 ahead: int | None = None) -> Outcome:
        """Evaluate one sample against :meth:`against`'s snapshot, changing nothing
        (so several may run at once on threads; ``ahead``: see
        :meth:`~objectives.evaluate.Evaluator.evaluate_role_until`)."""
        started = datetime.datetime.now()
        controller = self.loaded.structure.controller(params, self.loaded.space)
        if against is not None:
            # The incumbent's worst models first: they decide most trials.
            result = self.evaluator.evaluate_role_until(
                controller, self.role, self.names[0], against.stop_above, against.first,
                PENALTY if self.penalize else None, against.profile, ahead)
        else:
            result = self.evaluator.evaluate_role(controller, self.role)
        if isinstance(result, Stopped):
            # Its controller follows from its parameters; few attributes, few writes.
            attrs = {"stopped": result.reason, SIMULATED_RUNS: result.simulated_runs}
            if result.ranking is not None:
                attrs[RANKED_AS] = result.ranking
            return Outcome(None, attrs, result, None, started, datetime.datetime.now())
        values, attrs = self._values(result, controller)
        if values is None:  # no V: kept as a result, infeasible, with the reason
            diverged = [r.spec.model.name for r in result.runs if r.measures is None and r.spec.scored]
            stopped = Stopped(math.inf, math.inf, len(result.runs), len(result.runs), diverged,
                              simulated_runs=result.simulated_runs)
            attrs["stopped"] = stopped.reason
            return Outcome(None, attrs, stopped, None, started, datetime.datetime.now())
        profile = result.profile if result.feasible else None
        return Outcome(values, attrs, None, profile, started, datetime.datetime.now(),
                       result.feasible)

    def commit(self, outcome: Outcome) -> None:
        """Take an evaluated trial's outcome in: a better feasible value is the new incumbent."""
        if outcome.feasible and (self.incumbent is None or outcome.values[0] < self.incumbent):
            self.incumbent = outcome.values[0]
            self.first = tuple(outcome.attrs.get("worst_models", ()))
            self.profile = outcome.profile

    def result(self, params: dict[str, float]) -> tuple[list[float] | None, dict, Stopped | None]:
        """Evaluate one sample: ``(values, attrs, None)``, or ``(None, attrs,
        stopped)`` when early stopping proved it cannot beat the incumbent."""
        outcome = self.evaluate(params, self.against())
        self.commit(outcome)
        return outcome.values, outcome.attrs, outcome.stopped

    def _profile_stored_best(self) -> None:
        """The stored incumbent's :class:`Profile` (one full evaluation; a
        resumed search ranks its stopped trials as the first run did)."""
        try:
            controller = from_dict(self._stored_best)
        except ControllerError:
            self._stored_best = None
            return
        evaluation = self.evaluator.evaluate_role_until(controller, self.role, self.names[0],
                                                        math.inf, self.first)
        self._stored_best = None
        if isinstance(evaluation, Evaluation) and evaluation.feasible:
            self.profile = evaluation.profile

    def __call__(self, trial: optuna.Trial) -> list[float] | float:
        values, attrs, stopped = self.result(suggest(trial, self.distributions))
        if stopped is not None:   # "stopped", and all of a diverged design's
            _set_attrs(trial, attrs, {})
            if math.isfinite(stopped.lower_bound):  # a diverged design gets no value at all
                trial.report(stopped.lower_bound, step=stopped.samples)
            raise optuna.TrialPruned(stopped.reason)
        attrs["source"] = trial.user_attrs.get("source", "sampled")
        # Feasible when <= 0; TPE and NSGA-II prefer feasible trials. Written as
        # Optuna's own constraints_func handling writes it (no public setter of the list form).
        _set_attrs(trial, attrs, constraint_attrs(attrs[_CONSTRAINT_ATTR]))
        return values[0] if len(values) == 1 else values

    def finished_trial(self, params: dict[str, float], outcome: Outcome | None = None
                       ) -> FrozenTrial:
        """One sample as a finished trial, for :func:`optimize_in_memory`: its
        ``outcome`` (:meth:`evaluate`d against the current :meth:`against`),
        else evaluated now; either way committed."""
        if outcome is None:
            outcome = self.evaluate(params, self.against())
        self.commit(outcome)
        values, attrs, stopped = outcome.values, outcome.attrs, outcome.stopped
        common = {"params": params, "distributions": self.distributions}
        if stopped is not None:
            bound = stopped.lower_bound
            trial = optuna.trial.create_trial(
                state=TrialState.PRUNED, user_attrs=attrs, **common,
                intermediate_values={stopped.samples: bound} if math.isfinite(bound) else None)
        else:
            attrs["source"] = "sampled"
            trial = optuna.trial.create_trial(
                values=values, user_attrs=attrs,
                system_attrs=constraint_attrs(attrs[_CONSTRAINT_ATTR]), **common)
        trial.datetime_start, trial.datetime_complete = outcome.started, outcome.completed
        return trial


@dataclass(frozen=True, eq=False)
class Against:
    """What a trial is evaluated against (:meth:`Objective.against`)."""

    stop_above: float
    first: tuple[str, ...]
    profile: Profile | None

    def same(self, other: Against | None) -> bool:
        """Whether an evaluation against ``other`` would be this one's, bit for bit."""
        return (other is not None and other.stop_above == self.stop_above
                and other.first == self.first and other.profile is self.profile)


class Outcome(NamedTuple):
    """One evaluated sample (:meth:`Objective.evaluate`): objective values or
    None, trial attributes, the stop (or divergence), and for a complete
    feasible design its profile."""

    values: list[float] | None
    attrs: dict
    stopped: Stopped | None
    profile: Profile | None
    started: datetime.datetime
    completed: datetime.datetime
    feasible: bool = False


def _set_attrs(trial: optuna.Trial, user_attrs: dict, system_attrs: dict) -> None:
    """A running trial's attributes, in one transaction on a :class:`TunerStorage`."""
    backend = storage_backend(trial.storage)
    if isinstance(backend, TunerStorage):
        backend.set_trial_attrs(trial._trial_id, user_attrs, system_attrs)
        return
    for key, value in user_attrs.items():
        trial.set_user_attr(key, value)
    for key, value in system_attrs.items():
        trial.storage.set_trial_system_attr(trial._trial_id, key, value)


def add_finished(study: optuna.Study, trial: FrozenTrial, sampler: WarmStartCmaEs,
                 number: int) -> FrozenTrial:
    """Store a finished trial (one write) and tell the sampler.

    Returns the trial with its stored number (for the progress line and
    log; ``number``, the count of trials before it, on other storages:
    re-reading the stored trial costs a quarter of the write).
    """
    study.add_trial(trial)
    if trial.state == TrialState.COMPLETE:
        sampler.tell(trial.params, trial.values[0], bool(trial.user_attrs.get("feasible")))
    else:  # stopped early: its ranking, else its lower bound; diverged: ranked last
        bound = (trial.intermediate_values[max(trial.intermediate_values)]
                 if trial.intermediate_values else DIVERGED_VALUE)
        sampler.tell(trial.params, trial.user_attrs.get(RANKED_AS, bound), False)
    backend = storage_backend(study._storage)
    stored = backend.last_number if isinstance(backend, TunerStorage) else None
    trial.number = number if stored is None else stored
    return trial


def optimize_in_memory(study: optuna.Study, objective: Objective, sampler: WarmStartCmaEs,
                       n_trials: int | None, timeout: float | None, callbacks: list,
                       processes: int = 1) -> None:
    """The CMA-ES loop: sample in memory, store each finished trial in one write.

    Optuna's ``optimize`` writes a trial's parameters, attributes and states
    one commit each (about 20 for a trial, measured at 45 ms on SQLite, more
    than a trial stopped early takes to evaluate). Here a trial reaches the
    storage once it is finished, in one transaction (``Study.add_trial``):
    no RUNNING trials, so nothing to recover after a kill, which loses only
    the trial in flight. Stops at ``n_trials``, ``timeout`` or ``study.stop()``
    (a callback's), like ``optimize``.

    With ``processes`` > 1 (and early stopping), the next samples of the
    same CMA-ES generation are evaluated ahead in that many processes
    (:class:`tuner.ahead.Ahead`), each against the incumbent as it is when
    it starts and again if that changes before its turn: the trials, their
    order and every stored number are the one-process loop's.
    """
    deadline = None if timeout is None else time.monotonic() + timeout
    stop = {"requested": False}
    original_stop = study.stop
    study.stop = lambda: stop.update(requested=True)  # callbacks stop the loop as in optimize

    def against() -> Against | None:   # what the next trial is evaluated against
        objective.threshold = sampler.threshold
        return objective.against()

    def sample() -> tuple[dict[str, float], Against | None]:
        params = sampler.ask()
        return params, against()

    window = (ahead.Ahead(objective, processes) if processes > 1 and objective.early_stopping
              else None)
    try:
        done = 0
        number = sum(trial_counts(study)[0].values())   # in the database, no trial loaded
        while not stop["requested"] and (n_trials is None or done < n_trials):
            if deadline is not None and time.monotonic() >= deadline:
                break
            if window is None:
                params = sampler.ask()
                trial = objective.finished_trial(params, objective.evaluate(params, against()))
            else:
                # Within the generation only: its last tell changes what ask samples.
                window.fill(sample, sampler.asks_left() if n_trials is None
                            else min(sampler.asks_left(), n_trials - done))
                params, outcome = window.take(against())
                trial = objective.finished_trial(params, outcome)
            stored = add_finished(study, trial, sampler, number)
            done += 1
            number += 1
            if window is not None:
                window.refresh(against())
            for callback in callbacks:
                callback(study, stored)
    finally:
        study.stop = original_stop
        if window is not None:
            window.close()   # samples ahead are not stored


# --- Samplers ----------------------------------------------------------------------

def warm_start(study: optuna.Study, loaded: LoadedStudy) -> dict[str, float] | None:
    """Parameters of the best feasible stored trial, else of the first
    enqueued controller the structure holds, else None."""
    distributions = loaded.structure.distributions(loaded.space)
    best = best_trial(study)
    if best is not None and set(best.params) == set(distributions):
        return dict(best.params)
    for _, controller in loaded.enqueued:
        params = _params_in_space(loaded, controller)
        if params is not None:
            return params
    return None


def _params_in_space(loaded: LoadedStudy, controller: Controller) -> dict[str, float] | None:
    """The structure's parameters of ``controller`` if they lie inside the
    study's space, else None (not a point of the structure, or outside a
    narrowed range)."""
    params = loaded.structure.params_of(controller, loaded.space)
    distributions = loaded.structure.distributions(loaded.space)
    if params is None or not all(d.low <= params[k] <= d.high for k, d in distributions.items()):
        return None
    return params


def study_sampler(study: optuna.Study, loaded: LoadedStudy, seed: int | None = None
                  ) -> optuna.samplers.BaseSampler:
    """The study file's sampler (seeded with ``seed``, else the file's),
    started at the study's :func:`warm_start` and, for CMA-ES, told the best
    stored trial as the point to restart at."""
    settings = loaded.study
    sampler = make_sampler(settings.sampler_name, loaded.structure.distributions(loaded.space),
                           settings.seed if seed is None else seed, warm_start(study, loaded),
                           settings.sigma0_value, settings.population, settings.restart_value)
    best = best_trial(study)
    if isinstance(sampler, WarmStartCmaEs) and best is not None and len(best.values) == 1:
        sampler.incumbent(best.params, best.values[0])
    return sampler


# --- Progress ----------------------------------------------------------------------

class Progress:
    """Terminal progress and the run log: trials, best feasible, rate,
    simulation per trial (the bar counts the budget's run-equivalents when
    there is one, else trials), and the ETA, the least of what ``total``
    (the trials this run may add), the budget and ``timeout`` imply."""

    def __init__(self, label: str, total: int | None, names: list[str], quiet: bool = False,
                 budget: Budget | None = None, timeout: float | None = None):
        from tuner.eta import EtaBar, trials_format

        self.names = names
        self.started = time.monotonic()
        self.new = 0
        self.total = total
        self.simulated = 0.0   # run-equivalents of this run's trials
        self.budget = budget
        if budget is not None:
            self.bar = EtaBar(total=math.ceil(budget.budget), initial=self._budget_used(),
                              desc=label, disable=quiet, dynamic_ncols=True, timeout=timeout,
                              bar_format="{desc}: {n_fmt}/{total_fmt} run-equivalents |{bar}| "
                                         "{elapsed}<{left}{postfix}")
        else:
            self.bar = EtaBar(total=total, initial=0, desc=label, unit="trial", dynamic_ncols=True,
                              disable=quiet, timeout=timeout,
                              bar_format=trials_format(total, timeout))
        self.best: list[float] | None = None
        self.stopped = 0
        self.diverged = 0

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if trial.state == TrialState.COMPLETE:
            feasible = trial.user_attrs.get("feasible", False)
            if feasible and (self.best is None or trial.values[0] < self.best[0]):
                self.best = list(trial.values)
            log.info("trial %d: %s = %s, feasible %s, V = %s, violations %s, params %s",
                     trial.number, "/".join(self.names),
                     ", ".join(f"{v:.4f}" for v in trial.values), feasible,
                     trial.user_attrs.get("V"), trial.user_attrs.get("n_violations"), trial.params)
        elif trial.state == TrialState.PRUNED:
            if is_diverged(trial):
                self.diverged += 1
            else:
                self.stopped += 1
            log.info("trial %d: %s", trial.number, trial.user_attrs.get("stopped", "pruned"))
        else:
            log.info("trial %d: %s", trial.number, trial.state.name.lower())
        self.new += 1
        self.simulated += trial.user_attrs.get(SIMULATED_RUNS, 0.0)
        minutes = (time.monotonic() - self.started) / 60
        best = "none yet" if self.best is None else ", ".join(f"{v:.2f}" for v in self.best)
        stopped = (f", {self.stopped} stopped early" if self.stopped else "") + \
            (f", {self.diverged} diverged" if self.diverged else "")
        trials = f"{self.new:,} trials, " if self.budget is not None else ""
        self.bar.set_postfix_str(f"best feasible {'/'.join(self.names)}: {best}, {trials}"
                                 f"{self.new / max(minutes, 1e-9):.0f}/min, "
                                 f"{self.simulated / self.new:.2f} runs/trial{stopped}",
                                 refresh=False)
        if self.budget is not None:
            if self.total:   # n_trials bounds the run too
                self.bar.limits = [(self.new, self.total)]
            self.bar.update(self._budget_used() - self.bar.n)
        else:
            self.bar.update(1)

    def _budget_used(self) -> int:
        """The budget's whole run-equivalents charged so far (the bar's count)."""
        return min(math.floor(self.budget.charged), math.ceil(self.budget.budget))

    def close(self) -> None:
        self.bar.close()


class _RunLog(logging.FileHandler):
    """The run log; a write that fails (disk full) is one line on stderr,
    once, instead of logging's traceback per record, and the run goes on."""

    failed = False

    def handleError(self, record: logging.LogRecord) -> None:
        if not self.failed:
            self.failed = True
            error = sys.exc_info()[1]
            print(f"warning: cannot write the run log {self.baseFilename} ({error}); "
                  "the run goes on without it", file=sys.stderr)

    def close(self) -> None:
        try:   # its last flush fails on a full disk: not the error to report
            super().close()
        except OSError as error:
            self.stream = None
            self.handleError(logging.makeLogRecord({"msg": str(error)}))


def _setup_log(results_dir: Path, label: str | None = None) -> logging.Handler:
    """The run log, ``results_dir/run.log`` (appended; ``label``: a worker's)."""
    results_dir.mkdir(parents=True, exist_ok=True)
    handler = _RunLog(results_dir / "run.log")
    label_log(handler, label)
    for name in ("tuner", "optuna", "objectives"):
        logger = logging.getLogger(name)
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    # Optuna's per-trial lines go to the log file, not over the progress bar.
    optuna.logging.disable_default_handler()
    return handler


def label_log(handler: logging.Handler, label: str | None) -> None:
    """Mark the run log's lines from now on with ``label`` (a worker's), or not."""
    handler.setFormatter(logging.Formatter(
        "%(asctime)s %(levelname)s %(name)s" + (f" ({label})" if label else "") + ": %(message)s"))


class _StopOnInterrupt:
    """First Ctrl-C, SIGTERM or SIGHUP: finish the current trial, then stop.
    A second one: stop now (the trial in flight is marked failed)."""

    SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                    if hasattr(signal, name))

    def __init__(self, quiet: bool = False):
        self.requested = False
        self.quiet = quiet   # a worker's: the process that started it speaks
        self.signal: int | None = None   # the first one received
        self._previous: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():  # not in a Dask task's thread
            for number in self.SIGNALS:
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def __exit__(self, *exc):
        for number, previous in self._previous.items():
            signal.signal(number, previous)

    @property
    def exit_code(self) -> int:
        """128 + the signal's number, as a shell reports a process it stopped."""
        return 128 + (self.signal or signal.SIGINT)

    def _handle(self, signum, frame):
        if self.requested:
            for number in self.SIGNALS:
                signal.signal(number, signal.default_int_handler if number == signal.SIGINT
                              else signal.SIG_DFL)
            raise KeyboardInterrupt
        self.requested, self.signal = True, signum
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        try:   # after SIGHUP the terminal may be gone
            if not self.quiet:
                print(f"\n{name}: stopping after the current trial ({name} again to stop now)",
                      flush=True)
        except OSError:
            pass
        log.info("%s received: stopping after the current trial", name)

    def callback(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if self.requested:
            study.stop()


# --- Run ---------------------------------------------------------------------------

def _enqueue(study: optuna.Study, loaded: LoadedStudy, objective: Objective,
             starts: Sequence[tuple[str, dict[str, float]]] = ()) -> None:
    """Evaluate the study file's controllers, then ``starts`` (label, the
    structure's parameters), first (once, when the study is new). A controller
    outside the space is evaluated and stored without parameters."""
    files = [(entry, controller, _params_in_space(loaded, controller))
             for entry, controller in loaded.enqueued]
    for entry, controller, params in [*files, *((e, None, p) for e, p in starts)]:
        source = f"enqueued: {entry}"
        if params is not None and isinstance(study.sampler, WarmStartCmaEs):
            trial = objective.finished_trial(params)
            trial.user_attrs["source"] = source
            add_finished(study, trial, study.sampler, len(study.get_trials(deepcopy=False)))
            continue
        if params is not None:
            study.enqueue_trial(params, user_attrs={"source": source}, skip_if_exists=True)
            continue
        # Not expressible in this structure's parameters, or outside the space:
        # stored as a finished trial without parameters, so it still counts as a result.
        values, attrs = objective.values(controller)
        attrs["source"] = source
        if values is None:
            attrs["stopped"] = "diverged"
            study.add_trial(optuna.trial.create_trial(state=TrialState.PRUNED, user_attrs=attrs))
            continue
        study.add_trial(optuna.trial.create_trial(
            values=values, user_attrs=attrs,
            system_attrs=constraint_attrs(attrs[_CONSTRAINT_ATTR])))


def open_role(loaded: LoadedStudy, role: str, storage: TunerStorage, evaluator: Evaluator,
              starts: Sequence[tuple[str, dict[str, float]]] = ()) -> tuple[optuna.Study, int | None]:
    """Create the Optuna study of one role, or load it; returns it (with its
    sampler) and the seed this run's samplers derive from.

    The process that creates it (one of any started at once: the storage's
    unique study name decides) evaluates the file's enqueued controllers and
    ``starts`` (label, parameters of the structure) first and seeds with the
    file's seed. One that loads it fails the trials a killed run left RUNNING
    and seeds with the file's seed and its process id: runs started side by
    side on one study never draw the same samples.
    """
    from tuner.workers import worker_seed

    settings = loaded.study
    names = settings.objective_names(role)
    study_name = settings.study_name(role)
    try:
        # The dashboard's axis labels are a system attribute (set_metric_names).
        storage.create_study_with_attrs(
            study_name, [StudyDirection.MINIMIZE] * len(names),
            user_attrs={"definition": settings.definition(role, loaded.space)},
            system_attrs={"study:metric_names": names})
    except optuna.exceptions.DuplicatedStudyError:
        study = optuna.load_study(study_name=study_name, storage=storage)
        for number in fail_orphaned_trials(study, storage, settings.grace_period_s):
            log.info("trial %d: left RUNNING by a killed run, marked failed and retried", number)
        seed = worker_seed(settings.seed, os.getpid())
        study.sampler = study_sampler(study, loaded, seed)
        return study, seed
    study = optuna.load_study(study_name=study_name, storage=storage)
    start = warm_start(study, loaded)
    study.sampler = study_sampler(study, loaded)   # CMA-ES counts the enqueued trials in
    _enqueue(study, loaded, Objective(loaded, role, evaluator, study), starts)
    if warm_start(study, loaded) != start:  # a later start is better: search from there
        study.sampler = study_sampler(study, loaded)
    return study, settings.seed


def search_role(loaded: LoadedStudy, role: str, study: optuna.Study, evaluator: Evaluator,
                stopper: _StopOnInterrupt, quiet: bool = False,
                callbacks: Sequence[Any] = ()) -> optuna.Study:
    """Optimize a role's study (from :func:`open_role`, with its sampler)
    until ``n_trials`` (the study's total), the timeout or a stop.

    ``quiet``: one of several workers on the study; no terminal output, and
    it stops when the process that started the workers asks. ``callbacks``:
    more of Optuna's trial callbacks.
    """
    settings = loaded.study
    names = settings.objective_names(role)
    study_name = study.study_name
    storage = storage_backend(study._storage)
    objective = Objective(loaded, role, evaluator, study)
    # n_trials counts the trials evaluated to the end or stopped early.
    # Counted in the database: through Optuna's cache a first read loads every trial.
    counts, _ = trial_counts(study)
    complete, stopped = counts[TrialState.COMPLETE], counts[TrialState.PRUNED]
    done = (plural(complete, "complete trial")
            + (f" and {stopped:,} stopped early or diverged" if stopped else ""))
    remaining = None if settings.n_trials is None else max(settings.n_trials - complete - stopped, 0)
    if remaining == 0:
        if not quiet:
            print(f"{study_name}: already has {done} (n_trials = "
                  f"{settings.n_trials}); raise n_trials in {loaded.path} (or run "
                  "--n-trials N) to continue")
        return study
    budget = None if settings.budget is None else Budget(study, settings.budget, shared=quiet)
    if budget is not None and budget.reached:
        if not quiet:
            print(f"{study_name}: already used its budget ({budget.charged:,.1f} of "
                  f"{settings.budget:,g} run-equivalents, {done}); raise budget in "
                  f"{loaded.path} (or run --budget RUNS) to continue")
        return study
    if settings.n_trials is not None and isinstance(storage, TunerStorage):
        storage.trial_limits[study._study_id] = settings.n_trials   # exact with many workers
    if "last_run" in study.user_attrs and not quiet:   # an earlier run searched it
        print(f"{study_name}: continuing with {done}")
    progress = Progress(study_name, remaining, names, quiet=quiet, budget=budget,
                        timeout=settings.timeout)
    stored_best = best_trial(study)
    if stored_best is not None:  # the enqueued start or an earlier run's best
        progress.best = list(stored_best.values)
    asked = _StopRequested() if quiet else None
    callbacks = (([budget] if budget else []) + [progress, stopper.callback]
                 + ([asked] if asked else []) + list(callbacks))
    started = time.monotonic()
    why = "interrupt"   # unless the search returns
    try:
        try:
            if isinstance(study.sampler, WarmStartCmaEs) and len(names) == 1:
                # One of several workers keeps to its threads: a worker process on a
                # cluster may not start processes of its own.
                processes = (evaluator.n_jobs if evaluator.executor.threads and not quiet else 1)
                optimize_in_memory(study, objective, study.sampler, remaining, settings.timeout,
                                   callbacks=callbacks, processes=processes)
            else:
                study.optimize(objective, n_trials=remaining, timeout=settings.timeout,
                               callbacks=callbacks, gc_after_trial=False)
            limit = False
        except TrialLimitReached:
            limit = True   # other workers finished the study's n_trials
        why = stopped_by(stopper.requested or (asked is not None and asked.requested),
                         limit or (remaining is not None and progress.new >= remaining),
                         settings.timeout, time.monotonic() - started,
                         budget is not None and budget.reached)
    finally:
        progress.close()
        if not quiet:
            _record_last_run(study, why, progress.new, time.monotonic() - started,
                             run_settings(settings, evaluator.n_jobs))
    return study


def run_role(loaded: LoadedStudy, role: str, storage: TunerStorage, evaluator: Evaluator,
             stopper: _StopOnInterrupt, starts: Sequence[tuple[str, dict[str, float]]] = ()
             ) -> optuna.Study:
    """:func:`open_role`, then :func:`search_role`, in this process."""
    study, _ = open_role(loaded, role, storage, evaluator, starts)
    return search_role(loaded, role, study, evaluator, stopper)


class _StopRequested:
    """A worker's callback: stop once the process that started the workers
    asked (a study system attribute, so that it reaches a cluster too)."""

    #: Seconds between looks at the storage (a query per trial would cost
    #: every worker's trials for a stop that comes once).
    INTERVAL_S = 0.5

    def __init__(self):
        self.started = time.time()
        self.looked = 0.0
        self.requested = False

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if time.monotonic() - self.looked < self.INTERVAL_S:
            return
        self.looked = time.monotonic()
        asked = study._storage.get_study_system_attrs(study._study_id).get(STOP_KEY)
        if asked is not None and asked >= self.started:
            self.requested = True
            study.stop()


#: The study system attribute a stop request is written to (its time, s since the epoch).
STOP_KEY = "tuner:stop_requested"


def stopped_by(interrupted: bool, reached_n_trials: bool, timeout: float | None,
               elapsed: float, reached_budget: bool = False) -> str:
    """Why a search ended, a key of :data:`tuner.export.STOPPED_BY`."""
    return ("interrupt" if interrupted
            else "budget" if reached_budget
            else "n_trials" if reached_n_trials
            else "timeout" if timeout is not None and elapsed >= timeout
            else "finished")


def run_settings(settings: Study, n_jobs: int | None, workers: int = 1) -> dict[str, Any]:
    """The limits and parallelism a run used (the study file's, or the ``run``
    options' that override them), for the run log and the ``last_run`` record.
    ``n_jobs``: the threads (or processes ahead) of each search process, None
    for the default share of the cores."""
    return {"n_trials": settings.n_trials, "timeout": settings.timeout,
            "budget": settings.budget, "n_jobs": n_jobs, "workers": workers}


def _record_last_run(study: optuna.Study, why: str, trials: int, seconds: float,
                     used: dict[str, Any]) -> None:
    """How the run ended, for ``show`` (keys: see :data:`tuner.export.STOPPED_BY`),
    and ``used``, its :func:`run_settings`."""
    try:
        study.set_user_attr("last_run", {
            "stopped_by": why, "trials": trials, "seconds": round(seconds, 1),
            "ended": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "settings": used})
    except Exception as exc:  # noqa: BLE001 - never hide the run's own outcome behind this
        log.warning("could not record how the run ended: %s", exc)


def run_study(loaded: LoadedStudy, workers: int | None = None, cluster: str | None = None) -> int:
    """Run (or continue) every search of a study file; returns the exit code.

    ``workers`` processes (default: the file's ``workers``, 1) share each
    search, on a Dask cluster at ``cluster`` if given (:mod:`tuner.workers`).
    """
    check_resumable(loaded)
    settings = loaded.study
    workers = workers or settings.workers
    cluster = cluster or settings.cluster
    handler = _setup_log(settings.results_dir)
    try:
        storage = settings.open_storage()
        evaluator = Evaluator(n_jobs=settings.n_jobs)
        if (workers == 1 and cluster is None and settings.sampler_name == "cmaes"
                and settings.early_stopping_on
                and any(len(settings.objective_names(role)) == 1 for role in settings.roles)):
            ahead.prestart(evaluator.n_jobs)   # importing while the enqueued start is evaluated
        # The limits used, the file's or the run options'; several workers'
        # threads are their share of n_jobs (logged by tuner.workers).
        used = run_settings(settings, evaluator.n_jobs if workers == 1 and cluster is None
                            else settings.n_jobs, workers)
        shown = {key: ("default" if key == "n_jobs" else "none") if value is None else value
                 for key, value in used.items()}
        log.info("run %s: target %s, structure %s, sampler %s, storage %s; %s", settings.name,
                 settings.target, settings.structure, settings.sampler_name, settings.storage_url,
                 ", ".join(f"{key} {value}" for key, value in shown.items()))
        studies = {}
        with _StopOnInterrupt() as stopper:
            # Target both: C2 first, then C1 also from C2's best. C2's constraints
            # include Mnom's, so its best is a feasible C1 too (measured on
            # both_best: C1 from the reference PID stalled at V_nom 74.43; C2's
            # best alone has 68.77).
            for role in sorted(settings.roles, reverse=True):
                best_c2 = best_trial(studies["C2"]) if role == "C1" and "C2" in studies else None
                starts = [] if best_c2 is None or not best_c2.params else [
                    (f"best of {studies['C2'].study_name}, trial {best_c2.number}",
                     dict(best_c2.params))]
                if workers == 1 and cluster is None:
                    studies[role] = run_role(loaded, role, storage, evaluator, stopper, starts)
                else:
                    from tuner.workers import run_workers

                    study, seed = open_role(loaded, role, storage, evaluator, starts)
                    studies[role] = run_workers(loaded, role, study, seed, workers, cluster, stopper,
                                                 handler)
                if stopper.requested:
                    break
        _print_summary(loaded, studies)
        if settings.refine_top and not stopper.requested:
            from tuner.refine import refine_study

            refine_study(loaded, top=settings.refine_top)
        if stopper.requested:
            print("interrupted: every completed trial is saved; run the same command to continue")
            return stopper.exit_code
        return 0
    except KeyboardInterrupt:
        print("\ninterrupted: completed trials are saved, the current one is marked failed; "
              "run the same command to continue")
        return 130
    finally:
        ahead.release()
        for name in ("tuner", "optuna", "objectives"):
            logging.getLogger(name).removeHandler(handler)
        handler.close()


def _print_summary(loaded: LoadedStudy, studies: dict[str, optuna.Study]) -> None:
    settings = loaded.study
    try:
        print("\n" + summary(settings.storage_url, settings.name, settings.target,
                             loaded.path, settings.results_dir))
    except InputError:  # a search of target both not started yet (interrupted before it)
        print(f"stored in {settings.storage_url}; run the same command to continue")


__all__ = ["Objective", "check_resumable", "constraint_value", "existing_definitions",
           "objective_value", "open_role", "run_role", "run_settings", "run_study", "search_role",
           "study_sampler", "trial_attributes", "warm_start"]
