"""The Optuna objective of one role, and what a trial writes.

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

:class:`Objective` is Optuna's objective (``study.optimize``) and, through
:meth:`Objective.evaluate` and :meth:`Objective.finished_trial`, the
evaluation of the in-memory CMA-ES loop (:func:`tuner.search.optimize_in_memory`)
and of the processes ahead (:mod:`tuner.ahead`).
"""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import optuna
from optuna.trial import FrozenTrial, TrialState

from objectives import benchmark as bm
from objectives.controller import Controller, ControllerError, from_dict
from objectives.evaluate import OBJECTIVE_SETS, Evaluation, Evaluator, Penalty, Profile, Stopped, worst_models
from tuner.export import best_trial
from tuner.records import (
    CONTROLLER,
    FEASIBLE,
    N_VIOLATIONS,
    RANKED_AS,
    ROLE,
    SIMULATED_RUNS,
    SOURCE,
    STOPPED,
    VIOLATION,
    VIOLATIONS,
    WORST_MODELS,
    WRITTEN_COSTS,
    measure_key,
)
from tuner.sampler_kinds import SAMPLERS
from tuner.spaces import suggest
from tuner.storage import TunerStorage, storage_backend
from tuner.study import LoadedStudy

__all__ = ["CONSTRAINT_ATTR", "CONSTRAINTS_KEY", "PENALTY", "RANKED_AS", "Against", "Objective",
           "Outcome", "constraint_attrs", "constraint_value", "measure_attributes",
           "objective_value", "trial_attributes"]

#: What a sampler without constraints (CMA-ES) sees for an infeasible design:
#: V + this penalty of its violations, so the ranking prefers the nearly feasible.
PENALTY = Penalty(base=50.0, per_violation=10.0, per_excess=0.0)
#: User attribute of a trial: its constraint value (<= 0 when feasible; :mod:`tuner.records`).
CONSTRAINT_ATTR = VIOLATION
#: Optuna's system attribute of a trial's constraints, in the list form that
#: optuna-dashboard reads too (``Trial.set_constraint``'s keyed form it does not).
CONSTRAINTS_KEY = "constraints"


def objective_value(evaluation: Evaluation, name: str) -> float | None:
    """One objective of an evaluation: a V, or a measure's worst over the scored sets."""
    if name in bm.COSTS:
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
    Vs = {name: getattr(evaluation, name) for name in WRITTEN_COSTS}
    return {**{k: v for k, v in Vs.items() if v is not None},
            FEASIBLE: evaluation.feasible, N_VIOLATIONS: len(evaluation.violations),
            **measure_attributes(evaluation.measures),
            VIOLATIONS: [v.to_dict() for v in evaluation.violations[:50]],
            CONTROLLER: controller.to_dict(), ROLE: role}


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
                self.first = tuple(best.user_attrs.get(WORST_MODELS, ()))
                self._stored_best = best.user_attrs.get(CONTROLLER)

    def values(self, controller: Controller) -> tuple[list[float] | None, dict]:
        """Objective values (None if a run diverged) and trial attributes of
        one controller (full evaluation)."""
        return self._values(self.evaluator.evaluate_role(controller, self.role), controller)

    def _values(self, evaluation: Evaluation, controller: Controller) -> tuple[list[float], dict]:
        attrs = trial_attributes(evaluation, controller, self.role)
        attrs[CONSTRAINT_ATTR] = constraint_value(evaluation)
        attrs[SIMULATED_RUNS] = evaluation.simulated_runs
        if self.names[0] in OBJECTIVE_SETS:
            attrs[WORST_MODELS] = list(worst_models(evaluation, self.names[0])[:8])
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
            attrs = {STOPPED: result.reason, SIMULATED_RUNS: result.simulated_runs}
            if result.ranking is not None:
                attrs[RANKED_AS] = result.ranking
            return Outcome(None, attrs, result, None, started, datetime.datetime.now())
        values, attrs = self._values(result, controller)
        if values is None:  # no V: kept as a result, infeasible, with the reason
            diverged = [r.spec.model.name for r in result.runs if r.measures is None and r.spec.scored]
            stopped = Stopped(math.inf, math.inf, len(result.runs), len(result.runs), diverged,
                              simulated_runs=result.simulated_runs)
            attrs[STOPPED] = stopped.reason
            return Outcome(None, attrs, stopped, None, started, datetime.datetime.now())
        profile = result.profile if result.feasible else None
        return Outcome(values, attrs, None, profile, started, datetime.datetime.now(),
                       result.feasible)

    def commit(self, outcome: Outcome) -> None:
        """Take an evaluated trial's outcome in: a better feasible value is the new incumbent."""
        if outcome.feasible and (self.incumbent is None or outcome.values[0] < self.incumbent):
            self.incumbent = outcome.values[0]
            self.first = tuple(outcome.attrs.get(WORST_MODELS, ()))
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
        attrs[SOURCE] = trial.user_attrs.get(SOURCE, "sampled")
        # Feasible when <= 0; TPE and NSGA-II prefer feasible trials. Written as
        # Optuna's own constraints_func handling writes it (no public setter of the list form).
        _set_attrs(trial, attrs, constraint_attrs(attrs[CONSTRAINT_ATTR]))
        return values[0] if len(values) == 1 else values

    def finished_trial(self, params: dict[str, float], outcome: Outcome | None = None
                       ) -> FrozenTrial:
        """One sample as a finished trial, for :func:`tuner.search.optimize_in_memory`: its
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
            attrs[SOURCE] = "sampled"
            trial = optuna.trial.create_trial(
                values=values, user_attrs=attrs,
                system_attrs=constraint_attrs(attrs[CONSTRAINT_ATTR]), **common)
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

