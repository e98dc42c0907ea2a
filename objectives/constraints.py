"""Feasibility (BENCHMARK.md §6): each violated constraint becomes a :class:`Violation`.

The linear stability check closes the loop around the plant linearized at
each gear slope (k1_low, the mid slope, k1_high), discretized exactly with a
zero-order hold, with the measurement delay as a shift register per sensor.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg

from objectives import benchmark as bm
from objectives.controller import Controller, MultiSensorController
from objectives.plant import linearize, linearize_output
from objectives.sensors import loop_of

GEAR_SLOPES = ("low", "mid", "high")


@dataclass(frozen=True)
class Violation:
    """One violated constraint: what, where, and by how much."""

    constraint: str            # e.g. "Ts2 < 3 s", "T_NOISE < 5 Nm", "spectral radius < 1 (k1_low)"
    model: str                 # "Mnom", "M1[3]", ...
    controller: str            # "C1", "C2" or "C1=C2"
    case: str                  # "regular", "gain x2.5" or "Td = 2 ms"
    value: float | None        # the measured value; None if not finite
    limit: float
    amount: float | None       # how far past the limit; None if not finite

    def to_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        value = "not finite" if self.value is None else f"{self.value:.4g}"
        amount = "" if self.amount is None else f" (by {self.amount:.3g})"
        case = "" if self.case == "regular" else f", {self.case}"
        return f"{self.constraint}: {self.model} with {self.controller}{case}: {value}{amount}"


def violation(constraint: str, model: str, controller: str, case: str,
              value: float, limit: float) -> Violation:
    """A :class:`Violation` with ``amount = value - limit``, non-finite values as None."""
    finite = math.isfinite(value)
    return Violation(constraint, model, controller, case, float(value) if finite else None,
                     float(limit), float(value - limit) if finite else None)


@lru_cache(maxsize=256)
def discrete_plant(parameters: tuple[float, ...], slope: str) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretization (Phi, Gamma) from motor torque to state, at a gear slope."""
    A, B, _, _, _ = linearize(np.array(parameters), slope)
    n = A.shape[0]
    augmented = np.zeros((n + 1, n + 1))
    augmented[:n, :n] = A
    augmented[:n, n] = B[:, 0]
    exponential = scipy.linalg.expm(augmented * bm.SAMPLE_TIME)
    return exponential[:n, :n], exponential[:n, n]


def closed_loop_matrix(parameters: tuple[float, ...], controller: Controller | MultiSensorController,
                       slope: str, gain: float = 1.0,
                       delay_samples: int = bm.DELAY_SAMPLES) -> np.ndarray:
    """Linear discrete closed loop, states ``[x (8), one delay line (d) per sensor, xc]``.

    Each sensor's line takes its plant output linearized at the slope,
    ``y = Cy x + Dy u`` (:func:`objectives.plant.linearize_output`).
    """
    phi, gamma = discrete_plant(parameters, slope)
    A, B, C, D = controller.realization()
    sensors = loop_of(controller.sensors)
    nx, d, nc, k = phi.shape[0], delay_samples, A.shape[0], len(sensors)
    size = nx + k * d + nc
    M = np.zeros((size, size))
    xc = slice(nx + k * d, size)
    measured = [nx + j * d + d - 1 for j in range(k)]   # y_j,k = y_j(k - d)
    # u = gain (Cc xc - sum_j Dc_j y_j)
    M[:nx, :nx] = phi
    M[:nx, xc] = gain * np.outer(gamma, C)
    u_row = np.zeros(size)
    u_row[xc] = gain * C
    for j in range(k):
        M[:nx, measured[j]] = -gain * D[j] * gamma
        u_row[measured[j]] = -gain * D[j]
    for j, sensor in enumerate(sensors):
        first = nx + j * d
        Cy, Dy = linear_output(parameters, sensor.output, slope)
        M[first, :nx] = Cy                                # line_j[0] <- y_j
        if Dy:
            M[first] += Dy * u_row
        M[first + 1:first + d, first:first + d - 1] = np.eye(d - 1)   # shift
    M[xc, xc] = A
    for j in range(k):
        M[xc, measured[j]] = -B[:, j]
    return M


@lru_cache(maxsize=256)
def linear_output(parameters: tuple[float, ...], output: str, slope: str) -> tuple[np.ndarray, float]:
    """``(Cy, Dy)`` of a plant output at a gear slope (the motor angle: ``e_0``, 0)."""
    Cy, Dy, _ = linearize_output(np.array(parameters), output, slope)
    return Cy.ravel(), float(Dy.item())


def spectral_radius_name(slope: str) -> str:
    """The constraint's name in a :class:`Violation`."""
    return f"spectral radius < {bm.SPECTRAL_RADIUS_LIMIT:g} (k1_{slope})"


def spectral_radius(parameters: tuple[float, ...], controller: Controller | MultiSensorController,
                    slope: str, gain: float = 1.0,
                    delay_samples: int = bm.DELAY_SAMPLES) -> float:
    """max |eig| of :func:`closed_loop_matrix` (inf if it has non-finite entries).

    A part of a multi-sensor controller whose output is identically zero
    (``C = 0``, ``D = 0``) is driven by the loop but never acts on it: the
    matrix is block triangular, its eigenvalues those of the loop without
    that part, the part's own and the delay line's zeros. They are computed
    so, which makes a zero tool-acceleration part give the motor-only radius
    exactly.
    """
    radius = 0.0
    if isinstance(controller, MultiSensorController):
        acting = {name: part for name, part in controller.parts.items() if not part.silent}
        if tuple(acting) == ("motor",):
            for part in controller.parts.values():
                if part is not acting["motor"] and part.order:
                    radius = max(radius, _radius(part.A))
            controller = acting["motor"]
    return max(radius, _radius(closed_loop_matrix(parameters, controller, slope, gain,
                                                  delay_samples)))


def _radius(M: np.ndarray) -> float:
    if not np.all(np.isfinite(M)):
        return math.inf
    try:
        radius = float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0
    except np.linalg.LinAlgError:  # e.g. overflow inside LAPACK for absurd gains
        return math.inf
    return radius if math.isfinite(radius) else math.inf


def check_run(*, model: str, controller: str, case: str, bounded: bool, max_abs_z: float,
              limit_cycle_um: float, spectral_radii: dict[str, float],
              measures: dict[str, float] | None = None, settling_limit_s: float | None = None,
              ) -> list[Violation]:
    """Violations of one closed-loop run.

    Stability always: bounded, limit cycle and the linear spectral radius at
    each gear slope. ``measures`` (regular runs only) adds T_NOISE, and
    ``settling_limit_s`` the settling times.
    """
    found = []
    where = (model, controller, case)
    if not bounded:
        found.append(violation(f"bounded (|z| < {bm.Z_BOUND} m, finite)", *where,
                               max_abs_z, bm.Z_BOUND))
    elif limit_cycle_um > bm.LIMIT_CYCLE_LIMIT_UM:
        found.append(violation(f"limit cycle <= {bm.LIMIT_CYCLE_LIMIT_UM:g} um", *where,
                               limit_cycle_um, bm.LIMIT_CYCLE_LIMIT_UM))
    for slope, radius in spectral_radii.items():
        if not radius < bm.SPECTRAL_RADIUS_LIMIT:
            found.append(violation(spectral_radius_name(slope), *where,
                                   radius, bm.SPECTRAL_RADIUS_LIMIT))
    if bounded and measures is not None:
        if not measures["T_NOISE"] < bm.T_NOISE_LIMIT:
            found.append(violation(f"T_NOISE < {bm.T_NOISE_LIMIT:g} Nm", *where,
                                   measures["T_NOISE"], bm.T_NOISE_LIMIT))
        if settling_limit_s is not None:
            for i in range(1, bm.SETTLING_WINDOWS + 1):
                value = measures[f"Ts{i}"]
                if not value < settling_limit_s:
                    found.append(violation(f"Ts{i} < {settling_limit_s:g} s", *where,
                                           value, settling_limit_s))
    return found
