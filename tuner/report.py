"""Paper-style figures and tables for a controller design or a tuning study.

``python -m tuner report CONTROLLER.json [--c1 C1.json] [--out DIR]`` and
``python -m tuner report STUDY.toml [--out DIR]`` write PNG figures, a Markdown
file of tables (``tables.md``) and one HTML page (``index.html``) showing them all.
File names are fixed (:data:`FIGURE_FILES`, :data:`STUDY_FIGURES`): the same input
always writes the same files.

Every frequency response and margin is computed by python-control:

* the controller ``e -> u`` as a discrete state space (its own realization, so
  high orders stored in cascaded sections keep their poles; the same system as
  ``Controller.transfer_function()``);
* the plant linearized at a gear slope (paper eq. 13-15,
  :func:`objectives.plant.linearize`), torque ``u`` to measured motor angle
  ``qm``, with a zero-order hold over Ts;
* the loop gain ``L = P(z) z^-1 C(z)`` (u = C e, e = -y, y the motor angle one
  sample late), its margins by :func:`control.stability_margins` on a dense
  frequency response of ``L`` (the polynomial method is ill-conditioned for the
  poles clustered near z = 1 at 0.5 ms sampling), and ``S = 1/(1 + L)`` by
  :func:`control.feedback`;
* for a ``two_sensor`` controller (BENCHMARK.md §9, ``u = C_m(e_m) + C_a(e_a)``)
  the loop broken at the plant input is the sum of one loop gain per sensor
  channel, ``L = L_m + L_a`` with ``L_m = C_m(z) z^-1 G_qm(z)`` and ``L_a =
  C_a(z) z^-1 G_a(z)``, ``G_a`` the linearized plant with the tool-acceleration
  output (:func:`objectives.plant.linearize_output`); the margins and ``S`` are
  those of the total ``L``, the channels are shown beside it;
* the torque-to-motor-acceleration response ``(A, B, A[4, :], B[4, :])``
  (paper Fig. 11-13).

Figures are drawn with matplotlib's object API (:class:`matplotlib.figure.Figure`,
rendered by Agg; no pyplot, no display, no global state). The HTML page has inline
CSS and references the PNG files beside it by relative path, so the folder can be
copied as is.
"""

from __future__ import annotations

import html
import itertools
import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import control
import numpy as np
import optuna
import pandas as pd
import sqlalchemy
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from objectives import benchmark as bm
from objectives import constraints
from objectives.controller import (Controller, ControllerError, ControllerFileError,
                                   MultiSensorController, from_dict, load)
from objectives.cost import weighted_sum
from objectives.disturbances import disturbances
from objectives.evaluate import Evaluation, Evaluator, RunResult
from objectives.loop import Response, simulate
from objectives.models import NOMINAL, Model, model_sets
from objectives.plant import linearize, linearize_output
from objectives.sensors import loop_of
from tuner.errors import InputError
from tuner.export import (V_COLUMNS, best_trial, load_studies, objective_names, pareto_criteria,
                          pareto_frame, trials_frame)
from tuner.records import DIVERGED_VALUE
from tuner.storage import storage_backend
from tuner.study import load_study_file

__all__ = ["FIGURE_FILES", "INDEX", "STUDY_FIGURES", "TABLES", "Margins", "Report", "analyze_loop",
           "channel_loop_gains", "controller_parts", "controller_system", "frequency_response",
           "loop_gain", "margins", "report_controller_files", "report_study_file", "sensitivity"]


# =============================================================================
# Analysis: linear systems, margins, the runs shown (python-control)
# =============================================================================

TS = bm.SAMPLE_TIME
NYQUIST_HZ = 0.5 / TS
#: Gear slopes of the loop-gain figure and margins table.
LOOP_SLOPES = ("low", "high")
#: Frequency points of the log grid the margins are found on (600 per decade: the
#: margins agree with a 60,000-point grid to about 1e-9).
MARGIN_POINTS = 3000
#: Lowest frequency [Hz] of the loop-gain figure.
LOOP_F_MIN_HZ = 0.3
#: Highest frequency [Hz] of the loop-gain figure (the ZOH zero near z = -1 makes the
#: phase turn steeply just below the Nyquist frequency; margins use the full range).
LOOP_F_MAX_HZ = 900.0
#: Lowest frequency [Hz] searched for crossovers.
MARGIN_F_MIN_HZ = 0.01


def frequency_grid_hz(f_min: float = 0.1, f_max: float | None = None,
                      points: int = 1500) -> np.ndarray:
    """Log-spaced frequencies [Hz] up to just below the Nyquist frequency (1 kHz)."""
    f_max = NYQUIST_HZ * (1 - 1e-6) if f_max is None else min(f_max, NYQUIST_HZ * (1 - 1e-6))
    return np.logspace(math.log10(f_min), math.log10(f_max), points)


AnyController = Controller | MultiSensorController

#: How each sensor channel is shown: subscript of its part and loop gain (C_m, L_m),
#: the plant output it measures, and the unit of its part's gain (e -> u).
CHANNELS = {"motor": ("m", "motor angle qm", "Nm/rad"),
            "tool_acceleration": ("a", "tool acceleration a", "Nm/(m/s²)")}
#: Where each channel's loop-gain phase starts (see :func:`frequency_response`): the
#: motor channel holds the integrators of the total L (-360, as L); the acceleration
#: does not see the rigid-body double integrator, so L_a starts near 0 deg.
CHANNEL_PHASE_FROM = {"motor": -360.0, "tool_acceleration": -180.0}


def controller_parts(controller: AnyController) -> dict[str, Controller]:
    """The SISO parts of a controller by sensor name: ``{"motor": controller}`` for a
    motor-only controller, ``controller.parts`` for a multi-sensor one."""
    if isinstance(controller, MultiSensorController):
        return dict(controller.parts)
    return {"motor": controller}


def is_multi_sensor(controller: AnyController) -> bool:
    """Whether ``controller`` reads more than the motor angle (a ``two_sensor`` file)."""
    return len(controller.sensors) > 1


def controller_system(controller: AnyController) -> control.StateSpace:
    """The controller as a discrete python-control state space (dt = Ts).

    One output ``u`` and one input per sensor (:attr:`sensors`, in order): ``e ->
    u`` for a motor-only controller, ``(e_m, e_a) -> u`` for a ``two_sensor`` one
    (its block-diagonal realization; :func:`controller_parts` gives the SISO parts).
    """
    A, B, C, D = controller.realization()
    n, k = controller.order, len(controller.sensors)
    return control.ss(A.reshape(n, n), B.reshape(n, k), C.reshape(1, n), D.reshape(1, k), TS)


def plant_system(parameters: np.ndarray, k1: str, output: str = "motor_angle") -> control.StateSpace:
    """Continuous linearized plant at gear slope ``k1``: motor torque u [Nm] to a plant output.

    Parameters
    ----------
    parameters : numpy.ndarray
        The model's parameter vector.
    k1 : str
        Gear slope, ``"low"``, ``"mid"`` or ``"high"``.
    output : str
        One of :data:`objectives.plant.OUTPUTS`: ``"motor_angle"`` (qm [rad], the
        default) or ``"tool_acceleration"`` (a [m/s^2], with its feedthrough).

    Returns
    -------
    control.StateSpace
        ``(A, B, Cy, Dy)`` of :func:`objectives.plant.linearize` and
        :func:`objectives.plant.linearize_output`.
    """
    parameters = np.asarray(parameters, dtype=float)
    A, B, _, _, _ = linearize(parameters, k1)
    Cy, Dy, _ = linearize_output(parameters, output, k1)
    return control.ss(A, B, Cy, Dy)


def acceleration_system(parameters: np.ndarray, k1: str) -> control.StateSpace:
    """Continuous linearized plant at ``k1``: motor torque [Nm] to motor acceleration [rad/s^2]."""
    A, B, _, _, _ = linearize(np.asarray(parameters, dtype=float), k1)
    return control.ss(A, B, A[4:5, :], B[4:5, :])


def discrete_plant(parameters: np.ndarray, k1: str, output: str = "motor_angle") -> control.StateSpace:
    """:func:`plant_system` with a zero-order hold over Ts (a feedthrough stays: the
    acceleration at t_k with u_k held, BENCHMARK.md §9)."""
    return control.c2d(plant_system(parameters, k1, output), TS, "zoh")


def one_sample_delay() -> control.TransferFunction:
    """z^-1: the benchmark's 0.5 ms measurement delay."""
    return control.tf([1.0], [1.0, 0.0], TS)


def channel_loop_gains(parameters: np.ndarray, controller: AnyController,
                       k1: str) -> dict[str, control.StateSpace]:
    """The loop gain of each sensor channel, by sensor name (negative feedback).

    ``L_j(z) = G_j(z) z^-1 C_j(z)``: the part ``C_j`` of the controller behind
    the one-sample measurement delay and the plant from torque to the sensor's
    output, :func:`discrete_plant`. Motor-only: ``{"motor": P(z) z^-1 C(z)}``;
    ``two_sensor``: ``{"motor": L_m, "tool_acceleration": L_a}``.
    """
    parts = controller_parts(controller)
    return {sensor.name: discrete_plant(parameters, k1, sensor.output) * one_sample_delay()
            * controller_system(parts[sensor.name]) for sensor in loop_of(controller.sensors)}


def loop_gain(parameters: np.ndarray, controller: AnyController, k1: str) -> control.StateSpace:
    """Loop gain of the linearized plant at ``k1``, broken at the plant input (negative feedback).

    ``L(z) = P(z) z^-1 C(z)`` for a motor-only controller; the sum of the
    channels of :func:`channel_loop_gains`, ``L = L_m + L_a``, for a
    ``two_sensor`` one (``u = C_m(e_m) + C_a(e_a)``).
    """
    channels = list(channel_loop_gains(parameters, controller, k1).values())
    total = channels[0]
    for channel in channels[1:]:
        total = total + channel
    return total


def sensitivity(loop: control.LTI) -> control.LTI:
    """``S = 1/(1 + L)``."""
    return control.feedback(1, loop)


@dataclass(frozen=True)
class FrequencyResponse:
    """A SISO frequency response on a grid: magnitude (abs), phase (deg, unwrapped)."""

    f_hz: np.ndarray
    magnitude: np.ndarray
    phase_deg: np.ndarray

    @property
    def magnitude_db(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return 20 * np.log10(self.magnitude)


def frequency_response(system: control.LTI, f_hz: np.ndarray,
                       phase_from: float = -270.0) -> FrequencyResponse:
    """python-control's frequency response of ``system`` at ``f_hz``.

    The phase is unwrapped along the grid and shifted by a multiple of 360 deg
    so that it starts in ``(phase_from, phase_from + 360]`` at the lowest
    frequency (-270 suits controllers; loop gains use -360, so that a loop with
    two integrators starts near -180 deg).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        response = control.frequency_response(system, 2 * np.pi * np.asarray(f_hz))
    values = np.asarray(response.complex).reshape(-1)
    phase = np.degrees(np.unwrap(np.angle(values)))
    if phase.size and np.isfinite(phase[0]):
        phase -= 360.0 * math.ceil((phase[0] - phase_from) / 360.0 - 1.0)
    return FrequencyResponse(np.asarray(f_hz, dtype=float), np.abs(values), phase)


@dataclass(frozen=True)
class Margins:
    """Margins of a loop gain, as :func:`control.stability_margins` picks them.

    ``gain`` is the gain margin closest to 1 in log scale (a factor; < 1 means
    the loop goes unstable when its gain *drops* by that factor), ``phase_deg``
    the phase margin of smallest magnitude. ``delay_s`` is the smallest extra
    delay that brings a gain crossover to -180 deg: the minimum over all
    crossovers of ``(PM_i mod 360) / w_i``. ``ms`` is the peak of |S|. Missing
    crossovers give ``inf`` margins and ``nan`` frequencies.
    """

    gain: float
    gain_hz: float
    phase_deg: float
    phase_hz: float
    delay_s: float
    delay_hz: float
    ms: float
    ms_hz: float
    all_gains: tuple[float, ...] = ()
    all_gain_hz: tuple[float, ...] = ()
    all_phases_deg: tuple[float, ...] = ()
    all_phase_hz: tuple[float, ...] = ()

    @property
    def gain_db(self) -> float:
        return _db(self.gain)

    @property
    def lower_gain(self) -> float:
        """The lower gain margin: the largest gain factor below 1 at which a phase
        crossover of -180° reaches -1 (the loop goes unstable when its gain drops by
        it); ``nan`` if every crossover lies below |L| = 1."""
        below = [g for g in self.all_gains if g < 1.0]
        return max(below) if below else math.nan

    @property
    def upper_gain(self) -> float:
        """The upper gain margin: the smallest gain factor above 1 that puts a phase
        crossover at -1; ``inf`` if none."""
        return min((g for g in self.all_gains if g >= 1.0), default=math.inf)

    @property
    def ms_db(self) -> float:
        return 20 * math.log10(self.ms)

    @property
    def delay_samples(self) -> float:
        return self.delay_s / TS


def _db(gain: float) -> float:
    """A gain factor in dB (``inf`` for a missing margin)."""
    return 20 * math.log10(gain) if 0 < gain < math.inf else math.inf


def margins(loop: control.LTI, f_min_hz: float = MARGIN_F_MIN_HZ,
            points: int = MARGIN_POINTS) -> Margins:
    """Gain, phase and delay margins and the sensitivity peak of a discrete loop gain.

    The crossovers come from :func:`control.stability_margins` on python-control's
    frequency response of ``loop`` over a dense log grid from ``f_min_hz`` to just
    below the Nyquist frequency; the sensitivity peak from the response of
    :func:`sensitivity` on the same grid.
    """
    f_hz = frequency_grid_hz(f_min_hz, points=points)
    omega = 2 * np.pi * f_hz
    response = frequency_response(loop, f_hz)
    data = (response.magnitude, response.phase_deg, omega)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        gm, pm, _, wpc, wgc, _ = control.stability_margins(data)
        gms, pms, _, wpcs, wgcs, _ = control.stability_margins(data, returnall=True)
    gms, pms, wpcs, wgcs = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (gms, pms, wpcs, wgcs))
    if wgcs.size:
        delays = np.radians(np.remainder(pms, 360.0)) / wgcs
        worst = int(np.argmin(delays))
        delay_s, delay_hz = float(delays[worst]), float(wgcs[worst] / (2 * np.pi))
    else:
        delay_s, delay_hz = math.inf, math.nan
    s = frequency_response(sensitivity(loop), f_hz)
    peak = int(np.argmax(s.magnitude))
    return Margins(
        gain=float(gm), gain_hz=float(wpc) / (2 * np.pi),
        phase_deg=float(pm), phase_hz=float(wgc) / (2 * np.pi),
        delay_s=delay_s, delay_hz=delay_hz,
        ms=float(s.magnitude[peak]), ms_hz=float(f_hz[peak]),
        all_gains=tuple(map(float, gms)), all_gain_hz=tuple(map(float, wpcs / (2 * np.pi))),
        all_phases_deg=tuple(map(float, pms)), all_phase_hz=tuple(map(float, wgcs / (2 * np.pi))))


@dataclass(frozen=True)
class LoopAnalysis:
    """The loop of one controller with the linearized Mnom at one gear slope.

    ``loop``, ``sensitivity`` and ``margins`` are those of the total loop gain.
    For a multi-sensor controller ``channels`` and ``channel_margins`` hold each
    channel's loop gain ``L_j`` alone, by sensor name (empty for a motor-only one).
    """

    slope: str
    loop: FrequencyResponse
    sensitivity: FrequencyResponse
    margins: Margins
    spectral_radius: float          # of the linear closed loop (objectives.constraints)
    channels: dict[str, FrequencyResponse] = field(default_factory=dict)
    channel_margins: dict[str, Margins] = field(default_factory=dict)

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    @property
    def conditionally_stable(self) -> bool:
        """Stable, with a lower gain margin: unstable if the loop gain drops far enough."""
        return self.stable and math.isfinite(self.margins.lower_gain)


def analyze_loop(model: Model, controller: AnyController, slope: str,
                 f_hz: np.ndarray | None = None) -> LoopAnalysis:
    """Loop gain, sensitivity and margins of ``controller`` on ``model`` at ``slope``.

    For a multi-sensor controller also the loop gain and margins of each channel
    (:func:`channel_loop_gains`); the margins, ``S`` and stability are those of
    their sum.
    """
    f_hz = frequency_grid_hz(LOOP_F_MIN_HZ, LOOP_F_MAX_HZ) if f_hz is None else f_hz
    L = loop_gain(model.parameter_vector, controller, slope)
    channels, channel_margins = {}, {}
    if is_multi_sensor(controller):
        for name, L_j in channel_loop_gains(model.parameter_vector, controller, slope).items():
            channels[name] = frequency_response(L_j, f_hz,
                                                phase_from=CHANNEL_PHASE_FROM.get(name, -360.0))
            channel_margins[name] = margins(L_j)
    return LoopAnalysis(slope, frequency_response(L, f_hz, phase_from=-360.0),
                        frequency_response(sensitivity(L), f_hz),
                        margins(L), constraints.spectral_radius(model.parameters, controller, slope),
                        channels, channel_margins)


# --- Runs ------------------------------------------------------------------------


def scored_runs(evaluation: Evaluation, set_name: str) -> list[RunResult]:
    return [r for r in evaluation.runs if r.spec.scored and r.spec.model.set_name == set_name]


def run_cost(run: RunResult) -> float:
    """The weighted cost of one run's measures (inf if it diverged)."""
    return math.inf if run.measures is None else weighted_sum(run.measures)


def shown_runs(evaluation: Evaluation) -> dict[str, RunResult]:
    """The runs the time-response figures show: ``{"nom", "M1", "M2"}``.

    Mnom's scored run (with C1), and in M1 and M2 the model whose run has the
    largest weighted cost (a diverged run counts as the worst; ties go to the
    first model).
    """
    shown = {}
    for set_name in ("nom", "M1", "M2"):
        runs = scored_runs(evaluation, set_name)
        if runs:
            shown[set_name] = max(runs, key=run_cost)
    return shown


@dataclass(frozen=True)
class TimeRun:
    """One simulated run for a time-response figure."""

    key: str                    # "nom", "M1" or "M2"
    run: RunResult
    controller_label: str       # e.g. "C1=C2 (reference PID)"
    response: Response

    @property
    def model(self) -> Model:
        return self.run.spec.model


def simulate_runs(evaluation: Evaluation, controllers: dict[str, AnyController],
                  labels: dict[str, str]) -> list[TimeRun]:
    """Re-run the shown runs (the evaluation keeps measures, not signals)."""
    result = []
    for key, run in shown_runs(evaluation).items():
        controller = controllers[run.spec.controller]
        with np.errstate(all="ignore"):
            response = simulate(run.spec.model.parameter_vector, controller, run.spec.gain,
                                run.spec.delay_samples)
        result.append(TimeRun(key, run, labels[run.spec.controller], response))
    return result


# =============================================================================
# Controller figures (matplotlib): time responses, Bode, loop gain, plant
# =============================================================================

DPI = 100
SET_TITLES = {"nom": "Mnom", "M1": "the worst model of M1", "M2": "the worst model of M2"}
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
    ax_u.axhline(bm.TORQUE_LIMIT, color="0.4", linestyle=":", linewidth=1.0)
    ax_u.axhline(-bm.TORQUE_LIMIT, color="0.4", linestyle=":", linewidth=1.0,
                 label=f"saturation ±{bm.TORQUE_LIMIT:g} Nm")
    limit = min(max(peak, 1.0), bm.TORQUE_LIMIT * 1.05)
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
    from matplotlib.ticker import MaxNLocator

    return MaxNLocator(nbins=9, steps=[1, 1.5, 3, 4.5, 9, 10])


# --- 3. Loop gain, margins, sensitivity ------------------------------------------


def _interp_log(f_hz: np.ndarray, values: np.ndarray, at_hz: float) -> float:
    return float(np.interp(math.log10(at_hz), np.log10(f_hz), values))


def gain_margins_text(m: Margins, at: bool = True) -> str:
    """The lower and upper gain margins, e.g. ``"GM lower 0.476 (-6.4 dB) at 26.4 Hz,
    upper 2.63 (8.4 dB) at 94.7 Hz"`` (``at=False``: without the frequencies)."""
    parts = []
    for name, gain in (("lower", m.lower_gain), ("upper", m.upper_gain)):
        if not math.isfinite(gain):
            parts.append(f"{name} none" if name == "lower" else f"{name} ∞")
            continue
        where = f" at {m.all_gain_hz[m.all_gains.index(gain)]:.1f} Hz" if at else ""
        parts.append(f"{name} {gain:.3g} ({_db(gain):+.1f} dB){where}")
    return "GM " + ", ".join(parts)


def stability_text(loop: LoopAnalysis) -> str:
    """``"stable"``, ``"conditionally stable"`` or ``"CLOSED LOOP UNSTABLE"``."""
    if not loop.stable:
        return "CLOSED LOOP UNSTABLE"
    return "conditionally stable" if loop.conditionally_stable else "stable"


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
            ax_m.text(gain_hz * nudge, y, f"GM {name} {_db(gain):+.1f} dB", color=color,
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


def channel_names(analysis: LoopAnalysis) -> str:
    """``"L = L_m + L_a"`` for a multi-sensor loop, ``""`` for a motor-only one."""
    if not analysis.channels:
        return ""
    return "L = " + " + ".join(f"L_{CHANNELS[n][0]}" for n in analysis.channels)


#: Colour of each loop gain in a one-design channel figure (the total: ``"total"``).
CHANNEL_COLOR = {"total": "0.15", "motor": "C0", "tool_acceleration": "C3"}
#: Line style of each loop gain in a several-design channel figure.
CHANNEL_STYLE = {"total": "-", "motor": ":", "tool_acceleration": "-."}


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


# =============================================================================
# Study figures: optimization history, Pareto set, parameter importances
# =============================================================================

#: Most criterion pairs drawn in the Pareto figure.
MAX_PAIRS = 6


def axis_label(name: str) -> str:
    """``value_V1`` -> ``V1``; measures get their unit."""
    name = name.removeprefix("value_")
    unit = bm.MEASURE_UNITS.get(name)
    return f"{name} [{unit}]" if unit else name


def _elapsed_s(frame: pd.DataFrame) -> np.ndarray:
    """Completion time of each trial [s] since the first trial started."""
    start = pd.to_datetime(frame["datetime_start"])
    done = start + pd.to_timedelta(frame["duration_s"], unit="s")
    return (done - start.min()).dt.total_seconds().to_numpy(dtype=float)


#: The kinds of trial in :func:`history_frame`.
HISTORY_KINDS = ("complete", "stopped", "diverged")


def _finished_trials(study: optuna.Study) -> pd.DataFrame:
    """Every COMPLETE and PRUNED trial's ``number``, ``state``, ``datetime_start``,
    ``duration_s``, last intermediate value ``bound`` (NaN without one) and ``stopped``
    reason ("" without one).

    On an RDB storage one query of Optuna's tables (loading 17,000 stopped trials
    as Optuna's trials took 30 s); elsewhere through Optuna.
    """
    from optuna.storages import RDBStorage
    from optuna.storages._rdb import models

    states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    backend = storage_backend(study._storage)
    rows = []
    if isinstance(backend, RDBStorage):
        trials = models.TrialModel.__table__.c
        steps = models.TrialIntermediateValueModel.__table__.c
        attrs = models.TrialUserAttributeModel.__table__.c
        query = (sqlalchemy.select(trials.number, trials.state, trials.datetime_start,
                                   trials.datetime_complete, steps.step, steps.intermediate_value,
                                   steps.intermediate_value_type, attrs.value_json)
                 .select_from(models.TrialModel.__table__)
                 .outerjoin(models.TrialIntermediateValueModel.__table__,
                            steps.trial_id == trials.trial_id)
                 .outerjoin(models.TrialUserAttributeModel.__table__,
                            sqlalchemy.and_(attrs.trial_id == trials.trial_id, attrs.key == "stopped"))
                 .where(trials.study_id == study._study_id, trials.state.in_(states)))
        to_value = models.TrialIntermediateValueModel.stored_repr_to_intermediate_value
        with backend.engine.connect() as connection:
            for number, state, start, done, step, value, kind, stopped in connection.execute(query):
                rows.append((number, getattr(state, "name", state), start, done,
                             -1 if step is None else step,
                             math.nan if step is None else to_value(value, kind),
                             "" if stopped is None else json.loads(stopped)))
    else:
        for t in study.get_trials(deepcopy=False, states=states):
            step = max(t.intermediate_values, default=None)
            rows.append((t.number, t.state.name, t.datetime_start, t.datetime_complete,
                         -1 if step is None else step,
                         math.nan if step is None else t.intermediate_values[step],
                         str(t.user_attrs.get("stopped", ""))))
    frame = pd.DataFrame(rows, columns=["number", "state", "datetime_start", "datetime_complete",
                                        "step", "bound", "stopped"])
    # A trial's last intermediate value is its bound (one row per trial).
    frame = frame.sort_values(["number", "step"], kind="stable").drop_duplicates("number", keep="last")
    frame["duration_s"] = (pd.to_datetime(frame["datetime_complete"])
                           - pd.to_datetime(frame["datetime_start"])).dt.total_seconds()
    return frame.drop(columns=["datetime_complete", "step"]).reset_index(drop=True)


def history_frame(study: optuna.Study) -> pd.DataFrame:
    """Every finished trial of a study (complete and pruned), by trial number.

    Columns: ``number``, ``kind`` (one of :data:`HISTORY_KINDS`), ``elapsed_s``
    (completion since the first trial started), ``feasible``, ``enqueued`` and one
    ``value_<objective>`` per objective. A complete trial has its values; a trial
    stopped early its lower bound (its last intermediate value, as the search
    stores it) as the first objective's value, NaN elsewhere; a diverged trial
    (no V) NaN.
    """
    names = objective_names(study)
    values = [f"value_{name}" for name in names]
    frame = _finished_trials(study)
    complete = trials_frame(study)
    complete = complete[["number"] + values].assign(
        feasible=complete["feasible"].astype(bool),
        enqueued=complete["source"].astype(str).str.startswith("enqueued"))
    frame = frame.merge(complete, on="number", how="left")
    pruned = (frame["state"] == "PRUNED").to_numpy()
    diverged = frame["stopped"].astype(str).str.startswith("diverged").to_numpy()
    frame["kind"] = np.where(~pruned, "complete", np.where(diverged, "diverged", "stopped"))
    frame.loc[pruned, values[0]] = frame.loc[pruned, "bound"]
    frame["feasible"] = frame["feasible"].fillna(False).astype(bool)
    frame["enqueued"] = frame["enqueued"].fillna(False).astype(bool)
    frame["elapsed_s"] = _elapsed_s(frame) if len(frame) else np.zeros(0)
    return frame[["number", "kind", "elapsed_s", "feasible", "enqueued"] + values]


def _value_range(values: np.ndarray, feasible: np.ndarray) -> tuple[float, float]:
    """The y-range of a history panel: from the lowest value up to the highest feasible one
    (or, with fewer than two distinct feasible values, the highest value of a run that did
    not diverge), padded."""
    usable = np.isfinite(values) & (np.abs(values) < DIVERGED_VALUE)
    if not usable.any():
        return 0.0, 1.0
    low = float(values[usable].min())
    pool = values[usable & feasible]
    high = float(pool.max()) if pool.size else low
    if high - low <= 1e-9 * max(abs(high), 1.0):
        high = float(values[usable].max())
    span = high - low
    pad = 0.06 * span if span > 1e-9 * max(abs(high), 1.0) else max(abs(high) * 0.02, 1.0)
    return low - pad, high + pad


def best_so_far(values: np.ndarray, feasible: np.ndarray, sign: float) -> np.ndarray:
    """The best feasible value up to each position (``sign`` -1 for a maximized
    objective), NaN before the first feasible one."""
    ranked = np.where(feasible & np.isfinite(values), sign * values, np.inf)
    best = sign * np.minimum.accumulate(ranked) if ranked.size else ranked
    return np.where(np.isfinite(best), best, np.nan)


def history_figure(study: optuna.Study, title: str, path: Path) -> Path:
    """Write :func:`draw_history`'s figure to ``path``."""
    return save(draw_history(study, title), path)


def draw_history(study: optuna.Study, title: str) -> Figure:
    """Each objective against trial number and against time, over every trial.

    Complete trials at their values (feasible, infeasible), trials stopped early
    at their lower bound, diverged ones (no V) at the top edge; the line is the
    best feasible value so far, drawn to the last trial.
    """
    frame = history_frame(study)
    names = objective_names(study)
    kind = frame["kind"].to_numpy()
    complete, stopped, diverged = (kind == k for k in HISTORY_KINDS)
    feasible = frame["feasible"].to_numpy(dtype=bool) & complete
    enqueued = frame["enqueued"].to_numpy(dtype=bool)
    elapsed = frame["elapsed_s"].to_numpy(dtype=float)
    minutes = elapsed.size and np.nanmax(elapsed) > 180
    time_axis = elapsed / 60 if minutes else elapsed
    time_label = "time since the first trial started [min]" if minutes else \
        "time since the first trial started [s]"
    signs = [1.0 if d == optuna.study.StudyDirection.MINIMIZE else -1.0 for d in study.directions]
    # Many points: smaller and lighter markers, so the line and the best stay readable.
    dense = len(frame) > 2000

    fig = Figure(figsize=(12, 2.2 + 2.9 * len(names)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(names), 2, squeeze=False, sharey="row"))
    fig.suptitle(f"{title}: {complete.sum():,} complete, {stopped.sum():,} stopped early"
                 + (f", {diverged.sum():,} diverged" if diverged.any() else ""), fontsize=13)
    for row, (name, sign) in enumerate(zip(names, signs)):
        values = frame[f"value_{name}"].to_numpy(dtype=float)
        low, high = _value_range(np.where(complete, values, np.nan), feasible)
        best = best_so_far(values, feasible, sign)
        for col, (x, xlabel) in enumerate(((frame["number"].to_numpy(dtype=float), "trial number"),
                                           (time_axis, time_label))):
            ax = axes[row, col]
            shown = np.clip(values, low, high)
            off = ~np.isfinite(values) | (values > high) | (values < low)
            bounds = stopped & np.isfinite(values)
            if bounds.any():
                ax.scatter(x[bounds & ~off], values[bounds & ~off], s=4 if dense else 10,
                           marker=".", color="C1", alpha=0.35 if dense else 0.6, linewidths=0,
                           label="stopped early (lower bound)", zorder=1)
                if (bounds & off).any():
                    ax.scatter(x[bounds & off], shown[bounds & off], s=10, marker="^", color="C1",
                               alpha=0.35, linewidths=0, label="stopped early, bound off scale",
                               zorder=1, clip_on=False)
            ax.scatter(x[feasible], values[feasible], s=16, color="C0", alpha=0.8,
                       label="feasible trial", zorder=3)
            infeasible = complete & ~feasible
            if infeasible.any():
                ax.scatter(x[infeasible & ~off], values[infeasible & ~off], s=18,
                           marker="x", color="0.45", linewidths=1.0, label="infeasible trial",
                           zorder=2)
                if (infeasible & off).any():
                    ax.scatter(x[infeasible & off],
                               np.where(np.isfinite(shown[infeasible & off]),
                                        shown[infeasible & off], high), s=22,
                               marker="^", color="0.45", label="infeasible, off scale", zorder=2,
                               clip_on=False)
            if diverged.any():
                ax.scatter(x[diverged], np.full(diverged.sum(), high), s=22, marker="v",
                           color="C3", label="diverged (no V), at the top edge", zorder=2,
                           clip_on=False)
            if enqueued.any():
                ax.scatter(x[enqueued], shown[enqueued], s=120, marker="*", facecolors="none",
                           edgecolors="black", linewidths=1.0, label="enqueued start", zorder=5)
            order = np.argsort(x, kind="stable")
            if np.isfinite(best).any():
                # The running best over trial numbers; against time, over completion order.
                line = best if col == 0 else best_so_far(values[order], feasible[order], sign)
                ends = np.append(x[order], np.nanmax(x)) if col else np.append(x, np.nanmax(x))
                ax.step(ends, np.append(line, line[-1]), where="post", color="C3", linewidth=2.0,
                        label="best feasible so far", zorder=4)
            ax.set_ylim(low, high)
            ax.ticklabel_format(axis="y", useOffset=False)
            ax.set_xlabel(xlabel)
            ax.grid(True, alpha=0.4)
            if col == 0:
                ax.xaxis.set_major_locator(MaxNLocator(integer=True))
                ax.set_ylabel(axis_label(name))
                legend = ax.legend(fontsize=8.5, loc="upper right")
                for handle in legend.legend_handles:   # the small dense dots, legible
                    if hasattr(handle, "set_sizes"):
                        handle.set_sizes([max(handle.get_sizes()[0], 30.0)])
                        handle.set_alpha(1.0)
    return fig


def pareto_figure(study: optuna.Study, title: str, path: Path) -> Path | None:
    """Write :func:`draw_pareto`'s figure to ``path``; None (nothing written) without one."""
    fig = draw_pareto(study, title)
    return None if fig is None else save(fig, path)


def draw_pareto(study: optuna.Study, title: str) -> Figure | None:
    """Feasible trials and the Pareto set over the export criteria, pairwise, every
    point inside the axes (:func:`padded_limits`).

    Returns None when there is a single criterion or no feasible trial.
    """
    criteria, _ = pareto_criteria(study)
    frame = trials_frame(study)
    feasible = frame[frame["feasible"] & frame[criteria].notna().all(axis=1)]
    if len(criteria) < 2 or feasible.empty:
        return None
    pareto = pareto_frame(study)
    pairs = list(itertools.combinations(criteria, 2))[:MAX_PAIRS]
    columns = min(len(pairs), 3)
    rows = math.ceil(len(pairs) / columns)
    fig = Figure(figsize=(4.6 * columns + 1.0, 4.4 * rows + 0.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, columns, squeeze=False).ravel())
    fig.suptitle(title, fontsize=13)
    for ax, (x, y) in zip(axes, pairs):
        ax.scatter(feasible[x], feasible[y], s=14, color="C0", alpha=0.45,
                   label=f"feasible trials ({len(feasible)})")
        ax.scatter(pareto[x], pareto[y], s=40, color="C3", edgecolors="black", linewidths=0.6,
                   label=f"Pareto set ({len(pareto)})", zorder=3)
        if len(criteria) == 2 and len(pareto) > 1:
            front = pareto.sort_values(x)
            ax.step(front[x], front[y], where="post", color="C3", linewidth=1.2, zorder=2)
        ax.set_xlabel(axis_label(x))
        ax.set_ylabel(axis_label(y))
        ax.grid(True, alpha=0.4)
        ax.legend(fontsize=8.5, loc="best")
        ax.set_xlim(*padded_limits(np.concatenate([feasible[x], pareto[x]]).astype(float)))
        ax.set_ylim(*padded_limits(np.concatenate([feasible[y], pareto[y]]).astype(float)))
    for ax in axes[len(pairs):]:
        ax.set_visible(False)
    return fig


def padded_limits(values: np.ndarray, pad: float = 0.06) -> tuple[float, float]:
    """Axis limits that hold every finite value with a margin of ``pad`` of their
    span on each side (markers at the extremes stay whole)."""
    finite = values[np.isfinite(values)]
    if not finite.size:
        return 0.0, 1.0
    low, high = float(finite.min()), float(finite.max())
    margin = pad * (high - low) if high > low else max(abs(high) * 0.02, 1e-3)
    return low - margin, high + margin


def importances(study: optuna.Study) -> tuple[dict[str, dict[str, float]], str | None]:
    """Optuna's parameter importances per objective over the FEASIBLE complete trials.

    Returns ``(importances, None)``, or ``({}, reason)`` when Optuna cannot
    compute them (too few trials, a single parameter value, ...).
    """
    trials = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
              if t.user_attrs.get("feasible") is True and t.values
              and all(math.isfinite(v) for v in t.values)]
    if len(trials) < 2:
        return {}, (f"Optuna cannot compute parameter importances from {len(trials)} feasible "
                    "complete trial" + ("" if len(trials) == 1 else "s") + " (it needs at least 2)")
    result = {}
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Optuna warns whenever a target is given
            copy = optuna.create_study(directions=study.directions)
            copy.add_trials(trials)
            for i, (name, direction) in enumerate(zip(objective_names(study), study.directions)):
                # PED-ANOVA (Optuna's default evaluator; deterministic, no extra packages)
                # assumes lower is better.
                sign = 1.0 if direction == optuna.study.StudyDirection.MINIMIZE else -1.0
                result[name] = optuna.importance.get_param_importances(
                    copy, evaluator=optuna.importance.PedAnovaImportanceEvaluator(),
                    target=lambda t, i=i, sign=sign: sign * t.values[i])
    except Exception as exc:  # Optuna's own checks: say why on the page
        problem = " ".join(str(exc).split()) or type(exc).__name__
        return {}, f"Optuna could not compute parameter importances: {problem}"
    finally:
        optuna.logging.set_verbosity(verbosity)
    if not any(result.values()):
        return {}, "Optuna returned no parameter importances (no parameter varies)"
    return result, None


def importance_figure(values: dict[str, dict[str, float]], title: str, path: Path) -> Path:
    """Horizontal bars: importance of each parameter, one group per objective."""
    params = sorted({p for v in values.values() for p in v},
                    key=lambda p: -max(v.get(p, 0.0) for v in values.values()))
    fig = Figure(figsize=(9, 1.6 + 0.45 * len(params) * max(1, len(values)) ** 0.5),
                 layout="constrained")
    ax = fig.subplots()
    height = 0.8 / len(values)
    positions = np.arange(len(params))
    for i, (objective, importance) in enumerate(values.items()):
        bars = [importance.get(p, 0.0) for p in params]
        offset = (i - (len(values) - 1) / 2) * height
        ax.barh(positions + offset, bars, height=height * 0.95, color=f"C{i}",
                label=f"objective {axis_label(objective)}")
        for y, value in zip(positions + offset, bars):
            ax.text(value + 0.01, y, f"{value:.2f}", va="center", fontsize=9)
    ax.set_yticks(positions, params)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.12)
    ax.set_xlabel("importance (Optuna PED-ANOVA, normalized to sum 1) [-]")
    ax.set_title(title, fontsize=12)
    ax.grid(True, axis="x", alpha=0.4)
    ax.legend(fontsize=9, loc="lower right")
    return save(fig, path)


# =============================================================================
# Page: blocks rendered as Markdown (tables.md) and HTML (index.html)
# =============================================================================

@dataclass(frozen=True)
class Heading:
    text: str
    level: int = 2


@dataclass(frozen=True)
class Paragraph:
    text: str
    html_only: bool = False


@dataclass(frozen=True)
class Table:
    header: Sequence[str]
    rows: Sequence[Sequence[str]]
    caption: str = ""
    #: Per column: "l" or "r" (default: first column left, the others right).
    align: str = ""

    def alignment(self) -> str:
        return self.align or "l" + "r" * (len(self.header) - 1)


@dataclass(frozen=True)
class Code:
    text: str


@dataclass(frozen=True)
class FigureRef:
    file: str
    caption: str
    #: Shown only in HTML (Markdown keeps the tables and notes).
    html_only: bool = field(default=True)


Block = Heading | Paragraph | Table | Code | FigureRef


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown(title: str, blocks: Sequence[Block]) -> str:
    """Headings, notes, tables and code as GitHub Markdown (HTML-only blocks, such as the
    figures, left out)."""
    lines = [f"# {title}", ""]
    shown = [b for b in blocks if not getattr(b, "html_only", False)]
    for i, block in enumerate(shown):
        if isinstance(block, Heading):
            following = next((b for b in shown[i + 1:] if isinstance(b, Heading)
                              and b.level <= block.level), None)
            end = shown.index(following) if following is not None else len(shown)
            if end > i + 1:  # a heading over figures only is left out
                lines += ["#" * block.level + " " + block.text, ""]
        elif isinstance(block, Paragraph):
            lines += [block.text, ""]
        elif isinstance(block, Table):
            if block.caption:
                lines += [f"**{block.caption}**", ""]
            lines.append("| " + " | ".join(_md_cell(h) for h in block.header) + " |")
            lines.append("|" + "|".join(":---" if a == "l" else "---:"
                                        for a in block.alignment()) + "|")
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
            lines.append("")
        elif isinstance(block, Code):
            lines += ["```", block.text.rstrip("\n"), "```", ""]
        elif isinstance(block, FigureRef):
            lines += [f"![{block.caption}]({block.file})", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 0 auto;
       max-width: 1200px; padding: 1em 2em 3em; color: #1c1c1c; line-height: 1.45; }
h1 { font-size: 1.6em; border-bottom: 2px solid #345; padding-bottom: .2em; }
h2 { font-size: 1.3em; margin-top: 1.8em; border-bottom: 1px solid #bbb; }
h3 { font-size: 1.1em; margin-top: 1.4em; }
table { border-collapse: collapse; margin: .6em 0 1.2em; font-size: .92em; }
caption { text-align: left; font-weight: bold; padding-bottom: .3em; }
th, td { border: 1px solid #c8ccd2; padding: .25em .6em; }
th { background: #eef2f7; }
td.r { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1.2em 0 2em; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: .92em; color: #333; margin-top: .3em; }
pre { background: #f5f6f8; padding: .7em; overflow-x: auto; font-size: .85em; }
nav a { margin-right: 1em; }
.note { color: #444; }
"""


def _html_text(text: str) -> str:
    """Escape, then keep `code` spans readable."""
    escaped = html.escape(text)
    parts = escaped.split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


def render_html(title: str, blocks: Sequence[Block]) -> str:
    """One self-contained page: inline CSS, figures by relative path, a table of contents."""
    body, toc = [], []
    headings = 0
    for block in blocks:
        if isinstance(block, Heading):
            headings += 1
            anchor = f"s{headings}"
            if block.level == 2:
                toc.append(f'<a href="#{anchor}">{html.escape(block.text)}</a>')
            body.append(f'<h{block.level} id="{anchor}">{html.escape(block.text)}</h{block.level}>')
        elif isinstance(block, Paragraph):
            body.append(f'<p class="note">{_html_text(block.text)}</p>')
        elif isinstance(block, Table):
            cells = ["<table>"]
            if block.caption:
                cells.append(f"<caption>{html.escape(block.caption)}</caption>")
            cells.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in block.header)
                         + "</tr>")
            align = block.alignment()
            for row in block.rows:
                cells.append("<tr>" + "".join(
                    f'<td class="{align[i] if i < len(align) else "r"}">{html.escape(str(c))}</td>'
                    for i, c in enumerate(row)) + "</tr>")
            cells.append("</table>")
            body.append("\n".join(cells))
        elif isinstance(block, Code):
            body.append(f"<pre>{html.escape(block.text)}</pre>")
        elif isinstance(block, FigureRef):
            body.append(f'<figure><a href="{html.escape(block.file)}"><img src="{html.escape(block.file)}" '
                        f'alt="{html.escape(block.caption)}"></a>'
                        f"<figcaption>{_html_text(block.caption)}</figcaption></figure>")
    nav = f"<nav>{' '.join(toc)}</nav>" if toc else ""
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
            f"<h1>{html.escape(title)}</h1>\n{nav}\n" + "\n".join(body) + "\n</body>\n</html>\n")


# =============================================================================
# Assembly: the design part and the controller-file entry point
# =============================================================================

INDEX = "index.html"
TABLES = "tables.md"
#: Every file name a report can write, by figure.
FIGURE_FILES = {
    "time_nom": "time_nom.png", "time_M1": "time_m1.png", "time_M2": "time_m2.png",
    "controller_bode": "controller_bode.png",
    "loop_gain": "loop_gain.png", "loop_gain_C1": "loop_gain_c1.png",
    "loop_gain_C2": "loop_gain_c2.png",
    # Two-sensor controllers only: the loop gain of each sensor channel.
    "loop_channels": "loop_channels.png", "loop_channels_C1": "loop_channels_c1.png",
    "loop_channels_C2": "loop_channels_c2.png",
    "plant": "plant.png",
}
SET_COLUMNS = {"nom": "Mnom", "M1": "worst of M1", "M2": "worst of M2"}
K1_VALUES = {"low": bm.NOMINAL_PARAMETERS["k1_low"], "high": bm.NOMINAL_PARAMETERS["k1_high"]}


@dataclass
class Report:
    """What a report wrote, and the numbers it shows."""

    out_dir: Path
    files: list[Path] = field(default_factory=list)        # figures, then tables.md, index.html
    evaluation: Evaluation | None = None
    margins: dict[tuple[str, str], Margins] = field(default_factory=dict)  # (role, slope)
    notes: list[str] = field(default_factory=list)
    #: One line per design for the terminal (``compare``: its V's and feasibility).
    summary: list[str] = field(default_factory=list)

    @property
    def figures(self) -> list[Path]:
        return [p for p in self.files if p.suffix == ".png"]

    @property
    def index(self) -> Path:
        return self.out_dir / INDEX


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    value = float(value)
    if math.isnan(value):
        return "-"
    if math.isinf(value):
        return "∞" if value > 0 else "-∞"
    return f"{value:.{digits}f}"


def controller_name(controller: AnyController, fallback: str) -> str:
    name = controller.spec.get("name")
    return str(name) if isinstance(name, str) and name.strip() else fallback


def _prepare(out_dir: Path) -> Path:
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".report-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot write the report there "
                         f"({exc.strerror or exc})") from None
    return out_dir


# --- Tables -------------------------------------------------------------------


def measures_table(evaluation: Evaluation, column_roles: dict[str, str]) -> Table:
    header = ["measure", "unit", "weight γα_i"] + [f"{SET_COLUMNS[s]} ({column_roles[s]})"
                                                   for s in ("nom", "M1", "M2")]
    rows = []
    for name, weight in zip(bm.MEASURE_NAMES, bm.WEIGHTS):
        cells = [name, bm.MEASURE_UNITS[name], f"{weight:g}"]
        for s in ("nom", "M1", "M2"):
            m = evaluation.measures.get(s)
            cells.append("-" if m is None else _fmt(m[name]))
        rows.append(cells)
    return Table(header, rows, "Table I: performance measures (worst case over each set)", "llr" + "rrr")


def cost_table(evaluation: Evaluation) -> Table:
    row = [_fmt(evaluation.V_nom, 2), _fmt(evaluation.V1, 2), _fmt(evaluation.V2, 2),
           _fmt(evaluation.V, 2), "yes" if evaluation.feasible else
           f"no ({len(evaluation.violations)} violation{'s' if len(evaluation.violations) != 1 else ''})"]
    return Table(["V_nom", "V1", "V2", f"V = {bm.BETA_NOM} V_nom + {bm.BETA_1:g} V1 + {bm.BETA_2} V2",
                  "feasible"], [row], "Table II: cost and feasibility", "rrrrl")


def violations_table(evaluation: Evaluation) -> Table:
    rows = [[v.constraint, v.model, v.controller, v.case, _fmt(v.value, 4), _fmt(v.limit, 4),
             _fmt(v.amount, 4)] for v in evaluation.violations]
    return Table(["constraint", "model", "controller", "case", "value", "limit", "amount"], rows,
                 "Violated constraints", "llllrrr")


def shown_models_table(evaluation: Evaluation, runs: list[TimeRun]) -> Table:
    rows = []
    for r in runs:
        costs = [run_cost(x) for x in scored_runs(evaluation, r.key)]
        finite = [c for c in costs if math.isfinite(c)]
        spread = "-" if not finite else f"{min(finite):.2f} .. {max(finite):.2f}"
        rows.append([SET_COLUMNS[r.key], r.model.name, r.run.spec.controller,
                     _fmt(run_cost(r.run), 2), spread, str(len(costs))])
    return Table(["set", "model shown", "controller", "its run cost", "run costs in the set",
                  "models"], rows, "Models in the time-response figures (the worst run of each set)",
                 "lllrrr")


def _crossings(values, freqs, fmt: str) -> str:
    return ", ".join(fmt.format(v, f) for v, f in zip(values, freqs)) or "none"


def _margin_cells(m: Margins) -> list[str]:
    return [_fmt(m.gain, 3), _fmt(m.gain_db, 1), _fmt(m.gain_hz, 1),
            _fmt(m.lower_gain, 3), _fmt(m.upper_gain, 3), _fmt(m.phase_deg, 1), _fmt(m.phase_hz, 1),
            _fmt(m.delay_s * 1e3, 3), _fmt(m.delay_samples, 2),
            _fmt(m.ms, 2), _fmt(m.ms_db, 1), _fmt(m.ms_hz, 1)]


def _crossing_cells(m: Margins) -> list[str]:
    return [_crossings(m.all_gains, m.all_gain_hz, "{:.3g} at {:.3g} Hz"),
            _crossings(m.all_phases_deg, m.all_phase_hz, "{:.1f}° at {:.3g} Hz")]


def margins_table(loops: dict[str, list[LoopAnalysis]], labels: dict[str, str]) -> Table:
    """The margins of every loop analysed, one row per controller and gear slope.

    A multi-sensor controller's row holds the margins of its total loop gain
    ``L = L_m + L_a`` (the closed loop's); a row per channel follows with the
    margins of that channel's loop gain alone (the other part removed), whose
    closed-loop column is ``-``.
    """
    rows = []
    for role, analyses in loops.items():
        for a in analyses:
            m = a.margins
            slope = f"k1_{a.slope} = {K1_VALUES[a.slope]:g}"
            label = f"{labels[role]}: {channel_names(a)}" if a.channels else labels[role]
            rows.append([label, slope] + _margin_cells(m)
                        + [f"{stability_text(a)} ({a.spectral_radius:.5f})"]
                        + _crossing_cells(m))
            for name, channel in a.channel_margins.items():
                sub, what, _ = CHANNELS[name]
                rows.append([f"{labels[role]}: L_{sub} alone ({what})", slope]
                            + _margin_cells(channel) + ["-"] + _crossing_cells(channel))
    header = ["controller", "gear slope [Nm/rad]", "GM [-]", "GM [dB]", "at [Hz]",
              "GM lower [-]", "GM upper [-]", "PM [deg]",
              "at [Hz]", "delay margin [ms]", "[samples]", "Ms [-]", "Ms [dB]", "at [Hz]",
              "closed loop (spectral radius)", "all gain crossings of -180°", "all phase margins"]
    caption = "Loop margins: Mnom linearized, L = P(z) z^-1 C(z)"
    if any(a.channels for analyses in loops.values() for a in analyses):
        caption += ("; two-sensor: L = L_m + L_a, L_m = C_m(z) z^-1 G_qm(z), "
                    "L_a = C_a(z) z^-1 G_a(z), each channel also alone")
    return Table(header, rows, caption, "ll" + "r" * 12 + "lll")


def structure_text(controller: AnyController) -> str:
    """``"pid"``; a multi-sensor controller with its parts: ``"two_sensor (pid + tf)"``."""
    if not is_multi_sensor(controller):
        return controller.structure
    parts = " + ".join(part.structure for part in controller_parts(controller).values())
    return f"{controller.structure} ({parts})"


def _tf_code(title: str, controller: Controller, suffix: str = "") -> str:
    num, den = controller.transfer_function()
    return (f"# {title}\nnum{suffix} = [{', '.join(repr(float(v)) for v in num)}]\n"
            f"den{suffix} = [{', '.join(repr(float(v)) for v in den)}]")


def controllers_blocks(controllers: list[tuple[str, AnyController]]) -> list[Block]:
    """The controllers table (structure, order, file) and their transfer functions.

    A multi-sensor controller gets a row for the file and one per part (its
    structure and order), and one transfer function per part, ``num_m``/``den_m``
    (e_m -> u) and ``num_a``/``den_a`` (e_a -> u).
    """
    rows, code = [], []
    for label, c in controllers:
        rows.append([label, c.structure, str(c.order), json.dumps(c.to_dict())])
        if not is_multi_sensor(c):
            code.append(_tf_code(label, c))
            continue
        for name, part in controller_parts(c).items():
            sub, what, unit = CHANNELS[name]
            rows.append([f"{label}: part C_{sub}, e_{sub} → u ({what})", part.structure,
                         str(part.order), f'its "{name}" entry'])
            code.append(_tf_code(f"{label}: part C_{sub}(z), e_{sub} = -({what}) -> u [Nm], "
                                 f"gain {unit}", part, f"_{sub}"))
    text = f"As discrete transfer functions in powers of z^-1 (Ts = {bm.SAMPLE_TIME} s):"
    if any(is_multi_sensor(c) for _, c in controllers):
        text = (f"As discrete transfer functions in powers of z^-1 (Ts = {bm.SAMPLE_TIME} s), "
                "a two-sensor controller one per part, u = C_m(e_m) + C_a(e_a):")
    return [Table(["controller", "structure", "order", "controller file"], rows, "Controllers",
                  "llrl"),
            Paragraph(text),
            Code("\n\n".join(code))]


# --- The design part -----------------------------------------------------------


def design_report(out_dir: Path, c2: AnyController, c1: AnyController | None,
                  names: dict[str, str], comparisons: list[tuple[str, AnyController]] = (),
                  report: Report | None = None,
                  evaluator: Evaluator | None = None) -> tuple[Report, list[Block]]:
    """Evaluate the design (C1, C2) and draw its figures; return the report and page blocks.

    ``names`` maps ``"C1"`` and ``"C2"`` to display names. ``comparisons`` are
    extra controllers overlaid in the controller Bode plot only.
    """
    report = report or Report(out_dir)
    same = c1 is None or c1.key() == c2.key()
    c1 = c2 if c1 is None else c1
    evaluation = (evaluator or Evaluator()).evaluate(c2, None if same else c1)
    report.evaluation = evaluation
    controllers = {"C1": c1, "C2": c2, "C1=C2": c2}
    if same:
        labels = {"C1=C2": f"C1 = C2 = {names['C2']}", "C2": f"C2 = {names['C2']}",
                  "C1": f"C1 = {names['C2']}"}
        roles = {"C1=C2": c2}
    else:
        labels = {"C1": f"C1 = {names['C1']}", "C2": f"C2 = {names['C2']}", "C1=C2": "C1 = C2"}
        roles = {"C1": c1, "C2": c2}
    blocks: list[Block] = []
    files = report.files

    # Tables first: they are what the figures illustrate.
    column_roles = {"nom": "C1" if not same else "C1=C2", "M1": "C2", "M2": "C2"}
    blocks += [Heading("Results"), measures_table(evaluation, column_roles), cost_table(evaluation)]
    if not evaluation.feasible:
        blocks.append(violations_table(evaluation))
    if any(m is None for m in evaluation.measures.values()):
        blocks.append(Paragraph("A dash marks a set with a diverged run: it has no measures, "
                                "and its V is undefined."))

    runs = simulate_runs(evaluation, controllers, labels)
    blocks += [Heading("Time responses (paper Fig. 8-10)"), shown_models_table(evaluation, runs)]
    for r in runs:
        name = FIGURE_FILES[f"time_{r.key}"]
        files.append(time_response_figure(r, out_dir / name))
        what = "Mnom" if r.key == "nom" else f"{r.model.name}, the worst run of {r.key}"
        blocks.append(FigureRef(name, f"Tool position, motor torque and disturbances for {what} "
                                      f"with {labels[r.run.spec.controller]}. Windows W1..W8 shaded, "
                                      "e_i (peak to peak, dotted) and Ts_i (dashed) marked."))

    bode_items = [(labels[role] if not same else names["C2"], c) for role, c in roles.items()]
    bode_items += list(comparisons)
    name = FIGURE_FILES["controller_bode"]
    files.append(controller_bode_figure(bode_items, out_dir / name))
    inputs = ("per sensor input: the motor part C_m, e_m → u, and the tool-acceleration part "
              "C_a, e_a → u" if any(is_multi_sensor(c) for _, c in bode_items) else "e → u")
    blocks += [Heading("Controller frequency response (paper Fig. 15, 16)"),
               FigureRef(name, "Magnitude and phase of " + ", ".join(l for l, _ in bode_items)
                         + f" ({inputs}).")]

    loops: dict[str, list[LoopAnalysis]] = {}
    blocks.append(Heading("Loop gain, margins and sensitivity (Mnom, linearized)"))
    for role, controller in roles.items():
        analyses = [analyze_loop(NOMINAL, controller, s) for s in LOOP_SLOPES]
        loops[role] = analyses
        for a in analyses:
            report.margins[(role, a.slope)] = a.margins
        name = FIGURE_FILES["loop_gain" if same else f"loop_gain_{role}"]
        what = "L = L_m + L_a" if is_multi_sensor(controller) else "L = P(z)·z⁻¹·C(z)"
        files.append(loop_figure(f"Loop gain {what} of Mnom with {labels[role]}", analyses,
                                 K1_VALUES, out_dir / name))
        blocks.append(FigureRef(name, f"Loop gain with {labels[role]}: the plant linearized at "
                                      "k1_low and k1_high, zero-order hold, the 0.5 ms measurement "
                                      "delay; gain and phase margins marked (python-control "
                                      "stability_margins), and the sensitivity S = 1/(1+L)."))
        if is_multi_sensor(controller):
            name = FIGURE_FILES["loop_channels" if same else f"loop_channels_{role}"]
            files.append(channel_figure(
                f"Loop gain per sensor channel of Mnom with {labels[role]}: L = L_m + L_a, "
                "broken at the plant input\nL_m = C_m(z)·z⁻¹·G_qm(z) (motor angle), "
                "L_a = C_a(z)·z⁻¹·G_a(z) (tool acceleration)",
                [(labels[role], analyses)], K1_VALUES, out_dir / name))
            blocks.append(FigureRef(name, f"The loop gain of each sensor channel of {labels[role]} "
                                          "alone beside their sum L (whose margins are above): "
                                          "L_m through the motor angle, L_a through the tool "
                                          "acceleration (G_a: the plant's linearized acceleration "
                                          "output), each behind the one-sample delay."))
    blocks += [margins_table(loops, {role: role.replace("=", " = ") for role in roles}),
               Paragraph("Margins of the linearized loop at one gear slope; the benchmark's "
                         f"robustness runs use gain x{bm.ROBUST_GAIN:g} and Td = "
                         f"{bm.ROBUST_DELAY_SAMPLES * bm.SAMPLE_TIME * 1e3:g} ms, i.e. "
                         f"{(bm.ROBUST_DELAY_SAMPLES - bm.DELAY_SAMPLES) * bm.SAMPLE_TIME * 1e3:g} ms "
                         "beyond the loop's own delay. GM is the gain margin closest to 1 "
                         "(python-control's pick); GM lower is the largest gain factor below 1 "
                         "and GM upper the smallest above 1 at which a -180° crossing reaches -1: "
                         "the linear loop is stable between them (a loop with a lower margin is "
                         "conditionally stable: it goes unstable when its gain drops); the delay margin is the least extra delay that puts a "
                         "gain crossover at -180°.")]

    sets = model_sets()
    highlight = {r.key: r.model.name for r in runs}
    name = FIGURE_FILES["plant"]
    files.append(plant_figure(NOMINAL, {"M1": sets["M1"], "M2": sets["M2"]}, highlight,
                                      out_dir / name))
    blocks += [Heading("Plant frequency responses (paper Fig. 11-13)"),
               FigureRef(name, "Motor torque to motor acceleration of the linearized plant: Mnom in "
                               "its stiff and least stiff gear region, and every model of M1 and M2 "
                               "in the stiff region; the models shown in the time responses drawn "
                               "thick.")]
    blocks.append(Heading("Controllers"))
    blocks += controllers_blocks([(labels[role], c) for role, c in roles.items()])
    return report, blocks


def write_pages(report: Report, title: str, blocks: list[Block]) -> None:
    tables = report.out_dir / TABLES
    tables.write_text(markdown(title, blocks))
    index = report.out_dir / INDEX
    index.write_text(render_html(title, blocks))
    report.files += [tables, index]


# --- Entry points -----------------------------------------------------------------


def report_controller_files(c2_path: str | Path, c1_path: str | Path | None = None,
                            out_dir: str | Path | None = None,
                            evaluator: Evaluator | None = None) -> Report:
    """Report of a design given as controller files (``c1_path`` defaults to C2).

    The default folder is ``results/<C2 file stem>/report``.
    """
    try:
        c2 = load(c2_path)
        c1 = load(c1_path) if c1_path else None
    except ControllerFileError as exc:
        raise InputError(str(exc)) from None
    out = _prepare(Path(out_dir) if out_dir else Path("results") / Path(c2_path).stem / "report")
    names = {"C2": controller_name(c2, Path(c2_path).name)}
    names["C1"] = controller_name(c1, Path(c1_path).name) if c1 is not None else names["C2"]
    report, blocks = design_report(out, c2, c1, names, evaluator=evaluator)
    source = f"`{c2_path}`" + (f" (C2) and `{c1_path}` (C1)" if c1_path else " (C1 = C2)")
    head: list[Block] = [Paragraph(f"Report of the controller file{'s' if c1_path else ''} {source} "
                                   "on the Moberg-Öhr-Gunnarsson flexible-manipulator benchmark."),
                         Paragraph(f"The tables as Markdown: `{TABLES}`.", html_only=True)]
    title = f"Benchmark report: {names['C2']}" if c1 is None else \
        f"Benchmark report: C1 = {names['C1']}, C2 = {names['C2']}"
    write_pages(report, title, head + blocks)
    return report


def report_study_file(study_path: str | Path, out_dir: str | Path | None = None,
                      evaluator: Evaluator | None = None) -> Report:
    """Report of a study: its best feasible controller(s) and the study figures.

    The default folder is ``results/<name>/report``.
    """
    return study_report(Path(study_path), out_dir, evaluator)


# =============================================================================
# Study files: the best feasible controller(s), then the optimization
# =============================================================================

#: Study figure files per role; the suffix is "" for one study, "_c1"/"_c2" for target both.
STUDY_FIGURES = ("history{}.png", "pareto{}.png", "importance{}.png")
PARETO_ROWS = 25

_STATES = (("complete", optuna.trial.TrialState.COMPLETE), ("failed", optuna.trial.TrialState.FAIL),
           ("running", optuna.trial.TrialState.RUNNING), ("pruned", optuna.trial.TrialState.PRUNED),
           ("waiting", optuna.trial.TrialState.WAITING))


def _suffix(role: str, n_studies: int) -> str:
    return "" if n_studies == 1 else f"_{role.lower()}"


def _summary_table(loaded, studies: dict[str, optuna.Study],
                   best: dict[str, optuna.trial.FrozenTrial | None]) -> Table:
    rows = []
    for role, study in studies.items():
        trials = study.get_trials(deepcopy=False)
        counts = {label: sum(t.state == state for t in trials) for label, state in _STATES}
        complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
        feasible = sum(t.user_attrs.get("feasible") is True for t in complete)
        share = f" ({100 * feasible / len(complete):.0f} %)" if complete else ""
        trial = best[role]
        values = "-" if trial is None else ", ".join(
            f"{n} = {v:.4f}" for n, v in zip(objective_names(study), trial.values))
        rows.append([study.study_name, role, loaded.study.structure, loaded.study.sampler_name,
                     ", ".join(objective_names(study)),
                     ", ".join(f"{counts[k]} {k}" for k, _ in _STATES if counts[k] or k != "waiting"),
                     f"{feasible}/{len(complete)}{share}",
                     "none feasible" if trial is None else f"trial {trial.number} "
                     f"({trial.user_attrs.get('source', '?')}): {values}"])
    return Table(["study", "role", "structure", "sampler", "objectives", "trials", "feasible",
                  "best feasible"], rows, "Study", "llllllrl")


def _best_table(studies, best) -> Table:
    rows = []
    for role, study in studies.items():
        trial = best[role]
        if trial is None:
            continue
        rows.append([study.study_name, str(trial.number), str(trial.user_attrs.get("source", "?"))]
                    + [_fmt(trial.user_attrs.get(k), 4) for k in V_COLUMNS])
    return Table(["study", "trial", "source"] + list(V_COLUMNS), rows,
                 "Best feasible trials as stored (the evaluation above recomputes them)", "lll"
                 + "r" * len(V_COLUMNS))


def _pareto_table(study: optuna.Study) -> Table:
    criteria, _ = pareto_criteria(study)
    frame = pareto_frame(study)
    extra = [c for c in ("V_nom", "V1", "V2", "V") if c not in criteria]
    rows = [[str(int(r["number"])), str(r["source"])] + [_fmt(r[c], 4) for c in criteria + extra]
            for _, r in frame.head(PARETO_ROWS).iterrows()]
    more = f" (first {PARETO_ROWS} of {len(frame)})" if len(frame) > PARETO_ROWS else ""
    return Table(["trial", "source"] + [axis_label(c) for c in criteria + extra], rows,
                 f"Pareto set of {study.study_name} over {', '.join(map(axis_label, criteria))}"
                 f"{more}", "ll" + "r" * (len(criteria) + len(extra)))


def optimization_blocks(studies: dict[str, optuna.Study], out: Path, report: Report) -> list[Block]:
    """History, Pareto and importance figures (and tables) of every study."""
    blocks: list[Block] = [Heading("Optimization")]
    for role, study in studies.items():
        suffix = _suffix(role, len(studies))
        history, pareto, importance = (name.format(suffix) for name in STUDY_FIGURES)
        if len(studies) > 1:
            blocks.append(Heading(f"Study {study.study_name} (role {role})", 3))
        report.files.append(history_figure(
            study, f"Optimization history of {study.study_name}", out / history))
        blocks.append(FigureRef(history, "The objective of every trial against trial number "
                                "and against time: complete trials at their value, trials stopped "
                                "early at their lower bound (the value they were proven above), "
                                "diverged ones at the top edge; the line is the best feasible value "
                                "so far. Points off the scale are drawn at its top edge."))
        written = pareto_figure(study, f"Pareto set of {study.study_name}",
                                              out / pareto)
        criteria, _ = pareto_criteria(study)
        if written is None:
            reason = "a single criterion: the Pareto set is the best trial" if len(criteria) < 2 \
                else "no feasible trial yet"
            report.notes.append(f"{study.study_name}: no Pareto figure ({reason})")
            blocks.append(Paragraph(f"No Pareto figure for {study.study_name}: {reason}."))
        else:
            report.files.append(written)
            blocks.append(FigureRef(pareto, "Every feasible trial and the Pareto set over "
                                    + ", ".join(map(axis_label, criteria))
                                    + " (all minimized)."))
            blocks.append(_pareto_table(study))
        values, problem = importances(study)
        if problem is not None:
            report.notes.append(f"{study.study_name}: {problem}")
            blocks.append(Paragraph(f"Parameter importances of {study.study_name}: {problem}."))
        else:
            report.files.append(importance_figure(
                values, f"Parameter importances of {study.study_name} (feasible trials)",
                out / importance))
            blocks.append(FigureRef(importance, "Optuna's parameter importances (PED-ANOVA: how much "
                                    "each parameter matters for reaching the best 10 % of the "
                                    "feasible complete trials), per objective."))
            first = next(iter(values.values()))
            params = sorted({p for v in values.values() for p in v},
                            key=lambda p: (-first.get(p, 0.0), p))
            blocks.append(Table(["parameter"] + [f"importance for {o}" for o in values],
                                [[p] + [_fmt(v.get(p), 3) for v in values.values()] for p in params],
                                "Parameter importances"))
    return blocks


def study_report(path: Path, out_dir: str | Path | None,
                 evaluator: Evaluator | None = None) -> Report:
    loaded = load_study_file(path)
    settings = loaded.study
    try:
        studies = load_studies(settings.storage_url, settings.name, settings.target)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    best = {role: best_trial(study) for role, study in studies.items()}
    controllers = {}
    for role, trial in best.items():
        if trial is None:
            continue
        try:
            controllers[role] = from_dict(trial.user_attrs.get("controller"))
        except ControllerError as exc:
            raise InputError(f"{path}: trial {trial.number} of study "
                             f"{studies[role].study_name!r} holds no usable controller: {exc}") from None
    out = _prepare(Path(out_dir) if out_dir else settings.results_dir / "report")
    report = Report(out)

    blocks: list[Block] = [
        Paragraph(f"Report of the study file `{path}` (target {settings.target}, storage "
                  f"`{settings.storage_url}`): its best feasible controller"
                  f"{'s' if len(studies) > 1 else ''} on the benchmark, then the optimization."),
        Paragraph("The tables as Markdown: `tables.md`.", html_only=True),
        _summary_table(loaded, studies, best)]
    if len(controllers) == len(studies):
        names = {role: f"trial {best[role].number} of {studies[role].study_name}"
                 for role in controllers}
        if settings.target == "both":
            c1, c2 = controllers["C1"], controllers["C2"]
        else:
            (role, c2), = controllers.items()
            c1 = None
            names = {"C1": names[role], "C2": names[role]}
            if role == "C1":
                blocks.append(Paragraph("Target c1 tunes C1 on Mnom only; the M1 and M2 columns "
                                        "show the same controller used as C2."))
        reported = {c2.key()} | ({c1.key()} if c1 is not None else set())
        comparisons = [(f"start: {entry}", c) for entry, c in loaded.enqueued
                       if c.key() not in reported]
        report, design = design_report(out, c2, c1, names, comparisons, report, evaluator)
        blocks.append(_best_table(studies, best))
        blocks += design
    else:
        missing = ", ".join(studies[r].study_name for r in studies if r not in controllers)
        note = f"no feasible trial yet in {missing}: no controller figures"
        report.notes.append(note)
        blocks.append(Paragraph(f"No controller report: {note}."))
    blocks += optimization_blocks(studies, out, report)
    title = f"Study report: {settings.name}"
    write_pages(report, title, blocks)
    return report
