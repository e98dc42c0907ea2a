"""The closed loop with an adaptive ODE solver per sample: slow, for checks.

Same loop as :mod:`objectives.loop` (delay line, noise, controller,
saturation, zero-order hold) but each sample is integrated by
``scipy.integrate.solve_ivp`` on the CasADi plant. Tight tolerances make it
the accuracy reference for the compiled rollout; default ones make it the
naive baseline of the speed benchmark.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.integrate

from objectives import benchmark as bm
from objectives.controller import AnyController
from objectives.loop import Response
from objectives.plant import N_STATES, OUTPUTS, rhs_function, tool_position
from objectives.sensors import loop_of


def simulate_adaptive(model_parameters: np.ndarray, controller: AnyController,
                      inputs: np.ndarray, delay_samples: int = bm.DELAY_SAMPLES, gain: float = 1.0,
                      method: str = "RK45", rtol: float = 1e-3, atol: float = 1e-6,
                      torque_limit: float = bm.TORQUE_LIMIT) -> Response:
    """Simulate ``inputs`` (``n x (2 + sensors)``: w, v, each sensor's noise,
    :func:`objectives.loop.benchmark_inputs`) with one ``solve_ivp`` per sample."""
    f = rhs_function()
    p = np.asarray(model_parameters, dtype=float)
    sensors = loop_of(controller.sensors)
    x_sym, um, v_sym = ca.SX.sym("x", N_STATES), ca.SX.sym("um"), ca.SX.sym("v")
    z_of = ca.Function("z", [x_sym], [tool_position(x_sym, p)])
    y_of = ca.Function("y", [x_sym, um, v_sym],
                       [ca.vertcat(*(OUTPUTS[s.output](x_sym, um, v_sym, p) for s in sensors))])
    A, B, C, D = controller.realization()
    x = np.zeros(N_STATES)
    xc = np.zeros(A.shape[0])
    past = np.zeros((delay_samples, len(sensors)))   # each sensor's output at k-1 .. k-d
    z = np.empty(len(inputs))
    u_out = np.empty(len(inputs))
    for k, (w, v, *noise) in enumerate(inputs):
        error = -(past[-1] + np.asarray(noise))
        u = float(np.clip(gain * (C @ xc + D @ error), -torque_limit, torque_limit))
        xc = A @ xc + B @ error
        z[k], u_out[k] = float(z_of(x)), u
        past = np.vstack([np.array(y_of(x, u + w, v)).ravel(), past[:-1]])
        solution = scipy.integrate.solve_ivp(
            lambda t, state: np.asarray(f(state, u + w, v, p)).ravel(),
            (0.0, bm.SAMPLE_TIME), x, method=method, rtol=rtol, atol=atol)
        x = solution.y[:, -1]
    return Response(z, u_out)
