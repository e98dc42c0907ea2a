"""The runs a report shows in time: each set's worst scored run, simulated again."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from objectives.cost import weighted_sum
from objectives.evaluate import Evaluation, RunResult
from objectives.linear_analysis import AnyController
from objectives.loop import Response, simulate
from objectives.models import Model

__all__ = ["TimeRun", "run_cost", "scored_runs", "shown_runs", "simulate_runs"]


def scored_runs(evaluation: Evaluation, set_name: str) -> list[RunResult]:
    """The scored runs of one set (``"nom"``, ``"M1"`` or ``"M2"``)."""
    return [r for r in evaluation.runs if r.spec.scored and r.spec.model.set_name == set_name]


def run_cost(run: RunResult) -> float:
    """The weighted cost of one run's measures (inf if it diverged)."""
    return math.inf if run.measures is None else weighted_sum(run.measures)


def shown_runs(evaluation: Evaluation) -> dict[str, RunResult]:
    """The runs the time-response figures show: ``{"nom", "M1", "M2"}``.

    Mnom's scored run (with C1), and in M1 and M2 the model whose run has the
    largest weighted cost (a diverged run counts as the worst; ties go to the
    first model).
    """
    shown = {}
    for set_name in ("nom", "M1", "M2"):
        runs = scored_runs(evaluation, set_name)
        if runs:
            shown[set_name] = max(runs, key=run_cost)
    return shown


@dataclass(frozen=True)
class TimeRun:
    """One simulated run for a time-response figure."""

    key: str                    # "nom", "M1" or "M2"
    run: RunResult
    controller_label: str       # e.g. "C1=C2 (reference PID)"
    response: Response

    @property
    def model(self) -> Model:
        return self.run.spec.model


def simulate_runs(evaluation: Evaluation, controllers: dict[str, AnyController],
                  labels: dict[str, str]) -> list[TimeRun]:
    """Re-run the shown runs (the evaluation keeps measures, not signals)."""
    result = []
    for key, run in shown_runs(evaluation).items():
        controller = controllers[run.spec.controller]
        with np.errstate(all="ignore"):
            response = simulate(run.spec.model.parameter_vector, controller, run.spec.gain,
                                run.spec.delay_samples, torque_limit=run.spec.torque_limit)
        result.append(TimeRun(key, run, labels[run.spec.controller], response))
    return result
