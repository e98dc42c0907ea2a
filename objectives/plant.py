"""The four-mass flexible manipulator, written once as CasADi expressions.

Everything that needs the dynamics derives it from :func:`plant_rhs`: the
discrete closed loop (:mod:`objectives.loop`), the linearized model
(:func:`linearize`) and, through the smooth gear, gradients.

States ``x = [qm, qa1, qa2, qa3, dqm, dqa1, dqa2, dqa3]`` (angles on the motor
side of the gear, rad and rad/s); inputs are the motor-side torque ``u + w``
and the tool torque ``v`` [Nm]; the parameter vector follows
:data:`objectives.benchmark.PARAMETER_NAMES`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import casadi as ca
import numpy as np

from objectives import benchmark as bm

N_STATES = 8
N_PARAMETERS = len(bm.PARAMETER_NAMES)
Slope = Literal["low", "mid", "high"]   # a gear slope that linearize takes: k1_low, mean, k1_high


def _ramp(s, smooth_width: float | None):
    """max(s, 0), or its softplus smoothing eps*log(1+exp(s/eps))."""
    if smooth_width is None:
        return ca.fmax(s, 0)
    eps = smooth_width
    # Written as max(s,0) + eps*log1p(exp(-|s|/eps)) so it never overflows.
    return ca.fmax(s, 0) + eps * ca.log1p(ca.exp(-ca.fabs(s) / eps))


def gear_torque(delta, k1_low, k1_high, k1_pos, smooth_width: float | None = None):
    """Gear spring torque g(delta) [Nm] of the five-segment odd elasticity.

    Slopes ``k1_low`` for ``|delta| < k1_pos/2``, the mean slope up to
    ``k1_pos`` and ``k1_high`` beyond. With ``smooth_width`` [rad] the ramps
    are softplus-smoothed (for gradients only; evaluation uses the exact one).
    Works on CasADi symbols and on plain floats.
    """
    k1_mid = (k1_low + k1_high) / 2
    half_pos = k1_pos / 2
    r = lambda s: _ramp(s, smooth_width)  # noqa: E731
    return (k1_low * delta
            + (k1_mid - k1_low) * (r(delta - half_pos) - r(-delta - half_pos))
            + (k1_high - k1_mid) * (r(delta - k1_pos) - r(-delta - k1_pos)))


def gear_segment(deflection, k1_pos):
    """Index 0..4 of the gear segment holding ``deflection`` (CasADi or float).

    The kinks of :func:`gear_torque` are at ``±k1_pos/2``
    and ``±k1_pos``; a deflection exactly on a kink counts to the inner
    segment (g is continuous there, so either is exact).
    """
    half = k1_pos / 2
    return (2 + (deflection > half) + (deflection > k1_pos)
            - (deflection < -half) - (deflection < -k1_pos))


def plant_rhs(x, motor_torque, tool_torque, p, smooth_width: float | None = None):
    """dx/dt of the four-mass model (BENCHMARK.md §1) as a CasADi expression."""
    P = dict(zip(bm.PARAMETER_NAMES, ca.vertsplit(p)))
    qm, qa1, qa2, qa3, dqm, dqa1, dqa2, dqa3 = ca.vertsplit(x)
    tau1 = (gear_torque(qm - qa1, P["k1_low"], P["k1_high"], P["k1_pos"], smooth_width)
            + P["d1"] * (dqm - dqa1))
    tau2 = P["k2"] * (qa1 - qa2) + P["d2"] * (dqa1 - dqa2)
    tau3 = P["k3"] * (qa2 - qa3) + P["d3"] * (dqa2 - dqa3)
    return ca.vertcat(
        dqm, dqa1, dqa2, dqa3,
        (motor_torque - tau1 - P["fm"] * dqm) / P["Jm"],
        (tau1 - tau2 - P["fa1"] * dqa1) / P["Ja1"],
        (tau2 - tau3 - P["fa2"] * dqa2) / P["Ja2"],
        (tau3 + tool_torque - P["fa3"] * dqa3) / P["Ja3"],
    )


def tool_position(x, p):
    """Tool position z = (l1 qa1 + l2 qa2 + l3 qa3) / n [m]."""
    P = dict(zip(bm.PARAMETER_NAMES, ca.vertsplit(p)))
    return (P["l1"] * x[1] + P["l2"] * x[2] + P["l3"] * x[3]) / P["n"]


def tool_acceleration(x, motor_torque, tool_torque, p, smooth_width: float | None = None):
    """Tool acceleration a = (l1 ddqa1 + l2 ddqa2 + l3 ddqa3) / n [m/s^2] (BENCHMARK.md §9).

    The tool position's linear map applied to the accelerations of
    :func:`plant_rhs` at ``x`` with the inputs held: the right-hand
    derivative of the tool velocity, known once the torque is.
    """
    accelerations = plant_rhs(x, motor_torque, tool_torque, p, smooth_width)[N_STATES // 2:]
    return tool_position(accelerations, p)


def motor_angle(x, motor_torque, tool_torque, p, smooth_width: float | None = None):
    """Motor angle qm [rad], the benchmark's measured output."""
    return x[0]


#: An output function: ``f(x, motor_torque, tool_torque, p, smooth_width=None)``.
OutputFunction = Callable[..., Any]

#: The plant's outputs a sensor can measure, by name: ``f(x, motor_torque,
#: tool_torque, p, smooth_width)`` at a sample instant with the inputs held
#: over the sample. A new quantity is added by :func:`register_output` (and
#: its sensor by :func:`objectives.sensors.register_sensor`); everything else
#: is derived from it.
OUTPUTS: dict[str, OutputFunction] = {"motor_angle": motor_angle,
                                      "tool_acceleration": tool_acceleration}
#: Every function a name was ever bound to: the compiled loops are cached by
#: the output's name, so a name never changes its meaning within a process.
_BOUND: dict[str, OutputFunction] = dict(OUTPUTS)
_BUILTIN_OUTPUTS = frozenset(OUTPUTS)


def register_output(name: str, output: OutputFunction) -> None:
    """Make ``output`` measurable by sensors as ``name``.

    Parameters
    ----------
    name : str
        The output's key in :data:`OUTPUTS`, e.g. ``"motor_velocity"``.
    output : callable
        ``f(x, motor_torque, tool_torque, p, smooth_width=None)``, a CasADi
        expression of the states :func:`plant_rhs` integrates (e.g. ``x[4]``,
        the motor velocity); it must not restate the dynamics.

    Raises
    ------
    ValueError
        If ``name`` is, or once was, bound to another function in this process.
    """
    if not name.isidentifier():
        raise ValueError(f"output name {name!r} must be an identifier")
    if _BOUND.get(name, output) is not output:
        raise ValueError(f"plant output {name!r} is already bound to another function")
    _BOUND[name] = OUTPUTS[name] = output


def unregister_output(name: str) -> None:
    """Remove an output added by :func:`register_output` (the benchmark's stay)."""
    if name in _BUILTIN_OUTPUTS:
        raise ValueError(f"plant output {name!r} is the benchmark's own")
    OUTPUTS.pop(name, None)


def rhs_function(smooth_width: float | None = None) -> ca.Function:
    """``f(x, motor_torque, tool_torque, p) -> dx/dt`` as a CasADi Function."""
    x = ca.SX.sym("x", N_STATES)
    um = ca.SX.sym("motor_torque")
    v = ca.SX.sym("tool_torque")
    p = ca.SX.sym("p", N_PARAMETERS)
    return ca.Function("plant_rhs", [x, um, v, p],
                       [plant_rhs(x, um, v, p, smooth_width)],
                       ["x", "motor_torque", "tool_torque", "p"], ["dx"])


def rk4_step(f: ca.Function, x, motor_torque, tool_torque, p, dt: float, substeps: int):
    """Classic RK4 over ``dt`` in ``substeps`` equal substeps, inputs held."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, motor_torque, tool_torque, p)
        k2 = f(x + h / 2 * k1, motor_torque, tool_torque, p)
        k3 = f(x + h / 2 * k2, motor_torque, tool_torque, p)
        k4 = f(x + h * k3, motor_torque, tool_torque, p)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def segment_deflection(params: np.ndarray, k1: Slope) -> float:
    """A gear deflection [rad] strictly inside the segment with slope ``k1``."""
    k1_pos = params[bm.PARAMETER_NAMES.index("k1_pos")]
    return {"low": 0.0, "mid": 0.75 * k1_pos, "high": 2.0 * k1_pos}[k1]


#: :func:`_jacobians` by the outputs it covers (a registered output adds one).
_JACOBIANS: dict[tuple[str, ...], ca.Function] = {}


def _jacobians() -> ca.Function:
    """``(x, p) -> (A, B, Bv, E, then Cy, Dy, Dyv for each of OUTPUTS)``."""
    function = _JACOBIANS.get(tuple(OUTPUTS))
    if function is None:
        x = ca.SX.sym("x", N_STATES)
        um = ca.SX.sym("um")
        v = ca.SX.sym("v")
        p = ca.SX.sym("p", N_PARAMETERS)
        dx = plant_rhs(x, um, v, p)
        z = tool_position(x, p)
        outputs = []
        for output in OUTPUTS.values():
            y = output(x, um, v, p)
            outputs += [ca.jacobian(y, x), ca.jacobian(y, um), ca.jacobian(y, v)]
        function = _JACOBIANS[tuple(OUTPUTS)] = ca.Function(
            "plant_jacobians", [x, p],
            [ca.jacobian(dx, x), ca.jacobian(dx, um), ca.jacobian(dx, v), ca.jacobian(z, x),
             *outputs])
    return function


def _linearized(params: np.ndarray, k1: Slope) -> list[np.ndarray]:
    """:func:`_jacobians` at a deflection inside the gear segment ``k1``."""
    x0 = np.zeros(N_STATES)
    x0[0] = segment_deflection(params, k1)  # qm - qa1 inside the segment
    return [np.array(m, dtype=float) for m in _jacobians()(x0, params)]


def _output_jacobians(jacobians: list[np.ndarray], output: str) -> list[np.ndarray]:
    """``[Cy, Dy, Dyv]`` of one of :data:`OUTPUTS` in :func:`_linearized`'s list."""
    if output not in OUTPUTS:
        raise ValueError(f"unknown plant output {output!r} (one of {', '.join(OUTPUTS)})")
    first = 4 + 3 * list(OUTPUTS).index(output)
    return jacobians[first:first + 3]


def linearize(params: np.ndarray, k1: Slope = "high"):
    """Linearized model (paper eq. 13-15) at the gear segment ``k1``.

    Returns
    -------
    A, B, C, E, Bv : numpy arrays
        ``dx = A x + B (u + w) + Bv v``, ``y = C x``, ``z = E x``. The paper's
        B has both torque inputs as columns of J^-1; B and Bv are its first
        and last columns. ``C`` is the measured motor angle's row.
    """
    jacobians = _linearized(params, k1)
    A, B, Bv, E = jacobians[:4]
    C = _output_jacobians(jacobians, "motor_angle")[0]
    return A, B, C, E, Bv


def linearize_output(params: np.ndarray, output: str,
                     k1: Slope = "high"):
    """One of :data:`OUTPUTS` of the model linearized at ``k1`` (as :func:`linearize`).

    Returns
    -------
    Cy, Dy, Dyv : numpy arrays
        ``y = Cy x + Dy (u + w) + Dyv v``, from the same Jacobians.
    """
    Cy, Dy, Dyv = _output_jacobians(_linearized(params, k1), output)
    return Cy, Dy, Dyv


def resonance_frequencies_hz(params: np.ndarray, k1: Slope) -> np.ndarray:
    """Open-loop resonance frequencies [Hz], ascending.

    The damped frequencies, Im(lambda)/(2 pi), of the complex eigenvalue
    pairs of the linearized A at the gear segment ``k1``.
    """
    eigenvalues = np.linalg.eigvals(linearize(params, k1)[0])
    return np.sort(eigenvalues.imag[eigenvalues.imag > 0]) / (2 * np.pi)
