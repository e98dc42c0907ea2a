"""The samplers a study file can name, as one table.

The study file's allowed names, the CLI help and the error messages derive
from :data:`SAMPLERS`; :func:`tuner.samplers.make_sampler` makes each one.
This table needs no Optuna, so that reading a study file (``show``, ``run
--help``) does not import it.

Why these defaults (measured on the shipped studies, see
docs/measurements/cmaes-settings.md): CMA-ES started at the reference PID, embedded in the structure,
with a small step and restarts at the best finds the designs next to it
fastest (on the PID); on the 15 parameters of ``c2_best`` a population four
times cmaes' default and restarts from the start as new runs end lower (a
study file sets ``sigma0``, ``population`` and ``restart``); TPE is kept for
structures that do not contain the PID, GP for short studies (its cost per
trial grows with the trials), NSGA-II for Pareto studies.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

__all__ = ["RESTARTS", "SamplerKind", "SAMPLERS", "sampler_help"]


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
    requires : str or None
        A module it needs beyond the core packages.
    """

    name: str
    description: str
    penalized: bool
    multi_objective: bool
    learns_from_pruned: bool
    requires: str | None = None

    def missing(self) -> str | None:
        """The module it needs and cannot import, or None."""
        if self.requires is None or importlib.util.find_spec(self.requires) is not None:
            return None
        return self.requires


#: Where a stalled CMA-ES restarts (:class:`tuner.samplers.WarmStartCmaEs`).
RESTARTS = ("best", "start", "basins")


SAMPLERS: dict[str, SamplerKind] = {kind.name: kind for kind in (
    SamplerKind("cmaes", "CMA-ES, warm-started at the best stored or enqueued trial, "
                         "step sigma0 a fraction of each range, restarted when it stalls (restart: "
                         "at the best, from the start, or basins: from the start and locally "
                         "at the best few basins in turn)", True, False, True),
    SamplerKind("tpe", "multivariate TPE with the constant liar", False, True, False),
    SamplerKind("gp", "Gaussian-process Bayesian optimization, slow past ~1000 trials, "
                      "needs PyTorch (pip install '.[gp]')",
                False, True, False, requires="torch"),
    SamplerKind("nsga2", "NSGA-II, for Pareto studies", False, True, False),
    SamplerKind("random", "uniform random search, a baseline", False, True, False),
)}


def sampler_help() -> str:
    """``name (what it is)`` for every sampler, one line."""
    return "; ".join(f"{k.name}: {k.description}" for k in SAMPLERS.values())
