"""`show` and the run summary: the simulation per trial, summed in the database."""

import optuna
from optuna.trial import TrialState, create_trial
from test_run import write_study

from tuner.cli import main
from tuner.export import summary
from tuner.records import SIMULATED_RUNS

optuna.logging.set_verbosity(optuna.logging.WARNING)


def stored_study(folder, simulated):
    """A study of target c2 in SQLite: one trial per entry of ``simulated``
    (its run-equivalents; None: the trial stores none), and a failed trial."""
    url = f"sqlite:///{folder}/tiny.db"
    study = optuna.create_study(study_name="tiny", storage=url)
    for i, runs in enumerate(simulated):
        attrs = {"feasible": True, "V_C2": 120.0 + i}
        if runs is not None:
            attrs[SIMULATED_RUNS] = runs
        if i % 2:   # stopped early: a lower bound, no value
            study.add_trial(create_trial(state=TrialState.PRUNED, user_attrs=attrs))
        else:
            study.add_trial(create_trial(value=120.0 + i, user_attrs=attrs))
    study.add_trial(create_trial(state=TrialState.FAIL))
    return url


def test_show_prints_the_mean_and_total_simulation_per_trial(tmp_path, capsys):
    assert SIMULATED_RUNS == "simulated_runs"
    # 4 trials store it: 9.64 run-equivalents in all, 2.41 on average; one does not.
    url = stored_study(tmp_path, [0.5, 2.0, None, 4.75, 2.39])
    study_file = write_study(tmp_path, storage=url)
    assert main(["show", str(study_file)]) == 0
    shown = capsys.readouterr().out
    line = "  simulation 2.41 run-equivalents per trial (mean over 4 trials; 10 in all)"
    assert line in shown.splitlines(), shown
    assert line in summary(url, "tiny", "c2").splitlines()


def test_the_total_has_thousands_separators(tmp_path):
    url = stored_study(tmp_path, [600.0, 900.25, 500.0])
    assert ("  simulation 666.75 run-equivalents per trial (mean over 3 trials; 2,000 in all)"
            in summary(url, "tiny", "c2").splitlines())


def test_no_simulation_line_without_the_attribute(tmp_path):
    url = stored_study(tmp_path, [None, None])
    assert not any(line.startswith("  simulation ")
                   for line in summary(url, "tiny", "c2").splitlines())


def test_the_pareto_size_is_that_of_the_pareto_table(tmp_path):
    """show counts the Pareto set without the trials frame: the same number."""
    import math
    import random

    from tuner.export import pareto_frame, pareto_size

    study = optuna.create_study(study_name="tiny", storage=f"sqlite:///{tmp_path}/tiny.db")
    draw = random.Random(5)
    for i in range(60):
        v = [draw.choice([1.0, 2.0, 3.0]) for _ in range(3)]   # ties and dominated points
        attrs = {"role": "C2", "feasible": draw.random() < 0.8, "V_nom": v[0], "V1": v[1],
                 "V2": None if i % 17 == 0 else v[2]}
        study.add_trial(create_trial(value=v[1] + 0.6 * v[2] if attrs["V2"] else math.inf,
                                     user_attrs=attrs))
    assert 0 < pareto_size(study) == len(pareto_frame(study))
    shown = summary(f"sqlite:///{tmp_path}/tiny.db", "tiny", "c2")
    assert f"  pareto     {len(pareto_frame(study))} feasible designs not dominated in V_nom, V1, V2" \
        in shown.splitlines(), shown
