"""Refinement: it improves a poor start under the true evaluator, and every
failure is a one-line result that keeps the original trial."""

import json
import math

import numpy as np
import optuna
import pytest
from optuna.trial import TrialState
from test_run import load, tuner

from objectives.evaluate import Evaluator
from tuner.objective import Objective
from tuner.refine import refine_trial
from tuner.study import load_study_file

POOR_PID = {"type": "pid", "Kp": 15.0, "Ki": 60.0, "Kd": 1.8, "Tf": 0.005}


def poor_study(folder, n_trials=1):
    (folder / "poor.json").write_text(json.dumps(POOR_PID))
    path = folder / "tiny.toml"
    path.write_text(
        f'name = "tiny"\nstorage = "sqlite:///{folder}/tiny.db"\ntarget = "c2"\n'
        f'structure = "pid"\nsampler = "tpe"\nseed = 3\nn_trials = {n_trials}\nn_jobs = 2\n'
        'enqueue = ["poor.json"]\n'
        "[space]\nKp = [5.0, 100.0]\nKi = [5.0, 1000.0]\nKd = [0.3, 10.0]\nTf = [0.001, 0.02]\n")
    return path


@pytest.mark.slow
def test_refine_improves_the_true_objective(tmp_path):
    study_file = poor_study(tmp_path)
    assert tuner(tmp_path, "run", study_file).returncode == 0
    refined = tuner(tmp_path, "refine", study_file, "--top", "1", "--iterations", "6", timeout=900)
    assert refined.returncode == 0, refined.stderr
    assert "trial 0: surrogate" in refined.stdout and "kept as trial 1" in refined.stdout, refined.stdout
    trials = load(tmp_path).get_trials(states=(TrialState.COMPLETE,))
    start, new = trials[0], trials[1]
    assert new.user_attrs["source"] == "refined from trial 0" and new.user_attrs["feasible"]
    assert new.user_attrs["V_C2"] < start.user_attrs["V_C2"]
    assert new.user_attrs["surrogate_after"] < new.user_attrs["surrogate_before"]
    # export sees it, evaluate reproduces it
    assert tuner(tmp_path, "export", study_file).returncode == 0
    best = json.loads((tmp_path / "results" / "tiny" / "best_controller.json").read_text())
    assert "refined from trial 0" in best.pop("description") and best.pop("name") == "tiny trial 1"
    assert best.pop("provenance")["parameters"] == new.params
    assert best == {k: v for k, v in new.user_attrs["controller"].items() if k != "description"}


def test_refine_without_feasible_trials_is_an_input_error(tmp_path):
    study_file = poor_study(tmp_path)
    (tmp_path / "poor.json").write_text(json.dumps({**POOR_PID, "Kp": -5.0}))
    assert tuner(tmp_path, "run", study_file).returncode == 0
    refused = tuner(tmp_path, "refine", study_file)
    assert refused.returncode == 2
    assert "no feasible trial" in refused.stderr and len(refused.stderr.strip().splitlines()) == 1


class FakeSurrogate:
    """Stands in for the surrogate to drive the failure paths: a constant
    value, or ``slope . realization`` with its exact gradient."""

    def __init__(self, value=None, gradient_scale=1.0, slope=None):
        self.value, self.gradient_scale, self.slope = value, gradient_scale, slope

    def value_and_gradient(self, controller):
        from objectives.surrogate import realization

        r = realization(controller)
        if self.slope is not None:
            return float(self.slope * np.sum(r)), np.full(r.size, self.slope)
        return self.value, np.full(r.size, self.gradient_scale)


@pytest.fixture()
def stored(tmp_path, monkeypatch):
    study_file = poor_study(tmp_path)
    assert tuner(tmp_path, "run", study_file).returncode == 0
    monkeypatch.chdir(tmp_path)
    loaded = load_study_file(study_file)
    study = optuna.load_study(study_name="tiny", storage=f"sqlite:///{tmp_path}/tiny.db")
    return loaded, study, study.trials[0]


@pytest.mark.parametrize("surrogate, message", [
    (FakeSurrogate(math.inf), "the surrogate diverged at the start"),
    (FakeSurrogate(1.0, gradient_scale=math.nan), "the gradient is not finite at the start"),
    (FakeSurrogate(1.0, gradient_scale=0.0), "the surrogate did not improve"),
])
def test_failures_keep_the_original(stored, surrogate, message):
    loaded, study, trial = stored
    objective = Objective(loaded, "C2", Evaluator(n_jobs=1))
    outcome = refine_trial(loaded, study, trial, "C2", surrogate, objective, max_iterations=3)
    assert not outcome.kept and message in outcome.message
    assert len(outcome.line("V_C2").splitlines()) == 1
    assert len(study.trials) == 1  # nothing added, the original kept


def test_a_worse_true_result_is_not_kept(stored):
    # A surrogate that rewards large Kp: it improves, the true cost does not.
    loaded, study, trial = stored
    objective = Objective(loaded, "C2", Evaluator(n_jobs=1))
    outcome = refine_trial(loaded, study, trial, "C2", FakeSurrogate(slope=-1.0),
                           objective, max_iterations=3)
    assert not outcome.kept and outcome.true_after is not None
    assert "infeasible" in outcome.message or "did not improve" in outcome.message
    assert len(study.trials) == 1


def test_refine_starts_in_distinct_basins():
    """The K starts are the best trials at least BASIN_DISTANCE apart, not the
    K best of one basin."""
    from tuner.refine import best_trials

    study = optuna.create_study()
    distributions = {"Kp": optuna.distributions.FloatDistribution(1.0, 100.0, log=True),
                     "Tf": optuna.distributions.FloatDistribution(0.0, 1.0)}
    # Trials 0-2 share a basin (Kp within 1 %), 3 is elsewhere, 4 is infeasible.
    rows = [(10.0, 0.5, 1.0, True), (10.05, 0.5, 1.1, True), (9.97, 0.501, 1.2, True),
            (50.0, 0.1, 1.5, True), (30.0, 0.9, 0.5, False)]
    for kp, tf, value, feasible in rows:
        study.add_trial(optuna.trial.create_trial(
            params={"Kp": kp, "Tf": tf}, distributions=distributions, value=value,
            user_attrs={"feasible": feasible}))
    assert [t.number for t in best_trials(study, 2)] == [0, 3]
    assert [t.number for t in best_trials(study, 5)] == [0, 3]
    assert [t.number for t in best_trials(study, 3, distance=0.0)] == [0, 1, 2]


# --- Two sensors: a <motor>+acc structure (BENCHMARK.md section 9) ----------------------

def acc_study(folder, n_trials=30):
    """A small study like studies/acc_cascade.toml (its objective V, sampler and
    space) with the structure pid+acc: the reference PID enqueued (acc_gain = 0)."""
    import tomllib

    from conftest import ROOT

    shipped = tomllib.loads((ROOT / "studies" / "acc_cascade.toml").read_text())
    keys = ("Kp", "Ki", "Kd", "Tf", "acc_gain", "acc_hz")   # pid+acc's part of its space
    space = "".join(f"{k} = {shipped['space'][k]}\n" for k in keys)
    path = folder / "acc.toml"
    path.write_text(
        f'name = "acc"\nstorage = "sqlite:///{folder}/acc.db"\ntarget = "c2"\n'
        f'objectives = {json.dumps(shipped["objectives"])}\nstructure = "pid+acc"\n'
        f'sampler = "cmaes"\nsigma0 = {shipped["sigma0"]}\nseed = 1\nn_trials = {n_trials}\n'
        f'n_jobs = 2\nenqueue = ["{ROOT / "studies" / "reference_pid.json"}"]\n'
        f"[space]\n{space}")
    return path


def test_the_chain_rule_runs_through_both_parts(tmp_path, monkeypatch):
    """On a two_sensor controller the gradient with respect to the structure's
    parameters (motor and acceleration part alike) is the realization gradient
    through the parameter-to-realization map: checked on a surrogate linear in
    the realization, against central differences of it; and refinement takes
    the study's own objective V."""
    from objectives.controller import MultiSensorController
    from objectives.surrogate import realization
    from tuner.refine import _Problem, refine_objective

    monkeypatch.chdir(tmp_path)
    loaded = load_study_file(acc_study(tmp_path))
    assert refine_objective(loaded, "C2") == "V"
    distributions = loaded.structure.distributions(loaded.space)
    params = {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042, "acc_gain": 20.0, "acc_hz": 5.0}
    trial = optuna.trial.create_trial(params=params, distributions=distributions, value=150.0)
    weights = np.random.default_rng(0).standard_normal(
        realization(loaded.structure.controller(params, loaded.space)).size)

    class Linear:
        def value_and_gradient(self, controller):
            assert isinstance(controller, MultiSensorController)
            return float(weights @ realization(controller)), weights

    problem = _Problem(loaded, trial, Linear(), None)
    u = problem.scaled(params)
    _, gradient = problem.value_and_gradient(u)
    for i, name in enumerate(problem.names):
        h = 1e-5
        up, down = u.copy(), u.copy()
        up[i] += h
        down[i] -= h
        fd = (Linear().value_and_gradient(problem.controller(up))[0]
              - Linear().value_and_gradient(problem.controller(down))[0]) / (2 * h)
        # Both sides are central differences (steps 1e-6 relative and 1e-5): they
        # agree to about 1e-6 relative, which rounding alone moves between machines.
        assert gradient[i] == pytest.approx(fd, rel=1e-5, abs=1e-8), name
    assert gradient[problem.names.index("acc_gain")] != 0


@pytest.mark.slow
def test_refine_a_two_sensor_study(tmp_path):
    """Refinement of a pid+acc study's best trial, through both channels, does
    not make the study's best worse; here it improves it (measured: V 148.53 ->
    141.72 in three iterations, 93 s; 139.61 in ten), and the kept trial is a
    feasible two_sensor controller with a lower true V."""
    study_file = acc_study(tmp_path)
    assert tuner(tmp_path, "run", study_file, timeout=600).returncode == 0
    feasible = [t for t in load(tmp_path, "acc").get_trials(states=(TrialState.COMPLETE,))
                if t.user_attrs["feasible"]]
    best_before = min(t.user_attrs["V"] for t in feasible)
    refined = tuner(tmp_path, "refine", study_file, "--top", "1", "--iterations", "3", timeout=900)
    assert refined.returncode == 0, refined.stderr
    assert "on the surrogate of V (" in refined.stdout, refined.stdout
    after = [t for t in load(tmp_path, "acc").get_trials(states=(TrialState.COMPLETE,))
             if t.user_attrs["feasible"]]
    assert min(t.user_attrs["V"] for t in after) <= best_before
    assert "kept as trial" in refined.stdout, refined.stdout
    new = after[-1]
    start = next(t for t in feasible if t.number == new.user_attrs["refined_from"])
    assert new.user_attrs["source"] == f"refined from trial {start.number}"
    assert new.user_attrs["V"] < start.user_attrs["V"] and new.user_attrs["V"] < best_before
    assert new.user_attrs["controller"]["type"] == "two_sensor"
    assert set(new.params) == set(start.params)
    assert new.params["acc_gain"] != start.params["acc_gain"]
