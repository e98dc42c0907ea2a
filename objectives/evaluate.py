"""Full evaluation of a design (C1, C2): every run, measures, cost, feasibility.

One evaluation is the 21 regular runs (Mnom with C1, M1 and M2 with C2, and
Mnom with C2 when C2 differs from C1) plus the robustness runs on Mnom (gain
x2.5 and Td = 2 ms, for C1 and C2), each with its linear stability check.
Runs execute in strided shares on a :class:`objectives.executor.StridedExecutor`:
this process's threads by default (the compiled rollout releases the GIL),
or any ``concurrent.futures`` executor.
"""

from __future__ import annotations

import concurrent.futures
import functools
import math
import os
import threading
from dataclasses import dataclass, field, replace
from typing import cast

import numpy as np

from objectives import benchmark as bm
from objectives import constraints
from objectives.controller import Controller
from objectives.cost import c2_share, total_cost, weighted_sum, worst_case
from objectives.disturbances import disturbances
from objectives.executor import StridedExecutor
from objectives.lanes import LANES, LaneRun, LaneSimulation, lane_rollout, simulate_many
from objectives.loop import Simulation
from objectives.measures import BOUND_MARGIN, RunningMeasures
from objectives.models import SET_NAMES, ModelSets, benchmark_model_sets
from objectives.runs import Evaluation, RunResult, RunSpec, role_specs, run_result, run_specs, spectral_radii
from objectives.sensors import loop_of


class Evaluator:
    """Scores designs; holds the worker pool settings.

    Parameters
    ----------
    n_jobs : int, optional
        Parallel shares of the runs (default: all cores): threads of this
        process unless ``executor`` is given.
    compiled : bool
        Use the compiled rollout when a C compiler is available.
    method : {"exact", "rk4"}
        How the plant advances over a sample (see :mod:`objectives.loop`).
    executor : concurrent.futures.Executor, optional
        Where the shares run (see :mod:`objectives.executor`); default: a
        pool of ``n_jobs`` threads kept for the evaluator's lifetime.
    lanes : {4, 1}, optional
        Runs advanced side by side in one call (:class:`~objectives.lanes.LaneRollout`;
        the same numbers, bit for bit): a full evaluation's in groups of 4, a
        staged one's (:meth:`evaluate_role_until`) with one thread as its
        ``ahead`` says; 1: one
        run at a time. Default: ``$TUNER_LANES`` if set, else 4. Only the
        compiled exact method has lanes.
    models : ModelSets, optional
        What designs are scored on: a plant's nominal model, its sets and its
        limits (:class:`~objectives.models.ModelSets`); default the benchmark's.
    """

    def __init__(self, n_jobs: int | None = None, compiled: bool = True, method: str = "exact",
                 executor: concurrent.futures.Executor | None = None, lanes: int | None = None,
                 models: ModelSets | None = None):
        if lanes is None:
            lanes = _lanes_from_environment()
        if lanes not in (1, LANES):
            raise ValueError(f"lanes must be 1 or {LANES}, got {lanes}")
        self.executor = StridedExecutor(n_jobs, executor)
        self.n_jobs = self.executor.n_jobs
        self.compiled = compiled
        self.method = method
        self.lanes = lanes if compiled and method == "exact" else 1
        self.models = models or benchmark_model_sets()

    def evaluate(self, c2: Controller, c1: Controller | None = None) -> Evaluation:
        """Evaluate the design; ``c1`` defaults to ``c2``."""
        same = c1 is None or c1.key() == c2.key()
        c1 = c2 if c1 is None else c1
        return self._evaluate(run_specs(same, self.models), {"C1": c1, "C2": c2, "C1=C2": c2})

    def _evaluate(self, specs: list[RunSpec], chosen: dict[str, Controller]) -> Evaluation:
        by_spec = {id(r.spec): r for r in self._run(specs, chosen)}
        return summarize([by_spec[id(s)] for s in specs])

    def _run(self, specs: list[RunSpec], chosen: dict[str, Controller]) -> list[RunResult]:
        # Each controller's runs in groups that the lockstep rollout advances side by side.
        groups = []
        for label in dict.fromkeys(s.controller for s in specs):
            own = [s for s in specs if s.controller == label]
            groups += [own[first:first + self.lanes] for first in range(0, len(own), self.lanes)]
        done = self.executor.map(
            functools.partial(_run_group, chosen=chosen, compiled=self.compiled,
                              method=self.method), groups)
        # From another process, a result holds a copy of its spec: give it back ours.
        return [r if r.spec is s else replace(r, spec=s)
                for group, results in zip(groups, done) for s, r in zip(group, results)]

    def evaluate_role(self, controller: Controller, role: str) -> Evaluation:
        """Evaluate one controller alone as C1 or C2 (:func:`role_specs`).

        Sets a role does not run have ``None`` measures and V.
        """
        return self._evaluate(role_specs(role, self.models), {role: controller})

    def evaluate_role_until(self, controller: Controller, role: str, objective: str,
                            stop_above: float, first: tuple[str, ...] = (),
                            violation_cost: Penalty | None = None,
                            profile: Profile | None = None,
                            ahead: int | None = None) -> Evaluation | Stopped:
        """:meth:`evaluate_role`, stopped as soon as ``objective`` cannot be
        ``<= stop_above``.

        V_nom, V1 and V2 are weighted sums of per-measure maxima over models,
        with non-negative weights and measures, and every measure has a lower
        bound from a prefix of its run (:class:`~objectives.measures.RunningMeasures`),
        so the samples simulated so far bound each V from below. The runs go
        one after the other: the models named in ``first`` (e.g. the
        incumbent's worst ones), the other runs that enter ``objective``, then
        those that only carry constraints (robustness runs, and for V_C2 the
        Mnom run). Each advances in chunks that end at the measures' windows
        (:data:`CHECKPOINTS`), and after each chunk a bound above
        ``stop_above`` (or a diverged regular run) stops the evaluation.
        Otherwise the result is the full evaluation, identical to
        :meth:`evaluate_role`'s.

        That schedule is the same with any number of threads, so a stop, its
        bound and its :attr:`Stopped.simulated_runs` are too: further
        threads only simulate the next runs of the order ahead of time
        (wasted if the evaluation stops before it reaches them).

        Parameters
        ----------
        objective : {"V_C2", "V", "V_nom", "V1", "V2"}
            The quantity to bound.
        stop_above : float
            The incumbent: a design whose ``objective`` is surely above it
            cannot win.
        first : tuple of str
            Model names (``Mnom``, ``M1[3]``, ..) to run first.
        violation_cost : Penalty or None
            For a search that ranks infeasible designs by ``objective +
            violation_cost(violations)``: the bound then includes the penalty
            of the violations known so far (their values final), with the
            linear stability checks of the runs that only carry constraints
            (cheap: eigenvalues, no simulation) done before any simulation.
        profile : Profile or None
            The incumbent's (:attr:`Evaluation.profile`): a stopped design then
            gets a :attr:`Stopped.ranking`.
        ahead : int, optional
            Threads that simulate ahead besides the caller's (default
            ``n_jobs - 1``; 0 for a caller that runs several evaluations at
            once on its own threads). With none, one thread (``n_jobs``
            1) and :attr:`lanes`, the runs of the order go in groups of lanes:
            advancing the schedule's run to a checkpoint advances its group's
            next runs with it, at about the cost of two runs, ahead of time as
            threads would.

        A complete result carries its own :attr:`Evaluation.profile`; with
        ``stop_above = inf`` this is a full evaluation that has one.
        """
        specs = role_specs(role, self.models)
        sets = OBJECTIVE_SETS[objective]
        enters = [s for s in specs if s.scored and s.model.set_name in sets]
        rank = {name: i for i, name in enumerate(first)}
        entering = {id(s) for s in enters}   # by identity: comparing specs compares models
        order = (sorted(enters, key=lambda s: rank.get(s.model.name, len(rank)))
                 + [s for s in specs if id(s) not in entering])
        ahead = self.n_jobs - 1 if ahead is None else ahead
        if not self.executor.threads:
            ahead = 0   # ahead shares this evaluation's state: threads of this process only
        # Measured faster in a one-thread search only (docs/speed.md), so only there.
        grouped = self.lanes > 1 and not ahead and self.n_jobs == 1
        staged = _StagedEvaluation(controller, objective, violation_cost, self.compiled,
                                   self.method, order, grouped)
        if violation_cost is not None:
            staged.check_linear(order[len(enters):])
        staged.enter()
        if staged.bound() > stop_above:   # the linear checks alone decide
            return staged.stopped(stop_above, len(specs), profile)
        helpers = [self.executor.submit(staged.simulate_ahead) for _ in range(ahead)]
        try:
            while staged.current < len(order):
                if staged.passed_in_current():
                    staged.step()
                    if staged.current == len(order):
                        break   # every run done: the full evaluation
                    if staged.bound() > stop_above:
                        return staged.stopped(stop_above, len(specs), profile)
                    continue
                staged.advance_current()
        finally:
            staged.cancelled = True
            for helper in helpers:
                helper.result()   # within a chunk; re-raises a lane's error
        evaluation = summarize([staged.result(s) for s in specs], staged.simulated)
        value = getattr(evaluation, objective)
        if value is not None:
            evaluation.profile = staged.profile(value)
        return evaluation


#: Sample indices where a staged evaluation checks its bound: where a measure
#: becomes exact (T_NOISE's window, each settling window's end) and shortly
#: after each disturbance, when most of a window's peak-to-peak has happened.
CHECKPOINTS: tuple[int, ...] = tuple(sorted(
    {bm.NOISE_WINDOW[1], bm.N_SAMPLES}
    | {start + bm.WINDOW_SAMPLES for start in bm.WINDOW_STARTS}
    | {start + bm.WINDOW_SAMPLES // 6 for start in bm.WINDOW_STARTS}))


class _PartialRun:
    """One run of a staged evaluation: its simulation so far, the running
    bounds of its measures and their history at each checkpoint passed."""

    def __init__(self, spec: RunSpec, controller: Controller, simulation: Simulation | LaneRun,
                 radii: dict[str, float]):
        self.spec = spec
        self.controller = controller
        self.radii = radii
        self.simulation = simulation
        band = bm.SETTLING_BAND_MM[spec.model.set_name]
        self.running = RunningMeasures(disturbances().static_torque, band)
        #: The measures' bounds after each checkpoint passed (scored runs), then
        #: whether the run was bounded there.
        self.trace: list[np.ndarray] = []
        self.bounded: list[bool] = []
        self.result: RunResult | None = None   # once it has passed the last checkpoint
        self.lock = threading.Lock()           # held while a thread advances it
        self._known: dict[int, list[constraints.Violation]] = {}   # by checkpoints passed

    @property
    def passed(self) -> int:
        """Checkpoints passed."""
        return len(self.bounded)

    def advance(self) -> None:
        """Simulate up to the next checkpoint (in a worker thread); at the last,
        the run's measures and constraints."""
        end = CHECKPOINTS[self.passed]
        self.simulation.advance(end)
        if self.running.bounded:
            self.running.update(self.simulation.tool_position, self.simulation.torque, end)
        bounds = self.running.bounds() if self.spec.scored else None
        if self.passed + 1 == len(CHECKPOINTS):
            self.result = run_result(self.spec, self.controller, self.simulation.response(),
                                     self.radii)
            if self.result.measures is not None and self.spec.scored:
                bounds = _measure_vector(self.result.measures)
        if self.spec.scored:
            assert bounds is not None
            self.trace.append(bounds)
        self.bounded.append(self.running.bounded)   # last: another thread reads passed

    def known_violations(self, passed: int) -> list[constraints.Violation]:
        """The violations final after ``passed`` checkpoints, not the linear ones:
        a finished run's all; before, a regular run's T_NOISE and settling
        times of ended windows (if it diverges later, its bound is infinite)."""
        if passed not in self._known:
            self._known[passed] = self._known_after(passed)
        return self._known[passed]

    def _known_after(self, passed: int) -> list[constraints.Violation]:
        spec = self.spec
        if passed == len(CHECKPOINTS):
            assert self.result is not None
            return [v for v in self.result.violations if v.constraint not in _RADIUS_NAMES]
        if not passed or not spec.regular or not self.bounded[passed - 1]:
            return []
        at = CHECKPOINTS[passed - 1]
        final = {}
        if at >= bm.NOISE_WINDOW[1]:
            final["T_NOISE"] = self.running.exact_noise()
        for i in range(bm.SETTLING_WINDOWS):
            if at >= bm.WINDOW_STARTS[i] + bm.WINDOW_SAMPLES:
                final[f"Ts{i + 1}"] = self.running.exact_settling(i)
        limit = bm.SETTLING_LIMIT_S[spec.model.set_name] if spec.settling_checked else None
        # Each window read has ended (the run was updated up to ``at``): no None.
        return constraints.measure_violations(spec.model.name, spec.controller, spec.case,
                                              cast("dict[str, float]", final), limit)


#: The linear checks' constraint names (counted apart, as soon as a run is reached).
_RADIUS_NAMES = frozenset(constraints.spectral_radius_name(s) for s in constraints.GEAR_SLOPES)


class _StagedEvaluation:
    """The bookkeeping of :meth:`Evaluator.evaluate_role_until`: the runs in
    their order, how far the schedule has got (:attr:`current` run,
    :attr:`passed` checkpoints in it), the bounds and violations known there.
    Runs after the current one may be simulated ahead; they count only once
    the schedule reaches them."""

    def __init__(self, controller: Controller, objective: str, violation_cost: Penalty | None,
                 compiled: bool, method: str, order: list[RunSpec], grouped: bool = False):
        self.controller = controller
        self.objective = objective
        self.violation_cost = violation_cost
        self.compiled, self.method = compiled, method
        self.order = order
        self.current = 0    # index into order
        self.passed = 0     # checkpoints of the current run the schedule has checked
        self.radii: dict[int, dict[str, float]] = {}     # by id(spec)
        self.linear: dict[int, list[constraints.Violation]] = {}   # by id(spec), counted
        self.runs: dict[int, _PartialRun] = {}           # by id(spec), started
        self._lock = threading.Lock()                    # runs started, lanes' claims
        self._claimed: set[int] = set()                  # by id(spec), in a lane
        self.cancelled = False                           # the lanes stop
        # What the finished runs of the schedule add up to, kept as they finish.
        self._sets = OBJECTIVE_SETS[objective]
        self._finished_max: dict[str, np.ndarray] = {}   # per set, the measures' maxima
        self._known: list[constraints.Violation] = []     # linear, and finished runs'
        self._diverged: list[str] = []                    # finished regular runs
        # With lanes: the order's runs in groups, by the index of their first run.
        self._lanes = (lane_rollout(controller.order, loop_of(controller.sensors))
                       if grouped and compiled and method == "exact" else None)
        self._index = {id(s): i for i, s in enumerate(order)}
        self._groups: dict[int, LaneSimulation] = {}

    def check_linear(self, specs: list[RunSpec]) -> None:
        """The runs' spectral radii (in one batch), their violations known from now on."""
        cases = [(s.model.parameters, s.gain, s.delay_samples) for s in specs]
        for spec, radii in zip(specs, constraints.spectral_radii_many(cases, self.controller)):
            self.radii[id(spec)] = radii
            self.linear[id(spec)] = constraints.radius_violations(
                spec.model.name, spec.controller, spec.case, radii)
            self._known += self.linear[id(spec)]

    def _run(self, spec: RunSpec) -> _PartialRun:
        """The run of ``spec``, started if it was not."""
        with self._lock:
            run = self.runs.get(id(spec))
            if run is None:
                radii = self.radii.get(id(spec)) or spectral_radii(spec, self.controller)
                self.radii[id(spec)] = radii
                run = self.runs[id(spec)] = _PartialRun(spec, self.controller,
                                                         self._simulation(spec), radii)
            return run

    def _simulation(self, spec: RunSpec) -> Simulation | LaneRun:
        """The run's simulation: its lane in its group's, or its own."""
        if self._lanes is None:
            return Simulation(spec.model.parameter_vector, self.controller, spec.gain,
                              spec.delay_samples, self.compiled, self.method, spec.torque_limit)
        index = self._index[id(spec)]
        first = index - index % self._lanes.lanes
        group = self._groups.get(first)
        if group is None:
            group = self._groups[first] = LaneSimulation(
                self._lanes, [(s.model.parameter_vector, s.gain, s.delay_samples)
                              for s in self.order[first:first + self._lanes.lanes]],
                self.controller, spec.torque_limit)
        return group.run(index - first)

    def advance_current(self) -> None:
        """Simulate the schedule's current run to its next checkpoint."""
        run = self._run(self.order[self.current])
        with run.lock:
            if run.passed <= self.passed:   # a lane may just have done it
                run.advance()

    def simulate_ahead(self) -> None:
        """A lane: simulate runs after the schedule's current one, each to its
        end, until the evaluation ends (:attr:`cancelled`)."""
        while not self.cancelled:
            with self._lock:
                ahead = [i for i in range(self.current + 1, len(self.order))
                         if id(self.order[i]) not in self._claimed]
                if not ahead:
                    return
                index = ahead[0]
                self._claimed.add(id(self.order[index]))
            run = self._run(self.order[index])
            while not self.cancelled and run.result is None and index > self.current:
                with run.lock:
                    if run.result is None:
                        run.advance()

    def passed_in_current(self) -> bool:
        """Whether the current run has been simulated past the schedule's checkpoint."""
        run = self.runs.get(id(self.order[self.current]))
        return run is not None and run.passed > self.passed

    def enter(self) -> None:
        """The schedule reaches the current run: its linear checks count (before
        any of it is simulated)."""
        if self.current < len(self.order):
            spec = self.order[self.current]
            if id(spec) not in self.linear:
                if id(spec) not in self.radii:
                    self.radii[id(spec)] = spectral_radii(spec, self.controller)
                self.linear[id(spec)] = constraints.radius_violations(
                    spec.model.name, spec.controller, spec.case, self.radii[id(spec)])
                self._known += self.linear[id(spec)]

    def step(self) -> None:
        """The schedule's next checkpoint (the current run simulated past it)."""
        self.passed += 1
        if self.passed == len(CHECKPOINTS):
            run = self.runs[id(self.order[self.current])]
            if run.spec.regular and not run.bounded[-1]:
                self._diverged.append(run.spec.model.name)
            elif run.spec.scored and run.spec.model.set_name in self._sets:
                name = run.spec.model.set_name
                previous = self._finished_max.get(name)
                self._finished_max[name] = (run.trace[-1] if previous is None
                                            else np.maximum(previous, run.trace[-1]))
            self._known += run.known_violations(len(CHECKPOINTS))
            self.current, self.passed = self.current + 1, 0
            self.enter()

    def _counted(self) -> list[tuple[_PartialRun, int]]:
        """The runs the schedule has reached, each with the checkpoints passed."""
        done = [(self.runs[id(s)], len(CHECKPOINTS)) for s in self.order[:self.current]]
        if self.passed:
            done.append((self.runs[id(self.order[self.current])], self.passed))
        return done

    def result(self, spec: RunSpec) -> RunResult:
        result = self.runs[id(spec)].result
        assert result is not None   # asked for finished runs only
        return result

    @property
    def simulated(self) -> float:
        """Run-equivalents the schedule has simulated (simulated samples / a run's)."""
        return sum(CHECKPOINTS[passed - 1] for _, passed in self._counted()) / bm.N_SAMPLES

    def diverged(self) -> list[str]:
        return [run.spec.model.name for run, passed in self._counted()
                if run.spec.regular and not run.bounded[passed - 1]]

    def _bound_vectors(self) -> dict[tuple, np.ndarray]:
        return {_spec_key(run.spec): run.trace[passed - 1] for run, passed in self._counted()
                if run.spec.scored}

    def bound(self) -> float:
        """A lower bound of the objective (penalized with ``violation_cost``)."""
        run = self.runs.get(id(self.order[self.current])) if self.passed else None
        if self._diverged or (run is not None and run.spec.regular
                              and not run.bounded[self.passed - 1]):
            return math.inf
        sums = {}
        for name in self._sets:
            maxima = self._finished_max.get(name)
            if run is not None and run.spec.scored and run.spec.model.set_name == name:
                partial = run.trace[self.passed - 1]
                maxima = partial if maxima is None else np.maximum(maxima, partial)
            sums[name] = 0.0 if maxima is None else float(np.dot(_WEIGHTS, maxima))
        bound = _combine(sums, self.objective) * (1.0 - BOUND_MARGIN)
        if self.violation_cost is not None:
            known = self.known_violations()
            if known:
                bound += self.violation_cost(known)
        return bound

    def known_violations(self) -> list[constraints.Violation]:
        """The violations final where the schedule is."""
        if not self.passed:
            return self._known
        return self._known + self.runs[id(self.order[self.current])].known_violations(self.passed)

    def stopped(self, stop_above: float, total: int, profile: Profile | None) -> Stopped:
        bound = self.bound()
        known = self.known_violations() if self.violation_cost is not None else []
        ranking = None
        if profile is not None and math.isfinite(bound):
            progress = {_spec_key(run.spec): passed for run, passed in self._counted()
                        if run.spec.scored}
            ranking = profile.estimate(self._bound_vectors(), progress)
            if ranking is not None and known:
                assert self.violation_cost is not None   # else known is empty
                ranking += self.violation_cost(known)
            ranking = None if ranking is None else max(ranking, bound)
        return Stopped(bound, stop_above, self.current, total, self.diverged(), len(known),
                       self.simulated, ranking)

    def profile(self, value: float) -> Profile:
        """The :class:`Profile` of this (complete) evaluation, whose objective is ``value``."""
        return Profile(self.objective, value, {_spec_key(run.spec): run.trace
                                               for run in self.runs.values() if run.spec.scored})


_WEIGHTS = np.array(bm.WEIGHTS)


def _lanes_from_environment() -> int:
    """``$TUNER_LANES`` (1 or 4), default 4."""
    text = os.environ.get("TUNER_LANES", "").strip()
    if not text:
        return LANES
    if text not in ("1", str(LANES)):
        raise ValueError(f"TUNER_LANES must be 1 (one run at a time) or {LANES}, got {text!r}")
    return int(text)


def _spec_key(spec: RunSpec) -> tuple:
    """A run's identity across evaluations (``(set, model, controller, gain, delay)``)."""
    return (spec.model.set_name, spec.model.name, spec.controller, spec.gain, spec.delay_samples)


def _objective_of(rows: dict[tuple, np.ndarray], objective: str) -> float:
    """``objective`` from measure vectors of some scored runs (by :func:`_spec_key`)."""
    sums = {}
    for name in OBJECTIVE_SETS[objective]:
        vectors = [v for key, v in rows.items() if key[0] == name]
        sums[name] = float(np.dot(_WEIGHTS, np.max(vectors, axis=0))) if vectors else 0.0
    return _combine(sums, objective)


@dataclass(frozen=True)
class Profile:
    """How the lower bound of a complete design grew run by run, checkpoint by
    checkpoint: what a stopped design's bound is compared with to rank it.

    A stopped design has a true lower bound, which only says that it lost;
    for a sampler that ranks the losers too (CMA-ES), :meth:`estimate` scales
    the incumbent's value by the ratio of the two designs' bounds over the
    same runs and checkpoints. It is a ranking, never stored as a value.
    """

    objective: str
    value: float
    traces: dict[tuple, list[np.ndarray]] = field(repr=False)

    def estimate(self, bounds: dict[tuple, np.ndarray], progress: dict[tuple, int]) -> float | None:
        """The objective a stopped design would have if it were as much worse
        than this one as its bound is than this one's at the same point."""
        mine = {}
        for key, passed in progress.items():
            trace = self.traces.get(key)
            if trace is None:
                return None
            mine[key] = trace[passed - 1] if passed else np.zeros(len(bm.MEASURE_NAMES))
        reference = _objective_of(mine, self.objective)
        if not reference > 0:
            return None
        return self.value * _objective_of({k: bounds[k] for k in progress}, self.objective) / reference

    def __reduce__(self) -> tuple:
        # One array per run, not one per checkpoint: a search sends its
        # incumbent's profile with every sample it evaluates in another process.
        return (_unpack_profile, (self.objective, self.value, self._packed))

    @functools.cached_property
    def _packed(self) -> dict[tuple, np.ndarray]:
        return {key: np.array(trace) for key, trace in self.traces.items()}


def _unpack_profile(objective: str, value: float, packed: dict[tuple, np.ndarray]) -> Profile:
    return Profile(objective, value, {key: list(rows) for key, rows in packed.items()})


def _measure_vector(values: dict[str, float]) -> np.ndarray:
    return np.array([values[k] for k in bm.MEASURE_NAMES])


def _combine(v: dict[str, float], objective: str) -> float:
    """``objective`` from the weighted sums of its sets."""
    if objective == bm.V_C2:
        return c2_share(v["M1"], v["M2"])
    if objective == bm.V:
        return total_cost(v["nom"], v["M1"], v["M2"])
    return v[OBJECTIVE_SETS[objective][0]]


def _run_group(specs: list[RunSpec], chosen: dict[str, Controller], compiled: bool,
               method: str) -> list[RunResult]:
    """Runs of one controller in an evaluation, side by side where they can
    (:func:`~objectives.lanes.simulate_many`); at module level, so that it
    pickles for a process executor."""
    controller = chosen[specs[0].controller]
    # the runs of one evaluation share their plant, and so its torque limit
    responses = simulate_many([(s.model.parameter_vector, s.gain, s.delay_samples) for s in specs],
                              controller, compiled, method, specs[0].torque_limit)
    radii = constraints.spectral_radii_many(
        [(s.model.parameters, s.gain, s.delay_samples) for s in specs], controller)
    return [run_result(s, controller, r, x) for s, r, x in zip(specs, responses, radii)]


def summarize(results: list[RunResult], simulated_runs: float | None = None) -> Evaluation:
    """Combine run results into measures per set, V's and violations
    (``simulated_runs``: what they took, default one run-equivalent each)."""
    per_set: dict[str, list[dict[str, float] | None]] = {name: [] for name in SET_NAMES}
    for r in results:
        if r.spec.scored:
            per_set[r.spec.model.set_name].append(r.measures)
    table: dict[str, dict[str, float] | None] = {}
    for name, rows in per_set.items():
        table[name] = None if not rows or any(m is None for m in rows) else worst_case(
            [m for m in rows if m is not None])
    v = {name: None if m is None else weighted_sum(m) for name, m in table.items()}
    # not None, as None is not in v.values() (which mypy cannot narrow)
    total = None if None in v.values() else total_cost(v["nom"], v["M1"], v["M2"])  # type: ignore[arg-type]
    violations = [x for r in results for x in r.violations]
    return Evaluation(v["nom"], v["M1"], v["M2"], total, not violations, violations, table,
                      list(results),
                      float(len(results)) if simulated_runs is None else simulated_runs)


@dataclass(frozen=True)
class Penalty:
    """What a search adds to the objective of an infeasible design:
    ``base + per_violation * n + per_excess * sum(|amount| / |limit|)``.

    It grows with every violation added, so the penalty of the violations
    known during an evaluation is a lower bound of the final one. A
    violation whose amount is not finite counts ``excess_not_finite``.
    """

    base: float
    per_violation: float
    per_excess: float
    excess_not_finite: float = 100.0

    def excess(self, violations: list[constraints.Violation]) -> float:
        """The summed relative excess of ``violations``."""
        return sum(self.excess_not_finite if v.amount is None else abs(v.amount) / max(abs(v.limit), 1e-12)
                   for v in violations)

    def __call__(self, violations: list[constraints.Violation]) -> float:
        if not violations:
            return 0.0
        return (self.base + self.per_violation * len(violations)
                + self.per_excess * self.excess(violations))


#: The model sets whose measures enter each V (the table of objectives, :mod:`objectives.benchmark`).
OBJECTIVE_SETS = bm.OBJECTIVE_SETS


@dataclass(frozen=True)
class Stopped:
    """An evaluation stopped early: its objective is surely above the incumbent.

    ``lower_bound`` is a true lower bound of the objective, or of the
    penalized objective when ``violations_known`` (``inf`` when a run
    diverged, so the design has no V and is infeasible); it is not the
    objective's value.
    """

    lower_bound: float
    stop_above: float
    runs_done: int
    runs_total: int
    diverged: list[str]
    violations_known: int = 0
    #: Run-equivalents simulated before the stop (simulated samples / a run's).
    simulated_runs: float = 0.0
    #: What a sampler may rank it by (:meth:`Profile.estimate` plus the known
    #: penalty; at least ``lower_bound``), or None without a profile. Not a value.
    ranking: float | None = None

    @property
    def samples(self) -> int:
        """Samples simulated before the stop, over all runs."""
        return round(self.simulated_runs * bm.N_SAMPLES)

    @property
    def reason(self) -> str:
        done = (f"stopped after {self.simulated_runs:.2f} of {self.runs_total} runs "
                f"({self.runs_done} complete)")
        if self.diverged:
            more = f" and {len(self.diverged) - 1} more" if len(self.diverged) > 1 else ""
            return (f"diverged: {self.diverged[0]}{more} (after {self.simulated_runs:.2f} of "
                    f"{self.runs_total} runs)")
        known = (f" (penalized, {self.violations_known} violation"
                 f"{'s' if self.violations_known != 1 else ''} known)" if self.violations_known else "")
        return f"{done}: lower bound {self.lower_bound:.4f}{known} > incumbent {self.stop_above:.4f}"


def lower_bound(results: list[RunResult], objective: str) -> float:
    """A lower bound of ``objective`` from some of a design's scored runs.

    Per set, the maxima over the models run so far are at most those over
    the whole set; a set not run yet counts 0. ``inf`` if a regular run
    diverged (no V exists).
    """
    table = {}
    for name in OBJECTIVE_SETS[objective]:
        rows = [r for r in results if r.spec.scored and r.spec.model.set_name == name]
        if any(r.measures is None for r in rows):
            return math.inf
        measured = [r.measures for r in rows if r.measures is not None]   # all of rows
        table[name] = weighted_sum(worst_case(measured)) if rows else 0.0
    if objective == bm.V_C2:
        return c2_share(table["M1"], table["M2"])
    if objective == bm.V:
        return total_cost(table["nom"], table["M1"], table["M2"])
    return table[OBJECTIVE_SETS[objective][0]]


def worst_models(evaluation: Evaluation, objective: str) -> tuple[str, ...]:
    """The models that set some measure's maximum in ``objective``'s sets,
    most weighted cost first: the likeliest to be worst for a neighbour too."""
    weight = dict(zip(bm.MEASURE_NAMES, bm.WEIGHTS))
    share: dict[str, float] = {}
    for name in OBJECTIVE_SETS[objective]:
        for measure in bm.MEASURE_NAMES:
            worst = evaluation.worst_run(name, measure)
            if worst is not None:
                assert worst.measures is not None
                share[worst.spec.model.name] = (share.get(worst.spec.model.name, 0.0)
                                                + weight[measure] * worst.measures[measure])
    return tuple(sorted(share, key=share.__getitem__, reverse=True))


def evaluate(c2: Controller, c1: Controller | None = None, n_jobs: int | None = None) -> Evaluation:
    """Convenience: :meth:`Evaluator.evaluate` with default settings."""
    return Evaluator(n_jobs).evaluate(c2, c1)
