"""The surrogate of a role's objective: every run's smooth loop and soft measures,
the smooth worst cases, V's and penalties, and the reverse sweeps of their
gradient (the mathematics: ``docs/surrogate.md``)."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

from objectives import benchmark as bm
from objectives import constraints, loop
from objectives.controller import AnyController
from objectives.cost import c2_share, total_cost
from objectives.evaluate import RunSpec, role_specs
from objectives.executor import StridedExecutor
from objectives.models import Model, ModelSets
from objectives.sensors import Sensor, loop_of
from objectives.surrogate.realizations import realization_size
from objectives.surrogate.settings import C2_OBJECTIVES, OBJECTIVES, N, SurrogateSettings
from objectives.surrogate.smooth_loop import Engine, engine
from objectives.surrogate.soft_measures import (
    LIMIT_CYCLE_COLUMN,
    SOFT_MEASURE_NAMES,
    T_NOISE_COLUMN,
    TS1_COLUMN,
    SoftRun,
    smooth_max,
    soft_measures_of,
)
from objectives.surrogate.spectral import spectral_radius_and_gradient

__all__ = ["Surrogate", "SurrogateResult"]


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
    models : ModelSets, optional
        The plant's models and limits (default the benchmark's), as the
        evaluator's.
    """

    def __init__(self, role: str, objective: str | None = None,
                 settings: SurrogateSettings = SurrogateSettings(), n_jobs: int | None = None,
                 n_samples: int = N, compiled: bool = True, store_states: bool = True,
                 models: ModelSets | None = None):
        if role not in ("C1", "C2"):
            raise ValueError(f"role must be 'C1' or 'C2', got {role!r}")
        objective = objective or bm.DEFAULT_OBJECTIVE[role]
        if objective not in OBJECTIVES or (role == "C1" and objective in C2_OBJECTIVES):
            allowed = bm.OBJECTIVES["C1"] if role == "C1" else OBJECTIVES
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
        self.models = models
        self.runs: list[RunSpec] = [s for s in role_specs(role, models)
                                    if s.regular or settings.robustness_runs]
        self._inputs: dict[tuple[Sensor, ...], np.ndarray] = {}
        self._inputs_lock = threading.Lock()

    # -- public API ----------------------------------------------------------------
    def value(self, controller: AnyController) -> float:
        """The surrogate objective (with penalties); ``inf`` if a run diverged."""
        return self.evaluate(controller).value

    def value_and_gradient(self, controller: AnyController,
                           ) -> tuple[float, np.ndarray]:
        """Value and its exact gradient with respect to :func:`realization`.

        A diverged run gives ``(inf, all-NaN gradient)``; nothing raises.
        """
        result = self.evaluate(controller, gradient=True)
        assert result.gradient is not None
        return result.value, result.gradient

    def soft_measures(self, controller: AnyController,
                      model: Model) -> dict[str, float]:
        """The 15 soft measures and ``"limit_cycle_um"`` of ``model``'s regular run.

        All values are NaN if the run diverged.
        """
        soft, _ = self._soft_run(controller, RunSpec("C", model), store=False)
        if soft is None:
            return {k: math.nan for k in SOFT_MEASURE_NAMES}
        return soft.as_dict()

    def evaluate(self, controller: AnyController,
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
        # with gradient, result.gradient was set just above (mypy cannot narrow the attribute)
        if not math.isfinite(result.value) or (
                gradient and not np.all(np.isfinite(result.gradient))):  # type: ignore[arg-type]
            result.value = math.inf
            result.gradient = np.full(n_real, np.nan) if gradient else None
        return result

    # -- internals -------------------------------------------------------------------
    def _engine(self, controller: AnyController) -> Engine:
        return engine(controller.order, self.compiled, loop_of(controller.sensors))

    def _inputs_of(self, controller: AnyController) -> np.ndarray:
        """The benchmark's inputs for the controller's loop (w, v, one noise per sensor)."""
        sensors = loop_of(controller.sensors)
        with self._inputs_lock:
            if sensors not in self._inputs:
                self._inputs[sensors] = np.ascontiguousarray(
                    loop.benchmark_inputs(self.n_samples, sensors), dtype=float)
            return self._inputs[sensors]

    @staticmethod
    def _params(controller: AnyController, run: RunSpec) -> np.ndarray:
        return loop.loop_parameters(run.model.parameter_vector, controller, run.gain,
                                    run.delay_samples, run.torque_limit)

    def _soft_run(self, controller: AnyController, run: RunSpec,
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

    def _adjoint_run(self, controller: AnyController, run: RunSpec,
                     soft: SoftRun, states: np.ndarray | None, seed: np.ndarray) -> np.ndarray:
        """d(seed . soft measures)/d realization for one run."""
        gz, gu = soft.backward(seed)
        params = self._params(controller, run)
        inputs = self._inputs_of(controller)
        with np.errstate(all="ignore"):
            if states is None:    # store_states=False: recompute the forward pass
                *_, states = self._engine(controller).forward(
                    params, self.settings.gear_width, inputs, store=True)
            assert states is not None   # forward(store=True) keeps them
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

    def _spectral_penalty(self, controller: AnyController, gradient: bool):
        """Penalty on spectral radii above ``exp(-spectral_margin_per_s Ts)``, and its gradient."""
        s = self.settings
        total = 0.0
        grad = np.zeros(realization_size(controller.order, len(controller.sensors)))
        if s.spectral_margin_per_s is None:
            return total, grad
        threshold = math.exp(-s.spectral_margin_per_s * bm.SAMPLE_TIME)
        for run in role_specs(self.role, self.models):   # every run, robustness included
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
                    assert g is not None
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
        for key, set_name in ((bm.V_NOM, "nom"), (bm.V1, "M1"), (bm.V2, "M2")):
            rows = [i for i in scored if self.runs[i].model.set_name == set_name]
            if not rows:
                continue
            m, w = worst(rows)
            V[key] = float(weights @ m)
            g = np.zeros_like(values)
            g[rows, :n_measures] = w * weights
            dV[key] = g
        if bm.V1 in V and bm.V2 in V:
            V[bm.V_C2] = c2_share(V[bm.V1], V[bm.V2])
            dV[bm.V_C2] = bm.BETA_1 * dV[bm.V1] + bm.BETA_2 * dV[bm.V2]
            if bm.V_NOM in V:
                V[bm.V] = total_cost(V[bm.V_NOM], V[bm.V1], V[bm.V2])
                dV[bm.V] = bm.BETA_NOM * dV[bm.V_NOM] + dV[bm.V_C2]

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
                    add("settling time", row, TS1_COLUMN + i, bm.SETTLING_LIMIT_S[run.model.set_name])
            if run.regular:
                add("T_NOISE", row, T_NOISE_COLUMN, bm.T_NOISE_LIMIT)
            if has_limit_cycle:
                add("limit cycle", row, LIMIT_CYCLE_COLUMN, bm.LIMIT_CYCLE_LIMIT_UM)
        return float(objective), V, penalties, seeds
