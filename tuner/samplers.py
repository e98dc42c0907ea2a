"""The samplers a study file can name, as one table.

Each entry makes an Optuna sampler from the study's settings and a warm
start (the parameters of the best stored or enqueued trial). The study
file's allowed names, the CLI help and the error messages derive from
:data:`SAMPLERS`.

Why these defaults (measured on the shipped studies, see README *Search
progress*): CMA-ES started at the reference PID, embedded in the structure,
with a small step finds the basin next to it fastest; TPE is kept for
small spaces and multi-objective studies, GP for short expensive studies
(its cost grows with the number of trials), NSGA-II for Pareto studies.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

__all__ = ["SamplerKind", "SAMPLERS", "make_sampler", "sampler_help"]


@dataclass(frozen=True)
class SamplerKind:
    """One sampler a study file can name.

    Attributes
    ----------
    name : str
        The study file's ``sampler`` value.
    description : str
        One line for help texts.
    penalized : bool
        Whether it sees a penalized objective for infeasible trials because
        it takes no trial constraint (``Trial.set_constraint``).
    multi_objective : bool
        Whether it handles several objectives.
    learns_from_pruned : bool
        Whether it ranks trials stopped early by their lower bound; early
        stopping is on by default only for these (TPE, measured, learns
        nothing from stopped trials and stalls).
    factory : callable
        ``factory(seed, x0, sigma0) -> BaseSampler``; ``x0`` is the warm
        start (parameter name -> value) or None.
    """

    name: str
    description: str
    penalized: bool
    multi_objective: bool
    learns_from_pruned: bool
    factory: Callable[[int | None, dict[str, Any] | None, float | None], optuna.samplers.BaseSampler]


class _CmaEsSampler(optuna.samplers.CmaEsSampler):
    """Optuna's CMA-ES, reading trials stopped early without deep copies.

    With ``consider_pruned_trials`` Optuna deep-copies every pruned trial at
    every sample, to give the copy its last intermediate value: quadratic in
    the number of trials (measured: 80 % of the run time after 250 trials of
    ``c2_best``). A shallow copy with its own value is enough, since
    sampling only reads trials.
    """

    def _get_trials(self, study: optuna.Study) -> list[FrozenTrial]:
        trials = []
        for t in study._get_trials(deepcopy=False, use_cache=True):
            if t.state == TrialState.COMPLETE:
                trials.append(t)
            elif t.state == TrialState.PRUNED and t.intermediate_values:
                _, value = max(t.intermediate_values.items())
                if value is not None:
                    ranked = copy.copy(t)
                    ranked.value = value  # a new list in the copy; t keeps its own
                    trials.append(ranked)
        return trials


def _cmaes(seed, x0, sigma0):
    with warnings.catch_warnings():
        # consider_pruned_trials is flagged experimental: it lets CMA-ES rank
        # the trials stopped early by their lower bound.
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return _CmaEsSampler(x0=x0, sigma0=sigma0, seed=seed, consider_pruned_trials=True,
                             warn_independent_sampling=False)


def _gp(seed, x0, sigma0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.GPSampler(seed=seed, warn_independent_sampling=False)


SAMPLERS: dict[str, SamplerKind] = {kind.name: kind for kind in (
    SamplerKind("cmaes", "CMA-ES, warm-started at the best stored or enqueued trial, "
                         "step sigma0 a fraction of each range", True, False, True, _cmaes),
    SamplerKind("tpe", "multivariate TPE with the constant liar", False, True, False,
                lambda seed, x0, sigma0: optuna.samplers.TPESampler(
                    seed=seed, multivariate=True, constant_liar=True,
                    warn_independent_sampling=False)),
    SamplerKind("gp", "Gaussian-process Bayesian optimization, slow past ~1000 trials",
                False, True, False, _gp),
    SamplerKind("nsga2", "NSGA-II, for Pareto studies", False, True, False,
                lambda seed, x0, sigma0: optuna.samplers.NSGAIISampler(seed=seed)),
    SamplerKind("random", "uniform random search, a baseline", False, True, False,
                lambda seed, x0, sigma0: optuna.samplers.RandomSampler(seed=seed)),
)}


def sampler_help() -> str:
    """``name (what it is)`` for every sampler, one line."""
    return "; ".join(f"{k.name}: {k.description}" for k in SAMPLERS.values())


def make_sampler(name: str, seed: int | None = None, x0: dict[str, Any] | None = None,
                 sigma0: float | None = None) -> optuna.samplers.BaseSampler:
    """The sampler called ``name`` (see :data:`SAMPLERS`)."""
    return SAMPLERS[name].factory(seed, x0, sigma0)
