"""How channels, sets, criteria, margins and stability are named on the figures and tables."""

from __future__ import annotations

import math

from objectives import benchmark as bm
from objectives.linear_analysis import AnyController, LoopAnalysis, Margins, decibels
from objectives.sensors import SensorView

__all__ = ["CHANNELS", "SET_TITLES", "axis_label", "channel_names", "controller_name",
           "gain_margins_text", "stability_text"]


#: How each sensor channel is shown, from its registered :class:`Sensor`: subscript of
#: its part and loop gain (C_m, L_m), the plant output it measures, and the unit of its
#: part's gain (e -> u).
CHANNELS: SensorView[tuple[str, str, str]] = SensorView(
    lambda sensor: (sensor.symbol, sensor.label, sensor.gain_unit))
#: How the time-response figures name each set's run.
SET_TITLES = {"nom": "Mnom", "M1": "the worst model of M1", "M2": "the worst model of M2"}


def controller_name(controller: AnyController, fallback: str) -> str:
    """The ``name`` a controller file gives, else ``fallback``."""
    name = controller.spec.get("name")
    return str(name) if isinstance(name, str) and name.strip() else fallback


def axis_label(name: str) -> str:
    """``value_V1`` -> ``V1``; measures get their unit."""
    name = name.removeprefix("value_")
    unit = bm.MEASURE_UNITS.get(name)
    return f"{name} [{unit}]" if unit else name


def gain_margins_text(m: Margins, at: bool = True) -> str:
    """The lower and upper gain margins, e.g. ``"GM lower 0.476 (-6.4 dB) at 26.4 Hz,
    upper 2.63 (8.4 dB) at 94.7 Hz"`` (``at=False``: without the frequencies)."""
    parts = []
    for name, gain in (("lower", m.lower_gain), ("upper", m.upper_gain)):
        if not math.isfinite(gain):
            parts.append(f"{name} none" if name == "lower" else f"{name} ∞")
            continue
        where = f" at {m.all_gain_hz[m.all_gains.index(gain)]:.1f} Hz" if at else ""
        parts.append(f"{name} {gain:.3g} ({decibels(gain):+.1f} dB){where}")
    return "GM " + ", ".join(parts)


def stability_text(loop: LoopAnalysis) -> str:
    """``"stable"``, ``"conditionally stable"`` or ``"CLOSED LOOP UNSTABLE"``."""
    if not loop.stable:
        return "CLOSED LOOP UNSTABLE"
    return "conditionally stable" if loop.conditionally_stable else "stable"


def channel_names(analysis: LoopAnalysis) -> str:
    """``"L = L_m + L_a"`` for a multi-sensor loop, ``""`` for a motor-only one."""
    if not analysis.channels:
        return ""
    return "L = " + " + ".join(f"L_{CHANNELS[n][0]}" for n in analysis.channels)
