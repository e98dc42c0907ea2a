"""A differentiable surrogate of the benchmark cost, with exact gradients.

The true evaluator (:mod:`objectives.evaluate`) is piecewise: the gear has
kinks, the measures are maxima, peak-to-peaks and last-exit times, the cost
takes the worst model of a set. This module replaces each of these by a
smooth function with a parameter that recovers the true one in its limit, and
differentiates the result exactly (reverse-mode AD) with respect to the
controller's realization ``vec(A), vec(B), C, D`` (column-major, one column of
``B`` and entry of ``D`` per sensor; :func:`realization`). The loop is the
controller's (:mod:`objectives.sensors`): the benchmark's motor angle alone,
or with the tool acceleration of BENCHMARK.md §9 for a ``two_sensor``
controller, whose parts' block-diagonal realization is differentiated through
both channels at once.

Approximations (all parameters in :class:`SurrogateSettings`)
-------------------------------------------------------------
Closed loop
    The sample of :func:`objectives.loop.step_function` (delay line, noise,
    controller, gain, saturation; the plant by RK4 in two substeps), with the
    gear's ramps softplus-smoothed, ``max(s, 0) -> eps log(1 + exp(s/eps))``,
    ``eps = gear_width`` [rad] (:func:`objectives.plant.gear_torque`). The
    width is a run-time input of the generated code, so one compiled library
    per controller order and loop serves every width. A measured tool
    acceleration takes the same smooth gear (it contains the gear torque).
    The saturation is kept exact (``fmin/fmax``: its derivative is 0 in
    saturation, 1 outside, a valid subgradient at the corner). As
    ``gear_width -> 0`` the loop is the RK4 loop of the true gear, which
    agrees with the true (exact ZOH) rollout to about 1e-7 of the range of z
    (``tests/test_integrator.py``; for the two-sensor loop
    ``tests/test_surrogate.py``).
Smooth max
    ``smax_T(x) = T log sum_k exp(x_k / T)``: above ``max(x)`` by at most
    ``T log(len(x))`` (less where only a few samples are near the top), equal
    to it as ``T -> 0``; its gradient is the softmax of ``x / T``. A smooth
    peak-to-peak is ``smax_T(x) + smax_T(-x)``.
e1..e8 [mm]
    Smooth peak-to-peak of z over the window, temperature
    ``window_temperature_mm``.
Ts1..Ts4 [s]
    Soft last exit: ``smax_Tt over k of t_k sigma((|z_k - z_f| - band) / Tb + c)``
    with ``t_k = (k + 1) Ts`` the time since the window start, ``z_f`` the mean
    of the window's last 0.2 s (differentiated too), ``sigma`` the logistic
    function, ``Tb = band_temperature_mm``, ``Tt = time_temperature_s``,
    ``c = band_offset``. The offset (3, in units of Tb) makes a sample on the
    band count 95 %, so a ripple that barely leaves the band is not discounted;
    samples within about ``c Tb`` inside the band count partly instead (the
    proxy leans conservative). As ``Tb, Tt -> 0`` it converges to the true
    settling time, the time just after the last sample outside the band (when
    no sample is outside: ``Tt log(window)``, about 17 ms, against 0).
T_NOISE [Nm]
    Smooth peak-to-peak of the (saturated) torque u over [0.5 s, 1 s),
    temperature ``torque_temperature_nm``.
T_MAX [Nm]
    Smooth max of ``[u, -u]`` (that is, of |u|), ``torque_temperature_nm``.
T_RMS [Nm]
    Exact (it is smooth already).
Limit cycle [um]
    Smooth peak-to-peak of z over [26 s, 27 s), ``limit_cycle_temperature_um``.
Worst model of a set
    ``smax`` over the set's models of each measure with temperature
    ``model_temperature / (gamma alpha_i)`` in the measure's unit, so that
    ``model_temperature`` is in cost units: each weighted worst case is over
    by at most ``model_temperature log(10)``.
Cost
    ``V_nom, V1, V2`` the weighted sums (:data:`objectives.benchmark.WEIGHTS`)
    of the smooth worst cases, ``V_C2 = V1 + 0.3 V2``, ``V = 0.6 V_nom + V_C2``
    (C1 = C2); objectives ``"V_nom"`` (roles C1 and C2), ``"V1"``, ``"V2"``,
    ``"V_C2"``, ``"V"`` (role C2), or one of the
    15 measure names (its smooth worst over the role's scored runs).
Constraints
    Smooth penalties added to the objective, each
    ``penalty_weight * max(0, value / ((1 - constraint_margin) limit) - 1)^2``
    (zero inside the margin, continuously differentiable): the soft Ts_i of
    the settling-checked runs against 3 s (Mnom, M1) and 4 s (M2), the soft
    T_NOISE of every regular run against 5 Nm, the soft limit cycle of every
    run (the robustness runs, gain x2.5 and Td = 2 ms on Mnom, included)
    against 10 um. The margin matters for the 3 s settling limit: a window is
    3 s long, so the true constraint only fails for a response that has not
    settled when the window ends, where the proxy is near 3 s.
Linear stability
    For every run and gear slope, the spectral radius ``rho`` of
    :func:`objectives.constraints.closed_loop_matrix` (the true check's own
    matrix) is penalized by ``penalty_weight * max(0, (rho - rho0)/(1 - rho0))^2``,
    ``rho0 = exp(-spectral_margin_per_s Ts)`` (a closed-loop decay rate; 0.05 /s
    by default: feasible PIDs near the reference have modes as slow as
    0.15 /s, which a wider margin would wrongly penalize), with
    its exact derivative from the dominant eigenvalue's left and right
    eigenvectors (:func:`spectral_radius_and_gradient`; not differentiable
    where two different dominant modes tie, like any max).

Divergence
    A run (regular or robustness) whose rollout leaves ``|z| < 0.1 m`` or becomes non-finite
    (the bound of :func:`objectives.measures.is_bounded`) stops there; the
    surrogate's value is then ``inf`` and its gradient all NaN. Nothing
    raises.

Computation
    Per run, a compiled C driver (CasADi code generation of the SX sample and
    of its transposed Jacobian, built by ``cc`` and cached like
    :mod:`objectives.loop`, one library per controller order and loop) runs
    the forward rollout, keeping the loop states; the soft measures and their
    derivatives with respect to the samples ``z_k, u_k`` are closed-form
    numpy. The cost's derivative with respect to each run's measures then
    seeds one reverse sweep per run (exact reverse-mode AD: the sample's
    transposed Jacobian applied backwards in time), accumulating the
    derivative with respect to the realization. Runs execute in threads
    (:mod:`objectives.executor`; ctypes releases the GIL). ``store_states=False`` recomputes each
    forward rollout in the reverse pass instead of keeping the states. Without
    a compiler (or with ``TUNER_NO_COMPILE=1``) the same Functions run in
    CasADi's virtual machine through ``mapaccum``, with the same numbers,
    much slower.
"""

from __future__ import annotations

import ctypes
import math
import threading
from dataclasses import dataclass, field, fields, replace
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.special

from objectives import benchmark as bm
from objectives import constraints, loop
from objectives.controller import Controller, MultiSensorController, from_dict
from objectives.executor import StridedExecutor
from objectives.cost import c2_share, total_cost
from objectives.disturbances import disturbances
from objectives.evaluate import RunSpec, role_specs
from objectives.models import Model
from objectives.plant import N_PARAMETERS, N_STATES, plant_rhs, rk4_step
from objectives.sensors import MOTOR_ONLY, Sensor, loop_of, loop_tag

#: Samples of the full benchmark run.
N = bm.N_SAMPLES
#: Names of the per-model soft measures, in the order of their vectors.
SOFT_MEASURE_NAMES: tuple[str, ...] = bm.MEASURE_NAMES + ("limit_cycle_um",)
# Columns of a soft-measure vector: e1.., Ts1.. (one per window, consecutive),
# T_NOISE, T_MAX, T_RMS and the limit cycle.
_PEAK_TO_PEAK = SOFT_MEASURE_NAMES.index("e1")
_SETTLING = SOFT_MEASURE_NAMES.index("Ts1")
_T_NOISE = SOFT_MEASURE_NAMES.index("T_NOISE")
_T_MAX = SOFT_MEASURE_NAMES.index("T_MAX")
_T_RMS = SOFT_MEASURE_NAMES.index("T_RMS")
_LIMIT_CYCLE = SOFT_MEASURE_NAMES.index("limit_cycle_um")
OBJECTIVES = ("V_nom", "V1", "V2", "V_C2", "V") + bm.MEASURE_NAMES
#: The objectives only role C2 has (they need the model sets M1 and M2).
C2_OBJECTIVES = ("V1", "V2", "V_C2", "V")


@dataclass(frozen=True)
class SurrogateSettings:
    """Smoothing parameters of the surrogate; each recovers the true cost as it goes to 0.

    Attributes
    ----------
    gear_width : float
        Softplus width of the gear's ramps [rad] (kinks at 32 and 64 mrad).
        Default 2e-3.
    window_temperature_mm : float
        Temperature of the smooth max/min of z in e1..e8 [mm]. Default 2e-3.
    band_temperature_mm : float
        Logistic width of "outside the settling band" [mm] (bands 0.1 and
        0.3 mm). Default 5e-3.
    band_offset : float
        Shift of that logistic, in units of ``band_temperature_mm``: a sample
        on the band counts ``sigma(band_offset)`` (95 % at the default 3).
    time_temperature_s : float
        Temperature of the smooth last exit of Ts1..Ts4 [s]. Default 2e-3.
    torque_temperature_nm : float
        Temperature of the smooth max/min of u in T_NOISE and T_MAX [Nm].
        Default 1e-2.
    limit_cycle_temperature_um : float
        Temperature of the smooth peak-to-peak of z over [26 s, 27 s) [um].
        Default 0.05.
    model_temperature : float
        Temperature of the smooth worst model of a set, in cost units (per
        weighted measure). Default 1e-2.
    penalty_weight : float
        Weight of each squared relative constraint excess, in cost units.
        Default 1e3.
    constraint_margin : float
        Penalties start at ``(1 - margin)`` times each limit. Default 0.1.
    spectral_margin_per_s : float or None
        The spectral-radius penalty starts at ``rho = exp(-margin Ts)``, a
        closed-loop decay rate of ``margin`` [1/s] (the reference PID's
        slowest is about 1.2 /s, feasible neighbours' down to 0.15 /s); it is
        ``penalty_weight`` at ``rho = 1``. None: no spectral penalty.
        Default 0.05.
    robustness_runs : bool
        Also roll out the robustness runs (gain x2.5, Td = 2 ms) for their
        limit-cycle penalty and divergence. Default True.
    """

    gear_width: float = bm.SMOOTH_GEAR_WIDTH
    window_temperature_mm: float = 2e-3
    band_temperature_mm: float = 5e-3
    band_offset: float = 3.0
    time_temperature_s: float = 2e-3
    torque_temperature_nm: float = 1e-2
    limit_cycle_temperature_um: float = 0.05
    model_temperature: float = 1e-2
    penalty_weight: float = 1e3
    constraint_margin: float = 0.1
    spectral_margin_per_s: float | None = 0.05
    robustness_runs: bool = True

    #: The fields :meth:`scaled` multiplies: the smoothing, not the penalty.
    SMOOTHING = ("gear_width", "window_temperature_mm", "band_temperature_mm",
                 "time_temperature_s", "torque_temperature_nm", "limit_cycle_temperature_um",
                 "model_temperature")

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "robustness_runs" or value is None and f.name == "spectral_margin_per_s":
                continue
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{f.name} must be finite and >= 0, got {value}")
            if f.name in self.SMOOTHING and value == 0:
                raise ValueError(f"{f.name} must be > 0 (the limit itself is the true evaluator)")
        if self.constraint_margin >= 1:
            raise ValueError(f"constraint_margin must be < 1, got {self.constraint_margin}")

    def scaled(self, factor: float) -> SurrogateSettings:
        """These settings with every smoothing parameter multiplied by ``factor``."""
        return replace(self, **{name: getattr(self, name) * factor for name in self.SMOOTHING})


# --- Realization ----------------------------------------------------------------

def realization_size(order: int, k: int = 1) -> int:
    """Length of :func:`realization` for a controller of ``order`` states and ``k`` sensors."""
    return order * order + order * k + order + k


def realization(controller: Controller | MultiSensorController) -> np.ndarray:
    """The realization vector ``[vec(A), vec(B), C, D]`` (column-major) of a controller.

    ``B`` is ``order x k`` and ``D`` has ``k`` entries, one per sensor of its
    loop (``k = 1``: ``[vec(A), B, C, D]``; a :class:`MultiSensorController`
    gives its parts' block-diagonal realization). It is the controller's
    slice of :func:`objectives.loop.loop_parameters`;
    :meth:`Surrogate.value_and_gradient` differentiates with respect to it.
    """
    A, B, C, D = controller.realization()
    return np.concatenate([A.ravel(order="F"), B.ravel(order="F"), C, D]).astype(float)


def realization_blocks(template: MultiSensorController) -> np.ndarray:
    """Which entries of a multi-sensor :func:`realization` its parts hold.

    A boolean mask over the vector: False at the entries of ``A`` between
    different parts and of ``B`` outside a sensor's own part, which a
    ``two_sensor`` controller has zero (:func:`controller_from_realization`
    cannot represent them).
    """
    orders = [part.order for part in template.parts.values()]
    n, k = sum(orders), len(orders)
    owner = np.repeat(np.arange(k), orders)            # the part of each state
    in_A = (owner[:, None] == owner[None, :]).ravel(order="F")
    in_B = (owner[:, None] == np.arange(k)[None, :]).ravel(order="F")
    return np.concatenate([in_A, in_B, np.ones(n + k, dtype=bool)])


def controller_from_realization(vector: np.ndarray, order: int,
                                spec: dict[str, Any] | None = None,
                                template: MultiSensorController | None = None,
                                ) -> Controller | MultiSensorController:
    """The controller of a realization vector: ``"ss"``, or ``"ss"`` parts.

    Parameters
    ----------
    vector : array_like
        ``[vec(A) (column-major), B, C, D]``, length ``order^2 + 2 order + 1``;
        with ``template``, ``[vec(A), vec(B) (order x k), C, D (k)]``
        (:func:`realization` of a controller like ``template``).
    order : int
        Number of controller states (in all).
    spec : dict, optional
        A controller description whose ``name`` and ``description`` are kept.
    template : MultiSensorController, optional
        Gives the type, the parts' names and orders: the block-diagonal
        realization is split back into one ``"ss"`` part per sensor (the
        parts' states in the template's order).

    Raises
    ------
    ValueError
        If the length does not match the order, if ``template`` has another
        order, or if an entry outside the parts' blocks
        (:func:`realization_blocks`) is nonzero;
        :class:`objectives.controller.ControllerError` (a ValueError) if an
        entry is not finite.
    """
    vector = np.asarray(vector, dtype=float).ravel()
    k = 1 if template is None else len(template.parts)
    if template is not None and template.order != order:
        raise ValueError(f"the template controller has order {template.order}, not {order}")
    size = realization_size(order, k)
    if vector.size != size:
        raise ValueError(f"a realization of order {order} with {k} input(s) has {size} "
                         f"entries, got {vector.size}")
    n2 = order * order
    if template is None:
        A = vector[:n2].reshape(order, order, order="F")
        B, C, D = vector[n2:n2 + order], vector[n2 + order:n2 + 2 * order], vector[-1]
        description = {"type": "ss", "A": A.tolist(), "B": B.tolist(), "C": C.tolist(),
                       "D": float(D)}
    else:
        outside = ~realization_blocks(template) & (vector != 0)
        if outside.any():
            raise ValueError(f"a {template.structure} controller has no coupling between its "
                             f"parts: realization entries {np.flatnonzero(outside).tolist()} "
                             "must be 0")
        A = vector[:n2].reshape(order, order, order="F")
        B = vector[n2:n2 + order * k].reshape(order, k, order="F")
        C = vector[n2 + order * k:n2 + order * k + order]
        D = vector[-k:]
        description = {"type": template.structure}
        first = 0
        for j, (name, part) in enumerate(template.parts.items()):
            block = slice(first, first + part.order)
            description[name] = {"type": "ss", "A": A[block, block].tolist(),
                                 "B": B[block, j].tolist(), "C": C[block].tolist(),
                                 "D": float(D[j])}
            first += part.order
    for key in ("name", "description"):
        if spec and key in spec:
            description[key] = spec[key]
    return from_dict(description)


# --- The smooth closed loop ---------------------------------------------------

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
    seed = ca.SX.sym("outputs_bar", 2)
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

    Compiled to C when possible (cached in :func:`objectives.loop.cache_dir`),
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
            driver = loop.fill_template("surrogate.c", name=self.name,
                                        step=self.step.name(), adjoint=self.adjoint_step.name(),
                                        ns=self.n_state, ni=self.n_inputs, nr=self.n_real,
                                        zbound=repr(float(bm.Z_BOUND)))
            library = loop.compile_library(self.name, [self.step, self.adjoint_step], driver,
                                           (f"{self.name}_forward", f"{self.name}_adjoint"))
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
                column = ca.MX.sym("column", ns + ni + 2)
                lam_new, g = self.adjoint_step(column[:ns], column[ns:ns + ni], P, W, lam,
                                               column[ns + ni:])
                back = ca.Function("back", [lam, column, P, W], [lam_new, g])
                L = ca.MX.sym("lam", ns)
                columns = ca.MX.sym("columns", ns + ni + 2, n)
                lams, gs = back.mapaccum(n)(L, columns, ca.repmat(P, 1, n), ca.repmat(W, 1, n))
                function = ca.Function(f"{self.name}_vm_back{n}", [L, columns, P, W],
                                       [lams[:, -1], ca.sum2(gs)])
            self._vm[(kind, n)] = function
            return function

    def _vm_forward(self, params, width, inputs, store):
        n = inputs.shape[0]
        states = np.zeros((self.n_state, n + 1))
        outputs = np.full((2, n), np.nan)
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


# --- Soft measures ----------------------------------------------------------------

def smooth_max(x: np.ndarray, temperature: float) -> tuple[float, np.ndarray]:
    """``T log sum exp(x / T)`` and its gradient (the softmax of ``x / T``)."""
    top = float(np.max(x))
    e = np.exp((x - top) / temperature)
    total = e.sum()
    return top + temperature * math.log(total), e / total


def smooth_ptp(x: np.ndarray, temperature: float) -> tuple[float, np.ndarray]:
    """Smooth max minus smooth min of ``x`` and its gradient."""
    high, w_high = smooth_max(x, temperature)
    low, w_low = smooth_max(-x, temperature)
    return high + low, w_high - w_low


def soft_settling_time(window_mm: np.ndarray, band_mm: float, band_temperature_mm: float,
                       time_temperature_s: float,
                       band_offset: float = 0.0) -> tuple[float, np.ndarray]:
    """Soft last exit from the band [s] and its gradient with respect to the window.

    ``smax_Tt(t_k sigma((|z_k - z_f| - band) / Tb))``, ``t_k = (k + 1) Ts``,
    ``z_f`` the mean of the last :data:`~objectives.benchmark.FINAL_VALUE_SAMPLES`.
    Converges to :func:`objectives.measures.settling_time` as both temperatures go to 0.
    """
    F = bm.FINAL_VALUE_SAMPLES
    deviation = window_mm - window_mm[-F:].mean()
    outside = scipy.special.expit((np.abs(deviation) - band_mm) / band_temperature_mm
                                  + band_offset)
    t = np.arange(1, window_mm.size + 1) * bm.SAMPLE_TIME
    value, weights = smooth_max(t * outside, time_temperature_s)
    g = weights * t * outside * (1 - outside) / band_temperature_mm * np.sign(deviation)
    g[-F:] -= g.sum() / F
    return value, g


@dataclass
class SoftRun:
    """Soft measures of one rollout and their gradients with respect to z and u.

    ``values`` follows :data:`SOFT_MEASURE_NAMES`; ``parts[i]`` is a list of
    ``(signal, first, gradient)`` with ``signal`` "z" [per m] or "u" [per Nm].
    Measures whose window lies beyond a short horizon are 0 with no parts.
    """

    values: np.ndarray
    parts: list[list[tuple[str, int, np.ndarray]]] = field(repr=False)
    n: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(SOFT_MEASURE_NAMES, self.values)}

    def backward(self, seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(gz, gu)``: ``sum_i seed_i d(values_i)/d(z, u)``."""
        gz, gu = np.zeros(self.n), np.zeros(self.n)
        for weight, parts in zip(seed, self.parts):
            if weight == 0:
                continue
            for signal, first, g in parts:
                target = gz if signal == "z" else gu
                target[first:first + g.size] += weight * g
        return gz, gu


def soft_measures_of(z: np.ndarray, u: np.ndarray, band_mm: float, settings: SurrogateSettings,
                     limit_cycle_only: bool = False) -> SoftRun:
    """The 15 soft measures and the soft limit cycle of a response (z [m], u [Nm]).

    With ``limit_cycle_only`` (robustness runs) the 15 measures are left at 0.
    """
    s = settings
    n = z.size
    z_mm = z * 1e3
    values = np.zeros(len(SOFT_MEASURE_NAMES))
    parts: list[list] = [[] for _ in SOFT_MEASURE_NAMES]
    first, end = bm.LIMIT_CYCLE_WINDOW
    end = min(end, n)
    if end - first >= 2:
        values[_LIMIT_CYCLE], g = smooth_ptp(z[first:end] * 1e6, s.limit_cycle_temperature_um)
        parts[_LIMIT_CYCLE].append(("z", first, g * 1e6))
    if limit_cycle_only:
        return SoftRun(values, parts, n)
    for i, first in enumerate(bm.WINDOW_STARTS):
        end = min(first + bm.WINDOW_SAMPLES, n)
        if end - first >= 2:
            j = _PEAK_TO_PEAK + i
            values[j], g = smooth_ptp(z_mm[first:end], s.window_temperature_mm)
            parts[j].append(("z", first, g * 1e3))
        if i < bm.SETTLING_WINDOWS and end - first > bm.FINAL_VALUE_SAMPLES:
            j = _SETTLING + i
            values[j], g = soft_settling_time(z_mm[first:end], band_mm, s.band_temperature_mm,
                                              s.time_temperature_s, s.band_offset)
            parts[j].append(("z", first, g * 1e3))
    first, end = bm.NOISE_WINDOW
    end = min(end, n)
    if end - first >= 2:
        values[_T_NOISE], g = smooth_ptp(u[first:end], s.torque_temperature_nm)
        parts[_T_NOISE].append(("u", first, g))
    values[_T_MAX], g = smooth_max(np.concatenate([u, -u]), s.torque_temperature_nm)
    parts[_T_MAX].append(("u", 0, g[:n] - g[n:]))
    residual = u - disturbances().static_torque[:n]
    values[_T_RMS] = math.sqrt(np.mean(residual ** 2))
    if values[_T_RMS] > 0:
        parts[_T_RMS].append(("u", 0, residual / (n * values[_T_RMS])))
    return SoftRun(values, parts, n)


# --- Linear stability margin ------------------------------------------------------

def spectral_radius_and_gradient(parameters: tuple[float, ...],
                                 controller: Controller | MultiSensorController,
                                 slope: str, gain: float = 1.0,
                                 delay_samples: int = bm.DELAY_SAMPLES,
                                 gradient: bool = True) -> tuple[float, np.ndarray | None]:
    """Spectral radius of :func:`objectives.constraints.closed_loop_matrix` and
    its derivative with respect to :func:`realization`.

    The closed loop is affine in the realization, so with the dominant
    eigenvalue ``lambda`` and its right and left eigenvectors ``v, w``,
    ``d lambda / d M_ab = conj(w_a) v_b / (w^H v)`` and ``d rho = Re(conj(lambda)
    d lambda) / rho`` (exact where the dominant eigenvalue, or pair, is simple).
    A sensor with direct feedthrough from the torque (``y = Cy x + Dy u``;
    neither the motor angle nor the tool acceleration has any: u drives the
    motor alone) puts ``C`` and ``D`` into its delay line's first row as well.
    """
    sensors = loop_of(controller.sensors)
    k = len(sensors)
    n_real = realization_size(controller.order, k)
    M = constraints.closed_loop_matrix(parameters, controller, slope, gain, delay_samples)
    if not np.all(np.isfinite(M)):
        return math.inf, np.full(n_real, np.nan) if gradient else None
    if not gradient:
        return float(np.max(np.abs(np.linalg.eigvals(M)))), None
    eigenvalues, left, right = scipy.linalg.eig(M, left=True, right=True)
    i = int(np.argmax(np.abs(eigenvalues)))
    lam, w, v = eigenvalues[i], left[:, i], right[:, i]
    G = np.outer(np.conj(w), v) / (np.conj(w) @ v)           # d lambda / d M
    nx, d, nc = N_STATES, delay_samples, controller.order
    xc = slice(nx + k * d, nx + k * d + nc)
    measured = [nx + j * d + d - 1 for j in range(k)]        # the read tap of each line
    _, gamma = constraints.discrete_plant(parameters, slope)
    dA = G[xc, xc]                                             # d lambda / d A_ij
    dB = np.column_stack([-G[xc, m] for m in measured])        # d lambda / d B_ij
    dC = gain * (gamma @ G[:nx, xc])
    dD = np.array([-gain * (gamma @ G[:nx, m]) for m in measured])
    for j, sensor in enumerate(sensors):
        _, Dy = constraints.linear_output(parameters, sensor.output, slope)
        if Dy:                     # line j's input row: Dy u = Dy gain (C xc - sum D_i y_i)
            first = nx + j * d
            dC = dC + gain * Dy * G[first, xc]
            dD = dD - gain * Dy * G[first, measured]
    dlam = np.concatenate([dA.ravel(order="F"), dB.ravel(order="F"), dC, dD])
    rho = abs(lam)
    return float(rho), np.real(np.conj(lam) * dlam) / rho


# --- The surrogate of a role's objective -------------------------------------------

@dataclass
class SurrogateResult:
    """One surrogate evaluation.

    ``value = objective + penalty`` (``inf`` if a run diverged); ``V`` holds
    the smooth ``V_nom, V1, V2, V_C2, V`` the role has; ``measures`` the soft
    measures per run (keyed ``"M1[3]"``, robustness runs ``"Mnom, gain x2.5"``;
    None for a diverged run); ``penalties`` each constraint's share of
    ``penalty``; ``gradient`` d value / d realization (NaN if diverged) when
    requested.
    """

    value: float
    objective: float
    penalty: float
    V: dict[str, float]
    measures: dict[str, dict[str, float] | None]
    diverged: list[str]
    penalties: dict[str, float] = field(default_factory=dict)
    gradient: np.ndarray | None = None


def _run_name(spec: RunSpec) -> str:
    return spec.model.name if spec.regular else f"{spec.model.name}, {spec.case}"


class Surrogate:
    """Smooth surrogate of a role's objective with exact realization gradients.

    Parameters
    ----------
    role : {"C1", "C2"}
        The runs of :func:`objectives.evaluate.role_specs`: C1 scores Mnom
        alone; C2 the sets M1 and M2, with Mnom for V_nom, T_NOISE and
        stability; both with the robustness runs on Mnom (gain x2.5, Td = 2 ms).
    objective : str, optional
        ``"V_nom"`` (default for C1), ``"V_C2"`` (default for C2), ``"V1"``,
        ``"V2"``, ``"V"`` (C2 only: ``V = 0.6 V_nom + V_C2`` with Mnom's run
        of C2, as for C1 = C2), or a measure name (its smooth worst over the
        scored runs).
    settings : SurrogateSettings
        Smoothing and penalty parameters.
    n_jobs : int, optional
        Threads over the runs (default: all cores).
    n_samples : int
        Horizon; shorter than :data:`N` only for tests (windows past it are
        clipped or left out, and so is the limit-cycle penalty).
    compiled : bool
        Use the compiled C rollout when a compiler is available.
    store_states : bool
        Keep every run's loop states from the forward pass for the reverse
        sweep (fast; about 6 MB per run for a 2-state controller, 140 MB for
        role C2), or recompute each run's forward rollout in the reverse pass
        (slower, a few MB per thread).
    """

    def __init__(self, role: str, objective: str | None = None,
                 settings: SurrogateSettings = SurrogateSettings(), n_jobs: int | None = None,
                 n_samples: int = N, compiled: bool = True, store_states: bool = True):
        if role not in ("C1", "C2"):
            raise ValueError(f"role must be 'C1' or 'C2', got {role!r}")
        objective = objective or {"C1": "V_nom", "C2": "V_C2"}[role]
        if objective not in OBJECTIVES or (role == "C1" and objective in C2_OBJECTIVES):
            allowed = ("V_nom",) + bm.MEASURE_NAMES if role == "C1" else OBJECTIVES
            raise ValueError(f"objective {objective!r} is not one of {', '.join(allowed)} "
                             f"for role {role}")
        if not 1 <= n_samples <= N:
            raise ValueError(f"n_samples must be 1..{N}, got {n_samples}")
        self.role, self.objective, self.settings = role, objective, settings
        self.executor = StridedExecutor(n_jobs)   # threads: the runs share this object's engines
        self.n_jobs = self.executor.n_jobs
        self.n_samples = n_samples
        self.compiled = compiled
        self.store_states = store_states
        self.runs: list[RunSpec] = [s for s in role_specs(role)
                                    if s.regular or settings.robustness_runs]
        self._inputs: dict[tuple[Sensor, ...], np.ndarray] = {}
        self._inputs_lock = threading.Lock()

    # -- public API ----------------------------------------------------------------
    def value(self, controller: Controller | MultiSensorController) -> float:
        """The surrogate objective (with penalties); ``inf`` if a run diverged."""
        return self.evaluate(controller).value

    def value_and_gradient(self, controller: Controller | MultiSensorController,
                           ) -> tuple[float, np.ndarray]:
        """Value and its exact gradient with respect to :func:`realization`.

        A diverged run gives ``(inf, all-NaN gradient)``; nothing raises.
        """
        result = self.evaluate(controller, gradient=True)
        return result.value, result.gradient

    def soft_measures(self, controller: Controller | MultiSensorController,
                      model: Model) -> dict[str, float]:
        """The 15 soft measures and ``"limit_cycle_um"`` of ``model``'s regular run.

        All values are NaN if the run diverged.
        """
        soft, _ = self._soft_run(controller, RunSpec("C", model), store=False)
        if soft is None:
            return {k: math.nan for k in SOFT_MEASURE_NAMES}
        return soft.as_dict()

    def evaluate(self, controller: Controller | MultiSensorController,
                 gradient: bool = False) -> SurrogateResult:
        """Value, its parts and, with ``gradient``, d value / d realization."""
        store = gradient and self.store_states
        done = self._parallel(self._soft_run, [(controller, r, store) for r in self.runs])
        soft = [d[0] for d in done]
        names = [_run_name(r) for r in self.runs]
        measures = {name: None if s is None else s.as_dict() for name, s in zip(names, soft)}
        diverged = [name for name, s in zip(names, soft) if s is None]
        n_real = realization_size(controller.order, len(controller.sensors))
        if diverged:
            nan = np.full(n_real, np.nan) if gradient else None
            return SurrogateResult(math.inf, math.inf, math.inf, {}, measures, diverged, {}, nan)
        values = np.array([s.values for s in soft])
        with np.errstate(all="ignore"):
            objective, V, penalties, seeds = self._combine(values)
            spectral, spectral_gradient = self._spectral_penalty(controller, gradient)
        penalties["spectral radius"] = spectral
        penalty = float(sum(penalties.values()))
        result = SurrogateResult(objective + penalty, objective, penalty, V, measures, [],
                                 penalties)
        if gradient:
            tasks = [(controller, r, s, states, seed)
                     for r, (s, states), seed in zip(self.runs, done, seeds) if np.any(seed != 0)]
            del done
            grads = self._parallel(self._adjoint_run, tasks)
            result.gradient = (np.sum(grads, axis=0) if grads else np.zeros(n_real)) + spectral_gradient
        if not math.isfinite(result.value) or (
                gradient and not np.all(np.isfinite(result.gradient))):
            result.value = math.inf
            result.gradient = np.full(n_real, np.nan) if gradient else None
        return result

    # -- internals -------------------------------------------------------------------
    def _engine(self, controller: Controller | MultiSensorController) -> Engine:
        return engine(controller.order, self.compiled, loop_of(controller.sensors))

    def _inputs_of(self, controller: Controller | MultiSensorController) -> np.ndarray:
        """The benchmark's inputs for the controller's loop (w, v, one noise per sensor)."""
        sensors = loop_of(controller.sensors)
        with self._inputs_lock:
            if sensors not in self._inputs:
                self._inputs[sensors] = np.ascontiguousarray(
                    loop.benchmark_inputs(self.n_samples, sensors), dtype=float)
            return self._inputs[sensors]

    @staticmethod
    def _params(controller: Controller | MultiSensorController, run: RunSpec) -> np.ndarray:
        return loop.loop_parameters(run.model.parameter_vector, controller, run.gain,
                                    run.delay_samples)

    def _soft_run(self, controller: Controller | MultiSensorController, run: RunSpec,
                  store: bool) -> tuple[SoftRun | None, np.ndarray | None]:
        """Forward rollout and soft measures of one run (None if it diverged)."""
        with np.errstate(all="ignore"):
            z, u, bounded, states = self._engine(controller).forward(
                self._params(controller, run), self.settings.gear_width,
                self._inputs_of(controller), store)
            if not bounded:
                return None, None
            return soft_measures_of(z, u, bm.SETTLING_BAND_MM[run.model.set_name], self.settings,
                                    limit_cycle_only=not run.regular), states

    def _adjoint_run(self, controller: Controller | MultiSensorController, run: RunSpec,
                     soft: SoftRun, states: np.ndarray | None, seed: np.ndarray) -> np.ndarray:
        """d(seed . soft measures)/d realization for one run."""
        gz, gu = soft.backward(seed)
        params = self._params(controller, run)
        inputs = self._inputs_of(controller)
        with np.errstate(all="ignore"):
            if states is None:    # store_states=False: recompute the forward pass
                *_, states = self._engine(controller).forward(
                    params, self.settings.gear_width, inputs, store=True)
            return self._engine(controller).adjoint(params, self.settings.gear_width,
                                                    inputs, states, gz, gu)

    def _parallel(self, function, tasks: list[tuple]) -> list:
        if tasks:
            self._engine(tasks[0][0])  # build (or load) once, not once per thread
            self._inputs_of(tasks[0][0])
        return self.executor.map(lambda task: function(*task), tasks)

    def _hinge(self, value: float, threshold: float) -> tuple[float, float]:
        """``weight max(0, value / threshold - 1)^2`` and its derivative."""
        excess = value / threshold - 1
        if not excess > 0 or self.settings.penalty_weight == 0:
            return 0.0, 0.0
        w = self.settings.penalty_weight
        return w * excess ** 2, 2 * w * excess / threshold

    def _spectral_penalty(self, controller: Controller | MultiSensorController, gradient: bool):
        """Penalty on spectral radii above ``exp(-spectral_margin_per_s Ts)``, and its gradient."""
        s = self.settings
        total = 0.0
        grad = np.zeros(realization_size(controller.order, len(controller.sensors)))
        if s.spectral_margin_per_s is None:
            return total, grad
        threshold = math.exp(-s.spectral_margin_per_s * bm.SAMPLE_TIME)
        for run in role_specs(self.role):           # every run, robustness included
            for slope in constraints.GEAR_SLOPES:
                rho, _ = spectral_radius_and_gradient(run.model.parameters, controller, slope,
                                                      run.gain, run.delay_samples, gradient=False)
                if not rho > threshold:
                    continue
                # relative to the margin: 1 at rho = 1
                excess = (rho - threshold) / (1 - threshold)
                total += s.penalty_weight * excess ** 2
                if gradient:
                    _, g = spectral_radius_and_gradient(run.model.parameters, controller, slope,
                                                        run.gain, run.delay_samples)
                    grad += s.penalty_weight * 2 * excess / (1 - threshold) * g
        return total, grad

    def _combine(self, values: np.ndarray):
        """Objective, smooth V's, penalties and d(objective + penalties)/d(values) per run."""
        s = self.settings
        weights = np.array(bm.WEIGHTS)
        n_measures = len(bm.MEASURE_NAMES)
        seeds = np.zeros_like(values)

        def worst(rows: list[int]) -> tuple[np.ndarray, np.ndarray]:
            """Smooth worst case of each measure over runs ``rows`` and its softmax weights."""
            if len(rows) == 1:
                return values[rows[0], :n_measures].copy(), np.ones((1, n_measures))
            block = values[rows, :n_measures]
            out, w = np.empty(n_measures), np.empty_like(block)
            for i in range(n_measures):
                out[i], w[:, i] = smooth_max(block[:, i], s.model_temperature / weights[i])
            return out, w

        scored = [i for i, r in enumerate(self.runs) if r.scored]
        V: dict[str, float] = {}
        dV: dict[str, np.ndarray] = {}
        for key, set_name in (("V_nom", "nom"), ("V1", "M1"), ("V2", "M2")):
            rows = [i for i in scored if self.runs[i].model.set_name == set_name]
            if not rows:
                continue
            m, w = worst(rows)
            V[key] = float(weights @ m)
            g = np.zeros_like(values)
            g[rows, :n_measures] = w * weights
            dV[key] = g
        if "V1" in V and "V2" in V:
            V["V_C2"] = c2_share(V["V1"], V["V2"])
            dV["V_C2"] = bm.BETA_1 * dV["V1"] + bm.BETA_2 * dV["V2"]
            if "V_nom" in V:
                V["V"] = total_cost(V["V_nom"], V["V1"], V["V2"])
                dV["V"] = bm.BETA_NOM * dV["V_nom"] + dV["V_C2"]

        if self.objective in V:
            objective, seeds = V[self.objective], dV[self.objective].copy()
        else:                                   # one measure, worst over the scored runs
            i = bm.MEASURE_NAMES.index(self.objective)
            objective, w = smooth_max(values[scored, i], s.model_temperature / weights[i])
            seeds[scored, i] = w

        penalties = {"settling time": 0.0, "T_NOISE": 0.0, "limit cycle": 0.0}
        scale = 1 - s.constraint_margin

        def add(kind: str, row: int, column: int, limit: float) -> None:
            p, dp = self._hinge(values[row, column], scale * limit)
            penalties[kind] += p
            seeds[row, column] += dp

        has_limit_cycle = self.n_samples > bm.LIMIT_CYCLE_WINDOW[0] + 1
        for row, run in enumerate(self.runs):
            if run.settling_checked:
                for i in range(bm.SETTLING_WINDOWS):
                    add("settling time", row, _SETTLING + i, bm.SETTLING_LIMIT_S[run.model.set_name])
            if run.regular:
                add("T_NOISE", row, _T_NOISE, bm.T_NOISE_LIMIT)
            if has_limit_cycle:
                add("limit cycle", row, _LIMIT_CYCLE, bm.LIMIT_CYCLE_LIMIT_UM)
        return float(objective), V, penalties, seeds


__all__ = ["C2_OBJECTIVES", "N", "OBJECTIVES", "SOFT_MEASURE_NAMES", "Engine", "SoftRun",
           "Surrogate", "SurrogateResult", "SurrogateSettings", "adjoint_function",
           "controller_from_realization", "engine", "realization", "realization_blocks",
           "realization_size", "smooth_max", "smooth_ptp", "soft_measures_of",
           "soft_settling_time", "spectral_radius_and_gradient", "step_function"]
