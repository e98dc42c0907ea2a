"""Warm starts of the cascaded structures from designs of other families (issue 21, item 2).

:func:`fit_structure` fits a ``pid+<section>+..`` structure's parameters to
a discrete controller's frequency response: least squares on the log
magnitude and the phase over a log grid of frequencies up to just below
Nyquist, in the structure's log-parameter space, bounded by the study's
ranges (``scipy.optimize.least_squares``). :func:`hinf_start` fits it to the
balanced-truncated H-infinity design of :mod:`objectives.hinf`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize

from objectives import benchmark as bm
from objectives.controller import Controller, from_dict
from objectives.hinf import HinfDesign, hinf_realization
from objectives.models import NOMINAL
from tuner.spaces import PIDSectionsStructure, SpaceError, Structure

#: The fit's frequencies [Hz]: 0.1 Hz to 95 % of Nyquist, log-spaced.
FIT_HZ = np.geomspace(0.1, 0.95 * 0.5 / bm.SAMPLE_TIME, 100)
#: Random restarts of the fit beside the one from the reference PID's point.
RESTARTS = 2


def frequency_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: float,
                       hz: np.ndarray = FIT_HZ) -> np.ndarray:
    """``C (zI - A)^-1 B + D`` at ``z = exp(j 2 pi hz Ts)`` (one input, one output)."""
    z = np.exp(2j * np.pi * np.asarray(hz) * bm.SAMPLE_TIME)
    if A.size == 0:
        return np.full(z.shape, complex(D))
    resolvent = z[:, None, None] * np.eye(A.shape[0]) - A[None]
    x = np.linalg.solve(resolvent, np.broadcast_to(np.ravel(B), (len(z), A.shape[0]))[..., None])
    return (x[..., 0] @ np.ravel(C)) + D


def response_error(response: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per frequency, ``[log|r| - log|t|, angle(r / t)]`` (natural log and
    radians, the phase difference wrapped to (-pi, pi])."""
    ratio = response / target
    return np.concatenate([np.log(np.abs(ratio)), np.angle(ratio)])


@dataclass(frozen=True)
class Fit:
    """A fitted point of a structure.

    Attributes
    ----------
    params : dict
        The structure's parameters, inside the study's space.
    controller : Controller
        ``structure.controller(params, space)``.
    rms : float
        RMS of :func:`response_error` over :data:`FIT_HZ` (log units and radians).
    """

    params: dict[str, float]
    controller: Controller
    rms: float


def fit_structure(structure: Structure, space: dict[str, Any],
                  target: tuple[np.ndarray, np.ndarray, np.ndarray, float],
                  seed: int = 0) -> Fit:
    """The parameters of ``structure`` whose controller's frequency response
    is closest to ``target``'s ``(A, B, C, D)``.

    Starts from the reference PID's point of the structure (its sections at
    their identity) and from ``RESTARTS`` points drawn log-uniformly in the
    space (``seed``), and keeps the best.

    Raises
    ------
    SpaceError
        If ``structure`` is not a ``pid+<section>+..`` structure.
    """
    require_cascaded(structure)
    distributions = structure.distributions(space)
    names = list(distributions)
    low = np.array([math.log(distributions[n].low) for n in names])   # type: ignore[attr-defined]
    high = np.array([math.log(distributions[n].high) for n in names])  # type: ignore[attr-defined]
    wanted = frequency_response(*target)

    def params_at(x: np.ndarray) -> dict[str, float]:
        return {n: float(np.exp(np.clip(v, lo, hi))) for n, v, lo, hi in zip(names, x, low, high)}

    def residuals(x: np.ndarray) -> np.ndarray:
        A, B, C, D = structure.controller(params_at(x), space).realization()
        return response_error(frequency_response(A, B, C, float(np.ravel(D)[0])), wanted)

    reference = structure.params_of(_reference_pid(), space) or {}
    middle = (low + high) / 2
    first = np.array([math.log(reference[n]) if n in reference else m for n, m in zip(names, middle)])
    rng = np.random.default_rng(seed)
    starts = [np.clip(first, low, high), *(rng.uniform(low, high) for _ in range(RESTARTS))]
    best = None
    for x0 in starts:
        result = scipy.optimize.least_squares(residuals, x0, bounds=(low, high), x_scale=1.0,
                                              max_nfev=100 * len(names))
        if best is None or result.cost < best.cost:
            best = result
    assert best is not None
    params = params_at(best.x)
    rms = float(np.sqrt(2 * best.cost / (2 * len(FIT_HZ))))
    return Fit(params, structure.controller(params, space), rms)


def require_cascaded(structure: Structure) -> None:
    """Raise SpaceError (field ``structure``) unless ``structure`` is a
    ``pid+<section>+..`` structure, the only family fitted."""
    if not isinstance(structure, PIDSectionsStructure):
        raise SpaceError("structure", f"structure '{structure.name}' is not a cascaded "
                                      "pid+<section>+.. structure (e.g. pid+notch+lead)")


def _reference_pid() -> Controller:
    return from_dict({**bm.REFERENCE_PID, "Ts": bm.SAMPLE_TIME})  # type: ignore[return-value]


def hinf_start(structure: Structure, space: dict[str, Any], design: HinfDesign = HinfDesign(),
               order: int | None = None, parameters: tuple[float, ...] = NOMINAL.parameters
               ) -> tuple[Fit, tuple[np.ndarray, np.ndarray, np.ndarray, float]]:
    """The fit of ``structure`` to the H-infinity design (on the plant of
    ``parameters``) reduced to ``order`` states (default: the structure's
    order), and that reduced controller's discrete ``(A, B, C, D)``. Raises
    SpaceError for a structure that is not cascaded, ValueError if the
    synthesis fails."""
    require_cascaded(structure)   # before the synthesis
    target = hinf_realization(order or structure.order, design, parameters)
    return fit_structure(structure, space, target), target
