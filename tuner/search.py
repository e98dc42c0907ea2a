"""One role's search: its Optuna study, sampler and trials.

:func:`open_role` creates a role's study (its enqueued controllers
evaluated first) or loads it, :func:`study_sampler` gives it the study
file's sampler, and :func:`search_role` runs its trials, through Optuna's
``optimize`` with the :class:`tuner.objective.Objective`, or for CMA-ES
through the in-memory loop :func:`optimize_in_memory`, which stores each
finished trial in one write. Running every role of a study file, on one
process or many, is :mod:`tuner.orchestration`'s; the signals, run log and
progress around a search are :mod:`tuner.runtime`'s.

Storage is any Optuna RDB URL, opened by :mod:`tuner.storage`; SQLite files
get WAL journaling and a busy timeout so a dashboard can read the live file.
Trials send heartbeats: a run killed mid-trial leaves a RUNNING trial that a
later run marks failed and retries (Optuna's stale-trial handling with
``RetryHeartbeatStaleTrialCallback``, and
:func:`tuner.storage.fail_orphaned_trials` for a trial killed before its
first heartbeat).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import optuna
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial, TrialState

from objectives.controller import Controller
from objectives.evaluate import Evaluator
from tuner import ahead
from tuner.budget import Budget
from tuner.export import best_trial
from tuner.objective import CONSTRAINT_ATTR, Against, Objective, constraint_attrs
from tuner.provenance import params_from_provenance
from tuner.records import DIVERGED_VALUE, FEASIBLE, RANKED_AS, SOURCE, STOPPED
from tuner.runtime import Progress, StopOnInterrupt, StopRequested, record_last_run, run_settings, stopped_by
from tuner.samplers import WarmStartCmaEs, make_sampler
from tuner.storage import TrialLimitReached, TunerStorage, fail_orphaned_trials, storage_backend, trial_counts
from tuner.study import LoadedStudy
from tuner.text import plural

__all__ = ["add_finished", "open_role", "optimize_in_memory", "run_role", "search_role",
           "study_sampler", "warm_start", "worker_seed", "add_starts_after"]

log = logging.getLogger("tuner.run")


# --- The in-memory CMA-ES loop -----------------------------------------------------

def add_finished(study: optuna.Study, trial: FrozenTrial, sampler: WarmStartCmaEs,
                 number: int) -> FrozenTrial:
    """Store a finished trial (one write) and tell the sampler.

    Returns the trial with its stored number (for the progress line and
    log; ``number``, the count of trials before it, on other storages:
    re-reading the stored trial costs a quarter of the write).
    """
    study.add_trial(trial)
    if trial.state == TrialState.COMPLETE:
        sampler.tell(trial.params, trial.values[0], bool(trial.user_attrs.get(FEASIBLE)))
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
        params, _ = _params_in_space(loaded, controller)
        if params is not None:
            return params
    return None


def _params_in_space(loaded: LoadedStudy, controller: Controller
                     ) -> tuple[dict[str, float] | None, str]:
    """The structure's parameters of ``controller`` if they lie inside the
    study's space, else None and why (not a point of the structure, or outside
    a narrowed range)."""
    params = loaded.structure.params_of(controller, loaded.space)
    if params is None:   # a file of this structure's (an export, tuner hinf's fit)
        params = params_from_provenance(controller, loaded.structure, loaded.space)
    if params is None:
        return None, f"it is not a point of the structure {loaded.study.structure!r}"
    for name, d in loaded.structure.distributions(loaded.space).items():
        if not d.low <= params[name] <= d.high:
            return None, (f"its {name} = {params[name]:.6g} lies outside the space's "
                          f"[{d.low:.6g}, {d.high:.6g}]")
    return params, ""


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


def worker_seed(seed: int | None, worker: int) -> int | None:
    """Worker ``worker``'s sampler seed: ``seed`` itself for worker 0,
    distinct ones derived from it for the others. None stays None (every
    process draws its own)."""
    if seed is None or worker == 0:
        return seed
    return int(np.random.SeedSequence([seed, worker]).generate_state(1)[0])


# --- One role's search -------------------------------------------------------------

def _enqueue(study: optuna.Study, loaded: LoadedStudy, objective: Objective,
             starts: Sequence[tuple[str, dict[str, float]]] = ()) -> None:
    """Evaluate the study file's controllers, then ``starts`` (label, the
    structure's parameters), first (once, when the study is new). A controller
    outside the space is evaluated and stored without parameters."""
    files = []
    for entry, controller in loaded.enqueued:
        params, why = _params_in_space(loaded, controller)
        if params is None:
            print(f"note: enqueued {entry}: {why}; it is evaluated and stored as a trial "
                  f"without parameters, and the search does not start from it", file=sys.stderr)
        files.append((entry, controller, params))
    for entry, controller, params in [*files, *((e, None, p) for e, p in starts)]:
        source = f"enqueued: {entry}"
        if params is not None and isinstance(study.sampler, WarmStartCmaEs):
            trial = objective.finished_trial(params)
            trial.user_attrs[SOURCE] = source
            add_finished(study, trial, study.sampler, len(study.get_trials(deepcopy=False)))
            continue
        if params is not None:
            study.enqueue_trial(params, user_attrs={SOURCE: source}, skip_if_exists=True)
            continue
        # Not expressible in this structure's parameters, or outside the space:
        # stored as a finished trial without parameters, so it still counts as a result.
        values, attrs = objective.values(controller)
        attrs[SOURCE] = source
        if values is None:
            attrs[STOPPED] = "diverged"
            study.add_trial(optuna.trial.create_trial(state=TrialState.PRUNED, user_attrs=attrs))
            continue
        study.add_trial(optuna.trial.create_trial(
            values=values, user_attrs=attrs,
            system_attrs=constraint_attrs(attrs[CONSTRAINT_ATTR])))


def add_starts_after(study: optuna.Study, loaded: LoadedStudy, role: str, evaluator: Evaluator,
                     starts: Sequence[tuple[str, dict[str, float]]]) -> None:
    """Evaluate ``starts`` (label, the structure's parameters) in full after a
    search, as finished trials, unless the study holds them already:
    candidates for the study's best that the search did not start from."""
    stored = study.get_trials(deepcopy=False)
    sources = {t.user_attrs.get(SOURCE) for t in stored}
    objective = Objective(loaded, role, evaluator, study)
    for label, params in starts:
        source = f"enqueued: {label}"
        if source in sources or any(t.params == params for t in stored):
            continue
        trial = objective.finished_trial(params, objective.evaluate(params, None))
        trial.user_attrs[SOURCE] = source
        study.add_trial(trial)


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
    settings = loaded.study
    names = settings.objective_names(role)
    study_name = settings.study_name(role)
    try:
        # The dashboard's axis labels are a system attribute (set_metric_names).
        storage.create_study_with_attrs(
            study_name, [StudyDirection.MINIMIZE] * len(names),
            user_attrs={"definition": loaded.definition(role)},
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
                stopper: StopOnInterrupt, quiet: bool = False,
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
    runs = settings.role_budget(role)
    budget = None if runs is None else Budget(study, runs, shared=quiet)
    if budget is not None and budget.reached:
        own = role == "C1" and settings.c1_budget is not None   # run --budget sets budget
        if not quiet:
            print(f"{study_name}: already used its budget ({budget.charged:,.1f} of "
                  f"{runs:,g} run-equivalents, {done}); raise "
                  + (f"c1_budget in {loaded.path}" if own
                     else f"budget in {loaded.path} (or run --budget RUNS)") + " to continue")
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
    asked = StopRequested() if quiet else None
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
            record_last_run(study, why, progress.new, time.monotonic() - started,
                            run_settings(settings, evaluator.n_jobs))
    return study


def run_role(loaded: LoadedStudy, role: str, storage: TunerStorage, evaluator: Evaluator,
             stopper: StopOnInterrupt, starts: Sequence[tuple[str, dict[str, float]]] = ()
             ) -> optuna.Study:
    """:func:`open_role`, then :func:`search_role`, in this process."""
    study, _ = open_role(loaded, role, storage, evaluator, starts)
    return search_role(loaded, role, study, evaluator, stopper)

