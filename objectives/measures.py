"""Performance measures of one run (BENCHMARK.md §4, paper §V-E)."""

from __future__ import annotations

import numpy as np

from objectives import benchmark as bm
from objectives.loop import Response


def is_bounded(response: Response) -> bool:
    """True if the run stayed finite with |z| < Z_BOUND throughout."""
    z, u = response.tool_position, response.torque
    return bool(np.all(np.isfinite(z)) and np.all(np.isfinite(u))
                and np.max(np.abs(z)) < bm.Z_BOUND)


def limit_cycle_um(response: Response) -> float:
    """Peak-to-peak of z over the limit-cycle window (26 s .. 27 s) [um]."""
    first, end = bm.LIMIT_CYCLE_WINDOW
    return float(np.ptp(response.tool_position[first:end]) * 1e6)


def settling_time(window_mm: np.ndarray, band_mm: float) -> float:
    """Time [s] from the window start until |z - z_f| <= band for good.

    ``z_f`` is the mean over the window's last 0.2 s; the result is the time
    just after the last sample outside the band, 0 if none is.
    """
    final = window_mm[-bm.FINAL_VALUE_SAMPLES:].mean()
    outside = np.flatnonzero(np.abs(window_mm - final) > band_mm)
    return 0.0 if outside.size == 0 else (outside[-1] + 1) * bm.SAMPLE_TIME


def measures(response: Response, static_torque: np.ndarray, band_mm: float) -> dict[str, float]:
    """The 15 measures e1..e8 [mm], Ts1..Ts4 [s], T_NOISE, T_MAX, T_RMS [Nm]."""
    z_mm = response.tool_position * 1e3
    u = response.torque
    first = bm.WINDOW_STARTS[0]
    windows = z_mm[first:first + 8 * bm.WINDOW_SAMPLES].reshape(8, bm.WINDOW_SAMPLES)
    result = {f"e{i + 1}": float(np.ptp(w)) for i, w in enumerate(windows)}
    for i in range(bm.SETTLING_WINDOWS):
        result[f"Ts{i + 1}"] = settling_time(windows[i], band_mm)
    noise_first, noise_end = bm.NOISE_WINDOW
    result["T_NOISE"] = float(np.ptp(u[noise_first:noise_end]))
    result["T_MAX"] = float(np.max(np.abs(u)))
    result["T_RMS"] = float(np.sqrt(np.mean((u - static_torque[:u.size]) ** 2)))
    return result
