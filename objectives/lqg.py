"""LQG controllers from the linearized, discretized plant (issue 21, item 2).

The design model is the plant of :func:`objectives.constraints.discrete_plant`
(the CasADi Jacobians of :mod:`objectives.plant`, ZOH at Ts) at one gear slope,
augmented with

- the measurement delay as a shift register (``DELAY_SAMPLES`` states: the
  controller reads ``y_k = qm(k - d)``), as in
  :func:`objectives.constraints.closed_loop_matrix`;
- a constant input-torque disturbance state ``w+ = w`` acting like ``u``,
  which the Kalman filter estimates and the control law cancels
  (``u = -K x_hat - w_hat``): integral action, so the static loads leave no
  steady-state error.

State ``xi = [x (8), delay line (d), w]``, order ``8 + d + 1`` (10 at Td = 0.5 ms).
The LQR gain ``K`` (on ``x``) minimizes ``sum q_tool (z/1 mm)^2 + q_velocity
(dqm/1 rad/s)^2 + u^2`` (u in Nm); the Kalman filter (current-estimate form,
so the newest sample acts at once) assumes white torque noise on the motor
(``motor_noise`` Nm) and tool (``tool_noise`` Nm) inputs, a random-walk
disturbance (``drift_noise`` Nm per sample) and the benchmark's measurement
noise (``NOISE_STD`` rad).

With ``e = -y`` the controller is ``xc+ = A xc + B e``, ``u = C xc + D e``
with ``xc = xi_hat(k|k-1)``::

    F = Phi_a - Gamma_a Kbar,  M = Kalman gain,  H = [0 .. 0 1 0] (the line's end)
    A = F (I - M H),  B = -F M,  C = -Kbar (I - M H),  D = Kbar M

:func:`lqg_acc_realization` is the same design with the tool acceleration as
a second measurement (BENCHMARK.md §9): a second delay line, whose first tap
takes ``Ca x + Da (u + w) + Dav v`` (:func:`objectives.plant.linearize_output`:
the tool torque's direct term enters the process noise, a motor torque's would
enter through ``Gamma_a``, as the known ``u(k - d)``), ``H`` a row per sensor,
the measurement noise ``diag(NOISE_STD^2, (scale * TOOL_ACCELERATION_NOISE_STD)^2)``;
``B`` then has a column per sensor (an ``ss_multi`` controller, order ``8 + 2 d + 1``).
:func:`augmented_model` builds either model.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import cast

import numpy as np
import scipy.linalg

from objectives import benchmark as bm
from objectives.constraints import discrete_plant, linear_output
from objectives.models import NOMINAL
from objectives.plant import N_STATES, Slope, linearize, linearize_output
from objectives.sensors import loop_of

#: The controller order: 8 plant states, the delay line and the disturbance.
ORDER = N_STATES + bm.DELAY_SAMPLES + 1
#: The order of the two-sensor design: a delay line per sensor.
ACC_ORDER = N_STATES + 2 * bm.DELAY_SAMPLES + 1
MOTOR_ONLY = ("motor",)
BOTH_SENSORS = ("motor", "tool_acceleration")
#: Scales of the LQR weights: the tool position in mm, the motor velocity in rad/s.
TOOL_SCALE_M = 1e-3
VELOCITY_SCALE = 1.0


@lru_cache(maxsize=16)
def design_model(parameters: tuple[float, ...] = NOMINAL.parameters, slope: Slope = "mid"):
    """``(Phi, Gamma, Gamma_v, Cq, E)`` of the plant at ``slope``: the ZOH
    discretization from motor torque (and, the same hold, from tool torque),
    the measured motor angle's row and the tool position's row (read-only)."""
    phi, gamma = (array.copy() for array in discrete_plant(tuple(parameters), slope))
    A, B, _, E, Bv = linearize(np.array(parameters), slope)
    # Gamma_v: the tool torque held over the sample, as discrete_plant holds u.
    n = A.shape[0]
    block = np.zeros((n + 1, n + 1))
    block[:n, :n] = A
    block[:n, n] = Bv[:, 0]
    gamma_v = scipy.linalg.expm(block * bm.SAMPLE_TIME)[:n, n]
    Cq, _ = linear_output(tuple(parameters), "motor_angle", slope)
    arrays = (phi, gamma, gamma_v, Cq, np.asarray(E, dtype=float).ravel())
    for array in arrays:
        array.flags.writeable = False
    return arrays


def lqg_realization(tool_weight: float, velocity_weight: float, motor_noise: float,
                    tool_noise: float, drift_noise: float, *, slope: str = "mid",
                    parameters: tuple[float, ...] = NOMINAL.parameters,
                    delay_samples: int = bm.DELAY_SAMPLES):
    """``(A, B, C, D)`` of the LQG controller from ``e = -y`` to ``u`` (order
    ``8 + delay_samples + 1``); see the module docstring. Raises ValueError
    if a Riccati equation has no stabilizing solution."""
    model = augmented_model(tuple(parameters), slope, MOTOR_ONLY, delay_samples)
    A, B, C, D = _realize(model, tool_weight, velocity_weight, motor_noise, tool_noise,
                          drift_noise, (bm.NOISE_STD,))
    return A, B[:, 0], C, float(D[0])


def lqg_acc_realization(tool_weight: float, velocity_weight: float, motor_noise: float,
                        tool_noise: float, drift_noise: float, acceleration_noise: float = 1.0,
                        *, slope: str = "mid",
                        parameters: tuple[float, ...] = NOMINAL.parameters,
                        delay_samples: int = bm.DELAY_SAMPLES):
    """``(A, B, C, D)`` of the two-sensor LQG controller from ``(e_m, e_a) =
    -(y_m, y_a)`` to ``u``: ``B`` order x 2, ``D`` two entries (an ``ss_multi``
    realization, sensors ``motor``, ``tool_acceleration``), order ``8 + 2
    delay_samples + 1``.

    The filter also reads the tool acceleration, with the noise
    ``acceleration_noise * TOOL_ACCELERATION_NOISE_STD`` (a scale of the
    benchmark's 0.05 m/s^2); the weights are :func:`lqg_realization`'s.
    Raises ValueError if a Riccati equation has no stabilizing solution.
    """
    model = augmented_model(tuple(parameters), slope, BOTH_SENSORS, delay_samples)
    return _realize(model, tool_weight, velocity_weight, motor_noise, tool_noise, drift_noise,
                    (bm.NOISE_STD, acceleration_noise * bm.TOOL_ACCELERATION_NOISE_STD))


@dataclass(frozen=True)
class AugmentedModel:
    """The filter's model ``xi+ = Fa xi + Ga u + Gv v``, ``y = H xi`` (one row
    per sensor), ``xi = [x (8), one delay line (d) per sensor, w]``."""

    Fa: np.ndarray
    Ga: np.ndarray
    Gv: np.ndarray
    H: np.ndarray
    phi: np.ndarray          # the plant's part: for the LQR
    gamma: np.ndarray
    E: np.ndarray

    @property
    def nx(self) -> int:
        return self.phi.shape[0]


def augmented_model(parameters: tuple[float, ...], slope: str, sensors: tuple[str, ...],
                    delay_samples: int = bm.DELAY_SAMPLES) -> AugmentedModel:
    """The :class:`AugmentedModel` of the plant at ``slope`` read by ``sensors``
    (outputs of :data:`objectives.plant.OUTPUTS` via the sensors' ``output``).

    Each line's first tap takes its output at t_k, ``Cy x + Dy (u + w) + Dyv
    v`` (:func:`objectives.plant.linearize_output`), as the loop's delay lines
    do; so the measurement read at k depends on ``u(k - d)``, an input the
    filter knows (``Ga``'s entry in that line).
    """
    d = delay_samples
    if d < 1:
        raise ValueError("the LQG design needs a measurement delay of at least one sample")
    phi, gamma, gamma_v, _, E = design_model(tuple(parameters), cast(Slope, slope))
    nx, k = phi.shape[0], len(sensors)
    n = nx + k * d + 1
    w = n - 1
    Fa, Ga, Gv, H = np.zeros((n, n)), np.zeros(n), np.zeros(n), np.zeros((k, n))
    Fa[:nx, :nx] = phi
    Fa[:nx, w] = gamma                       # the disturbance acts like u
    Ga[:nx], Gv[:nx] = gamma, gamma_v
    for j, sensor in enumerate(loop_of(sensors)):
        first = nx + j * d
        Cy, Dy, Dyv = linearize_output(np.array(parameters), sensor.output, cast(Slope, slope))
        Fa[first, :nx] = np.ravel(Cy)        # line_j[0] <- y_j
        Fa[first, w] = Ga[first] = float(np.ravel(Dy)[0])   # ... + Dy (u + w)
        Gv[first] = float(np.ravel(Dyv)[0])
        Fa[first + 1:first + d, first:first + d - 1] = np.eye(d - 1)
        H[j, first + d - 1] = 1.0            # the controller reads the line's end
    Fa[w, w] = 1.0
    return AugmentedModel(Fa, Ga, Gv, H, phi, gamma, E)


def _realize(model: AugmentedModel, tool_weight: float, velocity_weight: float,
             motor_noise: float, tool_noise: float, drift_noise: float,
             measurement_std: tuple[float, ...]):
    """``(A, B, C, D)`` (``B`` order x sensors, ``D`` an entry per sensor) of the
    LQR and current-estimate Kalman filter of ``model``; the module docstring."""
    Fa, Ga, H, phi, gamma, nx = model.Fa, model.Ga, model.H, model.phi, model.gamma, model.nx
    n = Fa.shape[0]
    w = n - 1
    # LQR on the plant states.
    velocity = np.zeros(nx)
    velocity[nx // 2] = 1.0                  # dqm
    Q = (tool_weight * np.outer(model.E, model.E) / TOOL_SCALE_M ** 2
         + velocity_weight * np.outer(velocity, velocity) / VELOCITY_SCALE ** 2)
    R = np.array([[1.0]])
    V = np.diag(np.square(measurement_std))
    try:
        P = scipy.linalg.solve_discrete_are(phi, gamma[:, None], Q, R)
        K = np.linalg.solve(R + gamma @ P @ gamma[:, None], (gamma @ P @ phi)[None, :]).ravel()
        noise = motor_noise ** 2 * np.outer(Ga, Ga) + tool_noise ** 2 * np.outer(model.Gv, model.Gv)
        noise[w, w] += drift_noise ** 2
        S = scipy.linalg.solve_discrete_are(Fa.T, H.T, noise, V)
        M = np.linalg.solve(H @ S @ H.T + V, H @ S).T      # filter gain, n x sensors
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"no stabilizing Riccati solution: {exc}") from None
    Kbar = np.zeros(n)
    Kbar[:nx] = K
    Kbar[w] = 1.0                            # cancel the estimated disturbance
    F = Fa - np.outer(Ga, Kbar)
    I_MH = np.eye(n) - M @ H
    A_c = F @ I_MH
    B_c = -F @ M
    C_c = -Kbar @ I_MH
    D_c = Kbar @ M
    if not all(np.all(np.isfinite(m)) for m in (A_c, B_c, C_c, D_c)):
        raise ValueError("the LQG design gave non-finite matrices")
    return A_c, B_c, C_c, D_c
