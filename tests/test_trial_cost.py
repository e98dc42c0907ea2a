"""Simulating only what decides a trial (issue 19): bounds from a run's prefix,
chunked runs bit for bit, staged evaluations against full ones, and a study
bounded by its budget of simulated run-equivalents."""

import math
import os
import re
import signal

import numpy as np
import optuna
import pytest
from conftest import ROOT
from optuna.trial import TrialState
from test_early_stopping import neighbours, penalized
from test_run import tuner

from objectives import benchmark as bm
from objectives.controller import load
from objectives.disturbances import disturbances
from objectives.evaluate import CHECKPOINTS, Evaluation, Evaluator, Penalty, Stopped, worst_models
from objectives.loop import Response, Simulation, simulate
from objectives.measures import RunningMeasures, measures
from objectives.models import model_sets
from tuner.budget import MIN_CHARGE, SIMULATED_RUNS, charge, spent

REFERENCE = ROOT / "studies" / "reference_pid.json"


@pytest.fixture(scope="module")
def evaluator():
    return Evaluator(n_jobs=1)


def test_a_run_in_chunks_is_the_one_call_run_bit_for_bit():
    controller = neighbours(1, seed=3, structure="pid+notch+lowpass")[0]
    model = model_sets()["M2"][4]
    whole = simulate(model.parameter_vector, controller, gain=bm.ROBUST_GAIN)
    chunked = Simulation(model.parameter_vector, controller, gain=bm.ROBUST_GAIN)
    for end in (1, 999, 2000, 2001, 30_000, 30_000, bm.N_SAMPLES):
        chunked.advance(end)
        assert chunked.done == end
    assert np.array_equal(whole.tool_position, chunked.tool_position)
    assert np.array_equal(whole.torque, chunked.torque)


def test_running_bounds_never_exceed_the_measures_and_end_exact():
    static = disturbances().static_torque
    for controller in neighbours(6, seed=11, structure="pid+notch"):
        for model in (model_sets()["nom"][0], model_sets()["M1"][2], model_sets()["M2"][7]):
            band = bm.SETTLING_BAND_MM[model.set_name]
            simulation = Simulation(model.parameter_vector, controller)
            running = RunningMeasures(static, band)
            previous = np.zeros(len(bm.MEASURE_NAMES))
            for end in CHECKPOINTS:
                simulation.advance(end)
                running.update(simulation.tool_position, simulation.torque, end)
                bounds = running.bounds()
                assert np.all(bounds >= previous)   # a bound only grows
                previous = bounds
            response = Response(simulation.tool_position, simulation.torque)
            if not running.bounded:
                continue
            exact = np.array([measures(response, static, band)[k] for k in bm.MEASURE_NAMES])
            assert np.all(previous <= exact)
            assert np.allclose(previous, exact, rtol=1e-8, atol=0)


@pytest.mark.parametrize("role, objective", [("C2", "V_C2"), ("C2", "V"), ("C2", "V1"),
                                             ("C2", "V2"), ("C2", "V_nom"), ("C1", "V_nom")])
@pytest.mark.parametrize("cost", [None, Penalty(50.0, 10.0, 0.0)])
def test_bound_inside_runs_never_exceeds_the_objective(evaluator, role, objective, cost):
    """Stopped just below each design's own value (and far below), the bound
    is a true lower bound; above it, the evaluation is the full one."""
    stops = 0
    for controller in neighbours(5, seed=23, structure="pid+notch"):
        full = evaluator.evaluate_role(controller, role)
        value = penalized(full, objective, cost)
        if value is None:
            continue
        for stop_above in (0.999 * value, 0.7 * value):
            staged = evaluator.evaluate_role_until(controller, role, objective, stop_above,
                                                   violation_cost=cost)
            if isinstance(staged, Evaluation):   # decided by the last run: no stop needed
                assert staged.to_dict() == full.to_dict()
                continue
            stops += 1
            assert stop_above < staged.lower_bound <= value
            assert 0 <= staged.simulated_runs < len(full.runs)
        complete = evaluator.evaluate_role_until(controller, role, objective, value * 1.001,
                                                 violation_cost=cost)
        assert isinstance(complete, Evaluation)
        assert complete.to_dict() == full.to_dict()
        assert complete.simulated_runs == len(full.runs)
    assert stops


@pytest.mark.parametrize("n_jobs", [1, 2])
def test_completed_staged_evaluation_is_evaluate_bit_for_bit(n_jobs):
    evaluator = Evaluator(n_jobs=n_jobs)
    reference = load(REFERENCE)
    incumbent = evaluator.evaluate_role(reference, "C2")
    first = worst_models(incumbent, "V_C2")
    for controller in [reference, *neighbours(4, seed=5, structure="pid+lowpass")]:
        full = evaluator.evaluate_role(controller, "C2")
        staged = evaluator.evaluate_role_until(controller, "C2", "V_C2", math.inf, first,
                                               Penalty(50.0, 10.0, 0.0))
        assert staged.to_dict() == full.to_dict()
        assert [(r.spec, r.measures, r.violations, r.spectral_radii, r.max_abs_z)
                for r in staged.runs] == [(r.spec, r.measures, r.violations, r.spectral_radii,
                                           r.max_abs_z) for r in full.runs]


def test_a_stopped_design_is_ranked_against_the_incumbent(evaluator):
    reference = load(REFERENCE)
    incumbent = evaluator.evaluate_role_until(reference, "C2", "V_C2", math.inf)
    assert incumbent.profile is not None and incumbent.profile.value == incumbent.V_C2
    first = worst_models(incumbent, "V_C2")
    ranked = 0
    for controller in neighbours(8, seed=2):
        staged = evaluator.evaluate_role_until(controller, "C2", "V_C2", incumbent.V_C2, first,
                                               profile=incumbent.profile)
        if isinstance(staged, Stopped) and math.isfinite(staged.lower_bound):
            ranked += 1
            # Never below its bound; a ranking, the bound stays the bound.
            assert staged.ranking >= staged.lower_bound > incumbent.V_C2
    assert ranked
    # The incumbent itself, stopped at once against itself, ranks as itself.
    again = evaluator.evaluate_role_until(reference, "C2", "V_C2", 0.9 * incumbent.V_C2, first,
                                          profile=incumbent.profile)
    assert again.ranking == pytest.approx(max(incumbent.V_C2, again.lower_bound), rel=1e-9)


def test_charge_has_a_minimum():
    assert charge(0.0) == MIN_CHARGE and charge(2.5) == 2.5


def budget_study(folder, budget, n_jobs=1):
    path = folder / "spend.toml"
    path.write_text(
        f'name = "spend"\nstorage = "sqlite:///{folder}/spend.db"\ntarget = "c2"\n'
        f'structure = "pid"\nsampler = "cmaes"\nseed = 2\nbudget = {budget}\nn_jobs = {n_jobs}\n'
        f'enqueue = ["{REFERENCE}"]\n'
        "[space]\nKp = [5.0, 100.0]\nKi = [5.0, 1000.0]\nKd = [0.3, 10.0]\nTf = [0.001, 0.02]\n")
    return path


def charges(folder):
    study = optuna.load_study(study_name="spend", storage=f"sqlite:///{folder}/spend.db")
    trials = study.get_trials(deepcopy=False)
    assert all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials)
    return study, [charge(t.user_attrs[SIMULATED_RUNS]) for t in trials]


def test_budget_stops_where_it_says_and_a_resumed_study_continues_its_count(tmp_path):
    study_file = budget_study(tmp_path, 60)
    first = tuner(tmp_path, "run", study_file)
    assert first.returncode == 0, first.stderr
    assert "used its budget" in first.stdout
    study, spent_first = charges(tmp_path)
    # It stopped at the first trial that took the total to the budget.
    assert sum(spent_first) >= 60 > sum(spent_first[:-1])
    assert spent(study)[2] == pytest.approx(sum(spent_first))
    assert spent(study)[0] == len(spent_first)

    again = tuner(tmp_path, "run", study_file)
    assert again.returncode == 0 and "already used its budget" in again.stdout

    budget_study(tmp_path, 120)
    more = tuner(tmp_path, "run", study_file)
    assert more.returncode == 0, more.stderr
    _, spent_all = charges(tmp_path)
    assert spent_all[:len(spent_first)] == spent_first      # nothing re-run
    assert sum(spent_all) >= 120 > sum(spent_all[:-1])
    # run --budget overrides the file's, counted the same way.
    override = tuner(tmp_path, "run", study_file, "--budget", "150")
    assert override.returncode == 0, override.stderr
    _, spent_more = charges(tmp_path)
    assert spent_more[:len(spent_all)] == spent_all
    assert sum(spent_more) >= 150 > sum(spent_more[:-1])
    assert tuner(tmp_path, "run", study_file, "--budget", "-1").returncode == 2

    # The same file from scratch gives the same trials (the work, not the hour).
    (tmp_path / "fresh").mkdir()
    budget_study(tmp_path / "fresh", 60)
    fresh = tuner(tmp_path / "fresh", "run", tmp_path / "fresh" / "spend.toml")
    assert fresh.returncode == 0, fresh.stderr
    _, spent_fresh = charges(tmp_path / "fresh")
    assert spent_fresh == spent_first


def test_c1_budget_bounds_the_c1_search_of_a_pair(tmp_path):
    """Target both: ``budget`` bounds the C2 search and ``c1_budget`` the C1
    search; on another target the key is refused in one line."""
    path = budget_study(tmp_path, 40)
    text = path.read_text().replace('target = "c2"', 'target = "both"\nc1_budget = 8')
    path.write_text(text)
    done = tuner(tmp_path, "run", path)
    assert done.returncode == 0, done.stderr
    for role, runs in (("c2", 40), ("c1", 8)):
        study = optuna.load_study(study_name=f"spend.{role}", storage=f"sqlite:///{tmp_path}/spend.db")
        spent_role = [charge(t.user_attrs[SIMULATED_RUNS]) for t in study.get_trials(deepcopy=False)
                      if SIMULATED_RUNS in t.user_attrs]
        assert sum(spent_role) >= runs > sum(spent_role[:-1]), role
    again = tuner(tmp_path, "run", path)
    assert again.returncode == 0 and "raise c1_budget in" in again.stdout

    path.write_text(text.replace('target = "both"', 'target = "c2"'))
    refused = tuner(tmp_path, "run", path)
    assert refused.returncode == 2 and "c1_budget" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and "Traceback" not in refused.stderr


def test_the_schedule_is_the_same_with_any_number_of_threads():
    """More threads only simulate ahead: every stop, bound and count is the
    one-thread schedule's, so a search's trajectory does not depend on n_jobs."""
    one, two = Evaluator(n_jobs=1), Evaluator(n_jobs=2)
    reference = load(REFERENCE)
    incumbent = one.evaluate_role_until(reference, "C2", "V_C2", math.inf)
    first = worst_models(incumbent, "V_C2")
    cost = Penalty(50.0, 10.0, 0.0)
    outcomes = set()
    for i, controller in enumerate(neighbours(10, seed=9, structure="pid+notch")):
        stop_above = incumbent.V_C2 + (0.5 if i % 2 else 80.0)   # some complete
        a, b = (e.evaluate_role_until(controller, "C2", "V_C2", stop_above, first, cost,
                                      incumbent.profile) for e in (one, two))
        assert type(a) is type(b)
        outcomes.add(type(a))
        if isinstance(a, Stopped):
            assert a == b
        else:
            assert a.to_dict() == b.to_dict() and a.simulated_runs == b.simulated_runs
    assert outcomes == {Stopped, Evaluation}


def stored_trials(folder):
    """Everything a study stored per trial but its times."""
    study = optuna.load_study(study_name="spend", storage=f"sqlite:///{folder}/spend.db")
    return [(t.number, t.state, t.values, t.params, t.user_attrs, t.system_attrs,
             t.intermediate_values) for t in study.get_trials(deepcopy=False)]


def test_samples_evaluated_ahead_in_processes_are_the_one_process_trials(tmp_path):
    """n_jobs 2 evaluates the generation's next samples in two processes, each
    sent again when the incumbent changes before its turn: the stored study
    is the one-process study, trial for trial."""
    rows = {}
    for jobs in (1, 2):
        folder = tmp_path / f"jobs{jobs}"
        folder.mkdir()
        done = tuner(folder, "run", budget_study(folder, 250, n_jobs=jobs))
        assert done.returncode == 0, done.stderr
        rows[jobs] = stored_trials(folder)
    assert len(rows[1]) > 20 and rows[2] == rows[1]
    log = (tmp_path / "jobs2" / "results" / "spend" / "run.log").read_text()
    sent, resent = map(int, re.search(r"evaluated ahead: (\d+) samples sent, (\d+) of them "
                                      r"again", log).groups())
    assert resent > 0 and sent >= len(rows[2]) - 1   # all but the enqueued start went ahead


def test_evaluating_ahead_goes_on_in_this_process_when_its_workers_die(tmp_path, caplog):
    from tuner.ahead import Ahead
    from tuner.objective import Objective
    from tuner.study import load_study_file

    loaded = load_study_file(budget_study(tmp_path, 60))
    objective = Objective(loaded, "C2", Evaluator(n_jobs=1))
    start = loaded.structure.params_of(load(REFERENCE), loaded.space)
    full = objective.evaluate(start, objective.against())
    objective.commit(full)
    against = objective.against()
    rng = np.random.default_rng(4)
    samples = [{k: v * rng.uniform(0.8, 1.25) for k, v in start.items()} for _ in range(6)]
    ahead = Ahead(objective, 2)
    try:
        queue = list(samples)
        ahead.fill(lambda: (queue.pop(0), against), 6)
        params, outcome = ahead.take(against)     # from a worker
        assert params == samples[0] and outcome.attrs == objective.evaluate(params, against).attrs
        for worker in ahead._workers:   # as the OOM killer would
            os.kill(worker.process.pid, signal.SIGKILL)
            worker.process.join()
        for expected in samples[1:]:               # the rest evaluated here, the same
            params, outcome = ahead.take(against)
            assert params == expected
            assert outcome.attrs == objective.evaluate(params, against).attrs
        assert "evaluating in this process from here on" in caplog.text
    finally:
        ahead.close()


def test_evaluating_ahead_without_processes_evaluates_here(tmp_path, caplog, monkeypatch):
    """Where no process can be started (a process limit, a sandbox), the search
    goes on in this process with the same outcomes."""
    from tuner import ahead
    from tuner.objective import Objective
    from tuner.study import load_study_file

    def refused():
        raise BlockingIOError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(ahead, "_Worker", refused)
    loaded = load_study_file(budget_study(tmp_path, 60))
    objective = Objective(loaded, "C2", Evaluator(n_jobs=1))
    start = loaded.structure.params_of(load(REFERENCE), loaded.space)
    against = objective.against()
    window = ahead.Ahead(objective, 2)
    try:
        window.fill(lambda: (dict(start), against), 2)
        params, outcome = window.take(against)
        assert params == start and outcome.values == objective.evaluate(start, against).values
        assert "evaluating in this process" in caplog.text and window.sent == 0
    finally:
        window.close()


@pytest.mark.slow
def test_budget_is_shared_by_workers(tmp_path):
    study_file = budget_study(tmp_path, 80)
    done = tuner(tmp_path, "run", study_file, "--workers", "2")
    assert done.returncode == 0, done.stderr
    study, spent_all = charges(tmp_path)
    # Every worker stops once the study's total reaches the budget (read from the
    # storage twice a second, so the others' last trials may go past it).
    assert 80 <= sum(spent_all) < 80 + 200
    assert spent(study)[2] == pytest.approx(sum(spent_all))
