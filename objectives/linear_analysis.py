"""Linear analysis of a controller on the linearized benchmark plant (python-control).

Pure benchmark maths, no figures: every frequency response and margin the
report and compare pages show is computed here.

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
  those of the total ``L``, the channels are shown beside it; an ``ss_multi``
  controller's channels are its inputs' columns ``(A, B[:, j], C, D[j])``;
* the torque-to-motor-acceleration response ``(A, B, A[4, :], B[4, :])``
  (paper Fig. 11-13).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import control
import numpy as np

from objectives import benchmark as bm
from objectives import constraints
from objectives.controller import AnyController, Controller, MultiInputController, MultiSensorController
from objectives.models import Model
from objectives.plant import Slope, linearize, linearize_output
from objectives.sensors import SensorView, loop_of

__all__ = ["AnyController", "CHANNEL_PHASE_FROM", "FrequencyResponse", "K1_VALUES",
           "LOOP_F_MAX_HZ", "LOOP_F_MIN_HZ", "LOOP_SLOPES", "LoopAnalysis", "MARGIN_F_MIN_HZ",
           "MARGIN_POINTS", "Margins", "NYQUIST_HZ", "TS", "acceleration_system", "analyze_loop",
           "channel_loop_gains", "controller_parts", "controller_system", "decibels",
           "discrete_plant", "frequency_grid_hz", "frequency_response", "is_multi_sensor",
           "loop_gain", "margins", "one_sample_delay", "plant_system", "sensitivity"]

TS = bm.SAMPLE_TIME
NYQUIST_HZ = 0.5 / TS
#: Gear slopes of the loop-gain figure and margins table.
LOOP_SLOPES = ("low", "high")
#: The gear slope values [Nm/rad] of :data:`LOOP_SLOPES` (Mnom).
K1_VALUES = {"low": bm.NOMINAL_PARAMETERS["k1_low"], "high": bm.NOMINAL_PARAMETERS["k1_high"]}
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


#: Where each sensor channel's loop-gain phase starts (see :func:`frequency_response`),
#: its :attr:`Sensor.phase_from`: the motor channel holds the integrators of the total
#: L (-360, as L); the acceleration does not see the rigid-body double integrator, so
#: L_a starts near 0 deg (-180).
CHANNEL_PHASE_FROM: SensorView[float] = SensorView(lambda sensor: sensor.phase_from)


def controller_parts(controller: AnyController) -> dict[str, Controller]:
    """The SISO parts of a controller by sensor name: ``{"motor": controller}`` for a
    motor-only controller, ``controller.parts`` for a multi-sensor one, each input's
    channel (:meth:`MultiInputController.columns`, full order) for an ``ss_multi`` one."""
    if isinstance(controller, MultiSensorController):
        return dict(controller.parts)
    if isinstance(controller, MultiInputController):
        return controller.columns()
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


def plant_system(parameters: np.ndarray, k1: Slope, output: str = "motor_angle") -> control.StateSpace:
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


def acceleration_system(parameters: np.ndarray, k1: Slope) -> control.StateSpace:
    """Continuous linearized plant at ``k1``: motor torque [Nm] to motor acceleration [rad/s^2]."""
    A, B, _, _, _ = linearize(np.asarray(parameters, dtype=float), k1)
    return control.ss(A, B, A[4:5, :], B[4:5, :])


def discrete_plant(parameters: np.ndarray, k1: Slope, output: str = "motor_angle") -> control.StateSpace:
    """:func:`plant_system` with a zero-order hold over Ts (a feedthrough stays: the
    acceleration at t_k with u_k held, BENCHMARK.md §9)."""
    return control.c2d(plant_system(parameters, k1, output), TS, "zoh")


def one_sample_delay() -> control.TransferFunction:
    """z^-1: the benchmark's 0.5 ms measurement delay."""
    return control.tf([1.0], [1.0, 0.0], TS)


def channel_loop_gains(parameters: np.ndarray, controller: AnyController,
                       k1: Slope) -> dict[str, control.StateSpace]:
    """The loop gain of each sensor channel, by sensor name (negative feedback).

    ``L_j(z) = G_j(z) z^-1 C_j(z)``: the part ``C_j`` of the controller behind
    the one-sample measurement delay and the plant from torque to the sensor's
    output, :func:`discrete_plant`. Motor-only: ``{"motor": P(z) z^-1 C(z)}``;
    ``two_sensor``: ``{"motor": L_m, "tool_acceleration": L_a}``.
    """
    parts = controller_parts(controller)
    return {sensor.name: discrete_plant(parameters, k1, sensor.output) * one_sample_delay()
            * controller_system(parts[sensor.name]) for sensor in loop_of(controller.sensors)}


def loop_gain(parameters: np.ndarray, controller: AnyController, k1: Slope) -> control.StateSpace:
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
        return decibels(self.gain)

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


def decibels(gain: float) -> float:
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

    slope: Slope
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


def analyze_loop(model: Model, controller: AnyController, slope: Slope,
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
