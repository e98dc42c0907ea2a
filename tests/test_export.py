"""tuner.export: tables, Pareto sets and best trials from hand-built studies."""

import ast
import json
import re

import numpy as np
import optuna
import pandas as pd
import pytest

from objectives import benchmark as bm
from objectives.controller import from_dict, load
from tuner.export import (
    ExportError,
    best_trial,
    export,
    load_studies,
    non_dominated,
    pareto_frame,
    summary,
    trials_frame,
)

optuna.logging.set_verbosity(optuna.logging.WARNING)

PID_DISTRIBUTIONS = {
    "Kp": optuna.distributions.FloatDistribution(1.0, 100.0, log=True),
    "Ki": optuna.distributions.FloatDistribution(1.0, 1000.0, log=True),
    "Kd": optuna.distributions.FloatDistribution(0.1, 10.0, log=True),
    "Tf": optuna.distributions.FloatDistribution(1e-4, 0.1, log=True),
}


def pid(Kp=22.9, Ki=97.7, Kd=2.37, Tf=0.0042):
    return {"type": "pid", "Kp": Kp, "Ki": Ki, "Kd": Kd, "Tf": Tf, "Ts": 0.0005}


def measures(scale):
    one = {m: scale * (i + 1) for i, m in enumerate(bm.MEASURE_NAMES)}
    return {"nom": one, "M1": {m: 2 * v for m, v in one.items()}, "M2": None}


def add(study, objectives, V_nom, V1, V2, feasible=True, controller=None, source="sampled",
        role="C2"):
    """Add one COMPLETE trial following the tuner.objective contract."""
    controller = controller or pid(Kp=10 + V_nom)
    attrs = {"V_nom": V_nom, "V1": V1, "V2": V2, "V": 0.6 * V_nom + V1 + 0.3 * V2,
             "V_C2": V1 + 0.3 * V2}
    violations = [] if feasible else [{"constraint": "settling", "model": "M1",
                                       "controller": role, "case": "nominal", "value": 5.0,
                                       "limit": 3.0, "amount": 2.0}]
    attrs.update(feasible=feasible, violations=violations, n_violations=len(violations),
                 measures=measures(V_nom), controller=controller, role=role, source=source)
    params = {k: controller[k] for k in PID_DISTRIBUTIONS} if controller["type"] == "pid" else {}
    distributions = {k: PID_DISTRIBUTIONS[k] for k in params}
    study.add_trial(optuna.trial.create_trial(
        params=params, distributions=distributions,
        values=[attrs[o] for o in objectives], user_attrs=attrs))


def make_study(storage, study_name, role, objectives, target):
    study = optuna.create_study(storage=storage, study_name=study_name,
                                directions=["minimize"] * len(objectives))
    study.set_user_attr("definition", {
        "name": study_name.split(".")[0], "target": target, "role": role, "structure": "pid",
        "space": {}, "objectives": objectives, "directions": ["minimize"] * len(objectives)})
    return study


@pytest.fixture
def storage(tmp_path):
    return f"sqlite:///{tmp_path / 'studies.db'}"


@pytest.fixture
def multi(storage):
    """Target c2, objectives (V_nom, V2): trials 0..6 (see the comments)."""
    objectives = ["V_nom", "V2"]
    study = make_study(storage, "multi", "C2", objectives, "c2")
    add(study, objectives, 10.0, 5.0, 20.0)                      # 0 pareto
    add(study, objectives, 12.0, 5.0, 15.0)                      # 1 pareto
    add(study, objectives, 12.0, 5.0, 21.0)                      # 2 dominated by 0 and 1
    add(study, objectives, 1.0, 1.0, 1.0, feasible=False)        # 3 infeasible, dominates all
    add(study, objectives, 12.0, 9.0, 15.0)                      # 4 tie with 1 in (V_nom, V2)
    add(study, objectives, 10.0, 6.0, 20.0, source="refined from trial 0")  # 5 tie with 0
    add(study, objectives, 10.0, 5.0, 25.0)                      # 6 dominated by 0 (equal V_nom)
    return study


def test_non_dominated_exact():
    points = np.array([[1, 3], [2, 2], [3, 1], [2, 3], [1, 3], [3, 3], [0.5, 9]])
    assert non_dominated(points).tolist() == [True, True, True, False, True, False, True]
    assert non_dominated(np.zeros((0, 2))).tolist() == []


def test_pareto_multi_objective(multi):
    pareto = pareto_frame(multi)
    assert sorted(pareto["number"]) == [0, 1, 4, 5]
    assert list(pareto.columns) == list(trials_frame(multi).columns)
    assert pareto["feasible"].all()
    assert pareto["value_V_nom"].tolist() == [10.0, 10.0, 12.0, 12.0]


def test_pareto_single_objective_c2_over_v_nom_v1_v2(storage):
    study = make_study(storage, "single", "C2", ["V_C2"], "c2")
    add(study, ["V_C2"], 10.0, 5.0, 20.0)                  # 0 pareto
    add(study, ["V_C2"], 8.0, 6.0, 20.0)                   # 1 pareto (better V_nom)
    add(study, ["V_C2"], 10.0, 6.0, 20.0)                  # 2 dominated by 0 and 1
    add(study, ["V_C2"], 1.0, 1.0, 1.0, feasible=False)    # 3 infeasible
    add(study, ["V_C2"], 10.0, 5.0, 20.0)                  # 4 tie with 0
    assert sorted(pareto_frame(study)["number"]) == [0, 1, 4]
    assert best_trial(study).number == 0


def test_pareto_single_objective_c1_is_best_and_ties(storage):
    study = make_study(storage, "c1only", "C1", ["V_nom"], "c1")
    for V_nom, feasible in ((7.0, True), (5.0, True), (1.0, False), (5.0, True), (6.0, True)):
        add(study, ["V_nom"], V_nom, 1.0, 1.0, feasible=feasible, role="C1")
    assert pareto_frame(study)["number"].tolist() == [1, 3]
    assert best_trial(study).number == 1


def test_best_trial_ignores_infeasible(multi, storage):
    best = best_trial(multi)
    assert best.number == 0   # trial 3 has lower values but is infeasible; 5 ties later
    empty = make_study(storage, "empty", "C2", ["V_C2"], "c2")
    assert best_trial(empty) is None
    add(empty, ["V_C2"], 1.0, 1.0, 1.0, feasible=False)
    assert best_trial(empty) is None


def test_trials_frame_columns(multi):
    multi.add_trial(optuna.trial.create_trial(state=optuna.trial.TrialState.FAIL))
    frame = trials_frame(multi)
    assert frame["number"].tolist() == list(range(7))   # complete trials only
    head = ["number", "state", "datetime_start", "duration_s", "source", "feasible",
            "n_violations", "value_V_nom", "value_V2", "V_nom", "V1", "V2", "V", "V_C2",
            "param_Kp", "param_Ki", "param_Kd", "param_Tf"]
    assert list(frame.columns[:len(head)]) == head
    assert list(frame.columns[len(head):]) == (
        [f"{s}_{m}" for s in ("nom", "M1", "M2") for m in bm.MEASURE_NAMES] + ["controller"])
    row = frame.set_index("number").loc[3]
    assert row["state"] == "COMPLETE" and not row["feasible"] and row["n_violations"] == 1
    assert frame.loc[5, "source"] == "refined from trial 0"
    assert frame.loc[0, "nom_e1"] == 10.0 and frame.loc[0, "M1_T_MAX"] == 2 * 10.0 * 14
    assert frame["M2_Ts4"].isna().all()
    assert frame.loc[0, "param_Kp"] == 20.0
    assert frame.loc[0, "V_C2"] == pytest.approx(5.0 + 0.3 * 20.0)
    assert json.loads(frame.loc[0, "controller"]) == pid(Kp=20.0)


def test_export_single(multi, storage, tmp_path):
    out = tmp_path / "out" / "multi"
    paths = export(storage, "multi", "c2", out)
    assert [p.name for p in paths] == ["best_controller.json", "pareto.csv", "trials.csv",
                                       "coefficients.txt", "forms.json", "deploy.md", "checks.csv", "parts.csv", "controller.py", "controller.m"]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in paths)

    stored = from_dict(pid(Kp=20.0))
    loaded = load(out / "best_controller.json")
    description = loaded.spec.pop("description")
    assert loaded.spec.pop("name") == "multi trial 0"
    assert loaded.spec.pop("provenance") == {"structure": "pid", "space": {}, "parameters": {
        k: v for k, v in pid(Kp=20.0).items() if k in PID_DISTRIBUTIONS}}
    assert loaded.spec == stored.spec and loaded.key() == stored.key()
    assert description.startswith("C2 exported ") and "from study 'multi'" in description
    assert "trial 0 (" in description and "V_C2 = " in description

    pareto = pd.read_csv(out / "pareto.csv")
    assert sorted(pareto["number"]) == [0, 1, 4, 5]
    trials = pd.read_csv(out / "trials.csv")
    assert list(trials.columns) == list(trials_frame(multi).columns)
    assert len(trials) == 7

    text = (out / "coefficients.txt").read_text()
    assert "ready for a discrete transfer-function block" in text
    assert "role: C2" in text and "structure: pid" in text and "trial: 0" in text
    assert re.search(r"^Ts = 0\.0005$", text, re.M)
    num = ast.literal_eval(re.search(r"^num = (\[.*\])$", text, re.M).group(1))
    den = ast.literal_eval(re.search(r"^den = (\[.*\])$", text, re.M).group(1))
    expected_num, expected_den = stored.transfer_function()
    assert num == expected_num.tolist() and den == expected_den.tolist()   # exact: full repr
    assert den[0] == 1.0 and len(num) == len(den) == 3


def test_export_both(storage, tmp_path):
    c1 = make_study(storage, "pair.c1", "C1", ["V_nom"], "both")
    c1_controller = pid(Kp=30.0, Ki=50.0, Kd=1.5, Tf=0.01)
    add(c1, ["V_nom"], 4.0, 9.0, 9.0, controller=c1_controller, role="C1")
    add(c1, ["V_nom"], 2.0, 9.0, 9.0, feasible=False, role="C1")
    add(c1, ["V_nom"], 6.0, 9.0, 9.0, role="C1")
    c2 = make_study(storage, "pair.c2", "C2", ["V_C2"], "both")
    tf = {"type": "tf", "num": [2.0, -1.9], "den": [1.0, -0.5], "Ts": 0.0005}
    add(c2, ["V_C2"], 9.0, 3.0, 10.0, controller=tf, source="enqueued: studies/x.json")
    add(c2, ["V_C2"], 9.0, 4.0, 10.0)

    out = tmp_path / "both"
    paths = export(storage, "pair", "both", out)
    assert [p.name for p in paths] == [
        "best_controller_c1.json", "best_controller_c2.json",
        "pareto_c1.csv", "pareto_c2.csv", "trials_c1.csv", "trials_c2.csv", "coefficients.txt",
        "forms.json", "deploy.md", "checks.csv", "parts.csv", "controller.py", "controller.m"]
    for role, spec in (("c1", c1_controller), ("c2", tf)):
        loaded = load(out / f"best_controller_{role}.json").spec
        loaded.pop("provenance", None)   # the pid trial's (test_export_single checks it)
        description = loaded.pop("description")
        assert loaded.pop("name").startswith(f"pair.{role} trial ")
        assert loaded == from_dict(spec).spec
        assert description.startswith(f"{role.upper()} exported ")
        assert "total V = 0.6 V_nom(C1) + V_C2(C2)" in description and "--c1" in description
    assert pd.read_csv(out / "trials_c1.csv")["number"].tolist() == [0, 1, 2]
    assert pd.read_csv(out / "pareto_c1.csv")["number"].tolist() == [0]
    assert len(pd.read_csv(out / "trials_c2.csv")) == 2

    text = (out / "coefficients.txt").read_text()
    sections = re.split(r"^\[(C1|C2)\]$", text, flags=re.M)
    assert sections[1] == "C1" and sections[3] == "C2"
    for spec, section in ((c1_controller, sections[2]), (tf, sections[4])):
        num, den = from_dict(spec).transfer_function()
        assert ast.literal_eval(re.search(r"^num = (\[.*\])$", section, re.M).group(1)) == num.tolist()
        assert ast.literal_eval(re.search(r"^den = (\[.*\])$", section, re.M).group(1)) == den.tolist()
    assert "source: enqueued: studies/x.json" in sections[4]
    total = 0.6 * 4.0 + (3.0 + 0.3 * 10.0)
    assert f"= {total!r}" in text

    shown = summary(storage, "pair", "both")
    assert "study pair.c1" in shown and "study pair.c2" in shown
    assert f"total V = 0.6 V_nom(C1, trial 0) + V_C2(C2, trial 0) = {total:.3f}" in shown


def test_missing_study_and_storage(storage, tmp_path, multi):
    with pytest.raises(ExportError, match=r"no study named 'other' in sqlite:.*python -m tuner run"):
        load_studies(storage, "other", "c2")
    with pytest.raises(ExportError, match=r"'multi\.c1'"):
        export(storage, "multi", "both", tmp_path / "nothing")
    assert not (tmp_path / "nothing").exists()
    missing = tmp_path / "missing.db"
    with pytest.raises(ExportError, match="does not exist.*python -m tuner run <study file>"):
        load_studies(f"sqlite:///{missing}", "multi", "c2")
    assert not missing.exists()   # not created by looking
    with pytest.raises(ExportError, match="unknown target"):
        load_studies(storage, "multi", "c3")


def test_no_feasible_trial_writes_nothing(storage, tmp_path):
    study = make_study(storage, "bad", "C2", ["V_C2"], "c2")
    add(study, ["V_C2"], 1.0, 1.0, 1.0, feasible=False)
    out = tmp_path / "bad"
    with pytest.raises(ExportError, match="no feasible trial yet in study 'bad'") as error:
        export(storage, "bad", "c2", out)
    assert "\n" not in str(error.value)
    assert not out.exists()
    assert "no feasible trial yet" in summary(storage, "bad", "c2")


def test_summary_single(multi, storage):
    multi.add_trial(optuna.trial.create_trial(state=optuna.trial.TrialState.FAIL))
    multi.add_trial(optuna.trial.create_trial(state=optuna.trial.TrialState.FAIL))
    text = summary(storage, "multi", "c2")
    assert "9 trials: 7 evaluated in full (6 feasible, 86 %), 2 failed" in text
    assert "V_nom = 10.000, V2 = 20.000 (trial 0, sampled)" in text
    assert "V1 = 5.000" in text and "V_C2 = 11.000" in text
    assert re.search(r"pareto\s+4 feasible designs not dominated", text)
    assert "total V" not in text


def test_counts_and_filtered_reads_in_the_database_equal_those_of_the_loaded_trials(storage_url):
    from optuna.trial import TrialState, create_trial

    from tuner.storage import open_storage, trial_counts, trials_in_states

    study = optuna.create_study(study_name="counted", storage=open_storage(storage_url, 10, 20))
    made = [create_trial(value=1.0 + i, params={"Kp": 10.0}, user_attrs={"feasible": True},
                         distributions={"Kp": PID_DISTRIBUTIONS["Kp"]}) for i in range(3)]
    made += [create_trial(state=TrialState.PRUNED, user_attrs={"stopped": reason})
             for reason in ("diverged: M1[1] (after 4 of 23 runs)", "stopped after 4 of 23 runs",
                            "diverged: Mnom", "stopped after 20 of 23 runs: diverged later")]
    made += [create_trial(state=TrialState.FAIL)]
    for trial in made:
        study.add_trial(trial)
    study.enqueue_trial({"Kp": 20.0})
    other = optuna.create_study(study_name="other", storage=study._storage)
    other.add_trial(create_trial(state=TrialState.PRUNED, user_attrs={"stopped": "diverged: M2"}))

    loaded = study.get_trials(deepcopy=False)
    counts, diverged = trial_counts(study)
    assert counts == {state: sum(t.state == state for t in loaded) for state in TrialState}
    assert counts[TrialState.PRUNED] == 4 and counts[TrialState.WAITING] == 1
    assert diverged == 2   # by the reason's start, in this study only
    complete = trials_in_states(study, (TrialState.COMPLETE,))
    assert [t.values for t in complete] == [[1.0], [2.0], [3.0]]
    assert [t.number for t in trials_in_states(study, (TrialState.PRUNED, TrialState.FAIL))] == [3, 4, 5, 6, 7]


def test_export_of_a_two_sensor_best_trial(storage, tmp_path):
    """A two_sensor best trial (BENCHMARK.md §9) exports as a two_sensor file that reads back as
    the same controller, and coefficients.txt holds one transfer function per part."""
    acc = {"type": "two_sensor", "motor": pid(),
           "tool_acceleration": {"type": "tf", "num": [0.0099, 0.0099], "den": [1.0, -0.985]}}
    study = make_study(storage, "acc", "C2", ["V"], "c2")
    add(study, ["V"], 78.0, 80.0, 80.0, controller=pid())
    add(study, ["V"], 73.4, 76.45, 75.97, controller=acc)
    out = tmp_path / "acc"
    paths = export(storage, "acc", "c2", out)
    assert [p.name for p in paths] == ["best_controller.json", "pareto.csv", "trials.csv",
                                       "coefficients.txt", "forms.json", "deploy.md", "checks.csv", "parts.csv", "controller.py", "controller.m"]
    stored = from_dict(acc)
    loaded = load(out / "best_controller.json")
    assert loaded.structure == "two_sensor" and loaded.key() == stored.key()
    assert loaded.spec["name"] == "acc trial 1" and "trial 1 (" in loaded.spec["description"]
    assert json.loads((out / "best_controller.json").read_text())["tool_acceleration"]["num"] == [0.0099, 0.0099]

    text = (out / "coefficients.txt").read_text()
    assert "structure: two_sensor (order 3)" in text and "trial: 1" in text
    assert re.search(r"^num = ", text, re.M) is None   # no single e -> u transfer function
    for suffix, part in (("m", stored.parts["motor"]), ("a", stored.parts["tool_acceleration"])):
        num, den = part.transfer_function()
        assert ast.literal_eval(re.search(rf"^num_{suffix} = (\[.*\])$", text, re.M).group(1)) == num.tolist()
        assert ast.literal_eval(re.search(rf"^den_{suffix} = (\[.*\])$", text, re.M).group(1)) == den.tolist()
    assert "# motor part: pid (order 2), e_m = -(motor angle qm delayed) [rad] -> u [Nm]" in text
    assert "# tool_acceleration part: tf (order 1), e_a = " in text
    # The trials table keeps each trial's controller file; the summary names the structure.
    trials = pd.read_csv(out / "trials.csv")
    assert from_dict(json.loads(trials.loc[1, "controller"])).key() == stored.key()
    assert re.search(r"controller\s+two_sensor of order 3", summary(storage, "acc", "c2"))


def test_coefficients_of_a_third_sensor_part():
    """A multi-sensor controller with a sensor export does not know (here a
    motor velocity) gets its part named after the sensor, not a KeyError."""
    from types import SimpleNamespace

    from objectives.controller import MultiSensorController
    from tuner.export import coefficients_text, part_name

    specs = {"motor": pid(),
             "tool_acceleration": {"type": "tf", "num": [0.0099, 0.0099], "den": [1.0, -0.985]},
             "motor_velocity": {"type": "tf", "num": [0.5, -0.25], "den": [1.0, -0.5]}}
    parts = {name: from_dict(spec) for name, spec in specs.items()}
    controller = MultiSensorController({"type": "three_sensor", **specs}, parts)
    study = SimpleNamespace(study_name="three")
    trial = SimpleNamespace(number=4, user_attrs={"source": "sampled", "V": 70.0})
    text = coefficients_text("three", "c2", "sqlite:///three.db",
                             {"C2": (study, trial, controller)})
    assert "# u = C_m(e_m) + C_a(e_a) + C_motor_velocity(e_motor_velocity):" in text
    assert ("# motor_velocity part: tf (order 1), e_motor_velocity = -(motor velocity delayed)"
            " -> u [Nm]") in text
    for name, part in parts.items():
        num, den = part.transfer_function()
        suffix = part_name(name)[0]
        assert ast.literal_eval(re.search(rf"^num_{suffix} = (\[.*\])$", text, re.M).group(1)) == num.tolist()
        assert ast.literal_eval(re.search(rf"^den_{suffix} = (\[.*\])$", text, re.M).group(1)) == den.tolist()
    assert part_name("motor") == ("m", "e_m = -(motor angle qm delayed) [rad]")
    assert part_name("odd-name")[0] == "odd_name"    # an identifier for Python and Matlab
