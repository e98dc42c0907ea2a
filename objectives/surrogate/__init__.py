"""A differentiable surrogate of the benchmark cost, with exact gradients.

Each piecewise part of the true evaluator (:mod:`objectives.evaluate`: the
gear's kinks, maxima, peak-to-peaks, last-exit times, the worst model of a
set) is replaced by a smooth function whose parameter
(:class:`SurrogateSettings`) recovers it in the limit, and the result is
differentiated exactly (reverse-mode AD) with respect to the controller's
realization ``[vec(A), vec(B), C, D]`` (:func:`realization`), through both
channels of a ``two_sensor`` controller. :class:`Surrogate` is the entry
point (``python -m tuner refine``).

The approximations, their limits and the computation are set out in
``docs/surrogate.md``. The parts, one module each:

* :mod:`~objectives.surrogate.settings`: :class:`SurrogateSettings`, the objectives;
* :mod:`~objectives.surrogate.realizations`: the realization vector and its controller;
* :mod:`~objectives.surrogate.smooth_loop`: the smooth sample, its adjoint, :class:`Engine`;
* :mod:`~objectives.surrogate.soft_measures`: the soft measures and their gradients;
* :mod:`~objectives.surrogate.spectral`: the spectral radius and its gradient;
* :mod:`~objectives.surrogate.objective`: :class:`Surrogate`, a role's objective.
"""

from __future__ import annotations

from objectives.surrogate.objective import Surrogate, SurrogateResult
from objectives.surrogate.realizations import (
                                               controller_from_realization,
                                               realization,
                                               realization_blocks,
                                               realization_size,
)
from objectives.surrogate.settings import C2_OBJECTIVES, OBJECTIVES, N, SurrogateSettings
from objectives.surrogate.smooth_loop import N_OUTPUTS, Engine, adjoint_function, engine, step_function
from objectives.surrogate.soft_measures import (
                                               E1_COLUMN,
                                               LIMIT_CYCLE_COLUMN,
                                               SOFT_MEASURE_NAMES,
                                               T_MAX_COLUMN,
                                               T_NOISE_COLUMN,
                                               T_RMS_COLUMN,
                                               TS1_COLUMN,
                                               SoftRun,
                                               smooth_max,
                                               smooth_ptp,
                                               soft_measures_of,
                                               soft_settling_time,
)
from objectives.surrogate.spectral import spectral_radius_and_gradient

__all__ = ["C2_OBJECTIVES", "E1_COLUMN", "LIMIT_CYCLE_COLUMN", "N", "N_OUTPUTS", "OBJECTIVES",
           "SOFT_MEASURE_NAMES", "T_MAX_COLUMN", "T_NOISE_COLUMN", "T_RMS_COLUMN", "TS1_COLUMN",
           "Engine", "SoftRun", "Surrogate", "SurrogateResult", "SurrogateSettings",
           "adjoint_function", "controller_from_realization", "engine", "realization",
           "realization_blocks", "realization_size", "smooth_max", "smooth_ptp",
           "soft_measures_of", "soft_settling_time", "spectral_radius_and_gradient",
           "step_function"]
