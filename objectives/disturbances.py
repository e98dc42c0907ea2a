"""Load disturbances w and v (BENCHMARK.md §3), per sample; each sensor's noise is
:meth:`objectives.sensors.Sensor.noise`."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from objectives import benchmark as bm


def _boxes(boxes, n_samples: int) -> np.ndarray:
    signal = np.zeros(n_samples)
    for amplitude, first, end in boxes:
        signal[first:end] += amplitude
    return signal


def _chirp(start: int, n_samples: int) -> np.ndarray:
    signal = np.zeros(n_samples)
    tau = np.arange(bm.CHIRP_SAMPLES) * bm.SAMPLE_TIME
    duration = bm.CHIRP_SAMPLES * bm.SAMPLE_TIME
    phase = bm.CHIRP_F0 * tau + (bm.CHIRP_F1 - bm.CHIRP_F0) * tau**2 / (2 * duration)
    signal[start:start + bm.CHIRP_SAMPLES] = bm.CHIRP_AMPLITUDE * np.sin(2 * np.pi * phase)
    return signal


@dataclass(frozen=True)
class Disturbances:
    """Per-sample sequences over the whole run, held constant within a sample."""

    motor_torque: np.ndarray     # w [Nm]
    tool_torque: np.ndarray      # v [Nm]
    static_torque: np.ndarray    # u_static [Nm], the torque holding the static loads


@lru_cache(maxsize=1)
def disturbances() -> Disturbances:
    """The benchmark sequence, the same for every model and candidate."""
    n = bm.N_SAMPLES
    motor = _boxes(bm.MOTOR_BOXES, n) + _chirp(bm.MOTOR_CHIRP_START, n)
    tool = _boxes(bm.TOOL_BOXES, n) + _chirp(bm.TOOL_CHIRP_START, n)
    static = -_boxes((bm.STATIC_TOOL_BOX, bm.STATIC_MOTOR_BOX), n)
    for array in (motor, tool, static):
        array.flags.writeable = False
    return Disturbances(motor, tool, static)
