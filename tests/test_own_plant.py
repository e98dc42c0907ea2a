"""A user's own plant (issue 24): a plant file and its sets, scored, tuned,
exported and re-evaluated; the benchmark's plant file changes nothing."""

import json
import math

import pytest
from conftest import ROOT
from test_run import tuner, write_study

from objectives import benchmark as bm
from objectives.controller import load as load_controller
from objectives.evaluate import Evaluator
from objectives.models import benchmark_model_sets
from objectives.plant_models import load_model_sets

REFERENCE = ROOT / "studies" / "reference_pid.json"


def plant_text(changes: dict[str, float] | None = None, torque_limit: float | None = None,
               delay_samples: int | None = None, name: str = "stiff_axis") -> str:
    """A plant file: the benchmark's parameters with ``changes``."""
    parameters = {**bm.NOMINAL_PARAMETERS, **(changes or {})}
    lines = [f'name = "{name}"']
    if torque_limit is not None:
        lines.append(f"torque_limit = {torque_limit!r}")
    if delay_samples is not None:
        lines.append(f"delay_samples = {delay_samples}")
    lines.append("[parameters]")
    lines += [f"{key} = {value!r}" for key, value in parameters.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def reference():
    return load_controller(REFERENCE)


def test_the_benchmark_as_a_plant_file_is_the_benchmark_bit_for_bit(tmp_path, reference):
    path = tmp_path / "copy.toml"
    path.write_text(plant_text(name="copy"))
    models = load_model_sets(path)   # drawn sets: the benchmark's recipe around the same numbers
    assert models is benchmark_model_sets()
    built_in = Evaluator(n_jobs=1).evaluate(reference)
    again = Evaluator(n_jobs=1, models=models).evaluate(reference)
    assert again.to_dict() == built_in.to_dict()
    assert built_in.V == pytest.approx(151.42, abs=0.01)


def test_a_lower_torque_limit_is_a_run_time_input(tmp_path, reference):
    path = tmp_path / "weak.toml"
    path.write_text(plant_text(torque_limit=12.0, name="weak"))
    weak = Evaluator(n_jobs=1, models=load_model_sets(path)).evaluate(reference)
    normal = Evaluator(n_jobs=1).evaluate(reference)
    assert weak.V != normal.V
    # the same numbers on the shipped sets: only the saturation differs
    run = next(r for r in weak.runs if r.spec.model.name == "Mnom" and r.spec.regular)
    assert run.spec.torque_limit == 12.0


def test_a_changed_spring_and_inertia_score_differently_and_reproducibly(tmp_path, reference):
    path = tmp_path / "stiff.toml"
    path.write_text(plant_text({"k2": 110.0 * 1.3, "Ja2": 0.02 * 0.7}))
    models = load_model_sets(path)
    assert models.name == "stiff_axis" and not models.is_benchmark
    assert models.nominal.parameters[bm.PARAMETER_NAMES.index("k2")] == 110.0 * 1.3
    assert len(models.models["M1"]) == 10 and len(models.models["M2"]) == 10
    first = Evaluator(n_jobs=1, models=models).evaluate(reference)
    second = Evaluator(n_jobs=2, models=load_model_sets(path)).evaluate(reference)
    assert first.to_dict() == second.to_dict()
    assert first.V != Evaluator(n_jobs=1).evaluate(reference).V


def own_study(folder, plant: str, sets: str | None = None, n_trials: int = 6):
    extra = f'plant = "{plant}"' + (f'\nsets = "{sets}"' if sets else "")
    return write_study(folder, n_trials=n_trials, extra=extra)


def test_a_study_on_its_own_plant_runs_exports_and_its_export_re_evaluates_exactly(tmp_path):
    # a stiffer spring and a heavier arm, on which the reference PID stays feasible
    (tmp_path / "stiff.toml").write_text(plant_text({"k2": 132.0, "Ja2": 0.024}))
    study_file = own_study(tmp_path, "stiff.toml")
    done = tuner(tmp_path, "run", study_file)
    assert done.returncode == 0, done.stderr
    sets_csv = tmp_path / "results" / "tiny" / "model_sets.csv"
    assert sets_csv.exists()
    exported = tuner(tmp_path, "export", study_file)
    assert exported.returncode == 0, exported.stderr
    best = tmp_path / "results" / "tiny" / "best_controller.json"
    stored = json.loads(best.read_text())
    again = tuner(tmp_path, "evaluate", best, "--plant", tmp_path / "stiff.toml", "--sets",
                  sets_csv, "--json")
    assert again.returncode == 0, again.stderr
    result = json.loads(again.stdout)
    import optuna

    study = optuna.load_study(study_name="tiny", storage=f"sqlite:///{tmp_path}/tiny.db")
    best_trial = min((t for t in study.trials if t.values and t.user_attrs.get("feasible")),
                     key=lambda t: t.values[0])
    assert result["V_C2"] == best_trial.values[0]   # exactly: the same runs, bit for bit
    assert stored["type"] in ("pid", "ss", "tf", "cascade")
    # on the benchmark instead, another value
    benchmark = tuner(tmp_path, "evaluate", best, "--json")
    assert json.loads(benchmark.stdout)["V_C2"] != result["V_C2"]


def test_a_study_never_resumes_on_another_plant(tmp_path):
    (tmp_path / "stiff.toml").write_text(plant_text({"k2": 143.0}))
    study_file = own_study(tmp_path, "stiff.toml", n_trials=2)
    assert tuner(tmp_path, "run", study_file).returncode == 0
    (tmp_path / "stiff.toml").write_text(plant_text({"k2": 150.0}))
    again = tuner(tmp_path, "run", study_file)
    assert again.returncode == 2
    lines = again.stderr.strip().splitlines()
    assert len(lines) == 1 and "field 'plant'" in lines[0] and "stiff_axis" in lines[0], lines


def test_the_written_sets_reproduce_the_drawn_ones(tmp_path, reference):
    (tmp_path / "stiff.toml").write_text(plant_text({"k3": 95.0}))
    drawn = load_model_sets(tmp_path / "stiff.toml")
    from objectives.uncertainty import write_sets_csv

    write_sets_csv({k: drawn.models[k] for k in ("M1", "M2")}, tmp_path / "sets.csv")
    read = load_model_sets(tmp_path / "stiff.toml", tmp_path / "sets.csv")
    assert read.models == drawn.models


@pytest.mark.parametrize("plant, field", [
    ("missing.toml", "field 'plant'"),
    ("bad.toml", "Jm"),
])
def test_a_bad_plant_in_a_study_is_one_line_and_writes_nothing(tmp_path, plant, field):
    (tmp_path / "bad.toml").write_text(plant_text({"Jm": -1.0}))
    study_file = own_study(tmp_path, plant)
    done = tuner(tmp_path, "run", study_file)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and str(study_file) in lines[0] and field in lines[0], lines
    assert not (tmp_path / "tiny.db").exists() and not (tmp_path / "results").exists()


def test_evaluate_and_compare_take_a_plant_and_refuse_a_bad_one_in_one_line(tmp_path):
    (tmp_path / "bad.toml").write_text(plant_text({"k1_low": math.nan}))
    for command in (["evaluate", REFERENCE],
                    ["compare", REFERENCE, REFERENCE]):
        done = tuner(tmp_path, *command, "--plant", tmp_path / "bad.toml")
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "--plant" in lines[0] and "k1_low" in lines[0], lines


def test_a_two_sensor_design_scores_on_its_own_plant(tmp_path):
    # tool-acceleration feedback: the second sensor reads the same plant
    acc_cascade = ROOT / "results" / "designs" / "acc_cascade" / "controller.json"
    (tmp_path / "stiff.toml").write_text(plant_text({"k2": 132.0, "Ja2": 0.024}))
    own = tuner(tmp_path, "evaluate", acc_cascade, "--plant", tmp_path / "stiff.toml", "--json")
    assert own.returncode == 0, own.stderr
    models = load_model_sets(tmp_path / "stiff.toml")
    expected = Evaluator(models=models).evaluate(load_controller(acc_cascade)).to_dict()
    assert json.loads(own.stdout)["V"] == expected["V"]
    built_in = json.loads(tuner(tmp_path, "evaluate", acc_cascade, "--json").stdout)
    assert built_in["V"] != expected["V"]


@pytest.mark.slow
def test_refine_on_its_own_plant_scores_on_that_plant(tmp_path):
    (tmp_path / "stiff.toml").write_text(plant_text({"k2": 132.0, "Ja2": 0.024}))
    study_file = own_study(tmp_path, "stiff.toml", n_trials=1)
    assert tuner(tmp_path, "run", study_file).returncode == 0
    refined = tuner(tmp_path, "refine", study_file, "--top", "1", "--iterations", "3",
                    timeout=900)
    assert refined.returncode == 0, refined.stderr
    import optuna

    study = optuna.load_study(study_name="tiny", storage=f"sqlite:///{tmp_path}/tiny.db")
    models = load_model_sets(tmp_path / "stiff.toml")
    from objectives.controller import from_dict

    for trial in study.trials:
        if trial.values and "controller" in trial.user_attrs:
            evaluation = Evaluator(n_jobs=1, models=models).evaluate_role(
                from_dict(trial.user_attrs["controller"]), "C2")
            assert trial.user_attrs["V_C2"] == evaluation.V_C2, trial.number
    # the surrogate it refined on is this plant's, not the benchmark's
    from objectives.surrogate import Surrogate

    start = from_dict(study.trials[0].user_attrs["controller"])
    printed = float(refined.stdout.split("trial 0: surrogate ")[1].split(" ->")[0])
    own = Surrogate("C2", n_jobs=2, models=models).value(start)
    benchmark = Surrogate("C2", n_jobs=2).value(start)
    assert abs(own - printed) <= 5.1e-5 and abs(benchmark - own) > 1e-3, (own, benchmark, printed)
