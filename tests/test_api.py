"""tuner's Python API (tuner/api.py): docs/api.md's example run as it stands,
the lazy imports, and the command line's one-line errors as exceptions."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

import tuner
from tuner.cli import main
from tuner.errors import InputError
from tuner.export import read_studies

ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
EXAMPLE = ROOT / "docs" / "api.md"


def example_code() -> str:
    """docs/api.md's first Python code block."""
    found = re.search(r"```python\n(.*?)```", EXAMPLE.read_text(), re.S)
    assert found, "docs/api.md has no ```python block"
    return found.group(1)


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """The example run in a folder laid out as the repository root (studies/
    with the reference PID): its names and the folder."""
    folder = tmp_path_factory.mktemp("api")
    (folder / "studies").mkdir()
    shutil.copy(ROOT / "studies" / "reference_pid.json", folder / "studies")
    cwd = Path.cwd()
    os.chdir(folder)
    try:
        names: dict = {}
        exec(compile(example_code(), str(EXAMPLE), "exec"), names)
    finally:
        os.chdir(cwd)
    return names, folder


def chdir_error(argv, capsys, folder) -> str:
    """The command line's error line for ``argv`` run in ``folder``, without its prefix."""
    cwd = Path.cwd()
    os.chdir(folder)
    try:
        assert main(argv) == 2
    finally:
        os.chdir(cwd)
    line = capsys.readouterr().err.strip()
    return line.partition(": error: ")[2]


def test_the_example_of_the_docs_runs(example):
    names, folder = example
    result, run, best = names["result"], names["run"], names["best"]
    assert result.feasible and result.V == pytest.approx(151.4218341, abs=1e-6)
    assert run.exit_code == 0 and run.study.study.n_trials == 30
    assert best.feasible and set(best.values) == {"V_C2"} and set(best.params) == {
        "Kp", "Ki", "Kd", "Tf"}
    assert run.best["C2"] == best == tuner.best(run) == tuner.best(run.study)
    # Continued, not run again: the dict's 20 trials, then 10 more.
    settings = run.study.study
    (stored,) = read_studies(settings.storage_url, settings.name, settings.target).values()
    assert sum(stored.counts.values()) == 30
    log = (folder / "notebook" / "results" / "notebook" / "run.log").read_text()
    assert log.count("run notebook: target c2") == 2
    written = sorted(p.name for p in (folder / "notebook" / "results" / "notebook").iterdir())
    assert {"best_controller.json", "pareto.csv", "trials.csv", "coefficients.txt"} <= set(written)
    # The dict's study file is a study file the command line reads.
    study_file = folder / "notebook" / "notebook.toml"
    assert study_file.read_text().startswith("# Written by tuner.run")
    assert tuner.load_controller(folder / "notebook" / "results" / "notebook"
                                 / "best_controller.json").key() == best.controller.key()


def test_the_example_study_shown_by_the_command_line(example, capsys):
    _, folder = example
    cwd = Path.cwd()
    os.chdir(folder)
    try:
        assert main(["show", "notebook/notebook.toml"]) == 0
    finally:
        os.chdir(cwd)
    assert "30 trials" in capsys.readouterr().out


def test_import_tuner_is_light_and_best_reads_sqlite_without_optuna(example):
    _, folder = example
    code = ("import sys, tuner\n"
            "light = not {'numpy', 'casadi', 'optuna', 'pydantic'} & set(sys.modules)\n"
            "best = tuner.best('notebook/notebook.toml')\n"
            "print(light, 'optuna' in sys.modules, best.number, best.values['V_C2'])\n")
    shown = subprocess.run([sys.executable, "-c", code], cwd=folder, env=ENV,
                           capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr
    light, optuna, number, value = shown.stdout.split()
    assert (light, optuna) == ("True", "False")
    assert int(number) == example[0]["best"].number


def test_controllers_from_a_dict_and_a_structure():
    pid = {"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}
    assert tuner.controller(pid).order == 2
    notched = tuner.design("pid+notch", {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042,
                                         "notch1_hz": 20.0, "notch1_zeta_zero": 0.1,
                                         "notch1_zeta_pole": 0.5})
    assert notched.order == 4
    two = tuner.design("pid+acc", {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042,
                                   "acc_gain": 0.0, "acc_hz": 5.0})
    assert two.to_dict()["type"] == "two_sensor"
    with pytest.raises(InputError, match="notch1_hz"):
        tuner.design("pid+notch", {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042})
    with pytest.raises(InputError, match=r"^unknown structure 'pid\+fuzzy'"):
        tuner.design("pid+fuzzy", {})
    with pytest.raises(InputError, match="^controller: "):
        tuner.controller({"type": "fuzzy"})


def test_errors_are_the_command_lines(tmp_path, capsys):
    """A missing controller or study file: the line the command prints, raised."""
    for call, argv in ((lambda: tuner.evaluate("missing.json"), ["evaluate", "missing.json"]),
                       (lambda: tuner.run("missing.toml"), ["run", "missing.toml"]),
                       (lambda: tuner.export("missing.toml"), ["export", "missing.toml"])):
        cwd = Path.cwd()
        os.chdir(tmp_path)
        try:
            with pytest.raises(InputError) as raised:
                call()
        finally:
            os.chdir(cwd)
        assert str(raised.value) == chdir_error(argv, capsys, tmp_path)


def test_no_study_stored_yet_is_the_command_lines_line(tmp_path, capsys):
    study = {"name": "empty", "n_trials": 5}
    path = tuner.load_study(study, base_dir=tmp_path).path
    for call, argv in ((lambda: tuner.best(study, base_dir=tmp_path), ["show", str(path)]),
                       (lambda: tuner.export(study, base_dir=tmp_path), ["export", str(path)])):
        with pytest.raises(InputError) as raised:
            call()
        assert str(raised.value) == chdir_error(argv, capsys, tmp_path)


def test_run_overrides_are_checked_as_the_files_keys(tmp_path):
    study = {"name": "checked", "n_trials": 5}
    with pytest.raises(InputError, match=r"^n_trials=0: Input should be greater than 0"):
        tuner.run(study, base_dir=tmp_path, n_trials=0)
    with pytest.raises(InputError, match=r"^timeout='10': Input should be a valid number"):
        tuner.run(study, base_dir=tmp_path, timeout="10")
    with pytest.raises(InputError, match=r"^workers=300: "):
        tuner.run(study, base_dir=tmp_path, workers=300)
    assert not (tmp_path / "results").exists()   # nothing run, nothing stored


def test_a_study_dict_is_checked_as_a_file_and_never_written_over_one(tmp_path):
    with pytest.raises(InputError, match=r"checked\.toml: field 'n_trials': Input should be "
                                         r"greater than 0"):
        tuner.load_study({"name": "checked", "n_trials": -1}, base_dir=tmp_path)
    with pytest.raises(InputError, match=r"field 'timeout': .* is not a study-file value"):
        tuner.load_study({"name": "checked", "timeout": float("nan")}, base_dir=tmp_path)
    own = tmp_path / "mine.toml"
    own.write_text('name = "mine"\nn_trials = 3\n')
    with pytest.raises(InputError, match="not written from a dict"):
        tuner.load_study({"name": "mine", "n_trials": 5}, base_dir=tmp_path)
    assert own.read_text() == 'name = "mine"\nn_trials = 3\n'
    loaded = tuner.load_study({"name": "spaced", "n_trials": 5, "early_stopping": False,
                               "space": {"Kp": [5.0, 50.0]}}, base_dir=tmp_path)
    assert loaded.space["Kp"] == [5.0, 50.0] and loaded.study.early_stopping is False
    with pytest.raises(InputError, match=r"study\.toml: field 'name': String should match"):
        tuner.load_study({"name": "../up", "n_trials": 5}, base_dir=tmp_path)


def test_target_both_needs_a_role(tmp_path):
    with pytest.raises(InputError, match="target both has two searches; pass role='C1'"):
        tuner.best({"name": "pair", "target": "both", "n_trials": 5}, base_dir=tmp_path)
    with pytest.raises(InputError, match="role 'C3'"):
        tuner.best({"name": "pair", "target": "both", "n_trials": 5}, role="C3",
                   base_dir=tmp_path)
