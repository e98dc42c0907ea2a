"""The command line's habits: run --n-trials/--timeout/--jobs, the ETA of
the progress bar, quiet closed pipes, and an example at the end of every
command's --help."""

import argparse
import json
import os
import shlex
import subprocess
import sys
import tomllib

import optuna
import pytest
from conftest import ROOT
from optuna.trial import TrialState

from tuner.cli import PROG, build_parser, main
from tuner.eta import remaining_seconds
from tuner.runtime import Progress

ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)   # the trials n_trials counts


def tuner(folder, *args, stdout=subprocess.PIPE):
    return subprocess.run([sys.executable, "-m", "tuner", *map(str, args)], cwd=folder, env=ENV,
                          stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=300)


# --- ETA ---------------------------------------------------------------------------

def test_eta_is_the_least_of_what_the_limits_imply():
    # The bar: 21 of 99,999 trials after 3 s of a 180-s study said 9:35:00.
    assert remaining_seconds(3.0, 180.0, (21, 99_999)) == pytest.approx(177.0)
    # Without a timeout, n_trials alone: 21 trials in 3 s, 79 to go.
    assert remaining_seconds(3.0, None, (21, 100)) == pytest.approx(3.0 * 79 / 21)
    # The budget (run-equivalents: 30 of the 40 left at the start charged in
    # 60 s) ends before n_trials (10 of 100 trials) and the timeout.
    assert remaining_seconds(60.0, 600.0, (10, 100), (30.0, 40.0)) == pytest.approx(20.0)
    # Nothing done yet: the timeout alone, or nothing known.
    assert remaining_seconds(2.0, 45.0, (0, 50)) == pytest.approx(43.0)
    assert remaining_seconds(2.0, None, (0, 50)) is None
    assert remaining_seconds(50.0, 45.0, (10, 50)) == 0.0   # past the timeout: the current trial


@pytest.mark.parametrize("total", [99_999, None])
def test_the_progress_bar_of_a_study_with_a_timeout_counts_down_from_it(total):
    """The bar ``run`` shows, as made for a study with n_trials 99,999 (or
    none) and a 180-s timeout: its time left is the timeout's, not tqdm's."""
    progress = Progress("slow", total, ["V_C2"], timeout=180.0)
    try:
        left = progress.bar.format_dict["left"]
        minutes, seconds = map(int, left.split(":"))
        assert 0 < 60 * minutes + seconds <= 180, left
        assert "<" in str(progress.bar)
    finally:
        progress.close()


# --- run --n-trials --timeout --jobs -----------------------------------------------

@pytest.mark.parametrize("option, value", [
    ("--n-trials", "0"), ("--n-trials", "-5"), ("--n-trials", "2.5"), ("--n-trials", "many"),
    ("--timeout", "0"), ("--timeout", "-1"), ("--timeout", "inf"), ("--timeout", "nan"),
    ("--timeout", "soon"), ("--jobs", "0"), ("--jobs", "-2"), ("--jobs", "1.5")])
def test_bad_run_options_are_one_line_errors(capsys, option, value):
    with pytest.raises(SystemExit) as exc:
        main(["run", "studies/quick.toml", option, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert f"{PROG} run: error: argument {option}: " in err and value in err
    assert f"see {PROG} run --help" in err


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """studies/quick.toml with its storage and results in a temporary folder,
    run as the issue asks (--n-trials 50 --timeout 30 --jobs 1), then
    continued with --n-trials 80. Returns the folder, the study file and the
    two runs."""
    folder = tmp_path_factory.mktemp("quick")
    settings = tomllib.loads((ROOT / "studies" / "quick.toml").read_text())
    settings.update(storage=f"sqlite:///{folder}/quick.db", results=str(folder / "results"),
                    enqueue=[str(ROOT / "studies" / "reference_pid.json")])
    lines = [f"{k} = {json.dumps(v)}" for k, v in settings.items() if k != "space"]
    lines += ["[space]"] + [f"{k} = {json.dumps(v)}" for k, v in settings["space"].items()]
    study_file = folder / "quick.toml"
    study_file.write_text("\n".join(lines) + "\n")
    first = tuner(folder, "run", "--n-trials", 50, "--timeout", 30, "--jobs", 1, study_file)
    first_trials = load(folder).get_trials(states=FINISHED)
    first_record = load(folder).user_attrs.get("last_run")
    second = tuner(folder, "run", "--n-trials", 80, study_file)
    return folder, study_file, (first, first_trials, first_record), second


def load(folder):
    return optuna.load_study(study_name="quick", storage=f"sqlite:///{folder}/quick.db")


def test_run_options_set_the_totals_and_the_second_call_continues(quick):
    folder, study_file, (first, first_trials, record), second = quick
    assert first.returncode == 0, first.stderr
    # The values used go with the run: its record in the study, its run log.
    assert record["settings"] == {"n_trials": 50, "timeout": 30.0, "budget": None,
                                  "n_jobs": 1, "workers": 1}
    # n_trials is the study's total (the enqueued start included); a 30-s
    # timeout on a loaded machine may come first.
    if record["stopped_by"] == "n_trials":
        assert len(first_trials) == 50
    else:
        assert record["stopped_by"] == "timeout" and len(first_trials) < 50
    log = (folder / "results" / "quick" / "run.log").read_text()
    assert "n_trials 50, timeout 30.0, budget none, n_jobs 1, workers 1" in log

    assert second.returncode == 0, second.stderr
    assert "quick: continuing with" in second.stdout
    study = load(folder)
    after = study.get_trials(states=FINISHED)
    assert [(t.number, t.params, t.values) for t in after[:len(first_trials)]] == \
        [(t.number, t.params, t.values) for t in first_trials]   # kept, not re-run
    last = study.user_attrs["last_run"]
    # The file's timeout (45 s) and n_jobs (all cores) again; n_trials from the option.
    assert last["settings"]["n_trials"] == 80 and last["settings"]["timeout"] == 45.0
    if last["stopped_by"] == "n_trials":
        assert len(after) == 80
    else:
        assert last["stopped_by"] == "timeout" and len(first_trials) < len(after) < 80
    assert "n_trials 80, timeout 45.0" in (folder / "results" / "quick" / "run.log").read_text()


# --- a closed pipe -----------------------------------------------------------------

def closed_reader(folder, *args):
    """The command with its stdout a pipe whose reader has gone, as after
    ``| head -1`` read its line: every write meets a closed pipe."""
    read, write = os.pipe()
    os.close(read)
    try:
        return tuner(folder, *args, stdout=write)
    finally:
        os.close(write)


def test_show_into_a_closed_pipe_is_quiet(quick):
    folder, study_file, _, _ = quick
    done = closed_reader(folder, "show", study_file)
    assert done.returncode == 0 and done.stderr == ""


@pytest.mark.parametrize("args", [["evaluate", ROOT / "studies" / "reference_pid.json"],
                                  ["run", "--help"]])
def test_other_printing_commands_into_a_closed_pipe_are_quiet(tmp_path, args):
    done = closed_reader(tmp_path, *args)
    assert done.returncode == 0 and done.stderr == ""


def test_show_piped_into_head_prints_its_first_line(quick):
    folder, study_file, _, _ = quick
    done = subprocess.run(f"{shlex.quote(sys.executable)} -m tuner show {study_file} | head -1; "
                          'exit "${PIPESTATUS[0]}"', shell=True, executable="/bin/bash",
                          cwd=folder, env=ENV, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.startswith("quick (target c2) in sqlite:///") and done.stdout.count("\n") == 1


# --- --help ------------------------------------------------------------------------

def commands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    subcommands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {"": parser, **subcommands.choices}


@pytest.mark.parametrize("name", sorted(commands()))
def test_help_ends_with_examples_that_parse(name):
    """Each command's --help ends with an example; each example names this
    command, parses with its options, and the files it names exist."""
    text = commands()[name].format_help().rstrip().splitlines()
    start = next(i for i, line in enumerate(text) if line in ("example:", "examples:"))
    examples = [line.strip() for line in text[start + 1:]]
    assert examples and all(line.startswith(f"{PROG} {name}".rstrip() + " ") for line in examples)
    for line in examples:
        argv = shlex.split(line)[len(PROG.split()):]
        args = build_parser().parse_args(argv)
        if name:
            assert args.command == name
        for word in argv[1:]:
            if "/" in word and "." in word:   # a file of the repository
                assert (ROOT / word).exists(), word
