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
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.linalg

from objectives import benchmark as bm
from objectives.constraints import discrete_plant, linear_output
from objectives.models import NOMINAL
from objectives.plant import N_STATES, Slope, linearize

#: The controller order: 8 plant states, the delay line and the disturbance.
ORDER = N_STATES + bm.DELAY_SAMPLES + 1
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
    phi, gamma, gamma_v, Cq, E = design_model(tuple(parameters), slope)
    nx, d = phi.shape[0], delay_samples
    if d < 1:
        raise ValueError("the LQG design needs a measurement delay of at least one sample")
    n = nx + d + 1
    w = n - 1
    # Augmented model xi+ = Fa xi + Ga u, y = H xi.
    Fa = np.zeros((n, n))
    Fa[:nx, :nx] = phi
    Fa[:nx, w] = gamma                       # the disturbance acts like u
    Fa[nx, :nx] = Cq                         # line[0] <- qm
    Fa[nx + 1:nx + d, nx:nx + d - 1] = np.eye(d - 1)
    Fa[w, w] = 1.0
    Ga = np.zeros(n)
    Ga[:nx] = gamma
    H = np.zeros(n)
    H[nx + d - 1] = 1.0
    # LQR on the plant states.
    velocity = np.zeros(nx)
    velocity[nx // 2] = 1.0                  # dqm
    Q = (tool_weight * np.outer(E, E) / TOOL_SCALE_M ** 2
         + velocity_weight * np.outer(velocity, velocity) / VELOCITY_SCALE ** 2)
    R = np.array([[1.0]])
    try:
        P = scipy.linalg.solve_discrete_are(phi, gamma[:, None], Q, R)
        K = np.linalg.solve(R + gamma @ P @ gamma[:, None], (gamma @ P @ phi)[None, :]).ravel()
        noise = (motor_noise ** 2 * np.outer(Ga, Ga)
                 + tool_noise ** 2 * np.outer(np.r_[gamma_v, np.zeros(d + 1)],
                                              np.r_[gamma_v, np.zeros(d + 1)]))
        noise[w, w] += drift_noise ** 2
        S = scipy.linalg.solve_discrete_are(Fa.T, H[:, None], noise,
                                            np.array([[bm.NOISE_STD ** 2]]))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"no stabilizing Riccati solution: {exc}") from None
    M = S @ H / (H @ S @ H + bm.NOISE_STD ** 2)      # filter gain
    Kbar = np.zeros(n)
    Kbar[:nx] = K
    Kbar[w] = 1.0                            # cancel the estimated disturbance
    F = Fa - np.outer(Ga, Kbar)
    I_MH = np.eye(n) - np.outer(M, H)
    A_c = F @ I_MH
    B_c = -F @ M
    C_c = -Kbar @ I_MH
    D_c = float(Kbar @ M)
    if not all(np.all(np.isfinite(m)) for m in (A_c, B_c, C_c)) or not np.isfinite(D_c):
        raise ValueError("the LQG design gave non-finite matrices")
    return A_c, B_c, C_c, D_c
