"""The runs of one evaluation and what each gives: :class:`RunSpec` (which
model, controller and robustness case), :class:`RunResult` (its measures and
violations), :class:`Evaluation` (a design's V's, feasibility and runs), and
the run lists of a design (:func:`run_specs`) or of one role (:func:`role_specs`).
:mod:`objectives.evaluate` runs them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from objectives import benchmark as bm
from objectives import constraints
from objectives.controller import Controller
from objectives.cost import c2_share
from objectives.disturbances import disturbances
from objectives.loop import Response
from objectives.measures import is_bounded, limit_cycle_um, measures
from objectives.models import Model, ModelSets, benchmark_model_sets

if TYPE_CHECKING:   # a staged evaluation's bound profile, made by the evaluator
    from objectives.evaluate import Profile


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run: which controller on which model, and how."""

    controller: str                  # "C1", "C2" or "C1=C2"
    model: Model
    gain: float = 1.0
    delay_samples: int = bm.DELAY_SAMPLES
    scored: bool = False             # its measures enter V_nom, V1 or V2
    settling_checked: bool = False   # its Ts_i are constrained
    torque_limit: float = bm.TORQUE_LIMIT   # [Nm], the plant's
    plant_delay: int = bm.DELAY_SAMPLES      # the plant's own delay: a regular run's

    @property
    def regular(self) -> bool:
        return self.gain == 1.0 and self.delay_samples == self.plant_delay

    @property
    def case(self) -> str:
        if self.gain != 1.0:
            return f"gain x{self.gain:g}"
        if self.delay_samples != self.plant_delay:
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
        # rows' measures are not None, which mypy cannot see inside the lambda
        return max(rows, key=lambda r: r.measures[measure]) if rows else None  # type: ignore[index]

    def worst_model(self, set_name: str, measure: str) -> str | None:
        """The name of :meth:`worst_run`'s model."""
        run = self.worst_run(set_name, measure)
        return None if run is None else run.spec.model.name

    def to_dict(self) -> dict[str, Any]:
        """The ``evaluate --json`` object: the V's, feasibility, violations, the
        measures per set (worst over the set's models), for each the model
        that gave it, and the units."""
        return {**{name: getattr(self, name) for name in bm.COSTS}, "feasible": self.feasible,
                "violations": [v.to_dict() for v in self.violations],
                "measures": self.measures,
                "worst_models": {s: {m: self.worst_model(s, m) for m in bm.MEASURE_NAMES}
                                 for s in ("M1", "M2") if self.measures.get(s) is not None},
                "units": {**bm.MEASURE_UNITS, **{v: "1" for v in bm.COSTS}}}


def run_specs(same_controller: bool, models: ModelSets | None = None) -> list[RunSpec]:
    """Every run of one evaluation of a design on ``models`` (default the
    benchmark's), without duplicates when C1 = C2."""
    models = models or benchmark_model_sets()
    if same_controller:
        return _nominal_specs("C1=C2", True, True, models) + _set_specs(models)
    return (_nominal_specs("C1", True, True, models)
            + _nominal_specs("C2", False, False, models) + _set_specs(models))


def role_specs(role: str, models: ModelSets | None = None) -> list[RunSpec]:
    """The runs that score one controller alone on ``models`` (default the
    benchmark's): ``"C1"`` (Mnom, its settling times and robustness) or ``"C2"``
    (M1, M2, and Mnom for stability, T_NOISE and robustness; its Mnom measures
    give V_nom as if C1 = C2)."""
    models = models or benchmark_model_sets()
    if role == "C1":
        return _nominal_specs("C1", True, True, models)
    if role == "C2":
        return _nominal_specs("C2", True, False, models) + _set_specs(models)
    raise ValueError(f"role must be 'C1' or 'C2', got {role!r}")


def _spec(label: str, model: Model, models: ModelSets, **kwargs: Any) -> RunSpec:
    kwargs.setdefault("delay_samples", models.delay_samples)
    return RunSpec(label, model, torque_limit=models.torque_limit,
                   plant_delay=models.delay_samples, **kwargs)


def _nominal_specs(label: str, scored: bool, settling: bool, models: ModelSets) -> list[RunSpec]:
    """The regular Mnom run of one controller and its two robustness runs (the
    benchmark's gain x2.5 and 2-ms delay, whatever the plant's own delay)."""
    nominal = models.nominal
    return [_spec(label, nominal, models, scored=scored, settling_checked=settling),
            _spec(label, nominal, models, gain=bm.ROBUST_GAIN),
            _spec(label, nominal, models, delay_samples=bm.ROBUST_DELAY_SAMPLES)]


def _set_specs(models: ModelSets) -> list[RunSpec]:
    return [_spec("C2", m, models, scored=True, settling_checked=True)
            for set_name in ("M1", "M2") for m in models.models[set_name]]


def spectral_radii(spec: RunSpec, controller: Controller) -> dict[str, float]:
    """The closed loop's spectral radius at each gear slope, for one run."""
    return constraints.spectral_radii(spec.model.parameters, controller, spec.gain,
                                      spec.delay_samples)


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
