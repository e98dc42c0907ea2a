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
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from objectives import benchmark as bm
from objectives import constraints
from objectives.controller import Controller
from objectives.cost import c2_share, total_cost, weighted_sum, worst_case
from objectives.disturbances import disturbances
from objectives.executor import StridedExecutor
from objectives.loop import Response, Simulation, simulate
from objectives.measures import BOUND_MARGIN, RunningMeasures, is_bounded, limit_cycle_um, measures
from objectives.models import SET_NAMES, Model, model_sets


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run: which controller on which model, and how."""

    controller: str                  # "C1", "C2" or "C1=C2"
    model: Model
    gain: float = 1.0
    delay_samples: int = bm.DELAY_SAMPLES
    scored: bool = False             # its measures enter V_nom, V1 or V2
    settling_checked: bool = False   # its Ts_i are constrained

    @property
    def regular(self) -> bool:
        return self.gain == 1.0 and self.delay_samples == bm.DELAY_SAMPLES

    @property
    def case(self) -> str:
        if self.gain != 1.0:
            return f"gain x{self.gain:g}"
        if self.delay_samples != bm.DELAY_SAMPLES:
            return f"Td = {self.delay_samples * bm.SAMPLE_TIME * 1e3:g} ms"
        return "regular"


@dataclass(frozen=True)
class RunResult:
    """What one run produced; ``measures`` is None if the run diverged."""

    spec: RunSpec
    bounded: bool
    max_abs_z: float
    limit_cycle_um: float
    spectral_radii: dict[str, float]
    measures: dict[str, float] | None
    violations: list[constraints.Violation]


@dataclass
class Evaluation:
    """Cost and feasibility of a design. V values are None only where a run diverged."""

    V_nom: float | None
    V1: float | None
    V2: float | None
    V: float | None
    feasible: bool
    violations: list[constraints.Violation]
    measures: dict[str, dict[str, float] | None]     # "nom", "M1" (worst), "M2" (worst)
    runs: list[RunResult] = field(repr=False, default_factory=list)
    #: Simulated samples / a run's samples (BENCHMARK.md: 54,000): the work it took.
    simulated_runs: float = 0.0
    #: How its bound grew (staged evaluations only), to rank designs stopped against it.
    profile: Profile | None = field(default=None, repr=False)

    @property
    def V_C2(self) -> float | None:
        """C2's share of V, beta_1 V1 + beta_2 V2 (None if V1 or V2 is)."""
        return None if self.V1 is None or self.V2 is None else c2_share(self.V1, self.V2)

    def worst_run(self, set_name: str, measure: str) -> RunResult | None:
        """The scored run of ``set_name`` (``"M1"``, ``"M2"``, ``"nom"``) that
        gave the set's value of ``measure`` (its maximum; the first of ties)."""
        rows = [r for r in self.runs if r.spec.scored and r.spec.model.set_name == set_name
                and r.measures is not None]
        return max(rows, key=lambda r: r.measures[measure]) if rows else None

    def worst_model(self, set_name: str, measure: str) -> str | None:
        """The name of :meth:`worst_run`'s model."""
        run = self.worst_run(set_name, measure)
        return None if run is None else run.spec.model.name

    def to_dict(self) -> dict[str, Any]:
        """The ``evaluate --json`` object: the V's, feasibility, violations, the
        measures per set (worst over the set's models), for each the model
        that gave it, and the units."""
        return {"V_nom": self.V_nom, "V1": self.V1, "V2": self.V2, "V": self.V,
                "V_C2": self.V_C2, "feasible": self.feasible,
                "violations": [v.to_dict() for v in self.violations],
                "measures": self.measures,
                "worst_models": {s: {m: self.worst_model(s, m) for m in bm.MEASURE_NAMES}
                                 for s in ("M1", "M2") if self.measures.get(s) is not None},
                "units": {**bm.MEASURE_UNITS, **{v: "1" for v in
                                                 ("V_nom", "V1", "V2", "V", "V_C2")}}}


def run_specs(same_controller: bool) -> list[RunSpec]:
    """Every run of one evaluation of a design, without duplicates when C1 = C2."""
    if same_controller:
        return _nominal_specs("C1=C2", scored=True, settling=True) + _set_specs()
    return (_nominal_specs("C1", scored=True, settling=True)
            + _nominal_specs("C2", scored=False, settling=False) + _set_specs())


def role_specs(role: str) -> list[RunSpec]:
    """The runs that score one controller alone: ``"C1"`` (Mnom, its settling
    times and robustness) or ``"C2"`` (M1, M2, and Mnom for stability, T_NOISE
    and robustness; its Mnom measures give V_nom as if C1 = C2)."""
    if role == "C1":
        return _nominal_specs("C1", scored=True, settling=True)
    if role == "C2":
        return _nominal_specs("C2", scored=True, settling=False) + _set_specs()
    raise ValueError(f"role must be 'C1' or 'C2', got {role!r}")


def _nominal_specs(label: str, scored: bool, settling: bool) -> list[RunSpec]:
    """The regular Mnom run of one controller and its two robustness runs."""
    nominal = model_sets()["nom"][0]
    return [RunSpec(label, nominal, scored=scored, settling_checked=settling),
            RunSpec(label, nominal, gain=bm.ROBUST_GAIN),
            RunSpec(label, nominal, delay_samples=bm.ROBUST_DELAY_SAMPLES)]


def _set_specs() -> list[RunSpec]:
    return [RunSpec("C2", m, scored=True, settling_checked=True)
            for set_name in ("M1", "M2") for m in model_sets()[set_name]]


def spectral_radii(spec: RunSpec, controller: Controller) -> dict[str, float]:
    """The closed loop's spectral radius at each gear slope, for one run."""
    return constraints.spectral_radii(spec.model.parameters, controller, spec.gain,
                                      spec.delay_samples)


def run_one(spec: RunSpec, controller: Controller, compiled: bool = True,
            method: str = "exact", radii: dict[str, float] | None = None) -> RunResult:
    """Simulate one run and check its constraints (``radii``: its
    :func:`spectral_radii`, if already computed)."""
    response = simulate(spec.model.parameter_vector, controller, spec.gain, spec.delay_samples,
                        compiled=compiled, method=method)
    return run_result(spec, controller, response, radii)


def run_result(spec: RunSpec, controller: Controller, response: Response,
               radii: dict[str, float] | None = None) -> RunResult:
    """The measures and constraints of one run's whole response."""
    with np.errstate(invalid="ignore", over="ignore"):
        bounded = is_bounded(response)
        max_abs_z = float(np.max(np.abs(response.tool_position)))
        if not math.isfinite(max_abs_z):
            max_abs_z = math.inf
        cycle = limit_cycle_um(response) if bounded else math.inf
    if radii is None:
        radii = spectral_radii(spec, controller)
    run_measures = None
    if bounded and spec.regular:
        band = bm.SETTLING_BAND_MM[spec.model.set_name]
        run_measures = measures(response, disturbances().static_torque, band)
    violations = constraints.check_run(
        model=spec.model.name, controller=spec.controller, case=spec.case, bounded=bounded,
        max_abs_z=max_abs_z, limit_cycle_um=cycle, spectral_radii=radii,
        measures=run_measures if spec.regular else None,
        settling_limit_s=bm.SETTLING_LIMIT_S[spec.model.set_name] if spec.settling_checked else None)
    return RunResult(spec, bounded, max_abs_z, cycle, radii, run_measures, violations)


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
    """

    def __init__(self, n_jobs: int | None = None, compiled: bool = True, method: str = "exact",
                 executor: concurrent.futures.Executor | None = None):
        self.executor = StridedExecutor(n_jobs, executor)
        self.n_jobs = self.executor.n_jobs
        self.compiled = compiled
        self.method = method

    def evaluate(self, c2: Controller, c1: Controller | None = None) -> Evaluation:
        """Evaluate the design; ``c1`` defaults to ``c2``."""
        same = c1 is None or c1.key() == c2.key()
        c1 = c2 if c1 is None else c1
        return self._evaluate(run_specs(same), {"C1": c1, "C2": c2, "C1=C2": c2})

    def _evaluate(self, specs: list[RunSpec], chosen: dict[str, Controller]) -> Evaluation:
        by_spec = {id(r.spec): r for r in self._run(specs, chosen)}
        return summarize([by_spec[id(s)] for s in specs])

    def _run(self, specs: list[RunSpec], chosen: dict[str, Controller],
             radii: dict[int, dict[str, float]] | None = None) -> list[RunResult]:
        radii = radii or {}
        results = self.executor.map(
            functools.partial(_run_spec, chosen=chosen, compiled=self.compiled, method=self.method),
            [(s, radii.get(id(s))) for s in specs])
        # From another process, a result holds a copy of its spec: give it back ours.
        return [r if r.spec is s else replace(r, spec=s) for s, r in zip(specs, results)]

    def evaluate_role(self, controller: Controller, role: str) -> Evaluation:
        """Evaluate one controller alone as C1 or C2 (:func:`role_specs`).

        Sets a role does not run have ``None`` measures and V.
        """
        return self._evaluate(role_specs(role), {role: controller})

    def evaluate_role_until(self, controller: Controller, role: str, objective: str,
                            stop_above: float, first: tuple[str, ...] = (),
                            violation_cost: Penalty | None = None,
                            profile: Profile | None = None) -> Evaluation | Stopped:
        """:meth:`evaluate_role`, stopped as soon as ``objective`` cannot be
        ``<= stop_above``.

        V_nom, V1 and V2 are weighted sums of per-measure maxima over models,
        with non-negative weights and measures, and every measure has a lower
        bound from a prefix of its run (:class:`~objectives.measures.RunningMeasures`),
        so the samples simulated so far bound each V from below. Runs go one
        per thread, in order: the models named in ``first`` (e.g. the
        incumbent's worst ones), the other runs that enter ``objective``, then
        those that only carry constraints (robustness runs, and for V_C2 the
        Mnom run). Each advances in chunks that end at the measures' windows
        (:data:`CHECKPOINTS`); after each round of chunks, one per thread, a
        bound above ``stop_above`` (or a diverged regular run) stops the
        evaluation. Otherwise the result is the full evaluation, identical
        to :meth:`evaluate_role`'s.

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

        A complete result carries its own :attr:`Evaluation.profile`; with
        ``stop_above = inf`` this is a full evaluation that has one.
        """
        specs = role_specs(role)
        sets = OBJECTIVE_SETS[objective]
        enters = [s for s in specs if s.scored and s.model.set_name in sets]
        rank = {name: i for i, name in enumerate(first)}
        order = (sorted(enters, key=lambda s: rank.get(s.model.name, len(rank)))
                 + [s for s in specs if s not in enters])
        staged = _StagedEvaluation(controller, objective, violation_cost, self.compiled, self.method)
        if violation_cost is not None:
            staged.check_linear(order[len(enters):])
        pending = list(reversed(order))
        active: list[_PartialRun] = []
        while True:
            while pending and len(active) < self.n_jobs:
                active.append(staged.start(pending.pop()))
            if not active:
                break   # every run done: the full evaluation
            bound = staged.bound()
            if bound > stop_above:
                return staged.stopped(bound, stop_above, len(specs), profile)
            if len(active) == 1:
                active[0].advance()
            else:
                self.executor.map(_PartialRun.advance, active)
            for run in [r for r in active if r.finished]:
                active.remove(run)
                staged.finish(run)
        evaluation = summarize([staged.results[id(s)] for s in specs], staged.simulated)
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
    """One run of a staged evaluation: its simulation so far and the running
    bounds of its measures."""

    def __init__(self, spec: RunSpec, controller: Controller, compiled: bool, method: str,
                 radii: dict[str, float]):
        self.spec = spec
        self.controller = controller
        self.radii = radii
        self.simulation = Simulation(spec.model.parameter_vector, controller, spec.gain,
                                     spec.delay_samples, compiled, method)
        band = bm.SETTLING_BAND_MM[spec.model.set_name]
        self.running = RunningMeasures(disturbances().static_torque, band)
        self._next = 0   # index into CHECKPOINTS
        #: The measures' bounds after each checkpoint so far (for a :class:`Profile`).
        self.trace: list[np.ndarray] = []

    @property
    def finished(self) -> bool:
        return self.simulation.done >= self.simulation.n_samples

    def advance(self) -> None:
        """Simulate up to the next checkpoint (in a worker thread)."""
        end = CHECKPOINTS[self._next]
        self._next += 1
        self.simulation.advance(end)
        if self.running.bounded:
            self.running.update(self.simulation.tool_position, self.simulation.torque, end)
        if self.spec.scored:
            self.trace.append(self.running.bounds())

    def known_violations(self) -> list[constraints.Violation]:
        """Violations whose values are already final (a regular run's T_NOISE and
        ended settling windows; if it diverges later, its bound is infinite)."""
        if not self.spec.regular or not self.running.bounded:
            return []
        where = (self.spec.model.name, self.spec.controller, self.spec.case)
        found = []
        noise = self.running.exact_noise()
        if noise is not None and not noise < bm.T_NOISE_LIMIT:
            found.append(constraints.violation(f"T_NOISE < {bm.T_NOISE_LIMIT:g} Nm", *where,
                                               noise, bm.T_NOISE_LIMIT))
        if self.spec.settling_checked:
            limit = bm.SETTLING_LIMIT_S[self.spec.model.set_name]
            for i in range(bm.SETTLING_WINDOWS):
                value = self.running.exact_settling(i)
                if value is not None and not value < limit:
                    found.append(constraints.violation(f"Ts{i + 1} < {limit:g} s", *where,
                                                       value, limit))
        return found


class _StagedEvaluation:
    """The bookkeeping of :meth:`Evaluator.evaluate_role_until`: runs started,
    finished, their bounds and the violations known."""

    def __init__(self, controller: Controller, objective: str, violation_cost: Penalty | None,
                 compiled: bool, method: str):
        self.controller = controller
        self.objective = objective
        self.violation_cost = violation_cost
        self.compiled, self.method = compiled, method
        self.radii: dict[int, dict[str, float]] = {}     # by id(spec)
        self.linear: dict[int, list[constraints.Violation]] = {}   # by id(spec)
        self.running: list[_PartialRun] = []
        self.results: dict[int, RunResult] = {}          # by id(spec)
        self.traces: dict[tuple, list[np.ndarray]] = {}  # by _spec_key, finished runs

    def check_linear(self, specs: list[RunSpec]) -> None:
        """The runs' spectral radii (in one batch), their violations known from now on."""
        cases = [(s.model.parameters, s.gain, s.delay_samples) for s in specs]
        for spec, radii in zip(specs, constraints.spectral_radii_many(cases, self.controller)):
            self.radii[id(spec)] = radii
            self.linear[id(spec)] = [
                constraints.violation(constraints.spectral_radius_name(slope), spec.model.name,
                                      spec.controller, spec.case, radius,
                                      bm.SPECTRAL_RADIUS_LIMIT)
                for slope, radius in radii.items() if not radius < bm.SPECTRAL_RADIUS_LIMIT]

    def start(self, spec: RunSpec) -> _PartialRun:
        if id(spec) not in self.radii:
            self.check_linear([spec])
        run = _PartialRun(spec, self.controller, self.compiled, self.method, self.radii[id(spec)])
        self.running.append(run)
        return run

    def finish(self, run: _PartialRun) -> None:
        self.running.remove(run)
        result = self.results[id(run.spec)] = run_result(run.spec, self.controller,
                                                         run.simulation.response(), run.radii)
        if result.measures is not None and run.trace:
            run.trace[-1] = _measure_vector(result.measures)
        self.traces[_spec_key(run.spec)] = run.trace

    def profile(self, value: float) -> Profile:
        """The :class:`Profile` of this (complete) evaluation, whose objective is ``value``."""
        return Profile(self.objective, value, dict(self.traces))

    def progress(self) -> dict[tuple, int]:
        """Per scored run started: how many checkpoints it has passed."""
        done = {_spec_key(r.spec): len(CHECKPOINTS) for r in self.results.values() if r.spec.scored}
        done.update({_spec_key(r.spec): r._next for r in self.running if r.spec.scored})
        return done

    @property
    def simulated(self) -> float:
        """Run-equivalents simulated so far (simulated samples / a run's)."""
        samples = sum(r.simulation.done for r in self.running) + bm.N_SAMPLES * len(self.results)
        return samples / bm.N_SAMPLES

    def diverged(self) -> list[str]:
        return ([r.spec.model.name for r in self.results.values()
                 if r.measures is None and r.spec.regular]
                + [r.spec.model.name for r in self.running
                   if not r.running.bounded and r.spec.regular])

    def bound(self) -> float:
        """A lower bound of the objective (penalized with ``violation_cost``)."""
        if self.diverged():
            return math.inf
        per_set: dict[str, np.ndarray] = {}
        for name in OBJECTIVE_SETS[self.objective]:
            rows = ([_measure_vector(r.measures) for r in self.results.values()
                     if r.spec.scored and r.spec.model.set_name == name]
                    + [r.running.bounds() for r in self.running
                       if r.spec.scored and r.spec.model.set_name == name])
            per_set[name] = np.max(rows, axis=0) if rows else np.zeros(len(bm.MEASURE_NAMES))
        bound = _combine({k: float(np.dot(_WEIGHTS, v)) for k, v in per_set.items()},
                         self.objective) * (1.0 - BOUND_MARGIN)
        if self.violation_cost is not None:
            known = self.known_violations()
            if known:
                bound += self.violation_cost(known)
        return bound

    def known_violations(self) -> list[constraints.Violation]:
        # A finished run's violations include its linear ones.
        linear = [v for key, found in self.linear.items() if key not in self.results
                  for v in found]
        finished = [v for r in self.results.values() for v in r.violations]
        return linear + finished + [v for r in self.running for v in r.known_violations()]

    def stopped(self, bound: float, stop_above: float, total: int,
                profile: Profile | None) -> Stopped:
        known = self.known_violations() if self.violation_cost is not None else []
        ranking = None
        if profile is not None and math.isfinite(bound):
            ranking = profile.estimate(self._bound_vectors(), self.progress())
            if ranking is not None and known:
                ranking += self.violation_cost(known)
            ranking = None if ranking is None else max(ranking, bound)
        return Stopped(bound, stop_above, len(self.results), total, self.diverged(), len(known),
                       self.simulated, ranking)

    def _bound_vectors(self) -> dict[tuple, np.ndarray]:
        rows = {_spec_key(r.spec): _measure_vector(r.measures) for r in self.results.values()
                if r.spec.scored and r.measures is not None}
        rows.update({_spec_key(r.spec): r.running.bounds() for r in self.running if r.spec.scored})
        return rows


_WEIGHTS = np.array(bm.WEIGHTS)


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


def _measure_vector(values: dict[str, float]) -> np.ndarray:
    return np.array([values[k] for k in bm.MEASURE_NAMES])


def _combine(v: dict[str, float], objective: str) -> float:
    """``objective`` from the weighted sums of its sets."""
    if objective == "V_C2":
        return c2_share(v["M1"], v["M2"])
    if objective == "V":
        return total_cost(v["nom"], v["M1"], v["M2"])
    return v[OBJECTIVE_SETS[objective][0]]


def _run_spec(task: tuple[RunSpec, dict[str, float] | None], chosen: dict[str, Controller],
              compiled: bool, method: str) -> RunResult:
    """One run of an evaluation, ``task`` = (spec, its spectral radii if known);
    at module level, so that it pickles for a process executor."""
    spec, radii = task
    return run_one(spec, chosen[spec.controller], compiled, method, radii)


def summarize(results: list[RunResult], simulated_runs: float | None = None) -> Evaluation:
    """Combine run results into measures per set, V's and violations
    (``simulated_runs``: what they took, default one run-equivalent each)."""
    per_set: dict[str, list[dict[str, float] | None]] = {name: [] for name in SET_NAMES}
    for r in results:
        if r.spec.scored:
            per_set[r.spec.model.set_name].append(r.measures)
    table: dict[str, dict[str, float] | None] = {}
    for name, rows in per_set.items():
        table[name] = None if not rows or any(m is None for m in rows) else worst_case(rows)
    v = {name: None if m is None else weighted_sum(m) for name, m in table.items()}
    total = None if None in v.values() else total_cost(v["nom"], v["M1"], v["M2"])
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


#: The model sets whose measures enter each V.
OBJECTIVE_SETS: dict[str, tuple[str, ...]] = {
    "V_nom": ("nom",), "V1": ("M1",), "V2": ("M2",), "V_C2": ("M1", "M2"), "V": SET_NAMES}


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
        table[name] = weighted_sum(worst_case([r.measures for r in rows])) if rows else 0.0
    if objective == "V_C2":
        return c2_share(table["M1"], table["M2"])
    if objective == "V":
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
                share[worst.spec.model.name] = (share.get(worst.spec.model.name, 0.0)
                                                + weight[measure] * worst.measures[measure])
    return tuple(sorted(share, key=share.get, reverse=True))


def evaluate(c2: Controller, c1: Controller | None = None, n_jobs: int | None = None) -> Evaluation:
    """Convenience: :meth:`Evaluator.evaluate` with default settings."""
    return Evaluator(n_jobs).evaluate(c2, c1)
