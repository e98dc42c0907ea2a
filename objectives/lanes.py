"""Several closed-loop runs of one controller advanced in lockstep (SIMD across lanes).

The exact method's samples (:func:`objectives.loop.exact_step_function`) of up to
:data:`LANES` runs go through one SIMD kernel of CasADi's zoh
(:mod:`objectives.kernels`); each lane's numbers are :class:`objectives.loop.Rollout`'s
bit for bit. Full evaluations and one-thread staged evaluations use it
(``docs/speed.md``); without a compiler, or where CasADi's generated code has
another form, runs go one at a time through :mod:`objectives.loop`.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from objectives import benchmark as bm
from objectives.compiled import compile_library, fill_template, load_symbol
from objectives.controller import AnyController
from objectives.kernels import KERNEL_FLAGS, KernelError, zoh_kernel
from objectives.loop import (
    _SEGMENT_SIZE,
    DISCRETIZATION_SIZE,
    N_SEGMENTS,
    Response,
    build_label,
    discretization,
    loop_parameters,
    rollout,
    run_inputs,
    segment_function,
    simulate,
    step_function,
    zoh_function,
)
from objectives.plant import N_PARAMETERS
from objectives.sensors import MOTOR_ONLY, Sensor, loop_of, loop_tag

log = logging.getLogger(__name__)


#: Runs a :class:`LaneRollout` advances together: 4 lanes give about twice the one-lane
#: kernel's runs per second, 8 no more (``bench/lockstep.py``, ``docs/speed.md``).
LANES = 4


def _compile_lanes(order: int, sensors: tuple[Sensor, ...], lanes: int) -> tuple[Path, str] | None:
    """The cached library and exported symbol of a loop's ``lanes``-run lockstep rollout;
    None without a compiler, or if CasADi's zoh cannot be re-addressed as a kernel."""
    zoh, segment = zoh_function(order, sensors), segment_function(order, sensors)
    step = step_function(order, sensors=sensors)
    name = f"tuner_loop_lanes{lanes}_n{order}{loop_tag(sensors)}"
    try:
        kernel = zoh_kernel(zoh, f"{name}_zoh_kernel", lanes)
    except KernelError as exc:
        log.info("no lockstep rollout, runs go one at a time: %s", exc)
        return None
    driver = kernel + fill_template(
        "rollout_lanes.c", name=name, kernel=f"{name}_zoh_kernel", step=step.name(),
        segment=segment.name(), lanes=lanes, nstate=zoh.size1_in(0), ninputs=zoh.size1_in(1),
        nparams=zoh.size1_in(2), ntable=DISCRETIZATION_SIZE, blocksize=_SEGMENT_SIZE,
        nsegments=N_SEGMENTS)
    library = compile_library(name, [step, segment], driver, optimize=KERNEL_FLAGS,
                              label=build_label(order, sensors),
                              what=f"the {lanes}-lane rollout")
    return None if library is None else (library, f"{name}_rollout")


class LaneRollout:
    """:attr:`lanes` runs of one controller order and loop, advanced in lockstep.

    The exact method's samples (:func:`exact_step_function`) of all lanes go
    through one SIMD kernel of CasADi's zoh (:mod:`objectives.kernels`); a lane
    that crosses a gear kink is redone alone by the RK4 step. Each lane's
    numbers are :meth:`Rollout.run`'s bit for bit. Compiled C only: build it
    with :func:`lane_rollout`, which gives None where it cannot be built.
    """

    def __init__(self, order: int, sensors: tuple[Sensor, ...], lanes: int,
                 library: Path, symbol: str):
        self.order, self.sensors, self.lanes = order, sensors, lanes
        self.n_state = step_function(order, sensors=sensors).size1_in(0)
        function = load_symbol(library, symbol)
        function.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_long] + [ctypes.c_void_p] * 3 + [
            ctypes.c_long, ctypes.c_void_p]
        function.restype = ctypes.c_int
        self._function = function

    def run(self, params: Sequence[np.ndarray], inputs: np.ndarray
            ) -> list[tuple[np.ndarray, np.ndarray, int]]:
        """Simulate up to :attr:`lanes` runs side by side: ``(z [m], u [Nm], RK4
        fallbacks)`` of each, as :meth:`Rollout.run` (``count_fallbacks``) gives them.

        ``params``: each run's :func:`loop_parameters` vector; ``inputs``, shared
        by all, ``n x n_inputs`` (:func:`run_inputs`). Fewer runs than lanes
        fill the free lanes with copies of the first (wasted work).
        """
        if not 1 <= len(params) <= self.lanes:
            raise ValueError(f"1..{self.lanes} runs per call, got {len(params)}")
        lanes, tables = self.stacked(params)
        inputs = np.ascontiguousarray(inputs, dtype=float)
        n = inputs.shape[0]
        z, u = np.empty((self.lanes, n)), np.empty((self.lanes, n))
        states = np.zeros(self.n_state * self.lanes)
        fallbacks = self.bind(lanes, tables, inputs, states, z, u)(0, n)
        return [(z[l], u[l], int(fallbacks[l])) for l in range(len(params))]

    def stacked(self, params: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The lanes' params and :func:`discretization` tables, one C-contiguous row
        per lane; fewer runs than lanes fill the free lanes with copies of the first."""
        runs = [np.ascontiguousarray(p, dtype=float) for p in params]
        lanes = np.ascontiguousarray(np.stack(runs + [runs[0]] * (self.lanes - len(runs))))
        tables = np.ascontiguousarray(np.stack([discretization(p[:N_PARAMETERS]) for p in lanes]))
        return lanes, tables

    def bind(self, params: np.ndarray, tables: np.ndarray, inputs: np.ndarray, states: np.ndarray,
             z: np.ndarray, u: np.ndarray) -> Callable[[int, int], np.ndarray]:
        """``advance(first, end)``: every lane over samples ``first..end``, in place;
        it returns each lane's RK4 fallbacks in that call.

        ``params`` and ``tables`` are :attr:`lanes` rows (C-contiguous),
        ``states`` the lanes' loop states (lane-minor, :attr:`n_state` x
        :attr:`lanes`), ``z`` and ``u`` :attr:`lanes` x n; as
        :meth:`Rollout.bind`, chunks give one call's numbers bit for bit.
        """
        function, n_inputs, stride = self._function, inputs.shape[1], z.shape[1]
        p, t, w, x = params.ctypes.data, tables.ctypes.data, inputs.ctypes.data, states.ctypes.data
        zs, us = z.ctypes.data, u.ctypes.data
        fallbacks = np.zeros(self.lanes, dtype=np.int_)
        counted = fallbacks.ctypes.data

        def advance(first: int, end: int) -> np.ndarray:
            status = function(p, t, w + 8 * n_inputs * first, end - first, x, zs + 8 * first,
                              us + 8 * first, stride, counted)
            if status:
                raise RuntimeError(f"the compiled lockstep rollout reported an error ({status})")
            return fallbacks

        return advance


class LaneSimulation:
    """Up to :data:`LANES` closed-loop runs of one controller, advanced in lockstep in chunks.

    The lanes' counterpart of :class:`Simulation`: ``advance(end)`` simulates
    every run up to sample ``end``; :meth:`run` is one run's view, with
    :class:`Simulation`'s interface. Each run's numbers are :class:`Simulation`'s
    bit for bit. Fewer runs than lanes leave lanes that repeat the first run.
    """

    def __init__(self, lanes: LaneRollout, cases: Sequence[tuple[np.ndarray, float, int]],
                 controller: AnyController,
                 torque_limit: float = bm.TORQUE_LIMIT):
        if not 1 <= len(cases) <= lanes.lanes:
            raise ValueError(f"1..{lanes.lanes} runs, got {len(cases)}")
        self._params, self._tables = lanes.stacked(
            [loop_parameters(m, controller, g, d, torque_limit) for m, g, d in cases])
        self._inputs = run_inputs(lanes.sensors)
        self.n_samples = self._inputs.shape[0]
        self.tool_position = np.empty((lanes.lanes, self.n_samples))
        self.torque = np.empty((lanes.lanes, self.n_samples))
        self._states = np.zeros(lanes.n_state * lanes.lanes)
        self.done = 0
        self.lock = threading.Lock()
        self._advance = lanes.bind(self._params, self._tables, self._inputs, self._states,
                                   self.tool_position, self.torque)

    def advance(self, end: int) -> None:
        """Simulate every run over samples ``done..end``."""
        with self.lock:
            end = min(end, self.n_samples)
            if end > self.done:
                self._advance(self.done, end)
                self.done = end

    def run(self, lane: int) -> LaneRun:
        """Run ``lane`` of the group, as a :class:`Simulation`."""
        return LaneRun(self, lane)


class LaneRun:
    """One run of a :class:`LaneSimulation`, with :class:`Simulation`'s interface;
    advancing it advances its whole group."""

    def __init__(self, group: LaneSimulation, lane: int):
        self._group = group
        self.n_samples = group.n_samples
        self.tool_position = group.tool_position[lane]
        self.torque = group.torque[lane]

    @property
    def done(self) -> int:
        return self._group.done

    def advance(self, end: int) -> None:
        self._group.advance(end)

    def response(self) -> Response:
        self.advance(self.n_samples)
        return Response(self.tool_position, self.torque)


_LANE_ROLLOUTS_LOCK = threading.Lock()
_LANE_ROLLOUTS: dict[tuple[int, tuple[Sensor, ...], int], LaneRollout | None] = {}


def lane_rollout(order: int, sensors: tuple[Sensor, ...] = MOTOR_ONLY,
                 lanes: int = LANES) -> LaneRollout | None:
    """The (cached) :class:`LaneRollout` of a loop, None where it cannot be built
    (no C compiler, or generated code of another form)."""
    with _LANE_ROLLOUTS_LOCK:
        key = (order, sensors, lanes)
        if key not in _LANE_ROLLOUTS:
            built = _compile_lanes(order, sensors, lanes)
            lanes_rollout = None
            if built is not None:
                try:
                    lanes_rollout = LaneRollout(order, sensors, lanes, *built)
                except (OSError, AttributeError) as exc:
                    log.warning("loading the lockstep rollout failed, runs go one at a time: %s",
                                exc)
            _LANE_ROLLOUTS[key] = lanes_rollout
        return _LANE_ROLLOUTS[key]


def simulate_many(cases: Sequence[tuple[np.ndarray, float, int]],
                  controller: AnyController, compiled: bool = True,
                  method: str = "exact", torque_limit: float = bm.TORQUE_LIMIT) -> list[Response]:
    """:func:`simulate` of one controller on several ``(model_parameters, gain,
    delay_samples)``, in groups of :data:`LANES` side by side where the lockstep
    rollout exists (same responses, bit for bit), else one at a time."""
    sensors = loop_of(controller.sensors)
    lanes = (lane_rollout(controller.order, sensors)
             if compiled and method == "exact" and len(cases) > 1 else None)
    if lanes is None:
        return [simulate(m, controller, g, d, compiled=compiled, method=method,
                         torque_limit=torque_limit) for m, g, d in cases]
    params = [loop_parameters(m, controller, g, d, torque_limit) for m, g, d in cases]
    inputs = run_inputs(sensors)
    responses = []
    for first in range(0, len(params), lanes.lanes):
        group = params[first:first + lanes.lanes]
        if len(group) == 1:   # a lone run is cheaper in the one-run driver
            z, u = rollout(controller.order, compiled, method, sensors).run(group[0], inputs)
            responses.append(Response(z, u))
        else:
            responses += [Response(z, u) for z, u, _ in lanes.run(group, inputs)]
    return responses
