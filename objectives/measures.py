"""Performance measures of one run (BENCHMARK.md §4, paper §V-E)."""

from __future__ import annotations

import functools
import math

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


#: Relative margin taken off a bound from a partial run: float sums over a
#: prefix may round above the full run's value by an ulp or so.
BOUND_MARGIN = 1e-9


class RunningMeasures:
    """Lower bounds of the 15 measures from the samples of a run simulated so far.

    Fed in time order (:meth:`update`), it keeps each window's extrema, the
    torque's maximum and partial sum of squares: a peak-to-peak or maximum over
    a prefix is at most the whole run's, T_RMS's partial sum over the full
    length too, and a settling time is exact once its window has ended (0
    before). :meth:`bounds` never exceeds :func:`measures` of the whole run.
    """

    _WINDOW_ENDS = tuple(s + bm.WINDOW_SAMPLES for s in bm.WINDOW_STARTS)

    def __init__(self, static_torque: np.ndarray, band_mm: float):
        self.static_torque = static_torque
        self.band_mm = band_mm
        self.done = 0
        n = len(bm.WINDOW_STARTS)
        self._low = [math.inf] * n
        self._high = [-math.inf] * n
        self._settling = [0.0] * bm.SETTLING_WINDOWS
        self._noise = (np.inf, -np.inf)
        self._torque_max = 0.0
        self._squares = 0.0
        self.bounded = True   # so far: finite and |z| < Z_BOUND

    def update(self, tool_position: np.ndarray, torque: np.ndarray, end: int) -> None:
        """Take samples ``done..end`` of the run's arrays (``z`` [m], ``u`` [Nm])."""
        first, self.done = self.done, end
        z, u = tool_position[first:end], torque[first:end]
        # max and min propagate NaN without a warning, and NaN fails every
        # comparison; an infinite torque fails the last two.
        z_high, z_low, u_high, u_low = z.max(), z.min(), u.max(), u.min()
        if not (z_high < bm.Z_BOUND and -z_low < bm.Z_BOUND and u_high < np.inf
                and -u_low < np.inf):
            self.bounded = False
            return
        self._torque_max = max(self._torque_max, float(u_high), float(-u_low))
        deviation = u - self.static_torque[first:end]
        self._squares += float(np.dot(deviation, deviation))
        noise, windows = _overlaps(first, end)
        if noise is not None:
            part = u[noise[0]:noise[1]]
            self._noise = (min(self._noise[0], part.min()), max(self._noise[1], part.max()))
        for i, inside, low_index, high_index, settles in windows:
            if inside:   # the chunk inside the window
                low, high = z_low, z_high
            else:
                part = z[low_index:high_index]
                low, high = part.min(), part.max()
            self._low[i] = min(self._low[i], low)
            self._high[i] = max(self._high[i], high)
            if settles:
                start = bm.WINDOW_STARTS[i]
                self._settling[i] = settling_time(
                    tool_position[start:start + bm.WINDOW_SAMPLES] * 1e3, self.band_mm)

    def bounds(self) -> np.ndarray:
        """The 15 lower bounds, in :data:`~objectives.benchmark.MEASURE_NAMES` order."""
        windows = [(high - low) * 1e3 if high >= low else 0.0
                   for low, high in zip(self._low, self._high)]
        noise = self._noise[1] - self._noise[0] if self._noise[1] >= self._noise[0] else 0.0
        rms = math.sqrt(self._squares / bm.N_SAMPLES)
        return np.array(windows + self._settling + [noise, self._torque_max, rms]) \
            * (1.0 - BOUND_MARGIN)

    def settled(self, window: int) -> bool:
        """Whether settling window ``window`` (0-based) has ended."""
        return self.done >= self._WINDOW_ENDS[window]

    def exact_noise(self) -> float | None:
        """T_NOISE once its window has ended, else None."""
        return self._noise[1] - self._noise[0] if self.done >= bm.NOISE_WINDOW[1] else None

    def exact_settling(self, window: int) -> float | None:
        """Ts of settling window ``window`` (0-based) once it has ended, else None."""
        return float(self._settling[window]) if self.settled(window) else None


@functools.lru_cache(maxsize=1024)
def _overlaps(first: int, end: int) -> tuple[tuple[int, int] | None, tuple[tuple, ...]]:
    """What samples ``first..end`` of a run overlap, as slices of the chunk: the
    noise window's, or None; per measure window it meets ``(window, whole chunk
    inside, low, high, its settling window ends here)``. A staged run's chunks
    go from checkpoint to checkpoint, so these few are worked out once."""
    noise_first, noise_end = bm.NOISE_WINDOW
    noise = ((max(noise_first - first, 0), noise_end - first)
             if first < noise_end and end > noise_first else None)
    windows = []
    for i, start in enumerate(bm.WINDOW_STARTS):
        stop = start + bm.WINDOW_SAMPLES
        if first < stop and end > start:
            windows.append((i, start <= first and end <= stop, max(start - first, 0), stop - first,
                            i < bm.SETTLING_WINDOWS and end >= stop))
    return noise, tuple(windows)
