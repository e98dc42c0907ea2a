"""The smooth closed loop: one sample with the softplus gear, its transposed
Jacobian, and :class:`Engine`, which rolls them out forward and backward
(compiled C through :mod:`objectives.compiled`, else CasADi's VM).
The mathematics: ``docs/surrogate.md``.
"""

from __future__ import annotations

import ctypes
import threading

import casadi as ca
import numpy as np

from objectives import benchmark as bm
from objectives import loop
from objectives.compiled import compile_library, fill_template
from objectives.plant import N_PARAMETERS, plant_rhs, rk4_step
from objectives.sensors import MOTOR_ONLY, Sensor, loop_tag
from objectives.surrogate.realizations import realization_size

__all__ = ["N_OUTPUTS", "Engine", "adjoint_function", "engine", "step_function"]

#: Outputs of one sample of the loop, ``[z_k, u_k]`` (tool position, torque).
N_OUTPUTS = 2


def step_function(order: int, sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> ca.Function:
    """One sample of the closed loop with the smooth gear, width as an input.

    ``step(state, inputs, params, gear_width) -> (next_state, [z_k, u_k])``;
    ``state, inputs, params`` as in :func:`objectives.loop.step_function`
    for the loop with ``sensors`` (built from the same pieces), which for a
    fixed ``gear_width`` it equals. The sensors' outputs take the same smooth
    gear (a measured tool acceleration depends on the gear torque).
    """
    s = loop.loop_symbols(order) if sensors == MOTOR_ONLY else None
    width = ca.SX.sym("gear_width")
    if s is None:
        s = loop.loop_symbols(order, sensors, width)
    rhs = lambda x_, um, v_, p_: plant_rhs(x_, um, v_, p_, width)  # noqa: E731
    x_next = rk4_step(rhs, s.x, s.motor_torque, s.tool_torque, s.p, bm.SAMPLE_TIME,
                      bm.RK4_SUBSTEPS)
    return ca.Function(f"tuner_surrogate_step_n{order}{loop_tag(sensors)}",
                       [s.state, s.inputs, s.params, width],
                       [ca.vertcat(x_next, s.rest_next), s.outputs],
                       ["state", "inputs", "params", "gear_width"], ["next_state", "outputs"])


def adjoint_function(order: int, step: ca.Function | None = None,
                     sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> ca.Function:
    """The transposed Jacobian of one sample, applied to adjoint seeds.

    ``adjoint(state, inputs, params, gear_width, next_state_bar, outputs_bar)
    -> (state_bar, realization_bar)``: for ``y = [next_state; outputs]`` of
    :func:`step_function` and ``ybar = [next_state_bar; outputs_bar]``,
    ``state_bar = (dy/dstate)^T ybar`` and ``realization_bar = (dy/dr)^T ybar``
    with ``r`` the controller's slice of ``params`` (:func:`realization`).
    ``step`` must be :func:`step_function` of the same order and ``sensors``.
    """
    step = step or step_function(order, sensors)
    S = ca.SX.sym("state", step.size1_in(0))
    I = ca.SX.sym("inputs", step.size1_in(1))
    P = ca.SX.sym("params", step.size1_in(2))
    W = ca.SX.sym("gear_width")
    next_state, outputs = step(S, I, P, W)
    lam = ca.SX.sym("next_state_bar", step.size1_in(0))
    seed = ca.SX.sym("outputs_bar", N_OUTPUTS)
    y, ybar = ca.vertcat(next_state, outputs), ca.vertcat(lam, seed)
    r = P[N_PARAMETERS:N_PARAMETERS + realization_size(order, len(sensors))]
    return ca.Function(f"tuner_surrogate_adjoint_n{order}{loop_tag(sensors)}",
                       [S, I, P, W, lam, seed],
                       [ca.jtimes(y, S, ybar, True), ca.jtimes(y, r, ybar, True)],
                       ["state", "inputs", "params", "gear_width", "next_state_bar",
                        "outputs_bar"], ["state_bar", "realization_bar"])


class Engine:
    """Forward rollouts and reverse sweeps of the smooth loop for one controller
    order and one loop's sensors.

    Compiled to C when possible (cached in :func:`objectives.compiled.cache_dir`),
    else run in CasADi's virtual machine.
    """

    _VM_CHUNK = 2000

    def __init__(self, order: int, compiled: bool = True,
                 sensors: tuple[Sensor, ...] = MOTOR_ONLY):
        self.order = order
        self.sensors = sensors
        self.step = step_function(order, sensors)
        self.adjoint_step = adjoint_function(order, self.step, sensors)
        self.n_state = self.step.size1_in(0)
        self.n_inputs = self.step.size1_in(1)
        self.n_real = realization_size(order, len(sensors))
        self.name = f"tuner_surrogate_n{order}{loop_tag(sensors)}"
        library = None
        if compiled:
            driver = fill_template("surrogate.c", name=self.name,
                                   step=self.step.name(), adjoint=self.adjoint_step.name(),
                                   ns=self.n_state, ni=self.n_inputs, nr=self.n_real,
                                   zbound=repr(float(bm.Z_BOUND)))
            library = compile_library(self.name, [self.step, self.adjoint_step], driver,
                                      (f"{self.name}_forward", f"{self.name}_adjoint"),
                                      label=loop.build_label(order, sensors),
                                      what="the smooth loop and its adjoint")
        self.compiled = library is not None
        if self.compiled:
            lib = ctypes.CDLL(str(library))
            dp, lp = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_long)
            self._forward = lib[f"{self.name}_forward"]
            self._forward.argtypes = [dp, dp, dp, ctypes.c_long, dp, dp, dp, lp]
            self._forward.restype = ctypes.c_int
            self._adjoint = lib[f"{self.name}_adjoint"]
            self._adjoint.argtypes = [dp, dp, dp, ctypes.c_long, dp, dp, dp, dp]
            self._adjoint.restype = ctypes.c_int
        self._vm: dict[tuple[str, int], ca.Function] = {}
        self._vm_lock = threading.Lock()

    @staticmethod
    def _p(array: np.ndarray | None):
        return None if array is None else array.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def forward(self, params: np.ndarray, width: float, inputs: np.ndarray,
                store: bool = False) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray | None]:
        """Roll out ``inputs`` (``n x n_inputs``: w, v, one noise per sensor) from rest.

        Returns ``(z [m], u [Nm], bounded, states)``; ``states`` (``(n + 1) x
        n_state``, for :meth:`adjoint`) only with ``store``. A run that leaves
        ``|z| < Z_BOUND`` or turns non-finite stops there: ``bounded`` is
        False and the samples after it are NaN.
        """
        params = np.ascontiguousarray(params, dtype=float)
        inputs = np.ascontiguousarray(inputs, dtype=float)
        n = inputs.shape[0]
        if not self.compiled:
            return self._vm_forward(params, width, inputs, store)
        z, u = np.full(n, np.nan), np.full(n, np.nan)
        states = np.zeros((n + 1, self.n_state)) if store else None
        done = ctypes.c_long(0)
        status = self._forward(self._p(params), self._p(np.array([width], dtype=float)),
                               self._p(inputs), n, self._p(z), self._p(u), self._p(states),
                               ctypes.byref(done))
        if status not in (0, 3):
            raise RuntimeError(f"the compiled surrogate rollout failed (status {status})")
        return z, u, status == 0, states

    def adjoint(self, params: np.ndarray, width: float, inputs: np.ndarray, states: np.ndarray,
                gz: np.ndarray, gu: np.ndarray) -> np.ndarray:
        """``sum_k gz_k dz_k/dr + gu_k du_k/dr`` over a stored forward rollout.

        ``r`` is the realization; the sum is the exact reverse-mode derivative.
        """
        params = np.ascontiguousarray(params, dtype=float)
        inputs = np.ascontiguousarray(inputs, dtype=float)
        gz, gu = np.ascontiguousarray(gz, dtype=float), np.ascontiguousarray(gu, dtype=float)
        if not self.compiled:
            return self._vm_adjoint(params, width, inputs, states, gz, gu)
        grad = np.zeros(self.n_real)
        status = self._adjoint(self._p(params), self._p(np.array([width], dtype=float)),
                               self._p(inputs), inputs.shape[0], self._p(states), self._p(gz),
                               self._p(gu), self._p(grad))
        if status:
            raise RuntimeError(f"the compiled surrogate adjoint failed (status {status})")
        return grad

    # -- CasADi VM fallback ----------------------------------------------------
    def _vm_function(self, kind: str, n: int) -> ca.Function:
        with self._vm_lock:
            if (kind, n) in self._vm:
                return self._vm[(kind, n)]
            ns, ni = self.n_state, self.n_inputs
            P = ca.MX.sym("params", self.step.size1_in(2))
            W = ca.MX.sym("gear_width")
            if kind == "forward":
                S = ca.MX.sym("state", ns)
                I = ca.MX.sym("inputs", ni, n)
                states, outputs = self.step.mapaccum(n)(S, I, ca.repmat(P, 1, n),
                                                        ca.repmat(W, 1, n))
                function = ca.Function(f"{self.name}_vm_forward{n}", [S, I, P, W],
                                       [states, outputs])
            else:  # one reverse step per column, the columns backwards in time
                lam = ca.MX.sym("lam", ns)
                column = ca.MX.sym("column", ns + ni + N_OUTPUTS)
                lam_new, g = self.adjoint_step(column[:ns], column[ns:ns + ni], P, W, lam,
                                               column[ns + ni:])
                back = ca.Function("back", [lam, column, P, W], [lam_new, g])
                L = ca.MX.sym("lam", ns)
                columns = ca.MX.sym("columns", ns + ni + N_OUTPUTS, n)
                lams, gs = back.mapaccum(n)(L, columns, ca.repmat(P, 1, n), ca.repmat(W, 1, n))
                function = ca.Function(f"{self.name}_vm_back{n}", [L, columns, P, W],
                                       [lams[:, -1], ca.sum2(gs)])
            self._vm[(kind, n)] = function
            return function

    def _vm_forward(self, params, width, inputs, store):
        n = inputs.shape[0]
        states = np.zeros((self.n_state, n + 1))
        outputs = np.full((N_OUTPUTS, n), np.nan)
        bounded = True
        for first in range(0, n, self._VM_CHUNK):
            length = min(self._VM_CHUNK, n - first)
            s, o = self._vm_function("forward", length)(
                states[:, first], inputs[first:first + length].T, params, width)
            s, o = np.array(s), np.array(o)
            with np.errstate(invalid="ignore"):
                bad = ~(np.all(np.isfinite(s), axis=0) & np.isfinite(o[1])
                        & (np.abs(o[0]) < bm.Z_BOUND))
            if bad.any():           # stop at the first bad sample, as the C driver does
                last = int(np.argmax(bad))
                outputs[:, first:first + last] = o[:, :last]
                bounded = False
                break
            states[:, first + 1:first + 1 + length] = s
            outputs[:, first:first + length] = o
        return outputs[0].copy(), outputs[1].copy(), bounded, states.T.copy() if store else None

    def _vm_adjoint(self, params, width, inputs, states, gz, gu):
        n = inputs.shape[0]
        lam, grad = np.zeros(self.n_state), np.zeros(self.n_real)
        for end in range(n, 0, -self._VM_CHUNK):
            first = max(0, end - self._VM_CHUNK)
            index = np.arange(end - 1, first - 1, -1)      # backwards in time
            columns = np.vstack([states[index].T, inputs[index].T, gz[index], gu[index]])
            lam, g = self._vm_function("back", index.size)(lam, columns, params, width)
            lam = np.array(lam).ravel()
            grad += np.array(g).ravel()
        return grad


_ENGINES: dict[tuple[int, bool, tuple[Sensor, ...]], Engine] = {}
_ENGINES_LOCK = threading.Lock()


def engine(order: int, compiled: bool = True,
           sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> Engine:
    """The cached :class:`Engine` of a controller order and a loop's sensors."""
    key = (order, compiled, sensors)
    with _ENGINES_LOCK:
        if key not in _ENGINES:
            _ENGINES[key] = Engine(order, compiled, sensors)
        return _ENGINES[key]
