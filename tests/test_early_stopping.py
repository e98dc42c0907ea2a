"""Early stopping against full evaluations: a completed staged evaluation is
the full one, a stopped one's bound is a true lower bound above the
incumbent, so no stopped design could have been the new best."""

import math

import numpy as np
import pytest
from conftest import ROOT

from objectives.controller import load
from objectives.evaluate import Evaluator, Penalty, Stopped, lower_bound, worst_models
from tuner.spaces import get_structure


@pytest.fixture(scope="module")
def evaluator():
    return Evaluator()


def neighbours(n, seed, structure="pid+notch"):
    """Random designs around the reference PID (log-normal, 15 %), the kind a
    warm-started search meets: some better, most worse, some infeasible."""
    structure = get_structure(structure)
    space = structure.validate_space({})
    start = structure.params_of(load(ROOT / "studies" / "reference_pid.json"), space)
    rng = np.random.default_rng(seed)
    return [structure.controller({k: v * math.exp(0.15 * rng.standard_normal())
                                  for k, v in start.items()}, space) for _ in range(n)]


def penalized(evaluation, objective, cost):
    """What a search with ``violation_cost = cost`` ranks (tuner.objective's rule)."""
    value = getattr(evaluation, objective)
    if value is None or cost is None or evaluation.feasible:
        return value
    return value + cost(evaluation.violations)


@pytest.mark.parametrize("role, objective, cost, margin", [
    ("C2", "V_C2", None, 0.0), ("C1", "V_nom", None, 0.0),
    ("C2", "V_C2", Penalty(50.0, 10.0, 0.0), 3.0), ("C2", "V_C2", Penalty(2.0, 0.0, 300.0), 3.0)])
def test_stopping_never_loses_a_better_design(evaluator, role, objective, cost, margin):
    reference = load(ROOT / "studies" / "reference_pid.json")
    full_reference = evaluator.evaluate_role(reference, role)
    # A margin above the reference lets some feasible neighbours complete.
    incumbent = getattr(full_reference, objective) + margin
    first = worst_models(full_reference, objective)[:4]
    stopped = completed = 0
    for controller in neighbours(24, seed=7):
        full = evaluator.evaluate_role(controller, role)
        staged = evaluator.evaluate_role_until(controller, role, objective, incumbent, first, cost)
        value = penalized(full, objective, cost)
        if isinstance(staged, Stopped):
            stopped += 1
            # Never stops a design that would have been the new best ...
            assert value is None or value > incumbent
            # ... and its bound is a true lower bound, above the incumbent.
            assert staged.lower_bound > incumbent
            assert value is None or staged.lower_bound <= value
            assert staged.runs_done < staged.runs_total
        else:
            completed += 1
            # A completed staged evaluation is the full evaluation, exactly.
            assert penalized(staged, objective, cost) == value
            assert (staged.V_nom, staged.V1, staged.V2, staged.V) == (full.V_nom, full.V1, full.V2, full.V)
            assert staged.feasible == full.feasible
            assert [v.to_dict() for v in staged.violations] == [v.to_dict() for v in full.violations]
            assert staged.measures == full.measures
    # The sample has both kinds, so both branches were checked.
    assert stopped and completed


def test_lower_bound_grows_to_the_value(evaluator):
    reference = load(ROOT / "studies" / "reference_pid.json")
    full = evaluator.evaluate_role(reference, "C2")
    runs = [r for r in full.runs if r.spec.scored and r.spec.model.set_name != "nom"]
    bounds = [lower_bound(runs[:k], "V_C2") for k in range(len(runs) + 1)]
    assert bounds[0] == 0.0
    assert all(a <= b for a, b in zip(bounds, bounds[1:]))
    assert bounds[-1] == pytest.approx(full.V_C2, rel=1e-12)


def test_a_threshold_above_the_incumbent_stops_fewer_trials_and_changes_no_value(evaluator):
    # What a CMA-ES run from the start does: it stops trials only above its own best.
    from tuner.objective import Objective
    from tuner.study import load_study_file

    loaded = load_study_file(ROOT / "studies" / "c2_best.toml")
    objective = Objective(loaded, "C2", evaluator)
    start = loaded.structure.params_of(load(ROOT / "studies" / "reference_pid.json"), loaded.space)
    full = objective.values(loaded.structure.controller(start, loaded.space))[0][0]
    objective.incumbent = full - 3.0          # a better run's best: the start cannot beat it
    assert objective.result(start)[2] is not None
    objective.threshold = full + 1.0          # this run's best: the start can
    values, attrs, stopped = objective.result(start)
    assert stopped is None and values[0] == full
    objective.threshold = full - 5.0          # never below the incumbent
    assert objective.result(start)[2].lower_bound > full - 3.0


def test_the_cmaes_loop_stops_a_run_from_the_start_above_that_run_s_best(evaluator, tmp_path):
    import optuna

    from tuner.objective import Objective
    from tuner.samplers import WarmStartCmaEs
    from tuner.search import add_finished, optimize_in_memory
    from tuner.study import load_study_file

    loaded = load_study_file(ROOT / "studies" / "c2_pid.toml")
    distributions = loaded.structure.distributions(loaded.space)
    start = loaded.structure.params_of(load(ROOT / "studies" / "reference_pid.json"), loaded.space)
    study = optuna.create_study(storage=f"sqlite:///{tmp_path}/loop.db")
    sampler = WarmStartCmaEs(distributions, start, 0.04, seed=2, population=4, restart="start",
                             patience=1)
    objective = Objective(loaded, "C2", evaluator)
    add_finished(study, objective.finished_trial(start), sampler, 0)   # the enqueued start
    seen = []
    optimize_in_memory(study, objective, sampler, 40, None,
                       callbacks=[lambda s, t: seen.append((objective.threshold, sampler.restarts))])
    assert sampler.restarts >= 1
    # Every trial ran with the threshold of its run, and after a restart that is
    # not the study's best but the run's own (the start's value at first).
    assert all(threshold is not None for threshold, _ in seen)
    after = [threshold for threshold, restarts in seen if restarts >= 1]
    assert after and max(after) > objective.incumbent
