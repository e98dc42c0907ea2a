"""The discrete closed loop (BENCHMARK.md §2), generated from the CasADi plant.

One sample of the loop is a CasADi Function built from :func:`plant_rhs`:
measurement through the delay line, noise, controller, gain, saturation, and
the plant advanced over the sample with inputs held (zero-order hold).

Two ways to advance the plant, both derived from the same expressions:

* ``"rk4"`` (:func:`step_function`): classic RK4 with two substeps, the
  accuracy floor of BENCHMARK.md §2, kept as the reference.
* ``"exact"`` (:func:`exact_step_function`, the default): the gear g is
  piecewise linear, so inside each of its five segments the plant is affine,
  ``dx = A_s x + B (u+w) + Bv v + c_s``, and its zero-order-hold
  discretization ``x+ = Phi_s x + Gamma_s [u+w, v, 1]`` is exact.
  ``A_s, B, Bv, c_s`` are taken from :func:`plant_rhs` (its Jacobian and
  value at a point inside the segment) and discretized with ``expm``, once
  per model (:func:`discretization`). Each sample uses the segment of the
  deflection ``qm - qa1`` at its start; if the deflection at its end lies in
  another segment (a kink was crossed), the sample is redone with the RK4
  step, so the result is never less accurate than the RK4 loop. Only the
  chosen branch is executed (``Function.conditional``).

The rollout over all samples runs the sample Function as C: CasADi generates
the code, the system C compiler builds it once per controller order and
method into a shared library cached on disk (:mod:`objectives.compiled`), and
ctypes calls it (releasing the GIL, so threads run rollouts in parallel). Without
a working compiler the same Function runs in CasADi's virtual machine, slower,
with the same results.

Loop state ``[x (8), xc (order), delay line (4) per sensor]``; the motor's
delay line holds ``qm`` at the previous four samples, so ``y_k = qm(t_k - d Ts)
+ n_k`` selects tap ``d - 1`` (d = 1 or 4). Before t = 0 everything is at rest
at zero. The sensors are data (:mod:`objectives.sensors`): the benchmark's
loop has the motor angle alone, the variant of BENCHMARK.md §9 adds the tool
acceleration; every function here takes the loop's sensors.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.linalg

from objectives import benchmark as bm
from objectives.compiled import cache_dir, compile_library, fill_template, load_symbol
from objectives.controller import AnyController
from objectives.disturbances import disturbances
from objectives.kernels import KERNEL_FLAGS, KernelError, zoh_kernel
from objectives.plant import (
    N_PARAMETERS,
    N_STATES,
    OUTPUTS,
    gear_segment,
    plant_rhs,
    rhs_function,
    rk4_step,
    segment_deflection,
    tool_position,
)
from objectives.sensors import MOTOR_ONLY, Sensor, loop_of, loop_tag

log = logging.getLogger(__name__)

DELAY_LINE = bm.ROBUST_DELAY_SAMPLES  # taps: the longest delay of any run (the 2-ms check)
METHODS = ("exact", "rk4")

#: Gear segments, from the most negative deflection: slopes kh, km, kl, km, kh.
N_SEGMENTS = 5
#: Columns of one segment's ``[Phi | Gamma]``: 8 states, then u + w, v and 1.
_SEGMENT_COLUMNS = N_STATES + 3
_SEGMENT_SIZE = N_STATES * _SEGMENT_COLUMNS
#: Length of the :func:`discretization` vector.
DISCRETIZATION_SIZE = N_SEGMENTS * _SEGMENT_SIZE
_K1_POS = bm.PARAMETER_NAMES.index("k1_pos")


@dataclass(frozen=True)
class Response:
    """Sampled response of one closed-loop run."""

    tool_position: np.ndarray   # z_k [m]
    torque: np.ndarray          # u_k after saturation [Nm]


@dataclass(frozen=True)
class LoopSymbols:
    """Symbols and expressions of one sample of the loop, all but the plant update.

    ``state``, ``inputs`` and ``params`` are a step Function's inputs (the
    layout of :func:`loop_parameters`); ``x`` the plant state, ``motor_torque``
    the held ``u + w`` and ``tool_torque`` ``v`` it is advanced with, ``p`` the
    plant parameters; ``rest_next`` the rest of the next state
    ``[xc_next, lines_next]`` and ``outputs`` ``[z, u]``.
    """

    state: ca.SX
    inputs: ca.SX
    params: ca.SX
    x: ca.SX
    motor_torque: ca.SX
    tool_torque: ca.SX
    p: ca.SX
    rest_next: ca.SX
    outputs: ca.SX


def loop_symbols(order: int, sensors: tuple[Sensor, ...] = MOTOR_ONLY,
                 smooth_width: float | ca.SX | None = None) -> LoopSymbols:
    """The :class:`LoopSymbols` of the loop with ``sensors`` and a controller of ``order``.

    Each sensor's delay line takes its plant output at t_k (with u_k held,
    ``smooth_width`` for the gear as in :func:`objectives.plant.plant_rhs`);
    the controller reads tap ``d - 1`` of each line plus that sensor's noise.
    """
    k = len(sensors)
    x = ca.SX.sym("x", N_STATES)
    xc = ca.SX.sym("xc", order)
    line = ca.SX.sym("delay_line", DELAY_LINE * k)
    w, v, noise = ca.SX.sym("w"), ca.SX.sym("v"), ca.SX.sym("n", k)
    p = ca.SX.sym("p", N_PARAMETERS)
    Ac = ca.SX.sym("Ac", order, order)
    Bc = ca.SX.sym("Bc", order, k)
    Cc = ca.SX.sym("Cc", 1, order)
    Dc = ca.SX.sym("Dc", k)
    tap = ca.SX.sym("tap", DELAY_LINE)
    gain = ca.SX.sym("gain")
    torque_limit = ca.SX.sym("torque_limit")   # a run-time input: a plant file may change it

    lines = [line[j * DELAY_LINE:(j + 1) * DELAY_LINE] for j in range(k)]
    errors = [-(ca.dot(tap, lines[j]) + noise[j]) for j in range(k)]
    controller_output = (ca.mtimes(Cc, xc) if order else 0) + Dc[0] * errors[0]
    xc_next = ca.mtimes(Ac, xc) + Bc[:, 0] * errors[0]
    for j in range(1, k):
        controller_output += Dc[j] * errors[j]
        xc_next += Bc[:, j] * errors[j]
    u = ca.fmin(ca.fmax(gain * controller_output, -torque_limit), torque_limit)
    measured = [OUTPUTS[s.output](x, u + w, v, p, smooth_width) for s in sensors]
    lines_next = [ca.vertcat(measured[j], lines[j][:DELAY_LINE - 1]) for j in range(k)]

    state = ca.vertcat(x, xc, line)
    inputs = ca.vertcat(w, v, noise)
    params = ca.vertcat(p, ca.vec(Ac), ca.vec(Bc), ca.vec(Cc), Dc, tap, gain, torque_limit)
    return LoopSymbols(state, inputs, params, x, u + w, v, p, ca.vertcat(xc_next, *lines_next),
                       ca.vertcat(tool_position(x, p), u))


def step_function(order: int, smooth_width: float | None = None,
                  sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> ca.Function:
    """One sample of the closed loop, the plant by RK4 (two substeps).

    ``step(state, inputs, params) -> (next_state, [z_k, u_k])`` with
    ``inputs = [w_k, v_k, one noise per sensor]`` and ``params`` = plant
    parameters, then ``vec(Ac), vec(Bc), Cc, Dc``, the delay-tap selector (4),
    the loop gain and the torque limit [Nm].
    """
    s = loop_symbols(order, sensors, smooth_width)
    x_next = rk4_step(rhs_function(smooth_width), s.x, s.motor_torque, s.tool_torque, s.p,
                      bm.SAMPLE_TIME, bm.RK4_SUBSTEPS)
    return ca.Function(
        f"tuner_loop_step_n{order}{loop_tag(sensors)}",
        [s.state, s.inputs, s.params],
        [ca.vertcat(x_next, s.rest_next), s.outputs],
        ["state", "inputs", "params"], ["next_state", "outputs"])


def loop_parameters(model_parameters: np.ndarray, controller: AnyController,
                    gain: float = 1.0, delay_samples: int = bm.DELAY_SAMPLES,
                    torque_limit: float = bm.TORQUE_LIMIT) -> np.ndarray:
    """The ``params`` vector of :func:`step_function`."""
    if not 1 <= delay_samples <= DELAY_LINE:
        raise ValueError(f"delay_samples must be 1..{DELAY_LINE}, got {delay_samples}")
    tap = np.zeros(DELAY_LINE)
    tap[delay_samples - 1] = 1.0
    A, B, C, D = controller.realization()
    return np.concatenate([model_parameters, A.ravel(order="F"), B.ravel(order="F"), C, D,
                           tap, [gain, torque_limit]])


# --- Exact discretization per gear segment ------------------------------------

def _segment_deflections(model_parameters: np.ndarray) -> np.ndarray:
    """A deflection strictly inside each segment, in segment order."""
    high = segment_deflection(model_parameters, "high")
    mid = segment_deflection(model_parameters, "mid")
    low = segment_deflection(model_parameters, "low")
    return np.array([-high, -mid, low, mid, high])


_AFFINE: ca.Function | None = None


def _affine_function() -> ca.Function:
    """``(x0, p) -> (A, B, Bv, c)``: plant_rhs = A x + B (u+w) + Bv v + c near x0."""
    global _AFFINE
    if _AFFINE is None:
        x = ca.SX.sym("x", N_STATES)
        um, v = ca.SX.sym("um"), ca.SX.sym("v")
        p = ca.SX.sym("p", N_PARAMETERS)
        dx = plant_rhs(x, um, v, p)
        A = ca.jacobian(dx, x)
        c = ca.substitute(dx - ca.mtimes(A, x), ca.vertcat(um, v), ca.DM.zeros(2))
        _AFFINE = ca.Function("plant_affine", [x, p],
                              [A, ca.jacobian(dx, um), ca.jacobian(dx, v), c])
    return _AFFINE


def _check_affine(model_parameters: np.ndarray, pieces) -> None:
    """Check the affine pieces against plant_rhs across each whole segment.

    Test points sit near both ends of every segment, so a gear in
    :mod:`objectives.plant` whose kinks differ from :func:`gear_segment`
    fails here instead of silently giving wrong rollouts.
    """
    k1_pos = model_parameters[_K1_POS]
    ends = [(-10 * k1_pos, -k1_pos), (-k1_pos, -k1_pos / 2), (-k1_pos / 2, k1_pos / 2),
            (k1_pos / 2, k1_pos), (k1_pos, 10 * k1_pos)]
    rng = np.random.default_rng(0)
    f = rhs_function()
    for s, ((lo, hi), (A, B, Bv, c)) in enumerate(zip(ends, pieces)):
        margin = 1e-3 * (hi - lo)
        for deflection in (lo + margin, 0.5 * (lo + hi), hi - margin):
            x = rng.standard_normal(N_STATES)
            x[0] = x[1] + deflection
            um, v = rng.standard_normal(2)
            exact = np.array(f(x, um, v, model_parameters)).ravel()
            affine = A @ x + B * um + Bv * v + c
            scale = np.abs(A).max() * np.abs(x).max() + np.abs(B).max() + np.abs(Bv).max() + 1.0
            if (gear_segment(deflection, k1_pos) != s
                    or np.abs(exact - affine).max() > 1e-9 * scale):
                raise RuntimeError(
                    f"the affine model of gear segment {s} does not match plant_rhs at "
                    f"deflection {deflection:g} rad: gear_segment() and "
                    "objectives.plant.gear_torque disagree on the kinks")


def _discretize(model_parameters: np.ndarray) -> np.ndarray:
    """Affine pieces of plant_rhs per segment, then their ZOH over Ts."""
    affine = _affine_function()
    pieces = []
    for deflection in _segment_deflections(model_parameters):
        x0 = np.zeros(N_STATES)
        x0[0] = deflection  # qm - qa1 inside the segment
        A, B, Bv, c = affine(x0, model_parameters)
        pieces.append((np.array(A, dtype=float), *(np.array(m, dtype=float).ravel()
                                                    for m in (B, Bv, c))))
    _check_affine(model_parameters, pieces)
    blocks = []
    for A, B, Bv, c in pieces:
        augmented = np.zeros((_SEGMENT_COLUMNS, _SEGMENT_COLUMNS))
        augmented[:N_STATES, :N_STATES] = A
        augmented[:N_STATES, N_STATES:] = np.column_stack([B, Bv, c])
        # ZOH: expm([[A, G], [0, 0]] Ts) = [[Phi, Gamma], [0, I]].
        phi_gamma = scipy.linalg.expm(augmented * bm.SAMPLE_TIME)[:N_STATES]
        blocks.append(phi_gamma.ravel(order="F"))
    return np.concatenate(blocks)


_DISCRETIZATIONS: dict[bytes, np.ndarray] = {}
_DISCRETIZATIONS_LOCK = threading.Lock()
_DISCRETIZATIONS_MAX = 1024


def discretization(model_parameters: np.ndarray) -> np.ndarray:
    """``[vec([Phi_s | Gamma_s]) for s in 0..4]`` of one model (cached).

    ``x(t_k + Ts) = Phi_s x(t_k) + Gamma_s [u + w, v, 1]`` exactly while the
    gear stays in segment ``s`` (:func:`gear_segment`) over the sample.
    """
    model_parameters = np.ascontiguousarray(model_parameters, dtype=float)
    if model_parameters.shape != (N_PARAMETERS,):
        raise ValueError(f"expected {N_PARAMETERS} model parameters, got shape "
                         f"{model_parameters.shape}")
    key = model_parameters.tobytes()
    with _DISCRETIZATIONS_LOCK:
        cached = _DISCRETIZATIONS.get(key)
    if cached is not None:
        return cached
    result = _discretize(model_parameters)
    result.setflags(write=False)
    with _DISCRETIZATIONS_LOCK:
        if len(_DISCRETIZATIONS) >= _DISCRETIZATIONS_MAX:
            _DISCRETIZATIONS.clear()
        _DISCRETIZATIONS[key] = result
    return result


def segment_function(order: int, sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> ca.Function:
    """``segment(state, params) -> s``: the gear segment of the loop state."""
    s = loop_symbols(order, sensors)
    return ca.Function(f"tuner_loop_segment_n{order}{loop_tag(sensors)}", [s.state, s.params],
                       [gear_segment(s.x[0] - s.x[1], s.p[_K1_POS])], ["state", "params"],
                       ["segment"])


def zoh_function(order: int, sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> ca.Function:
    """One sample by the exact discretization of one gear segment.

    ``zoh(state, inputs, params, block) -> (next_state, [z_k, u_k, s_end])``,
    ``block`` = ``vec([Phi_s | Gamma_s])`` of the segment holding the gear at
    the start of the sample, ``s_end`` the segment at its end. Exact when
    ``s_end`` is that segment (the deflection is smooth within a sample).
    """
    s = loop_symbols(order, sensors)
    block = ca.SX.sym("block", _SEGMENT_SIZE)
    x_next = ca.mtimes(ca.reshape(block, N_STATES, _SEGMENT_COLUMNS),
                       ca.vertcat(s.x, s.motor_torque, s.tool_torque, 1))
    return ca.Function(
        f"tuner_loop_zoh_n{order}{loop_tag(sensors)}", [s.state, s.inputs, s.params, block],
        [ca.vertcat(x_next, s.rest_next),
         ca.vertcat(s.outputs, gear_segment(x_next[0] - x_next[1], s.p[_K1_POS]))],
        ["state", "inputs", "params", "block"], ["next_state", "outputs"])


def exact_step_function(order: int, sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> ca.Function:
    """One sample of the closed loop, the plant by exact per-segment ZOH.

    ``step(state, inputs, params, discretization) -> (next_state, [z_k, u_k,
    fallback])``: ``state``, ``inputs`` and ``params`` as in
    :func:`step_function`, ``discretization`` from :func:`discretization`.
    The sample is :func:`zoh_function` with the block of the gear's segment
    at its start; if the gear ends the sample in another segment it is redone
    by :func:`step_function` (RK4) and ``fallback`` is 1, else 0. Only the
    chosen branches are evaluated. This is the definition the compiled
    rollout driver follows (it calls the same three Functions).
    """
    segment, zoh = segment_function(order, sensors), zoh_function(order, sensors)
    rk4 = step_function(order, sensors=sensors)
    tag = f"n{order}{loop_tag(sensors)}"
    S = ca.MX.sym("state", rk4.size1_in(0))
    I = ca.MX.sym("inputs", rk4.size1_in(1))
    P = ca.MX.sym("params", rk4.size1_in(2))
    T = ca.MX.sym("discretization", DISCRETIZATION_SIZE)

    # One branch per segment, each passing its block of the table to zoh.
    S_, I_, P_, T_ = (ca.MX.sym(e.name(), e.sparsity()) for e in (S, I, P, T))
    branches = [ca.Function(f"tuner_loop_zoh{s}_{tag}", [S_, I_, P_, T_],
                            zoh(S_, I_, P_, T_[s * _SEGMENT_SIZE:(s + 1) * _SEGMENT_SIZE]))
                for s in range(N_SEGMENTS)]
    by_segment = ca.Function.conditional(f"tuner_loop_zoh_by_segment_{tag}",
                                         branches[:-1], branches[-1])
    X_ = ca.MX.sym("next_state", S.sparsity())
    O_ = ca.MX.sym("outputs", 3)
    keep = ca.Function(f"tuner_loop_keep_{tag}", [S_, I_, P_, X_, O_], [X_, O_[:2]])
    redo = ca.Function(f"tuner_loop_redo_{tag}", [S_, I_, P_, X_, O_], rk4(S_, I_, P_))
    keep_or_redo = ca.Function.conditional(f"tuner_loop_keep_or_redo_{tag}", [keep], redo)

    start = segment(S, P)
    X, O = by_segment(start, S, I, P, T)
    fallback = O[2] != start
    X, O = keep_or_redo(fallback, S, I, P, X, O)
    return ca.Function(f"tuner_loop_exact_{tag}", [S, I, P, T],
                       [X, ca.vertcat(O, fallback)],
                       ["state", "inputs", "params", "discretization"],
                       ["next_state", "outputs"])


# --- Compiled rollout ----------------------------------------------------------

def build_label(order: int, sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> str:
    """How a build of a loop's library is announced: ``order N`` (and its sensors)."""
    return f"order {order}" + ("" if sensors == MOTOR_ONLY else
                               f", sensors {'+'.join(s.name for s in sensors)}")


def _compile_rollout(order: int, method: str,
                     sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> tuple[Path, str] | None:
    """The cached library and exported symbol of one loop's rollout."""
    step = step_function(order, sensors=sensors)
    nstate, ninputs = step.size1_in(0), step.size1_in(1)
    label = build_label(order, sensors)
    if method == "rk4":
        name = step.name()
        driver = fill_template("rollout_rk4.c", step=name, nstate=nstate, ninputs=ninputs)
        library = compile_library(name, [step], driver, label=label)
    else:
        zoh, segment = zoh_function(order, sensors), segment_function(order, sensors)
        name = f"tuner_loop_exact_n{order}{loop_tag(sensors)}"
        values = dict(exact=name, step=step.name(), segment=segment.name(), nstate=nstate,
                      ninputs=ninputs, nsegments=N_SEGMENTS, blocksize=_SEGMENT_SIZE)
        generated = "if ({zoh}(arg, res, iw, w, 0)) { status = 1; break; }".replace(
            "{zoh}", zoh.name())
        library = None
        try:   # CasADi's zoh re-addressed as a plain kernel: about twice as fast, same values
            kernel = zoh_kernel(zoh, f"{name}_zoh_kernel")
            call = (f"{name}_zoh_kernel(state, inputs + {ninputs} * k, params, "
                    f"table + {_SEGMENT_SIZE} * (long)segment, next, out);")
            library = compile_library(name, [zoh, step, segment],
                                      kernel + fill_template("rollout_exact.c", zoh_call=call,
                                                             **values),
                                      optimize=KERNEL_FLAGS, label=label)
        except KernelError as exc:
            log.info("the rollout uses CasADi's zoh function: %s", exc)
        if library is None:
            library = compile_library(name, [zoh, step, segment],
                                      fill_template("rollout_exact.c", zoh_call=generated,
                                                    **values), label=label)
    return None if library is None else (library, f"{name}_rollout")


class Rollout:
    """Closed-loop simulation for controllers of one order, with one loop's sensors.

    ``method="exact"`` (default) advances the plant by the exact per-segment
    discretization with the RK4 fallback at kinks (:func:`exact_step_function`);
    ``method="rk4"`` by RK4 throughout (:func:`step_function`). ``step`` is
    always the RK4 sample Function, ``exact_step`` the exact one.
    """

    _VM_CHUNK = 2000  # samples per call of the VM rollout

    def __init__(self, order: int, compiled: bool = True, method: str = "exact",
                 sensors: tuple[Sensor, ...] = MOTOR_ONLY):
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.order = order
        self.method = method
        self.sensors = sensors
        self.step = step_function(order, sensors=sensors)
        self.exact_step = exact_step_function(order, sensors) if method == "exact" else None
        self._sample: ca.Function = self.exact_step if method == "exact" else self.step
        assert self._sample is not None
        self.n_inputs = self.step.size1_in(1)
        built = _compile_rollout(order, method, sensors) if compiled else None
        function = None
        if built is not None:
            try:
                function = load_symbol(*built)
            except (OSError, AttributeError) as exc:   # verified, yet not loadable here
                log.warning("loading the rollout failed, using CasADi's VM (slower): %s", exc)
        self.compiled = function is not None
        if self.compiled:
            assert function is not None
            # Raw addresses: a run advances in chunks, each a call at an offset.
            function.argtypes = [ctypes.c_void_p] * 7 + [ctypes.POINTER(ctypes.c_long)]
            function.argtypes[3] = ctypes.c_long
            function.restype = ctypes.c_int
            self._function = function
        self.n_state = self._sample.size1_in(0)
        self._vm: dict[int, ca.Function] = {}

    def _vm_rollout(self, n: int) -> ca.Function:
        """``(state, inputs (n_inputs x n), params[, discretization]) -> (state_n, outputs)``.

        ``mapaccum`` over ``n`` samples with the per-run constants repeated
        inside the graph (cheap) rather than passed in as ``n`` columns.
        """
        if n not in self._vm:
            sample = self._sample
            state = ca.MX.sym("state", sample.size1_in(0))
            inputs = ca.MX.sym("inputs", sample.size1_in(1), n)
            constants = [ca.MX.sym(sample.name_in(i), sample.size1_in(i))
                         for i in range(2, sample.n_in())]
            states, outputs = sample.mapaccum(n)(state, inputs,
                                                 *(ca.repmat(c, 1, n) for c in constants))
            self._vm[n] = ca.Function(f"{sample.name()}_vm{n}", [state, inputs, *constants],
                                      [states[:, -1], outputs])
        return self._vm[n]

    def _advance_vm(self, params: np.ndarray, table: np.ndarray | None, inputs: np.ndarray,
                    state: np.ndarray, z: np.ndarray, u: np.ndarray) -> int:
        n = inputs.shape[0]
        fallbacks = 0
        constants = [params] if table is None else [params, table]
        for first in range(0, n, self._VM_CHUNK):
            length = min(self._VM_CHUNK, n - first)
            last, outputs = self._vm_rollout(length)(
                state, inputs[first:first + length].T, *constants)
            state[:] = np.array(last).ravel()
            outputs = np.array(outputs)
            z[first:first + length] = outputs[0]
            u[first:first + length] = outputs[1]
            if table is not None:
                fallbacks += int(np.count_nonzero(outputs[2]))
        return fallbacks

    def table(self, params: np.ndarray) -> np.ndarray | None:
        """The model's :func:`discretization` for the exact method (None for RK4)."""
        return discretization(params[:N_PARAMETERS]) if self.method == "exact" else None

    def advance(self, params: np.ndarray, table: np.ndarray | None, inputs: np.ndarray,
                state: np.ndarray, z: np.ndarray, u: np.ndarray, first: int = 0,
                end: int | None = None) -> int:
        """Advance samples ``first..end`` of a run, in place; returns the RK4 fallbacks.

        ``state`` (length :attr:`n_state`, C-contiguous float) is the loop state at
        sample ``first`` and becomes the state at ``end``; ``z[first:end]`` and
        ``u[first:end]`` are written; ``inputs`` is the run's whole ``n x
        n_inputs`` array. Chunks advanced one after the other give the same
        numbers, bit for bit, as one call over their union.
        """
        end = inputs.shape[0] if end is None else end
        if not self.compiled:
            return self._advance_vm(params, table, inputs[first:end], state,
                                    z[first:end], u[first:end])
        return self.bind(params, table, inputs, state, z, u)(first, end)

    def bind(self, params: np.ndarray, table: np.ndarray | None, inputs: np.ndarray,
             state: np.ndarray, z: np.ndarray, u: np.ndarray) -> Callable[[int, int], int]:
        """:meth:`advance` of these arrays as ``advance(first, end)``, their
        addresses taken once (a chunked run calls it a few dozen times)."""
        if not self.compiled:
            return lambda first, end: self.advance(params, table, inputs, state, z, u, first, end)
        function, n_inputs = self._function, self.n_inputs
        p, t = params.ctypes.data, None if table is None else table.ctypes.data
        w, x, zs, us = inputs.ctypes.data, state.ctypes.data, z.ctypes.data, u.ctypes.data
        count = ctypes.c_long(0)
        counted = ctypes.byref(count)

        def advance(first: int, end: int) -> int:
            status = function(p, t, w + 8 * n_inputs * first, end - first, x, zs + 8 * first,
                              us + 8 * first, counted)
            if status:
                raise RuntimeError(f"the compiled rollout reported an error ({status})")
            return count.value

        return advance

    def run(self, params: np.ndarray, inputs: np.ndarray, count_fallbacks: bool = False):
        """Simulate; ``inputs`` is ``n x n_inputs`` (w, v, one noise per sensor,
        :func:`benchmark_inputs`). Returns z [m], u [Nm].

        ``params`` is :func:`loop_parameters`' vector (the exact method adds
        the model's :func:`discretization`, cached per model). With
        ``count_fallbacks`` also returns how many samples took the RK4
        fallback (always 0 for ``method="rk4"``).
        """
        params = np.ascontiguousarray(params, dtype=float)
        inputs = np.ascontiguousarray(inputs, dtype=float)
        if inputs.ndim != 2 or inputs.shape[1] != self.n_inputs:
            raise ValueError(f"inputs must be n x {self.n_inputs}, got shape {inputs.shape}")
        n = inputs.shape[0]
        z, u = np.empty(n), np.empty(n)
        fallbacks = self.advance(params, self.table(params), inputs, np.zeros(self.n_state), z, u)
        return (z, u, fallbacks) if count_fallbacks else (z, u)


class Simulation:
    """One closed-loop run of the benchmark sequence that advances in chunks.

    ``advance(end)`` simulates up to sample ``end``; :attr:`done` samples of
    ``tool_position`` and ``torque`` are valid. Run to the end, it is
    :func:`simulate`'s response bit for bit.
    """

    def __init__(self, model_parameters: np.ndarray,
                 controller: AnyController, gain: float = 1.0,
                 delay_samples: int = bm.DELAY_SAMPLES, compiled: bool = True,
                 method: str = "exact", torque_limit: float = bm.TORQUE_LIMIT):
        sensors = loop_of(controller.sensors)
        self._rollout = rollout(controller.order, compiled, method, sensors)
        self._inputs = run_inputs(sensors)
        self._params = np.ascontiguousarray(
            loop_parameters(model_parameters, controller, gain, delay_samples, torque_limit),
            dtype=float)
        self._table = self._rollout.table(self._params)
        self._state = np.zeros(self._rollout.n_state)
        self.n_samples = self._inputs.shape[0]
        self.tool_position = np.empty(self.n_samples)
        self.torque = np.empty(self.n_samples)
        self.done = 0
        self._advance = self._rollout.bind(self._params, self._table, self._inputs, self._state,
                                           self.tool_position, self.torque)

    def advance(self, end: int) -> None:
        """Simulate samples ``done..end``."""
        end = min(end, self.n_samples)
        if end > self.done:
            self._advance(self.done, end)
            self.done = end

    def response(self) -> Response:
        """The whole run's response (simulating what is left)."""
        self.advance(self.n_samples)
        return Response(self.tool_position, self.torque)


_ROLLOUTS: dict[tuple[int, bool, str, tuple[Sensor, ...]], Rollout] = {}
_ROLLOUTS_LOCK = threading.Lock()


def rollout(order: int, compiled: bool = True, method: str = "exact",
            sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> Rollout:
    """The (cached) :class:`Rollout` for a controller order and a loop's sensors."""
    with _ROLLOUTS_LOCK:
        key = (order, compiled, method, sensors)
        if key not in _ROLLOUTS:
            _ROLLOUTS[key] = Rollout(order, compiled, method, sensors)
        return _ROLLOUTS[key]


def benchmark_inputs(n_samples: int = bm.N_SAMPLES,
                     sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> np.ndarray:
    """The benchmark's ``n x (2 + sensors)`` input sequence (w, v, each sensor's noise)."""
    d = disturbances()
    return np.column_stack([d.motor_torque, d.tool_torque,
                            *(s.noise() for s in sensors)])[:n_samples]


_INPUTS: dict[tuple[Sensor, ...], np.ndarray] = {}


def run_inputs(sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> np.ndarray:
    """:func:`benchmark_inputs` of a loop, C-contiguous and cached (read-only)."""
    if sensors not in _INPUTS:
        inputs = np.ascontiguousarray(benchmark_inputs(sensors=sensors))
        inputs.setflags(write=False)
        _INPUTS[sensors] = inputs
    return _INPUTS[sensors]


def simulate(model_parameters: np.ndarray, controller: AnyController,
             gain: float = 1.0, delay_samples: int = bm.DELAY_SAMPLES,
             n_samples: int = bm.N_SAMPLES, compiled: bool = True,
             method: str = "exact", torque_limit: float = bm.TORQUE_LIMIT) -> Response:
    """Run the benchmark sequence through the closed loop of one model
    (``torque_limit`` [Nm]: the saturation, the benchmark's by default)."""
    sensors = loop_of(controller.sensors)
    params = loop_parameters(model_parameters, controller, gain, delay_samples, torque_limit)
    z, u = rollout(controller.order, compiled, method, sensors).run(
        params, run_inputs(sensors)[:n_samples])
    return Response(z, u)


__all__ = ["DISCRETIZATION_SIZE", "LoopSymbols", "METHODS", "N_SEGMENTS", "Response", "Rollout", "Simulation", "build_label",
           "benchmark_inputs", "cache_dir", "compile_library", "discretization", "exact_step_function",
           "fill_template", "gear_segment", "loop_parameters", "loop_symbols", "plant_rhs", "rollout", "run_inputs",
           "segment_function", "simulate", "step_function",
           "zoh_function"]
