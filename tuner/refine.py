"""Gradient refinement: polish a study's best trials on the smooth surrogate.

For each of K good feasible trials from distinct basins (:func:`best_trials`): L-BFGS-B over the structure's
parameters (log-scaled where the search space is log-uniform, within its
bounds) on :class:`objectives.surrogate.Surrogate`, whose gradient with
respect to the controller's realization is exact (CasADi AD through the
rollouts). The chain rule to the structure's parameters uses central
differences of the cheap parameter-to-realization map. The result is then
re-evaluated with the true piecewise-linear evaluator and kept only if it is
feasible and its true objective is better; it is stored as a new trial of the
same study (``source`` says from which trial), so the dashboard, ``show`` and
``export`` see it. Every failure is one line; the original trial stays.

The objective is the study's own when it has a single cost objective the
surrogate smooths (``V_nom``, ``V1``, ``V2``, ``V_C2``, ``V``; e.g. ``V`` of
``studies/acc_best.toml``), else the role's default (V_nom for C1, V_C2 for
C2). A ``<motor>+acc`` structure's two_sensor controllers are refined through
both channels: the surrogate's gradient is with respect to the parts'
block-diagonal realization (motor angle and tool acceleration inputs), and
the chain rule goes through every parameter of both parts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import optuna
import scipy.optimize
from optuna.distributions import FloatDistribution
from optuna.trial import FrozenTrial, TrialState

from objectives import benchmark as bm
from objectives.controller import AnyController, MultiSensorController
from objectives.evaluate import Evaluator
from tuner.errors import InputError
from tuner.export import load_studies
from tuner.objective import Objective, constraint_attrs
from tuner.records import (
    FEASIBLE,
    N_VIOLATIONS,
    REFINED_FROM,
    SOURCE,
    SURROGATE_AFTER,
    SURROGATE_BEFORE,
    SURROGATE_EVALUATIONS,
    VIOLATION,
)
from tuner.study import LoadedStudy

#: Relative step of the central differences of the parameter-to-realization map.
_STEP = 1e-6
#: Scale of the search variables: a unit step changes log-parameters by this
#: much (about 10 %), so L-BFGS-B's first steps stay near the start.
_SCALE = 0.1
#: The penalty L-BFGS-B gets, as the surrogate value, for a step whose rollout
#: diverged (far above any finite surrogate value), so the line search backs
#: off; never stored. Not the stored stand-in of a diverged design
#: (:data:`tuner.records.DIVERGED_VALUE`).
_DIVERGED_PENALTY = 1e6


def refine_objective(loaded: LoadedStudy, role: str) -> str:
    """The objective refinement minimizes and compares for ``role``: the
    study's, if it has one cost objective the surrogate smooths, else the
    role's default (a measure or several objectives: the default). The
    surrogate smooths every cost of the role (:data:`objectives.benchmark.ROLE_COSTS`)."""
    names = loaded.study.objective_names(role)
    if len(names) == 1 and names[0] in bm.ROLE_COSTS[role]:
        return names[0]
    return bm.DEFAULT_OBJECTIVE[role]


def _form(controller: AnyController) -> str | None:
    """The realization form ("tf" or "ss") to keep across neighbouring
    parameters: the controller's, or its motor part's (the part a structure's
    ``form`` applies to); None where the structure has no choice."""
    if isinstance(controller, MultiSensorController):
        controller = controller.parts["motor"]
    return controller.structure if controller.structure in ("tf", "ss") else None


@dataclass
class Outcome:
    """What refining one trial did."""

    trial: int
    surrogate_before: float
    surrogate_after: float
    true_before: float
    true_after: float | None
    kept: bool
    new_trial: int | None
    message: str

    def line(self, objective: str) -> str:
        after = "-" if self.true_after is None else f"{self.true_after:.4f}"
        return (f"trial {self.trial}: surrogate {self.surrogate_before:.4f} -> "
                f"{self.surrogate_after:.4f}, true {objective} {self.true_before:.4f} -> {after}: "
                f"{self.message}")


class _Problem:
    """The surrogate as a function of scaled structure parameters."""

    def __init__(self, loaded: LoadedStudy, trial: FrozenTrial, surrogate, form: str | None):
        from objectives.surrogate import realization

        self.loaded = loaded
        self.surrogate = surrogate
        self.form = form
        self.realization = realization
        self.names = list(trial.distributions)
        self.log = [isinstance(d, FloatDistribution) and d.log for d in trial.distributions.values()]
        # u = log(p) / scale for log-uniform parameters, p / (scale * width) otherwise
        self.unit = [_SCALE if log else _SCALE * (d.high - d.low)
                     for d, log in zip(trial.distributions.values(), self.log)]
        self.bounds = [(self._to_u(d.low, log, unit), self._to_u(d.high, log, unit))
                       for d, log, unit in zip(trial.distributions.values(), self.log, self.unit)]
        self.evaluations = 0
        self.diverged = 0
        self.best: tuple[float, np.ndarray] | None = None  # L-BFGS-B may end on a worse point
        self.progress = None

    @staticmethod
    def _to_u(p: float, log: bool, unit: float) -> float:
        return (math.log(p) if log else p) / unit

    def params(self, u: np.ndarray) -> dict[str, float]:
        return {n: float(math.exp(x * unit) if log else x * unit)
                for n, x, log, unit in zip(self.names, u, self.log, self.unit)}

    def scaled(self, params: dict[str, float]) -> np.ndarray:
        return np.array([self._to_u(params[n], log, unit)
                         for n, log, unit in zip(self.names, self.log, self.unit)])

    def _show(self, value: float | None) -> None:
        if self.progress is not None:
            best = "-" if self.best is None else f"{self.best[0]:.4f}"
            self.progress.set_postfix_str(f"surrogate {'diverged' if value is None else f'{value:.4f}'}"
                                          f", best {best}", refresh=False)
            self.progress.update(1)

    def controller(self, u: np.ndarray) -> AnyController:
        return self.loaded.structure.controller(self.params(u), self.loaded.space, form=self.form)

    def value_and_gradient(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        self.evaluations += 1
        value, gradient = self.surrogate.value_and_gradient(self.controller(u))
        if not math.isfinite(value) or not np.all(np.isfinite(gradient)):
            if self.evaluations == 1:
                raise FloatingPointError("the surrogate diverged" if not math.isfinite(value)
                                         else "the gradient is not finite")
            self.diverged += 1  # a step too far: a high value makes the line search back off
            self._show(None)
            return _DIVERGED_PENALTY, np.zeros_like(u)
        if self.best is None or value < self.best[0]:
            self.best = (float(value), u.copy())
        self._show(value)
        jacobian = np.empty((gradient.size, u.size))
        for i in range(u.size):
            h = _STEP * max(1.0, abs(u[i]))
            up, down = u.copy(), u.copy()
            up[i] += h
            down[i] -= h
            jacobian[:, i] = (self.realization(self.controller(up))
                              - self.realization(self.controller(down))) / (2 * h)
        return float(value), jacobian.T @ gradient


#: Two trials are in distinct basins when their parameters, each scaled to its
#: (log) range, are at least this far apart (root mean square over parameters).
BASIN_DISTANCE = 0.05


def _unit_point(trial: FrozenTrial) -> np.ndarray:
    """The trial's parameters, each mapped to [0, 1] over its (log) range."""
    point = []
    for name, d in sorted(trial.distributions.items()):
        value, low, high = trial.params[name], d.low, d.high
        if isinstance(d, FloatDistribution) and d.log:
            value, low, high = math.log(value), math.log(low), math.log(high)
        point.append((value - low) / (high - low) if high > low else 0.0)
    return np.array(point)


def best_trials(study: optuna.Study, k: int, distance: float = BASIN_DISTANCE) -> list[FrozenTrial]:
    """Up to K feasible complete trials from distinct basins, best first.

    Greedy over the trials sorted by their first objective: a trial is taken
    when it is at least ``distance`` (RMS over the parameters scaled to their
    ranges) from every trial taken, so refinement starts in several basins
    instead of K times in one. Trials added from files without parameters
    are skipped.
    """
    trials = sorted((t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
                     if t.user_attrs.get(FEASIBLE) and t.distributions),
                    key=lambda t: t.values[0])
    chosen: list[tuple[FrozenTrial, np.ndarray]] = []
    for trial in trials:
        point = _unit_point(trial)
        if all(np.sqrt(np.mean((point - p) ** 2)) >= distance for _, p in chosen):
            chosen.append((trial, point))
        if len(chosen) == k:
            break
    return [t for t, _ in chosen]


def refine_trial(loaded: LoadedStudy, study: optuna.Study, trial: FrozenTrial, role: str,
                 surrogate, objective: Objective, max_iterations: int,
                 name: str | None = None) -> Outcome:
    """Refine one trial; store the result as a new trial if it is better.

    ``name`` is the true objective compared (a trial attribute; default
    :func:`refine_objective`), the one ``surrogate`` smooths.
    """
    name = name or refine_objective(loaded, role)
    true_before = trial.user_attrs[name]
    form = _form(loaded.structure.controller(trial.params, loaded.space))
    problem = _Problem(loaded, trial, surrogate, form)
    u0 = np.clip(problem.scaled(trial.params), *np.array(problem.bounds).T)
    nan = float("nan")
    try:
        before, _ = problem.value_and_gradient(u0)
    except FloatingPointError as exc:
        return Outcome(trial.number, nan, nan, true_before, None, False, None,
                       f"kept the original: {exc} at the start")
    from tqdm import tqdm

    problem.progress = tqdm(desc=f"  trial {trial.number}", unit="gradient", leave=False,
                            dynamic_ncols=True)
    try:
        result = scipy.optimize.minimize(problem.value_and_gradient, u0, jac=True,
                                         method="L-BFGS-B", bounds=problem.bounds,
                                         options={"maxiter": max_iterations})
    except Exception as exc:  # noqa: BLE001 - an optimizer failure is a result, not a crash
        return Outcome(trial.number, before, nan, true_before, None, False, None,
                       f"kept the original: L-BFGS-B failed ({type(exc).__name__}: {exc})")
    finally:
        problem.progress.close()
    after, u_best = problem.best
    if problem.diverged:
        print(f"  trial {trial.number}: {problem.diverged} of {problem.evaluations} surrogate "
              "evaluations diverged (steps too far; the line search backed off)")
    if not after < before:
        return Outcome(trial.number, before, after, true_before, None, False, None,
                       f"kept the original: the surrogate did not improve ({result.message})")

    params = problem.params(u_best)
    controller = loaded.structure.controller(params, loaded.space)
    values, attrs = objective.values(controller)
    true_after = attrs.get(name)   # absent if a run diverged
    if not attrs[FEASIBLE]:
        return Outcome(trial.number, before, after, true_before, true_after, False, None,
                       f"kept the original: the refined controller is infeasible "
                       f"({attrs[N_VIOLATIONS]} violations)")
    if true_after is None or not true_after < true_before:
        return Outcome(trial.number, before, after, true_before, true_after, False, None,
                       "kept the original: the true objective did not improve")
    attrs.update({SOURCE: f"refined from trial {trial.number}", REFINED_FROM: trial.number,
                  SURROGATE_BEFORE: before, SURROGATE_AFTER: after,
                  SURROGATE_EVALUATIONS: problem.evaluations})
    study.add_trial(optuna.trial.create_trial(
        params=params, distributions=trial.distributions, values=values, user_attrs=attrs,
        system_attrs=constraint_attrs(attrs[VIOLATION])))
    number = study.get_trials(deepcopy=False)[-1].number
    return Outcome(trial.number, before, after, true_before, true_after, True, number,
                   f"kept as trial {number}")


def refine_study(loaded: LoadedStudy, top: int, max_iterations: int = 30) -> int:
    """Refine the ``top`` best feasible trials of every search of a study file."""
    from objectives.surrogate import Surrogate

    settings = loaded.study
    studies = load_studies(settings.storage_url, settings.name, settings.target)
    storage = settings.open_storage()
    evaluator = Evaluator(n_jobs=settings.n_jobs, models=loaded.models)
    for role, stored in studies.items():
        study = optuna.load_study(study_name=stored.study_name, storage=storage)
        name = refine_objective(loaded, role)
        candidates = best_trials(study, top)
        if not candidates:
            raise InputError(f"{loaded.path}: study '{study.study_name}' has no feasible trial "
                             "with parameters to refine; run it first")
        surrogate = Surrogate(role, name, n_jobs=settings.n_jobs, models=loaded.models)
        objective = Objective(loaded, role, evaluator)
        print(f"{study.study_name}: refining {len(candidates)} trial(s) on the surrogate "
              f"of {name} (L-BFGS-B, at most {max_iterations} iterations each)")
        for trial in candidates:
            started = time.monotonic()
            outcome = refine_trial(loaded, study, trial, role, surrogate, objective,
                                   max_iterations, name)
            print(f"  {outcome.line(name)} ({time.monotonic() - started:.0f} s)", flush=True)
    return 0
