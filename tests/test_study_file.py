"""Study files: every bad input is one line naming the file and field, exit 2,
and nothing is written to the storage."""

import pytest
from conftest import ROOT

from tuner.cli import main

REFERENCE = ROOT / "studies" / "reference_pid.json"


def study_text(tmp_path, **overrides) -> str:
    fields = {
        "name": '"tiny"',
        "storage": f'"sqlite:///{tmp_path}/tiny.db"',
        "target": '"c2"',
        "structure": '"pid"',
        "sampler": '"tpe"',
        "seed": "1",
        "n_trials": "4",
        "n_jobs": "1",
    }
    fields.update(overrides)
    space = fields.pop("space", 'Kp = [5.0, 100.0]\nKi = [5.0, 1000.0]\nKd = [0.3, 10.0]\nTf = [0.001, 0.02]')
    lines = [f"{k} = {v}" for k, v in fields.items() if v is not None]
    return "\n".join(lines) + "\n[space]\n" + space + "\n"


BAD = {
    "unknown_key": ({"colour": '"blue"'}, "field 'colour': unknown key"),
    "wrong_type": ({"n_trials": '"ten"'}, "field 'n_trials'"),
    "negative_trials": ({"n_trials": "-3"}, "field 'n_trials'"),
    "unknown_structure": ({"structure": '"fuzzy"'}, "field 'structure'"),
    "unknown_order": ({"structure": '"order14"', "space": ""}, "field 'structure'"),
    "unknown_sampler": ({"sampler": '"annealing"'}, "field 'sampler': unknown sampler 'annealing' (use cmaes"),
    "cmaes_two_objectives": ({"sampler": '"cmaes"', "objectives": '["V1", "V2"]'},
                             "sampler cmaes is single-objective; use one of tpe, gp, nsga2, random"),
    "sigma0_without_cmaes": ({"sigma0": "0.1"}, "'sigma0' is CMA-ES's"),
    "population_without_cmaes": ({"sampler": '"tpe"', "population": "48"}, "'population' is CMA-ES's"),
    "population_too_small": ({"sampler": '"cmaes"', "population": "2"}, "field 'population'"),
    "restart_unknown": ({"sampler": '"cmaes"', "restart": '"middle"'}, "field 'restart'"),
    "restart_without_cmaes": ({"sampler": '"tpe"', "restart": '"start"'}, "'restart' is CMA-ES's"),
    "sigma0_too_big": ({"sampler": '"cmaes"', "sigma0": "2.0"}, "field 'sigma0'"),
    "section_without_identity": ({"structure": '"pid+lowpass"', "space": "lowpass_ratio = [2.0, 9.0]"},
                                 "field 'space.lowpass_ratio': 'lowpass_ratio' must hold 1"),
    "unknown_section": ({"structure": '"pid+wobble"'}, "field 'structure': unknown structure 'pid+wobble'"),
    "unknown_target": ({"target": '"c3"'}, "field 'target'"),
    "bad_name": ({"name": '"my study"'}, "field 'name'"),
    "empty_range": ({"space": "Kp = [5.0, 5.0]"}, "field 'space.Kp'"),
    "inverted_range": ({"space": "Kp = [100.0, 5.0]"}, "field 'space.Kp'"),
    "range_not_numbers": ({"space": 'Kp = ["a", "b"]'}, "field 'space.Kp'"),
    "unknown_space_key": ({"space": "Kq = [1.0, 2.0]"}, "field 'space.Kq'"),
    "no_stop": ({"n_trials": None}, "set budget, n_trials or timeout"),
    "unknown_objective": ({"objectives": '["V9"]'}, "unknown objective 'V9'"),
    "objective_for_c1": ({"target": '"c1"', "objectives": '["V2"]'}, "unknown objective 'V2'"),
    "missing_enqueue": ({"enqueue": '["nowhere.json"]'}, "field 'enqueue[0]'"),
    # Types are strict: nothing is coerced.
    "trials_as_text": ({"n_trials": '"10"'}, "field 'n_trials': Input should be a valid integer"),
    "trials_as_bool": ({"n_trials": "true"}, "field 'n_trials': Input should be a valid integer"),
    "trials_as_float": ({"n_trials": "1e12"}, "field 'n_trials': Input should be a valid integer"),
    "seed_as_text": ({"seed": '"1"'}, "field 'seed': Input should be a valid integer"),
    "timeout_as_text": ({"timeout": '"20"'}, "field 'timeout': Input should be a valid number"),
    "timeout_infinite": ({"timeout": "inf"}, "field 'timeout': Input should be a finite number"),
    "name_dot": ({"name": '"."'}, "field 'name'"),
    "name_dot_dot": ({"name": '".."'}, "field 'name'"),
    "storage_empty": ({"storage": '""'}, "field 'storage'"),
    "storage_in_memory": ({"storage": '"sqlite:///:memory:"'}, "field 'storage': an in-memory"),
    "storage_in_proc": ({"storage": '"sqlite:////proc/tiny.db"'}, "field 'storage': cannot write /proc"),
    "storage_in_sys": ({"storage": '"sqlite:////sys/tiny.db"'}, "field 'storage': cannot write /sys"),
    "enqueue_dev_zero": ({"enqueue": '["/dev/zero"]'}, "field 'enqueue[0]': /dev/zero"),
}


def run_bad(tmp_path, capsys, text):
    path = tmp_path / "study.toml"
    path.write_text(text)
    code = main(["run", str(path)])
    captured = capsys.readouterr()
    return path, code, captured


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_study_file(tmp_path, capsys, case):
    overrides, message = BAD[case]
    path, code, captured = run_bad(tmp_path, capsys, study_text(tmp_path, **overrides))
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert str(path) in lines[0] and message in lines[0], lines[0]
    assert "Traceback" not in captured.err
    assert not (tmp_path / "tiny.db").exists()       # nothing written to the storage
    assert not (ROOT / "results" / "tiny").exists()
    assert not (tmp_path / "results").exists()       # no run log either


def test_invalid_toml(tmp_path, capsys):
    path, code, captured = run_bad(tmp_path, capsys, "name = \n")
    assert code == 2 and "not valid TOML" in captured.err and str(path) in captured.err


def test_missing_study_file(tmp_path, capsys):
    assert main(["run", str(tmp_path / "none.toml")]) == 2
    assert "cannot read the file" in capsys.readouterr().err


def test_unwritable_storage_path(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    text = study_text(tmp_path, storage=f'"sqlite:///{blocker}/sub/tiny.db"')
    path, code, captured = run_bad(tmp_path, capsys, text)
    assert code == 2 and "field 'storage'" in captured.err and "cannot write" in captured.err
    assert blocker.read_text() == "not a folder"


def test_not_a_database_url(tmp_path, capsys):
    path, code, captured = run_bad(tmp_path, capsys, study_text(tmp_path, storage='"results/x.db"'))
    assert code == 2 and "field 'storage'" in captured.err and "not a database URL" in captured.err


def test_every_shipped_study_file_is_valid():
    from tuner.study import load_study_file

    names = sorted(p.name for p in (ROOT / "studies").glob("*.toml"))
    assert {"quick.toml", "c1_pid.toml", "c2_pid.toml", "c2_leadlag.toml", "c2_order5.toml",
            "pareto_pid.toml", "c2_best.toml", "both_best.toml"} <= set(names)
    for name in names:
        loaded = load_study_file(ROOT / "studies" / name)
        assert loaded.study.name == name.removesuffix(".toml")
        assert loaded.enqueued, f"{name} should start from the reference PID"


def test_unwritable_export_folder_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    study = tmp_path / "study.toml"
    study.write_text(study_text(tmp_path))
    # no stored study yet: the missing storage is reported first, without writing
    assert main(["export", str(study), "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(study) in err and "does not exist" in err
    assert not (tmp_path / "tiny.db").exists()
