"""Feasibility (BENCHMARK.md §6): each violated constraint becomes a :class:`Violation`.

The linear stability check closes the loop around the plant linearized at
each gear slope (k1_low, the mid slope, k1_high), discretized exactly with a
zero-order hold, with the measurement delay as a shift register per sensor.
:func:`spectral_radius` computes one radius; :func:`spectral_radii` (one run,
every slope) and :func:`spectral_radii_many` (many runs) the same values, with
the plant's part of the matrices kept per run and one stacked eigenvalue
call per matrix size.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.linalg

from objectives import benchmark as bm
from objectives.controller import AnyController, MultiSensorController
from objectives.plant import Slope, linearize, linearize_output
from objectives.sensors import loop_of

GEAR_SLOPES: tuple[Slope, ...] = ("low", "mid", "high")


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
def discrete_plant(parameters: tuple[float, ...], slope: Slope) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretization (Phi, Gamma) from motor torque to state, at a gear slope."""
    A, B, _, _, _ = linearize(np.array(parameters), slope)
    n = A.shape[0]
    augmented = np.zeros((n + 1, n + 1))
    augmented[:n, :n] = A
    augmented[:n, n] = B[:, 0]
    exponential = scipy.linalg.expm(augmented * bm.SAMPLE_TIME)
    return exponential[:n, :n], exponential[:n, n]


def closed_loop_matrix(parameters: tuple[float, ...], controller: AnyController,
                       slope: Slope, gain: float = 1.0,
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
def linear_output(parameters: tuple[float, ...], output: str, slope: Slope) -> tuple[np.ndarray, float]:
    """``(Cy, Dy)`` of a plant output at a gear slope (the motor angle: ``e_0``, 0)."""
    Cy, Dy, _ = linearize_output(np.array(parameters), output, slope)
    return Cy.ravel(), float(Dy.item())


def spectral_radius_name(slope: str) -> str:
    """The constraint's name in a :class:`Violation`."""
    return f"spectral radius < {bm.SPECTRAL_RADIUS_LIMIT:g} (k1_{slope})"


def spectral_radius(parameters: tuple[float, ...], controller: AnyController,
                    slope: Slope, gain: float = 1.0,
                    delay_samples: int = bm.DELAY_SAMPLES) -> float:
    """max |eig| of :func:`closed_loop_matrix` (inf if it has non-finite entries).

    A part of a multi-sensor controller whose output is identically zero
    (``C = 0``, ``D = 0``) is driven by the loop but never acts on it: the
    matrix is block triangular, its eigenvalues those of the loop without
    that part, the part's own and the delay line's zeros. They are computed
    so, which makes a zero tool-acceleration part give the motor-only radius
    exactly.
    """
    radius, acting = _acting(controller)
    return max(radius, _radius(closed_loop_matrix(parameters, acting, slope, gain,
                                                  delay_samples)))


def spectral_radii(parameters: tuple[float, ...], controller: AnyController,
                   gain: float = 1.0, delay_samples: int = bm.DELAY_SAMPLES) -> dict[str, float]:
    """``{slope: spectral_radius(parameters, controller, slope, gain, delay_samples)}``
    for every slope of :data:`GEAR_SLOPES`, the same values bit for bit.

    The three closed loops are built at once from the run's plant part (kept
    per parameter tuple, loop and delay) and go to one stacked
    ``np.linalg.eigvals`` call.
    """
    return spectral_radii_many([(parameters, gain, delay_samples)], controller)[0]


def spectral_radii_many(cases: Sequence[tuple[tuple[float, ...], float, int]],
                        controller: AnyController) -> list[dict[str, float]]:
    """:func:`spectral_radii` of each ``(parameters, gain, delay_samples)`` in
    ``cases`` (e.g. every run of an evaluation), in order.

    The controller's realization is read once, every matrix of one size is
    filled in one stack and their eigenvalues come from one
    ``np.linalg.eigvals`` call: the values are :func:`spectral_radius`'s
    bit for bit.
    """
    if any(d < 1 for _, _, d in cases):   # no delay line: the plain check
        return [{slope: spectral_radius(p, controller, slope, g, d) for slope in GEAR_SLOPES}
                for p, g, d in cases]
    silent, controller = _acting(controller)
    A, B, C, D = controller.realization()
    batch = _batch(tuple((p, g, int(d)) for p, g, d in cases), controller.sensors, A.shape[0])
    radii = np.empty(len(batch.keys) * len(GEAR_SLOPES))
    for group in batch.groups:
        radii[group.rows] = _stack_radii(group.matrices(A, B, C, D))
    per_case = radii.reshape(len(batch.keys), len(GEAR_SLOPES)).tolist()
    return [{slope: max(silent, r) for slope, r in zip(GEAR_SLOPES, row)} for row in per_case]


def _acting(controller: AnyController
            ) -> tuple[float, AnyController]:
    """``(radius, controller)``: of a multi-sensor controller whose only acting
    part is the motor's, the largest radius of its silent parts and that part
    (see :func:`spectral_radius`); of any other controller, 0 and itself."""
    radius = 0.0
    if isinstance(controller, MultiSensorController):
        acting = {name: part for name, part in controller.parts.items() if not part.silent}
        if tuple(acting) == ("motor",):
            for part in controller.parts.values():
                if part is not acting["motor"] and part.order:
                    radius = max(radius, _radius(part.A))
            controller = acting["motor"]
    return radius, controller


class _PlantPart:
    """What the closed loops of one run (parameters, loop, delay) share at
    every slope: ``[x, delay lines]`` of :func:`closed_loop_matrix`, without
    the controller, stacked over :data:`GEAR_SLOPES`."""

    def __init__(self, parameters: tuple[float, ...], sensors: tuple[str, ...], d: int):
        loop = loop_of(sensors)
        plants = [discrete_plant(parameters, slope) for slope in GEAR_SLOPES]
        nx, k = plants[0][0].shape[0], len(loop)
        self.nx, self.k, self.d = nx, k, d
        self.size = nx + k * d
        self.gamma = np.array([gamma for _, gamma in plants])             # (slopes, nx)
        self.matrix = np.zeros((len(GEAR_SLOPES), self.size, self.size))
        self.matrix[:, :nx, :nx] = [phi for phi, _ in plants]
        self.measured = [nx + j * d + d - 1 for j in range(k)]
        #: (slope index, line_j[0]'s row, Dy) of each output with a direct term.
        self.direct: list[tuple[int, int, float]] = []
        for j, sensor in enumerate(loop):
            first = nx + j * d
            for s, slope in enumerate(GEAR_SLOPES):
                Cy, Dy = linear_output(parameters, sensor.output, slope)
                self.matrix[s, first, :nx] = Cy
                if Dy:
                    self.direct.append((s, first, Dy))
            self.matrix[:, first + 1:first + d, first:first + d - 1] = np.eye(d - 1)


class _Group:
    """The runs of a batch whose matrices have one size: their plant parts
    stacked, and where their radii go in the batch's flat list."""

    def __init__(self, parts: list[_PlantPart], gains: list[float], rows: list[int], nc: int):
        first = parts[0]
        self.nx, self.measured, self.k = first.nx, first.measured, first.k
        self.nc, self.size = nc, first.size + nc
        slopes = len(GEAR_SLOPES)
        self.rows = np.array(rows)
        self.template = np.zeros((len(parts) * slopes, self.size, self.size))
        for i, part in enumerate(parts):
            self.template[i * slopes:(i + 1) * slopes, :first.size, :first.size] = part.matrix
        self.gamma = np.concatenate([part.gamma for part in parts])
        self.gains = np.repeat(np.array(gains, dtype=float), slopes)
        self.direct = [(i * slopes + s, row, Dy) for i, part in enumerate(parts)
                       for s, row, Dy in part.direct]

    def matrices(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray) -> np.ndarray:
        """The closed loops of :func:`closed_loop_matrix`, entry for entry (the
        same products in the same order)."""
        M = self.template.copy()
        nx, gains, gamma = self.nx, self.gains, self.gamma
        xc = slice(self.size - self.nc, self.size)
        # gain * outer(gamma, C)
        np.multiply(np.multiply(gamma[:, :, None], C), gains[:, None, None], out=M[:, :nx, xc])
        for j, column in enumerate(self.measured):
            M[:, :nx, column] = ((-gains) * D[j])[:, None] * gamma   # -gain D_j gamma
            M[:, xc, column] = -B[:, j]
        M[:, xc, xc] = A
        for row, first, Dy in self.direct:
            # line_j[0] <- Cy x + Dy u, u = gain (Cc xc - sum_j Dc_j y_j)
            gain = gains[row]
            u_row = np.zeros(self.size)
            u_row[xc] = gain * C
            for j, column in enumerate(self.measured):
                u_row[column] = -gain * D[j]
            M[row, first] += Dy * u_row
        return M


class _Batch:
    """The groups of one list of runs, for controllers of one loop and order."""

    def __init__(self, keys: tuple, sensors: tuple[str, ...], nc: int):
        self.keys = keys
        slopes = len(GEAR_SLOPES)
        by_size: dict[int, tuple[list, list, list]] = {}
        for i, (parameters, gain, d) in enumerate(keys):
            part = _plant_part(parameters, sensors, d)
            parts, gains, rows = by_size.setdefault(part.size, ([], [], []))
            parts.append(part)
            gains.append(gain)
            rows.extend(range(i * slopes, (i + 1) * slopes))
        self.groups = [_Group(parts, gains, rows, nc) for parts, gains, rows in by_size.values()]


# Kept by the identity of the parameter tuples (the models' own, alive for the
# process), which skips hashing their floats; each entry holds its tuples, so
# an id is never reused while its entry lives. Equal tuples of other identity
# share the plant parts through a dict by value.
_BATCHES: dict[tuple, _Batch] = {}
_PLANT_PARTS: dict[tuple, _PlantPart] = {}
_CACHE_SIZE = 256


def _cached(cache: dict, key: tuple, make: Callable[[], Any]) -> Any:
    """``cache[key]``, made first if missing (the cache cleared when full)."""
    value = cache.get(key)
    if value is None:
        if len(cache) >= _CACHE_SIZE:
            cache.clear()
        value = cache[key] = make()
    return value


def _batch(keys: tuple, sensors: tuple[str, ...], nc: int) -> _Batch:
    identity = (sensors, nc) + tuple((id(p), g, d) for p, g, d in keys)
    return _cached(_BATCHES, identity, lambda: _Batch(keys, sensors, nc))


def _plant_part(parameters: tuple[float, ...], sensors: tuple[str, ...], d: int) -> _PlantPart:
    return _cached(_PLANT_PARTS, (parameters, sensors, d),
                   lambda: _PlantPart(parameters, sensors, d))


def _stack_radii(M: np.ndarray) -> np.ndarray:
    """:func:`_radius` of each matrix of the stack ``M``, with one eigenvalue
    call for the finite ones (LAPACK's result per matrix is the same as alone)."""
    radii = np.full(len(M), math.inf)
    finite = np.isfinite(M).all(axis=(1, 2))
    if not M[0].size:
        radii[:] = 0.0
        return radii
    if np.any(finite):
        chosen = M if finite.all() else M[finite]
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                found = np.max(np.abs(np.linalg.eigvals(chosen)), axis=-1)
        except np.linalg.LinAlgError:   # one matrix failed: each on its own
            found = np.array([_radius(m) for m in chosen])
        radii[finite] = np.where(np.isfinite(found), found, math.inf)
    return radii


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
    found += radius_violations(model, controller, case, spectral_radii)
    if bounded and measures is not None:
        found += measure_violations(model, controller, case, measures, settling_limit_s)
    return found


def radius_violations(model: str, controller: str, case: str,
                      spectral_radii: dict[str, float]) -> list[Violation]:
    """The linear stability violations of one run's spectral radii (by gear slope)."""
    return [violation(spectral_radius_name(slope), model, controller, case, radius,
                      bm.SPECTRAL_RADIUS_LIMIT)
            for slope, radius in spectral_radii.items() if not radius < bm.SPECTRAL_RADIUS_LIMIT]


def measure_violations(model: str, controller: str, case: str, measures: Mapping[str, float],
                       settling_limit_s: float | None = None) -> list[Violation]:
    """T_NOISE's and (with ``settling_limit_s``) the settling times' violations
    among ``measures``: a bounded regular run's, or those of its measures
    that are final so far (a key left out is not checked)."""
    found = []
    where = (model, controller, case)
    if "T_NOISE" in measures and not measures["T_NOISE"] < bm.T_NOISE_LIMIT:
        found.append(violation(f"T_NOISE < {bm.T_NOISE_LIMIT:g} Nm", *where,
                               measures["T_NOISE"], bm.T_NOISE_LIMIT))
    if settling_limit_s is not None:
        for i in range(1, bm.SETTLING_WINDOWS + 1):
            value = measures.get(f"Ts{i}")
            if value is not None and not value < settling_limit_s:
                found.append(violation(f"Ts{i} < {settling_limit_s:g} s", *where,
                                       value, settling_limit_s))
    return found
