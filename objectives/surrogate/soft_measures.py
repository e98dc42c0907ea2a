"""Soft measures: smooth max and peak-to-peak, the soft settling time, and the 15
soft measures and soft limit cycle of one response with their gradients
(the mathematics: ``docs/surrogate.md``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.special

from objectives import benchmark as bm
from objectives.disturbances import disturbances
from objectives.surrogate.settings import SurrogateSettings

__all__ = ["E1_COLUMN", "LIMIT_CYCLE_COLUMN", "SOFT_MEASURE_NAMES", "T_MAX_COLUMN",
           "T_NOISE_COLUMN", "T_RMS_COLUMN", "TS1_COLUMN", "SoftRun", "smooth_max",
           "smooth_ptp", "soft_measures_of", "soft_settling_time"]


#: Names of the per-model soft measures, in the order of their vectors.
SOFT_MEASURE_NAMES: tuple[str, ...] = bm.MEASURE_NAMES + ("limit_cycle_um",)
#: Columns of a soft-measure vector: e1.., Ts1.. (one per window, consecutive),
# T_NOISE, T_MAX, T_RMS and the limit cycle.
E1_COLUMN = SOFT_MEASURE_NAMES.index("e1")
TS1_COLUMN = SOFT_MEASURE_NAMES.index("Ts1")
T_NOISE_COLUMN = SOFT_MEASURE_NAMES.index("T_NOISE")
T_MAX_COLUMN = SOFT_MEASURE_NAMES.index("T_MAX")
T_RMS_COLUMN = SOFT_MEASURE_NAMES.index("T_RMS")
LIMIT_CYCLE_COLUMN = SOFT_MEASURE_NAMES.index("limit_cycle_um")


def smooth_max(x: np.ndarray, temperature: float) -> tuple[float, np.ndarray]:
    """``T log sum exp(x / T)`` and its gradient (the softmax of ``x / T``)."""
    top = float(np.max(x))
    e = np.exp((x - top) / temperature)
    total = e.sum()
    return top + temperature * math.log(total), e / total


def smooth_ptp(x: np.ndarray, temperature: float) -> tuple[float, np.ndarray]:
    """Smooth max minus smooth min of ``x`` and its gradient."""
    high, w_high = smooth_max(x, temperature)
    low, w_low = smooth_max(-x, temperature)
    return high + low, w_high - w_low


def soft_settling_time(window_mm: np.ndarray, band_mm: float, band_temperature_mm: float,
                       time_temperature_s: float,
                       band_offset: float = 0.0) -> tuple[float, np.ndarray]:
    """Soft last exit from the band [s] and its gradient with respect to the window.

    ``smax_Tt(t_k sigma((|z_k - z_f| - band) / Tb))``, ``t_k = (k + 1) Ts``,
    ``z_f`` the mean of the last :data:`~objectives.benchmark.FINAL_VALUE_SAMPLES`.
    Converges to :func:`objectives.measures.settling_time` as both temperatures go to 0.
    """
    F = bm.FINAL_VALUE_SAMPLES
    deviation = window_mm - window_mm[-F:].mean()
    outside = scipy.special.expit((np.abs(deviation) - band_mm) / band_temperature_mm
                                  + band_offset)
    t = np.arange(1, window_mm.size + 1) * bm.SAMPLE_TIME
    value, weights = smooth_max(t * outside, time_temperature_s)
    g = weights * t * outside * (1 - outside) / band_temperature_mm * np.sign(deviation)
    g[-F:] -= g.sum() / F
    return value, g


@dataclass
class SoftRun:
    """Soft measures of one rollout and their gradients with respect to z and u.

    ``values`` follows :data:`SOFT_MEASURE_NAMES`; ``parts[i]`` is a list of
    ``(signal, first, gradient)`` with ``signal`` "z" [per m] or "u" [per Nm].
    Measures whose window lies beyond a short horizon are 0 with no parts.
    """

    values: np.ndarray
    parts: list[list[tuple[str, int, np.ndarray]]] = field(repr=False)
    n: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(SOFT_MEASURE_NAMES, self.values)}

    def backward(self, seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(gz, gu)``: ``sum_i seed_i d(values_i)/d(z, u)``."""
        gz, gu = np.zeros(self.n), np.zeros(self.n)
        for weight, parts in zip(seed, self.parts):
            if weight == 0:
                continue
            for signal, first, g in parts:
                target = gz if signal == "z" else gu
                target[first:first + g.size] += weight * g
        return gz, gu


def soft_measures_of(z: np.ndarray, u: np.ndarray, band_mm: float, settings: SurrogateSettings,
                     limit_cycle_only: bool = False) -> SoftRun:
    """The 15 soft measures and the soft limit cycle of a response (z [m], u [Nm]).

    With ``limit_cycle_only`` (robustness runs) the 15 measures are left at 0.
    """
    s = settings
    n = z.size
    z_mm = z * 1e3
    values = np.zeros(len(SOFT_MEASURE_NAMES))
    parts: list[list] = [[] for _ in SOFT_MEASURE_NAMES]
    first, end = bm.LIMIT_CYCLE_WINDOW
    end = min(end, n)
    if end - first >= 2:
        values[LIMIT_CYCLE_COLUMN], g = smooth_ptp(z[first:end] * 1e6, s.limit_cycle_temperature_um)
        parts[LIMIT_CYCLE_COLUMN].append(("z", first, g * 1e6))
    if limit_cycle_only:
        return SoftRun(values, parts, n)
    for i, first in enumerate(bm.WINDOW_STARTS):
        end = min(first + bm.WINDOW_SAMPLES, n)
        if end - first >= 2:
            j = E1_COLUMN + i
            values[j], g = smooth_ptp(z_mm[first:end], s.window_temperature_mm)
            parts[j].append(("z", first, g * 1e3))
        if i < bm.SETTLING_WINDOWS and end - first > bm.FINAL_VALUE_SAMPLES:
            j = TS1_COLUMN + i
            values[j], g = soft_settling_time(z_mm[first:end], band_mm, s.band_temperature_mm,
                                              s.time_temperature_s, s.band_offset)
            parts[j].append(("z", first, g * 1e3))
    first, end = bm.NOISE_WINDOW
    end = min(end, n)
    if end - first >= 2:
        values[T_NOISE_COLUMN], g = smooth_ptp(u[first:end], s.torque_temperature_nm)
        parts[T_NOISE_COLUMN].append(("u", first, g))
    values[T_MAX_COLUMN], g = smooth_max(np.concatenate([u, -u]), s.torque_temperature_nm)
    parts[T_MAX_COLUMN].append(("u", 0, g[:n] - g[n:]))
    residual = u - disturbances().static_torque[:n]
    values[T_RMS_COLUMN] = math.sqrt(np.mean(residual ** 2))
    if values[T_RMS_COLUMN] > 0:
        parts[T_RMS_COLUMN].append(("u", 0, residual / (n * values[T_RMS_COLUMN])))
    return SoftRun(values, parts, n)
