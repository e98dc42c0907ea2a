"""Making the samplers a study file names: :func:`make_sampler`.

Each sampler of the table :data:`tuner.sampler_kinds.SAMPLERS` is made here
(:data:`FACTORIES`) as an Optuna sampler, from the study's settings and a
warm start (the parameters of the best stored or enqueued trial); CMA-ES is
this module's :class:`WarmStartCmaEs`. The table itself (names,
descriptions, what each sampler takes) needs no Optuna, so that reading a
study file does not import it; it is imported here too.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import optuna
from optuna.trial import TrialState

from tuner.records import FEASIBLE
from tuner.sampler_kinds import RESTARTS, SAMPLERS, SamplerKind, sampler_help

__all__ = ["BASINS", "FACTORIES", "RESTARTS", "SamplerKind", "SAMPLERS", "WarmStartCmaEs", "make_sampler",
           "sampler_help"]


#: How many of the best distinct run ends ``restart="basins"`` restarts local runs at.
BASINS = 3


class WarmStartCmaEs(optuna.samplers.BaseSampler):
    """CMA-ES (the ``cmaes`` package) from a warm start, with restarts.

    Each parameter is searched on [0, 1] over its range (log ranges on a log
    scale). The search starts at ``x0`` (the best stored trial or the
    enqueued controller) with step ``sigma0`` and ``population`` samples a
    generation (default cmaes' 4 + 3 ln n). A trial stopped early counts
    with its lower bound (above the incumbent, so it ranks as it should).
    When a generation's spread has collapsed or ``patience`` generations
    pass without a better value in the current run, CMA-ES restarts:

    * ``restart="best"``: at the best point seen, with ``sigma0`` again and
      its population times ``population_growth`` (IPOP). The best designs
      sit on the feasible set's boundary, where CMA-ES converges to a point
      and stalls; a wider population samples more around it (measured on
      C1 from C2's best: 68.765 to 67.446 after three restarts).
    * ``restart="start"``: a new, independent run from ``x0`` with a new
      seed and the first population. Its trials are stopped early only
      above the run's own best (:attr:`threshold`), so it ranks its trials
      as the first run did; the study keeps the best of all runs. Measured
      on ``c2_best`` (population 48): IPOP restarts at the best seldom
      improved a converged run, while runs from the start with other seeds
      end in other basins (94.15, 94.18, 95.12; docs/measurements/cmaes-settings.md).
    * ``restart="basins"``: BIPOP-style, runs of two kinds in turn, each
      kind given about half of the trials. An exploring run is a run from
      the start, as ``"start"``'s. A local run starts at one of the
      :data:`BASINS` best distinct run ends (the best point of a finished
      run; two ends closer than ``sigma0`` are one basin), with a step of
      ``sigma0 * 10**(-2u)``, ``u`` uniform on [0, 1], and cmaes' default
      population: it refines a basin an exploring run found, at the cost
      of a few hundred trials, where an IPOP restart at the best spends
      thousands. Trials are stopped early above the run's own best, the
      basin's value for a local run.

    Why not Optuna's ``CmaEsSampler``: it re-reads, and with pruned trials
    deep-copies, every trial at every sample and stores its state in the
    storage: its cost per trial grew past the evaluation's (80 % of the run
    time after 250 trials), and its restarts begin again at ``x0``. This
    sampler keeps its state in memory; a new run starts afresh at the best
    stored trial.
    """

    def __init__(self, distributions: dict[str, optuna.distributions.BaseDistribution],
                 x0: dict[str, float] | None, sigma0: float, seed: int | None = None,
                 population: int | None = None, restart: str = "best", patience: int = 15,
                 population_growth: float = 2.0, max_population: int = 200):
        if restart not in RESTARTS:
            raise ValueError(f"unknown restart {restart!r} (use {', '.join(RESTARTS)})")
        self._restart = restart
        self._names = [n for n, d in distributions.items()
                       if isinstance(d, optuna.distributions.FloatDistribution)]
        self._distributions = distributions
        self._sigma0 = sigma0
        self._patience = patience
        self._growth = population_growth
        self._max_population = max(max_population, population or 0)
        self._population = population  # None: cmaes' default, 4 + 3 ln(n)
        self._rng = np.random.default_rng(seed)
        self._independent = optuna.samplers.RandomSampler(seed=seed)
        mean = (self._to_unit(x0) if x0 is not None and all(n in x0 for n in self._names)
                else np.full(len(self._names), 0.5))
        self._best: tuple[float, np.ndarray] = (math.inf, mean)
        self._start_point = mean
        self._start_value = math.inf     # the objective at x0, once told
        self._run_best = math.inf        # the best feasible value of the current run
        self._run_best_x = mean          # and its point
        self._ends: list[tuple[float, np.ndarray]] = []   # finished runs' bests ("basins")
        self._local = False              # the current run is a local one ("basins")
        self._trials = {False: 0, True: 0}   # points told, exploring and local runs
        self.restarts = 0
        self._start(mean)

    # --- the unit cube ---
    def _to_unit(self, params: dict[str, float]) -> np.ndarray:
        x = []
        for name in self._names:
            d = self._distributions[name]
            low, high, value = d.low, d.high, params[name]
            if d.log:
                low, high, value = math.log(low), math.log(high), math.log(value)
            x.append((value - low) / (high - low))
        return np.clip(np.array(x), 0.0, 1.0)

    def _from_unit(self, x: np.ndarray) -> dict[str, float]:
        params = {}
        for name, u in zip(self._names, np.clip(x, 0.0, 1.0)):
            d = self._distributions[name]
            if d.log:
                value = math.exp(math.log(d.low) + u * (math.log(d.high) - math.log(d.low)))
            else:
                value = d.low + u * (d.high - d.low)
            params[name] = float(min(max(value, d.low), d.high))
        return params

    def _start(self, mean: np.ndarray, sigma: float | None = None, local: bool = False) -> None:
        """A new CMA-ES run at ``mean``: step ``sigma`` (default ``sigma0``),
        the study's population, or cmaes' default for a ``local`` run."""
        bounds = np.tile([0.0, 1.0], (len(self._names), 1))
        import cmaes

        self._cma = cmaes.CMA(mean=mean, sigma=self._sigma0 if sigma is None else sigma,
                              bounds=bounds, seed=int(self._rng.integers(1, 2**31 - 2)),
                              population_size=None if local else self._population)
        if not local:
            self._population = self._cma.population_size
        self._local = local
        self._told: list[tuple[np.ndarray, float]] = []
        self._stalled = 0
        self._generation_best = self._run_best

    @property
    def threshold(self) -> float | None:
        """The value above which a trial of the current run may be stopped
        early (its run's best), or None for the study's incumbent: a run
        from the start ranks its trials by their values, not by bounds
        above a better run's best."""
        if self._restart in ("start", "basins") and math.isfinite(self._run_best):
            return self._run_best
        return None

    def incumbent(self, params: dict[str, float], value: float) -> None:
        """Know ``params`` (a feasible stored trial of objective ``value``) as a
        point restarts may go to, without counting it in a generation: a
        sampler created at the best stored trial would otherwise restart at
        its own best sample, which may be worse."""
        if all(n in params for n in self._names):
            self._feasible(self._to_unit(params), value)

    def _feasible(self, x: np.ndarray, value: float) -> None:
        """Count a feasible point: the best (restarts at the best go there), the
        run's best, and the start's value (a run from the start begins there)."""
        if value < self._best[0]:
            self._best = (value, x)
        if value < self._run_best:
            self._run_best, self._run_best_x = value, x
        if np.array_equal(x, self._start_point):
            self._start_value = min(self._start_value, value)

    # --- ask and tell, for a loop without Optuna trials ---
    def ask(self) -> dict[str, float]:
        """The next point to evaluate (for a loop that runs without Optuna trials)."""
        return self._from_unit(self._cma.ask())

    def asks_left(self) -> int:
        """Points that may be asked before the next tells: the rest of the
        generation (its last tell updates the distribution, maybe restarts)."""
        return self._cma.population_size - len(self._told)

    def tell(self, params: dict[str, float], value: float, feasible: bool) -> None:
        """The ranking value of an evaluated point: its objective, the penalized
        one if infeasible, or the lower bound of a trial stopped early."""
        if not all(n in params for n in self._names) or not math.isfinite(value):
            return
        # The point as it ran, so that enqueued trials count too.
        x = self._to_unit(params)
        if feasible:
            self._feasible(x, value)
        self._told.append((x, value))
        self._trials[self._local] += 1
        if len(self._told) < self._cma.population_size:
            return
        self._cma.tell(self._told)
        self._told = []
        improved = self._run_best < self._generation_best - 1e-9 * abs(self._generation_best)
        self._stalled = 0 if improved else self._stalled + 1
        self._generation_best = self._run_best
        if not (self._cma.should_stop() or self._stalled >= self._patience):
            return
        self.restarts += 1
        log = logging.getLogger("tuner.run")
        if self._restart == "start":
            log.info("cmaes: restart %d from the start, a new run (population %d), after %d "
                     "generations without improvement; best of this run %.4f, of all %.4f",
                     self.restarts, self._population, self._stalled, self._run_best, self._best[0])
            self._run_best = self._start_value
            self._start(self._start_point)
            return
        if self._restart == "basins":
            self._restart_basins(log)
            return
        # IPOP: each restart samples more widely around the best.
        self._population = min(int(self._population * self._growth), self._max_population)
        log.info("cmaes: restart %d at the best point (value %.4f) after %d generations "
                 "without improvement, population %d", self.restarts, self._best[0],
                 self._stalled, self._population)
        self._run_best = self._best[0]
        self._start(self._best[1])

    def basins(self) -> list[tuple[float, np.ndarray]]:
        """The :data:`BASINS` best distinct ends of the finished runs, best
        first: an end within ``sigma0`` (unit-cube distance) of a better one
        is the same basin."""
        distinct: list[tuple[float, np.ndarray]] = []
        for value, x in sorted(self._ends, key=lambda end: end[0]):
            if all(np.linalg.norm(x - y) > self._sigma0 for _, y in distinct):
                distinct.append((value, x))
        return distinct[:BASINS]

    def _restart_basins(self, log: logging.Logger) -> None:
        if math.isfinite(self._run_best):
            self._ends.append((self._run_best, self._run_best_x))
        basins = self.basins()
        if basins and self._trials[True] < self._trials[False]:
            value, x = basins[int(self._rng.integers(len(basins)))]
            sigma = self._sigma0 * 10.0 ** (-2.0 * self._rng.random())
            log.info("cmaes: restart %d, a local run at a basin of value %.4f (%d known), step "
                     "%.4f; best of all %.4f", self.restarts, value, len(basins), sigma,
                     self._best[0])
            self._run_best, self._run_best_x = value, x
            self._start(x, sigma, local=True)
            return
        log.info("cmaes: restart %d from the start, an exploring run (population %d); best of "
                 "all %.4f", self.restarts, self._population, self._best[0])
        self._run_best, self._run_best_x = self._start_value, self._start_point
        self._start(self._start_point)

    # --- Optuna's sampler interface ---
    def infer_relative_search_space(self, study, trial):
        return {n: self._distributions[n] for n in self._names}

    def sample_relative(self, study, trial, search_space):
        return self.ask() if search_space else {}

    def sample_independent(self, study, trial, param_name, param_distribution):
        return self._independent.sample_independent(study, trial, param_name, param_distribution)

    def after_trial(self, study, trial, state, values):
        if state == TrialState.COMPLETE:
            value = values[0]
        elif state == TrialState.PRUNED and trial.intermediate_values:
            value = trial.intermediate_values[max(trial.intermediate_values)]
        else:
            return  # failed: its sample is lost, the next one replaces it
        # The tuner's feasible attribute where it is set.
        self.tell(trial.params, value, trial.user_attrs.get(FEASIBLE, state == TrialState.COMPLETE))


def _cmaes(distributions, seed, x0, sigma0, population, restart):
    return WarmStartCmaEs(distributions, x0, sigma0, seed, population, restart)


def _gp(distributions, seed, x0, sigma0, population, restart):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.GPSampler(seed=seed, warn_independent_sampling=False)


#: How each sampler of :data:`SAMPLERS` is made: ``factory(distributions, seed,
#: x0, sigma0, population, restart) -> BaseSampler``; ``x0`` is the warm start
#: (parameter name -> value) or None; ``sigma0``, ``population`` and
#: ``restart`` are CMA-ES's settings.
FACTORIES: dict[str, Callable[[dict, int | None, dict[str, Any] | None, float | None, int | None, str],
                              optuna.samplers.BaseSampler]] = {
    "cmaes": _cmaes,
    "tpe": lambda distributions, seed, x0, sigma0, population, restart: optuna.samplers.TPESampler(
        seed=seed, multivariate=True, constant_liar=True),
    "gp": _gp,
    "nsga2": lambda distributions, seed, x0, sigma0, population, restart: optuna.samplers.NSGAIISampler(seed=seed),
    "random": lambda distributions, seed, x0, sigma0, population, restart: optuna.samplers.RandomSampler(seed=seed),
}
if set(FACTORIES) != set(SAMPLERS):
    raise ImportError(f"tuner.samplers makes {sorted(FACTORIES)}, the table names {sorted(SAMPLERS)}")


def make_sampler(name: str, distributions: dict[str, optuna.distributions.BaseDistribution],
                 seed: int | None = None, x0: dict[str, Any] | None = None,
                 sigma0: float = 0.04, population: int | None = None, restart: str = "best"
                 ) -> optuna.samplers.BaseSampler:
    """The sampler called ``name`` (see :data:`SAMPLERS`) for a search over
    ``distributions``, warm-started at ``x0`` where it takes a start."""
    return FACTORIES[name](distributions, seed, x0, sigma0, population, restart)
