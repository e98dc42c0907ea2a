"""Controller figures (matplotlib): time responses, Bode, loop gain, plant.

Drawn with matplotlib's object API (:class:`matplotlib.figure.Figure`,
rendered by Agg; no pyplot, no display, no global state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from objectives import benchmark as bm
from objectives.controller import Controller
from objectives.disturbances import disturbances
from objectives.linear_analysis import (
    AnyController,
    LoopAnalysis,
    acceleration_system,
    controller_parts,
    controller_system,
    decibels,
    frequency_grid_hz,
    frequency_response,
)
from objectives.models import Model
from objectives.sensors import get_sensor
from tuner.report.labels import CHANNELS, SET_TITLES, channel_names, gain_margins_text, stability_text
from tuner.report.runs import TimeRun, run_cost

__all__ = ["BODE_RANGE_DB", "CHANNEL_COLOR", "CHANNEL_STYLE", "DPI", "SLOPE_STYLE",
           "WINDOW_SHADES", "channel_figure", "controller_bode_figure", "disturbance_panel",
           "loop_figure", "margin_label", "plant_figure", "register_channel", "save",
           "shade_windows", "time_response_figure", "unregister_channel"]


DPI = 100
SLOPE_STYLE = {"low": dict(color="C1", linestyle="--"), "high": dict(color="C0", linestyle="-")}
WINDOW_SHADES = ("#eef2f7", "#dde4ee")
_LABEL_BOX = dict(boxstyle="round,pad=0.15", facecolor="white", edgecolor="none", alpha=0.85)


def save(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as PNG (no timestamp metadata) and return ``path``."""
    fig.savefig(path, dpi=DPI, metadata={"Software": None})
    return path


def _format_value(value: float, digits: int = 2) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def shade_windows(ax, label: bool) -> None:
    """Shade W1..W8; with ``label``, name them along the top edge."""
    for i, start in enumerate(bm.WINDOW_STARTS):
        t0, t1 = start * bm.SAMPLE_TIME, (start + bm.WINDOW_SAMPLES) * bm.SAMPLE_TIME
        ax.axvspan(t0, t1, color=WINDOW_SHADES[i % 2], zorder=0, linewidth=0)
        if label:
            ax.text((t0 + t1) / 2, 0.975, f"W{i + 1}", transform=ax.get_xaxis_transform(),
                    ha="center", va="top", fontsize=10, fontweight="bold", color="0.25")


# --- 1. Time responses (paper Fig. 8-10) -----------------------------------------


def disturbance_panel(ax, n: int) -> None:
    """The load disturbances of the first ``n`` samples (paper Fig. 8), windows shaded:
    the bottom panel of a time-response figure (its time axis labelled)."""
    d = disturbances()
    t = np.arange(n) * bm.SAMPLE_TIME
    shade_windows(ax, label=False)
    ax.plot(t, d.tool_torque[:n], color="C1", linewidth=0.9, label="v: tool torque")
    ax.plot(t, d.motor_torque[:n], color="C2", linestyle="--", linewidth=0.9,
            label="w: motor torque")
    ax.set_ylabel("disturbance [Nm]")
    ax.set_xlabel("time [s]")
    ax.set_xlim(0, n * bm.SAMPLE_TIME)
    ax.legend(loc="upper right", fontsize=8.5, ncols=2, framealpha=0.9)
    ax.grid(True, alpha=0.4)


def time_response_figure(time_run: TimeRun, path: Path) -> Path:
    """Tool position, motor torque and disturbances of one run, windows and measures marked."""
    run, response = time_run.run, time_run.response
    n = response.tool_position.size
    t = np.arange(n) * bm.SAMPLE_TIME
    z_mm = np.array(response.tool_position, dtype=float) * 1e3
    u = np.array(response.torque, dtype=float)
    diverged_at = None
    with np.errstate(invalid="ignore"):
        outside = np.flatnonzero(~np.isfinite(z_mm) | (np.abs(z_mm) >= bm.Z_BOUND * 1e3))
    if outside.size:
        diverged_at = outside[0]
        z_mm[diverged_at + 1:] = np.nan
        u[diverged_at + 1:] = np.nan
    measures = run.measures
    d = disturbances()

    fig = Figure(figsize=(13, 9), layout="constrained")
    grid = fig.add_gridspec(3, 1, height_ratios=(3.2, 2.0, 1.2))
    ax_z = fig.add_subplot(grid[0])
    ax_u = fig.add_subplot(grid[1], sharex=ax_z)
    ax_d = fig.add_subplot(grid[2], sharex=ax_z)
    model = time_run.model
    what = SET_TITLES[time_run.key]
    if time_run.key == "nom":
        extra = " (diverged)" if measures is None else ""
    else:
        extra = f" ({model.name}, " + ("diverged)" if measures is None else
                                       f"run cost {_format_value(run_cost(run))})")
    fig.suptitle(f"Time response of {what}{extra} with {time_run.controller_label}",
                 fontsize=13)

    # Tool position with windows, e_i and Ts_i.
    shade_windows(ax_z, label=True)
    ax_z.plot(t, z_mm, color="C0", linewidth=0.7, label="tool position z")
    finite = z_mm[np.isfinite(z_mm)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (-1.0, 1.0)
    span = max(high - low, 1e-3)
    ax_z.set_ylim(low - 0.05 * span, high + 0.42 * span)
    if measures is not None:
        for i, start in enumerate(bm.WINDOW_STARTS):
            t0 = start * bm.SAMPLE_TIME
            t1 = t0 + bm.WINDOW_SAMPLES * bm.SAMPLE_TIME
            window = z_mm[start:start + bm.WINDOW_SAMPLES]
            ax_z.hlines([window.min(), window.max()], t0 + 0.08, t1 - 0.08, colors="C3",
                        linestyles=":", linewidth=1.0)
            lines = [f"e{i + 1} = {measures[f'e{i + 1}']:.2f} mm"]
            if i < bm.SETTLING_WINDOWS:
                settle = measures[f"Ts{i + 1}"]
                ax_z.axvline(t0 + settle, ymax=0.79, color="C2", linestyle="--", linewidth=1.0)
                lines.append(f"Ts{i + 1} = {settle:.3f} s")
            ax_z.text((t0 + t1) / 2, 0.905, "\n".join(lines), transform=ax_z.get_xaxis_transform(),
                      ha="center", va="top", fontsize=8.5, linespacing=1.3,
                      bbox=dict(boxstyle="round,pad=0.2", facecolor="white", edgecolor="none",
                                alpha=0.8))
        ax_z.plot([], [], color="C3", linestyle=":", label="e_i: peak to peak in W_i")
        ax_z.plot([], [], color="C2", linestyle="--",
                  label=f"Ts_i: settled within ±{bm.SETTLING_BAND_MM[model.set_name]:g} mm")
    if diverged_at is not None:
        ax_z.axvline(t[diverged_at], color="red", linewidth=1.5,
                     label=f"diverged at {t[diverged_at]:.2f} s (|z| ≥ {bm.Z_BOUND * 1e3:g} mm)")
    ax_z.set_ylabel("tool position z [mm]")
    ax_z.legend(loc="lower right", fontsize=8.5, framealpha=0.9)
    ax_z.grid(True, alpha=0.4)

    # Motor torque.
    shade_windows(ax_u, label=False)
    first, end = bm.NOISE_WINDOW
    ax_u.axvspan(first * bm.SAMPLE_TIME, end * bm.SAMPLE_TIME, color="#f6d6a8", zorder=0.5,
                 linewidth=0, label="T_NOISE window (0.5-1 s)")
    ax_u.plot(t, u, color="C0", linewidth=0.5, label="motor torque u (applied)")
    ax_u.plot(t, d.static_torque[:n], color="0.2", linestyle="--", linewidth=1.0,
              label="u_static (holds the static loads)")
    finite = u[np.isfinite(u)]
    peak = float(np.abs(finite).max()) if finite.size else 1.0
    saturation = run.spec.torque_limit   # the plant's
    ax_u.axhline(saturation, color="0.4", linestyle=":", linewidth=1.0)
    ax_u.axhline(-saturation, color="0.4", linestyle=":", linewidth=1.0,
                 label=f"saturation ±{saturation:g} Nm")
    limit = min(max(peak, 1.0), saturation * 1.05)
    ax_u.set_ylim(-limit * 1.15, limit * 1.6)
    if measures is not None:
        text = (f"T_NOISE = {measures['T_NOISE']:.2f} Nm\nT_MAX = {measures['T_MAX']:.2f} Nm\n"
                f"T_RMS = {measures['T_RMS']:.2f} Nm")
        ax_u.text(0.005, 0.97, text, transform=ax_u.transAxes, ha="left", va="top", fontsize=9,
                  bbox=dict(boxstyle="round,pad=0.3", facecolor="white", edgecolor="0.6"))
    ax_u.set_ylabel("motor torque u [Nm]")
    ax_u.legend(loc="upper right", fontsize=8.5, ncols=4, framealpha=0.9)
    ax_u.grid(True, alpha=0.4)

    disturbance_panel(ax_d, n)
    for ax in (ax_z, ax_u):
        ax.tick_params(labelbottom=False)
    return save(fig, path)


# --- 2. Controller frequency responses (paper Fig. 15, 16) ------------------------


def _is_zero(controller: Controller) -> bool:
    """A part that is identically zero (e.g. the tool-acceleration part of a motor-only
    design written as two_sensor): it has no frequency response to draw."""
    num, _ = controller.transfer_function()
    return not np.any(num)


#: The magnitude range [dB] of a two-sensor controller's Bode panels.
BODE_RANGE_DB = 100.0


def controller_bode_figure(controllers: Sequence[tuple[str, AnyController]], path: Path) -> Path:
    """Magnitude and phase of one or more controllers, overlaid.

    Motor-only controllers give one column, ``e -> u``. If any controller is
    multi-sensor, there is one column per sensor input: the motor part ``C_m``,
    ``e_m -> u`` [Nm/rad] (a motor-only controller is drawn there), and the
    tool-acceleration part ``C_a``, ``e_a -> u`` [Nm/(m/s²)]; each controller
    keeps its colour across the columns, and a part that is identically zero is
    only named in the legend.
    """
    f = frequency_grid_hz(0.1, points=1200)
    inputs = list(dict.fromkeys(name for _, c in controllers for name in c.sensors))
    single = inputs == ["motor"]
    fig = Figure(figsize=(10, 7.5) if single else (8 * len(inputs), 7.5), layout="constrained")
    axes = fig.subplots(2, len(inputs), sharex=True, squeeze=False)
    styles = ("-", "--", "-.", ":")
    for i, (label, controller) in enumerate(controllers):
        style = dict(color=f"C{i % 10}", linestyle=styles[(i // 10 + i) % 4 if i else 0],
                     linewidth=2.0 if i == 0 else 1.5)
        parts = controller_parts(controller)
        for name in inputs:
            if name not in parts:   # a motor-only controller beside a two-sensor one
                axes[0, inputs.index(name)].plot([], [], label=f"{label}: no C_{CHANNELS[name][0]}",
                                                 **style)
        for name, part in parts.items():
            ax_m, ax_p = axes[:, inputs.index(name)]
            if _is_zero(part) and not single:
                ax_m.plot([], [], label=f"{label}: C_{CHANNELS[name][0]} = 0", **style)
                continue
            r = frequency_response(controller_system(part), f)
            ax_m.semilogx(f, r.magnitude_db, label=label, **style)
            ax_p.semilogx(f, r.phase_deg, label=label, **style)
    if single:
        fig.suptitle("Controller frequency response C(e^jωTs), e → u"
                     if len(controllers) == 1 else "Controller frequency responses, e → u",
                     fontsize=13)
        axes[0, 0].set_ylabel("magnitude |C| [dB re 1 Nm/rad]")
        axes[1, 0].set_ylabel("phase arg C [deg]")
    else:
        fig.suptitle("Controller frequency response per sensor input, u = C_m(e_m) + C_a(e_a)"
                     if len(controllers) == 1 else
                     "Controller frequency responses per sensor input, u = C_m(e_m) + C_a(e_a)",
                     fontsize=13)
        for column, name in enumerate(inputs):
            sub, what, unit = CHANNELS[name]
            axes[0, column].set_title(f"{what}: C_{sub}(e^jωTs), e_{sub} → u", fontsize=11)
            axes[0, column].set_ylabel(f"magnitude |C_{sub}| [dB re 1 {unit}]")
            axes[1, column].set_ylabel(f"phase arg C_{sub} [deg]")
            # At most BODE_RANGE_DB shown: a Tustin zero at z = -1 dives to -160 dB.
            low, high = axes[0, column].get_ylim()
            axes[0, column].set_ylim(max(low, high - BODE_RANGE_DB), high)
    for ax_m, ax_p in axes.T:
        ax_p.set_xlabel(f"frequency [Hz] (Nyquist {0.5 / bm.SAMPLE_TIME:g} Hz)")
        ax_p.set_xlim(f[0], f[-1])
        ax_p.yaxis.set_major_locator(_degree_locator())
        for ax in (ax_m, ax_p):
            ax.grid(True, which="both", alpha=0.35)
            if ax.get_legend_handles_labels()[0]:   # an all-zero part draws no phase
                ax.legend(fontsize=9, loc="best")
    return save(fig, path)


def _degree_locator():
    return MaxNLocator(nbins=9, steps=[1, 1.5, 3, 4.5, 9, 10])


# --- 3. Loop gain, margins, sensitivity ------------------------------------------


def _interp_log(f_hz: np.ndarray, values: np.ndarray, at_hz: float) -> float:
    return float(np.interp(math.log10(at_hz), np.log10(f_hz), values))


def margin_label(loop: LoopAnalysis, k1_value: float) -> str:
    """The legend entry of one gear slope: stability, both gain margins, phase and
    delay margins (three lines)."""
    m = loop.margins
    phase = "PM ∞" if not math.isfinite(m.phase_deg) else \
        f"PM {m.phase_deg:.1f}° at {m.phase_hz:.1f} Hz"
    delay = "delay margin ∞" if not math.isfinite(m.delay_s) else \
        f"delay margin {m.delay_s * 1e3:.2f} ms"
    return (f"k1_{loop.slope} = {k1_value:g} Nm/rad: {stability_text(loop)}\n"
            f"{gain_margins_text(m)}\n{phase}, {delay}")


def loop_figure(title: str, analyses: Sequence[LoopAnalysis], k1_values: dict[str, float],
                path: Path) -> Path:
    """|L|, arg L with gain and phase margins marked, and |S|, at each gear slope."""
    fig = Figure(figsize=(11, 10.5), layout="constrained")
    ax_m, ax_p, ax_s = fig.subplots(3, 1, sharex=True, height_ratios=(1.2, 1.2, 1.0))
    fig.suptitle(title, fontsize=13)
    phase_low, phase_high = math.inf, -math.inf
    magnitude_high = -math.inf
    for index, a in enumerate(analyses):
        style = SLOPE_STYLE.get(a.slope, dict(color="C2", linestyle="-."))
        color = style["color"]
        f = a.loop.f_hz
        ax_m.semilogx(f, a.loop.magnitude_db, linewidth=1.6, label=margin_label(a, k1_values[a.slope]),
                      **style)
        ax_p.semilogx(f, a.loop.phase_deg, linewidth=1.6, label=f"k1_{a.slope}", **style)
        ax_s.semilogx(f, a.sensitivity.magnitude_db, linewidth=1.6,
                      label=f"k1_{a.slope}: Ms = {a.margins.ms:.2f} ({a.margins.ms_db:.1f} dB) "
                            f"at {a.margins.ms_hz:.1f} Hz", **style)
        phase_low = min(phase_low, float(np.nanmin(a.loop.phase_deg)))
        phase_high = max(phase_high, float(np.nanmax(a.loop.phase_deg)))
        magnitude_high = max(magnitude_high, float(np.nanmax(a.loop.magnitude_db)))
        m = a.margins
        arrow = dict(arrowstyle="<|-|>", color=color, linewidth=1.8, shrinkA=0, shrinkB=0,
                     mutation_scale=9)
        # Labels of the first slope to the left of their arrow, of the second to the right.
        side = dict(ha="right") if index % 2 == 0 else dict(ha="left")
        nudge = 1 / 1.08 if index % 2 == 0 else 1.08
        for name, gain in (("lower", m.lower_gain), ("upper", m.upper_gain)):
            if not math.isfinite(gain):
                continue
            gain_hz = m.all_gain_hz[m.all_gains.index(gain)]
            if not f[0] <= gain_hz <= f[-1]:
                continue
            level = _interp_log(f, a.loop.magnitude_db, gain_hz)
            ax_m.annotate("", xy=(gain_hz, 0.0), xytext=(gain_hz, level), arrowprops=arrow)
            # The lower margin's arrow points down from |L| > 1: its label above the 0 dB line.
            y, va = (max(level, 0.0) + 4, "bottom") if name == "lower" else (min(level, 0.0) - 4, "top")
            ax_m.text(gain_hz * nudge, y, f"GM {name} {decibels(gain):+.1f} dB", color=color,
                      fontsize=9, va=va, fontweight="bold", bbox=_LABEL_BOX, **side)
        if math.isfinite(m.phase_deg) and f[0] <= m.phase_hz <= f[-1]:
            phase = _interp_log(f, a.loop.phase_deg, m.phase_hz)
            reference = phase - m.phase_deg
            ax_p.annotate("", xy=(m.phase_hz, reference), xytext=(m.phase_hz, phase),
                          arrowprops=arrow)
            ax_p.text(m.phase_hz * nudge, reference - 12, f"PM {m.phase_deg:.1f}°",
                      color=color, fontsize=9, va="top", fontweight="bold", bbox=_LABEL_BOX, **side)
        if f[0] <= m.ms_hz <= f[-1]:
            ax_s.plot([m.ms_hz], [m.ms_db], marker="o", color=color, markersize=6)
    ax_m.axhline(0.0, color="0.2", linewidth=0.9)
    ax_m.set_ylim(-60, min(max(magnitude_high, 20.0), 60.0) + 25)
    ax_m.set_ylabel("|L| [dB]")
    ax_m.legend(fontsize=8.5, loc="upper right", title="margins (python-control)",
                title_fontsize=8.5, framealpha=0.95)
    # -180 deg lines (mod 360) within the phase range.
    first = math.ceil((phase_low + 180) / 360)
    last = math.floor((phase_high + 180) / 360)
    for k in range(first, last + 1):
        ax_p.axhline(-180 + 360 * k, color="0.2", linewidth=0.9, linestyle=":")
    ax_p.set_ylabel("arg L [deg]")
    ax_p.yaxis.set_major_locator(_degree_locator())
    ax_p.legend(fontsize=8.5, loc="lower left")
    ax_s.axhline(20 * math.log10(2.0), color="0.4", linewidth=0.9, linestyle=":",
                 label="Ms = 2 (6 dB)")
    ax_s.set_ylim(max(ax_s.get_ylim()[0], -50), None)
    ax_s.set_ylabel("|S| = |1/(1+L)| [dB]")
    ax_s.set_xlabel(f"frequency [Hz] (Nyquist {0.5 / bm.SAMPLE_TIME:g} Hz)")
    ax_s.legend(fontsize=8.5, loc="upper left")
    ax_s.set_xlim(analyses[0].loop.f_hz[0], analyses[0].loop.f_hz[-1])
    for ax in (ax_m, ax_p, ax_s):
        ax.grid(True, which="both", alpha=0.35)
    return save(fig, path)


#: Colour of each loop gain in a one-design channel figure (the total: ``"total"``;
#: a sensor without one is drawn in ``"C2"``; :func:`register_channel` sets one).
CHANNEL_COLOR = {"total": "0.15", "motor": "C0", "tool_acceleration": "C3"}
#: Line style of each loop gain in a several-design channel figure (default ``"--"``).
CHANNEL_STYLE = {"total": "-", "motor": ":", "tool_acceleration": "-."}


def register_channel(sensor: str, color: str | None = None, style: str | None = None) -> None:
    """How a registered sensor's loop gain is drawn in the channel figures: its
    matplotlib ``color`` (one design) and line ``style`` (several). Its names
    (symbol, label, unit) come from the :class:`objectives.sensors.Sensor`."""
    get_sensor(sensor)     # raises for an unknown sensor
    for table, value in ((CHANNEL_COLOR, color), (CHANNEL_STYLE, style)):
        if value is not None:
            table[sensor] = value


def unregister_channel(sensor: str) -> None:
    """Forget :func:`register_channel`'s colour and style (the benchmark's stay)."""
    if sensor in ("total", "motor", "tool_acceleration"):
        raise ValueError(f"channel {sensor!r} is the benchmark's own")
    CHANNEL_COLOR.pop(sensor, None)
    CHANNEL_STYLE.pop(sensor, None)


def channel_figure(title: str, designs: Sequence[tuple[str, Sequence[LoopAnalysis]]],
                   k1_values: dict[str, float], path: Path) -> Path:
    """|L_j| and arg L_j of each sensor channel beside the total L, one column per gear slope.

    Parameters
    ----------
    title : str
        The figure's title.
    designs : sequence of (str, sequence of LoopAnalysis)
        Each design's label and its analyses, one per gear slope; designs whose
        analyses have no :attr:`LoopAnalysis.channels` (motor-only) are skipped
        but keep their colour index.
    k1_values : dict[str, float]
        The gear slope values [Nm/rad] by slope name, for the column titles.
    path : pathlib.Path
        The PNG to write.

    Returns
    -------
    pathlib.Path
        ``path``. One design: a colour per loop gain (L black, L_m blue, L_a
        red). Several (``compare``): the colour of the design (its index) and
        a line style per loop gain (L solid, L_m dotted, L_a dash-dotted).
    """
    one = len(designs) == 1
    slopes = list(dict.fromkeys(a.slope for _, analyses in designs for a in analyses))
    fig = Figure(figsize=(14, 8), layout="constrained")
    axes = fig.subplots(2, len(slopes), sharex=True, sharey="row", squeeze=False)
    fig.suptitle(title, fontsize=13)
    kinds: dict[str, str] = {}
    f_hz = None
    for i, (label, analyses) in enumerate(designs):
        if not any(a.channels for a in analyses):
            continue
        if not one:
            axes[0, -1].plot([], [], color=f"C{i % 10}", linewidth=2.0, label=label)
        for a in analyses:
            ax_m, ax_p = axes[:, slopes.index(a.slope)]
            curves = [("total", channel_names(a), a.loop)] + [
                (name, f"L_{CHANNELS[name][0]}: {CHANNELS[name][1]} channel alone", response)
                for name, response in a.channels.items()]
            for name, what, response in curves:
                kinds.setdefault(name, what)
                if one:
                    style = dict(color=CHANNEL_COLOR.get(name, "C2"), linestyle="-")
                else:
                    style = dict(color=f"C{i % 10}", linestyle=CHANNEL_STYLE.get(name, "--"))
                style["linewidth"] = (2.4 if one else 1.8) if name == "total" else 1.2
                shown = dict(label=what) if one and a is analyses[-1] else {}
                if not np.any(response.magnitude):   # a zero part: no response to draw
                    if shown:
                        axes[0, -1].plot([], [], label=f"{what} (zero)", **style)
                    continue
                ax_m.semilogx(response.f_hz, response.magnitude_db, **shown, **style)
                ax_p.semilogx(response.f_hz, response.phase_deg, **style)
                f_hz = response.f_hz
    if not one:
        for name, what in kinds.items():
            axes[0, -1].plot([], [], color="0.3", linestyle=CHANNEL_STYLE.get(name, "--"),
                             linewidth=1.2, label=what)
    for column, slope in enumerate(slopes):
        ax_m, ax_p = axes[:, column]
        ax_m.set_title(f"k1_{slope} = {k1_values[slope]:g} Nm/rad", fontsize=11)
        ax_m.axhline(0.0, color="0.2", linewidth=0.9)
        low, high = ax_p.get_ylim()
        for k in range(math.ceil((low + 180) / 360), math.floor((high + 180) / 360) + 1):
            ax_p.axhline(-180 + 360 * k, color="0.2", linewidth=0.9, linestyle=":")
        ax_p.set_xlabel(f"frequency [Hz] (Nyquist {0.5 / bm.SAMPLE_TIME:g} Hz)")
        if f_hz is not None:
            ax_p.set_xlim(f_hz[0], f_hz[-1])
        ax_p.yaxis.set_major_locator(_degree_locator())
        for ax in (ax_m, ax_p):
            ax.grid(True, which="both", alpha=0.35)
    axes[0, 0].set_ylim(-60, None)
    axes[0, 0].set_ylabel("|L| [dB]")
    axes[1, 0].set_ylabel("arg L [deg]")
    axes[0, -1].legend(fontsize=8.5, loc="upper right", framealpha=0.95)
    return save(fig, path)


# --- 4. Plant torque-to-acceleration responses (paper Fig. 11-13) ----------------


def plant_figure(nominal: Model, sets: dict[str, Sequence[Model]], highlight: dict[str, str],
                 path: Path) -> Path:
    """|motor acceleration / torque| of Mnom (both slopes) and of every model in M1 and M2."""
    f = frequency_grid_hz(1.0, 200.0, points=1500)
    fig = Figure(figsize=(10, 11), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True, sharey=True)
    fig.suptitle("Plant: motor torque → motor acceleration (linearized)", fontsize=13)
    nominal_high = frequency_response(acceleration_system(nominal.parameter_vector, "high"), f)
    nominal_low = frequency_response(acceleration_system(nominal.parameter_vector, "low"), f)
    ax = axes[0]
    ax.semilogx(f, nominal_high.magnitude_db, color="C0", linewidth=1.8,
                label="stiff region (k1_high)")
    ax.semilogx(f, nominal_low.magnitude_db, color="C1", linestyle="--", linewidth=1.8,
                label="least stiff region (k1_low)")
    ax.set_title("Mnom (paper Fig. 11)", fontsize=11)
    for ax, (set_name, models), figure_number in zip(axes[1:], sets.items(), (12, 13)):
        for i, model in enumerate(models):
            r = frequency_response(acceleration_system(model.parameter_vector, "high"), f)
            worst = model.name == highlight.get(set_name)
            ax.semilogx(f, r.magnitude_db, color=f"C{i % 10}", linewidth=2.4 if worst else 1.0,
                        label=f"{model.name} (worst run)" if worst else model.name,
                        zorder=3 if worst else 2)
        ax.semilogx(f, nominal_high.magnitude_db, color="black", linestyle=":", linewidth=1.5,
                    label="Mnom", zorder=4)
        ax.set_title(f"every model of {set_name}, stiff region k1_high (paper Fig. {figure_number})",
                     fontsize=11)
    for ax in axes:
        ax.set_ylabel("|acc/torque| [dB re 1 rad/(s² Nm)]")
        ax.grid(True, which="both", alpha=0.35)
        ax.legend(fontsize=8, loc="upper left", ncols=1 if ax is axes[0] else 4)
    axes[-1].set_xlabel("frequency [Hz]")
    axes[-1].set_xlim(f[0], f[-1])
    return save(fig, path)
