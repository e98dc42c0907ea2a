"""Mixed-sensitivity H-infinity controllers, reduced by balanced truncation (issue 21, item 2).

The design model is the plant of :func:`objectives.plant.linearize` (the CasADi
Jacobians of :mod:`objectives.plant`) at one gear slope, from the motor torque
to the measured motor angle (its row from :func:`objectives.constraints.linear_output`),
continuous time, with two changes:

- **The delay.** The measurement delay (``DELAY_SAMPLES`` samples) plus half a
  sample for the zero-order hold, as a second-order Padé approximation.
  A continuous design because python-control's ``hinfsyn`` (SLICOT ``sb10ad``)
  and ``balred`` (``ab09ad``/``ab09md``) are continuous-time only; the reduced
  controller is mapped to Ts by Tustin.
- **A shift.** Every plant pole is moved left by ``SHIFT`` rad/s: the rigid-body
  pole at s = 0 violates ``sb10ad``'s rank condition on the imaginary axis
  (``[A - jwI, B1; C2, D21]``: the reference does not reach that mode).

The weights (``control.mixsyn``, ``u = K (r - y)``):

- ``W1 = (s/M + wb)/(s + wb A)``: the sensitivity is below ``1/W1``, so
  ``|S| < M`` at high frequencies and ``|S| < A`` (=> integral action) at low
  ones, ``wb = 2 pi bandwidth_hz``. Its pole at ``-wb A`` (not 0) keeps the
  same rank condition; the controller gets a stable pole there (a near-integrator).
- ``W2 = control_weight`` (constant, per Nm/rad): the control effort ``K S``.

No complementary-sensitivity weight: robustness (gain x2.5, Td = 2 ms) is
left to the peak ``M`` and to the search that starts from the design.

:func:`reduce` truncates the controller to a fixed order by balanced
truncation (``control.balred``): a stable controller by ``ab09ad``; one with
poles at Re s >= 0 by ``ab09md``, which keeps that unstable part whole and
truncates the stable part only (the order asked includes it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import control
import numpy as np
import scipy.linalg

from objectives import benchmark as bm
from objectives.constraints import linear_output
from objectives.models import NOMINAL
from objectives.plant import Slope, linearize

#: The delay of the design model [s]: the measurement delay and half a sample (ZOH).
DESIGN_DELAY = (bm.DELAY_SAMPLES + 0.5) * bm.SAMPLE_TIME
#: Order of the delay's Padé approximation.
PADE_ORDER = 2
#: How far every plant pole is moved left [rad/s] (the rigid-body pole off s = 0).
SHIFT = 1e-3
#: The design methods of :class:`HinfDesign`.
METHODS = ("loop_shaping", "mixed_sensitivity")
#: Where the loop-shaping weight's integrator sits [rad/s] (a stable pole, so
#: that balanced truncation's stable branch takes it; z = 1 - 5e-7 at Ts).
INTEGRATOR_SHIFT = 1e-3
#: The sensitivity weight's low-frequency floor A: |S| < A there (integral action).
LOW_FREQUENCY_SENSITIVITY = 1e-4


@dataclass(frozen=True)
class HinfDesign:
    """The knobs of a design, with their defaults.

    Attributes
    ----------
    method : str
        ``"loop_shaping"`` (Glover-McFarlane, :func:`loop_shaping_controller`)
        or ``"mixed_sensitivity"`` (:func:`generalized_plant`, ``hinfsyn``).
    shaping_gain : float
        Loop shaping: the shaping weight is this times the reference PID.
    gamma_factor : float
        Loop shaping: ``gamma`` over the optimal ``gamma_min`` (> 1; larger
        stays closer to the shaped loop).
    bandwidth_hz : float
        Mixed sensitivity: ``wb / 2 pi`` of ``W1``, about where ``|S|`` reaches 1.
    control_weight : float
        Mixed sensitivity: ``W2`` [per Nm/rad]; larger gives a smaller gain.
    disturbance_weight : float
        Mixed sensitivity: the input disturbance's weight (the S G block).
    peak : float
        Mixed sensitivity: ``M``, the bound of ``|S|`` at high frequencies.
    slope : str
        The gear slope of the design model (``"low"``, ``"mid"``, ``"high"``).
    shift : float
        How far the design model's poles (and zeros) move left [rad/s].
    """

    method: str = "loop_shaping"
    shaping_gain: float = 1.2
    gamma_factor: float = 1.2
    bandwidth_hz: float = 3.0
    control_weight: float = 0.01
    disturbance_weight: float = 1.0
    peak: float = 2.0
    slope: str = "mid"
    shift: float = SHIFT


def design_plant(parameters: tuple[float, ...] = NOMINAL.parameters,
                 slope: Slope = "mid", shift: float = SHIFT) -> control.StateSpace:
    """The continuous design model from the motor torque to the measured motor
    angle: the linearized plant, shifted by ``SHIFT``, times the Padé delay."""
    A, B, _, _, _ = linearize(np.array(parameters), slope)
    Cq, Dq = linear_output(tuple(parameters), "motor_angle", slope)
    n = A.shape[0]
    plant = control.ss(A - shift * np.eye(n), B[:, :1], Cq[None, :], [[Dq]])
    delay = control.ss(control.tf(*control.pade(DESIGN_DELAY, PADE_ORDER)))
    return cast(control.StateSpace, control.series(delay, plant))


def loop_shaping_controller(design: HinfDesign = HinfDesign(),
                            parameters: tuple[float, ...] = NOMINAL.parameters
                            ) -> tuple[control.StateSpace, float]:
    """The Glover-McFarlane loop-shaping controller ``K = W K_inf`` (``u = K e``)
    and its ``gamma``.

    The shaping weight ``W`` is ``shaping_gain`` times the reference PID
    (continuous, its integrator at ``-INTEGRATOR_SHIFT``, see :data:`objectives.benchmark.REFERENCE_PID`);
    ``K_inf`` is the central controller that robustly stabilizes the
    normalized coprime factors of ``G W`` at ``gamma = gamma_factor gamma_min``
    (Skogestad and Postlethwaite, eq. 9.66-9.70, D = 0), from two Riccati
    equations (``scipy.linalg.solve_continuous_are``).
    """
    Kp, Ki, Kd, Tf = (bm.REFERENCE_PID[key] for key in ("Kp", "Ki", "Kd", "Tf"))
    pid = (control.tf([Kp], [1]) + control.tf([Ki], [1, INTEGRATOR_SHIFT])
           + control.tf([Kd, 0], [Tf, 1]))
    weight = control.ss(pid) * design.shaping_gain
    shaped = control.series(weight, design_plant(parameters, cast(Slope, design.slope), design.shift))
    A, B, C = (np.asarray(m, dtype=float) for m in (shaped.A, shaped.B, shaped.C))
    try:
        X = scipy.linalg.solve_continuous_are(A, B, C.T @ C, np.eye(1))
        Z = scipy.linalg.solve_continuous_are(A.T, C.T, B @ B.T, np.eye(1))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"loop-shaping synthesis failed: {exc}") from None
    gamma = design.gamma_factor * float(np.sqrt(1 + max(np.linalg.eigvals(X @ Z).real)))
    L = (1 - gamma ** 2) * np.eye(A.shape[0]) + X @ Z
    ZC = np.linalg.solve(L.T, Z @ C.T)
    k_inf = control.ss(A - B @ B.T @ X + gamma ** 2 * ZC @ C, gamma ** 2 * ZC, B.T @ X, 0)
    # K_inf is for positive feedback, u = W K_inf y; with e = -y, K = -W K_inf.
    return cast(control.StateSpace, -control.series(k_inf, weight)), gamma


def generalized_plant(design: HinfDesign = HinfDesign(),
                      parameters: tuple[float, ...] = NOMINAL.parameters) -> control.StateSpace:
    """The generalized plant ``P``: inputs ``[r, d, u]``, outputs ``[z1, z2, e]``.

    ``e = r - G (u + disturbance_weight d)``, ``z1 = W1 e``, ``z2 = W2 u``:
    mixsyn's S/KS problem plus an input disturbance ``d`` (the S G block),
    which stops the controller from cancelling the plant's lightly damped
    poles (a cancellation that the other gear slopes undo: S/KS alone gave
    designs unstable at k1_low).
    """
    G = design_plant(parameters, cast(Slope, design.slope), design.shift)
    Ag, Bg, Cg = (np.asarray(m, dtype=float) for m in (G.A, G.B, G.C))
    wb = 2 * np.pi * design.bandwidth_hz
    w1 = control.ss(control.tf([1 / design.peak, wb], [1, wb * LOW_FREQUENCY_SENSITIVITY]))
    a1, b1, c1, d1 = (float(np.asarray(m).item()) for m in (w1.A, w1.B, w1.C, w1.D))
    n, kd = Ag.shape[0], design.disturbance_weight
    A = np.zeros((n + 1, n + 1))
    A[:n, :n] = Ag
    A[n, :n] = -b1 * Cg[0]
    A[n, n] = a1
    B = np.zeros((n + 1, 3))                 # [r, d, u]
    B[:n, 1] = kd * Bg[:, 0]
    B[:n, 2] = Bg[:, 0]
    B[n, 0] = b1
    C = np.zeros((3, n + 1))                 # [z1, z2, e]
    C[0, :n] = -d1 * Cg[0]
    C[0, n] = c1
    C[2, :n] = -Cg[0]
    D = np.zeros((3, 3))
    D[0, 0] = d1
    D[1, 2] = design.control_weight
    D[2, 0] = 1.0
    return cast(control.StateSpace, control.ss(A, B, C, D))


def hinf_controller(design: HinfDesign = HinfDesign(),
                    parameters: tuple[float, ...] = NOMINAL.parameters
                    ) -> tuple[control.StateSpace, float]:
    """The full-order controller ``K(s)`` (``u = K e``) of ``design.method`` and its ``gamma``.

    Raises
    ------
    ValueError
        For an unknown method, or if the synthesis fails.
    """
    if design.method == "loop_shaping":
        return loop_shaping_controller(design, parameters)
    if design.method == "mixed_sensitivity":
        return mixed_sensitivity_controller(design, parameters)
    raise ValueError(f"unknown method {design.method!r} (use {' or '.join(METHODS)})")


def mixed_sensitivity_controller(design: HinfDesign = HinfDesign(),
                                 parameters: tuple[float, ...] = NOMINAL.parameters
                                 ) -> tuple[control.StateSpace, float]:
    """The full-order H-infinity controller ``K(s)`` of :func:`generalized_plant`
    (``u = K e``, ``e = r - y``) and the achieved closed-loop norm ``gamma``.

    Raises
    ------
    ValueError
        If the synthesis fails (SLICOT's error as the message).
    """
    try:
        K, _, gamma, _ = control.hinfsyn(generalized_plant(design, parameters), 1, 1)
    except Exception as exc:   # slycot raises its own arithmetic/value errors
        raise ValueError(f"H-infinity synthesis failed: {str(exc).strip().splitlines()[0]}") from None
    return cast(control.StateSpace, K), float(gamma)


def reduce(controller: control.StateSpace, order: int) -> control.StateSpace:
    """``controller`` truncated to ``order`` states by balanced truncation
    (``control.balred``; an unstable part is kept whole, see the module
    docstring). A controller of at most ``order`` states is returned as it is."""
    if order < 1:
        raise ValueError(f"the order must be at least 1, got {order}")
    if controller.nstates <= order:
        return controller
    return cast(control.StateSpace, control.balred(controller, order))


def discretize(controller: control.StateSpace) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``(A, B, C, D)`` of ``controller`` mapped to Ts by Tustin, ``B`` and
    ``C`` as vectors (the shape of an ``ss`` controller file)."""
    discrete: Any = control.c2d(controller, bm.SAMPLE_TIME, method="tustin")
    A, B, C, D = (np.asarray(m, dtype=float) for m in (discrete.A, discrete.B, discrete.C, discrete.D))
    return A, B[:, 0], C[0], float(D[0, 0])


def hinf_realization(order: int, design: HinfDesign = HinfDesign(),
                     parameters: tuple[float, ...] = NOMINAL.parameters
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The discrete ``(A, B, C, D)`` (from ``e = -y`` to ``u``) of the design
    reduced to ``order`` states: :func:`hinf_controller`, :func:`reduce`,
    :func:`discretize`."""
    controller, _ = hinf_controller(design, parameters)
    return discretize(reduce(controller, order))
