"""Property-based fuzzing of what a user hands the tuner: controller files,
study files and command lines.

The property, for every generated input: a result, or one line on stderr
and exit code 2 (or the parser's one-line error type); never a traceback,
never a hang (each example runs under an alarm). Deterministic: hypothesis
derandomized, no example database. Sizes: :data:`PARSER_EXAMPLES` per
parser, :data:`RUN_EXAMPLES` through ``evaluate`` and ``run`` (orders of 2
and 3 only, compiled once).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import tempfile
from pathlib import Path

import pytest
from conftest import ROOT, cli_in_process
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import tuner.compare  # noqa: F401  (imported once here: an example's alarm times the
import tuner.dashboard  # noqa: F401   example, not the first import of the report stack)
import tuner.orchestration  # noqa: F401
import tuner.report  # noqa: F401
from objectives.controller import ControllerError, from_dict, load
from tuner.api import study_file_text
from tuner.errors import InputError
from tuner.study import Study, load_study_file

PARSER_EXAMPLES = 2000
RUN_EXAMPLES = 100
REFERENCE = ROOT / "studies" / "reference_pid.json"



def fuzz(examples: int) -> settings:
    """Deterministic settings: derandomized, no example database, no
    hypothesis deadline (the alarm bounds each example instead)."""
    return settings(max_examples=examples, derandomize=True, database=None, deadline=None,
                    print_blob=False, suppress_health_check=list(HealthCheck),
                    phases=(Phase.explicit, Phase.generate, Phase.shrink))


class Hang(Exception):
    """An example ran past its alarm."""


@contextlib.contextmanager
def alarm(seconds: int):
    def ring(signum, frame):
        raise Hang(f"no answer after {seconds} s")

    previous = signal.signal(signal.SIGALRM, ring)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


# --- Values a hostile or careless user writes ------------------------------------------

numbers = st.one_of(
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -0.0, 1e-300, 1e300, 5e-324, 22.9, 97.7, 2.37, 0.0042, 0.0005]))
texts = st.one_of(st.text(max_size=20),
                  st.text(alphabet=st.characters(min_codepoint=0xD800, max_codepoint=0xDFFF),
                          max_size=3),
                  st.sampled_from(["pid", "tf", "ss", "two_sensor", "", " ", "..", "../x"]))
scalars = st.one_of(st.none(), st.booleans(), numbers, texts)
json_values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.one_of(texts, st.sampled_from(
        ["type", "Kp", "Ki", "Kd", "Tf", "num", "den", "A", "B", "C", "D"])), inner, max_size=5)),
    max_leaves=6)

CONTROLLER_KEYS = ["type", "Kp", "Ki", "Kd", "Tf", "num", "den", "A", "B", "C", "D", "Ts", "name",
                   "description", "provenance", "motor", "tool_acceleration"]
matrices = st.lists(st.lists(numbers, max_size=4), max_size=4)
controller_like = st.fixed_dictionaries(
    {"type": st.one_of(st.sampled_from(["pid", "tf", "ss", "two_sensor"]), json_values)},
    optional={key: st.one_of(numbers, matrices, st.lists(numbers, max_size=5), json_values)
              for key in CONTROLLER_KEYS[1:]})


def json_text(value) -> str:
    try:
        return json.dumps(value)
    except (ValueError, UnicodeEncodeError):
        return repr(value)


controller_files = st.one_of(
    controller_like.map(json_text),
    json_values.map(json_text),
    st.text(max_size=200),                              # not JSON at all
    controller_like.map(json_text).map(lambda t: t[: len(t) // 2]),   # cut short
    st.builds(lambda k, a, b: f'{{"type": "pid", "{k}": {a}, "{k}": {b}, "Ki": 97.7, "Kd": 2.37, '
                              f'"Tf": 0.0042, "Kp": 22.9}}', st.sampled_from(CONTROLLER_KEYS),
              st.sampled_from(["1", "\"oops\"", "null"]), st.sampled_from(["2", "[]"])))


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    return path


@fuzz(PARSER_EXAMPLES)
@given(text=controller_files)
def test_the_controller_loader_gives_a_controller_or_one_line(text):
    with tempfile.TemporaryDirectory() as folder, alarm(10):
        path = write(Path(folder), "c.json", text)
        try:
            controller = load(path)
        except ControllerError as exc:
            assert "\n" not in str(exc) and str(exc), repr(str(exc))
        else:   # a result is a usable controller
            assert controller.order >= 0
            assert all(math.isfinite(x) for x in controller.realization()[0].ravel())


@fuzz(PARSER_EXAMPLES // 4)
@given(spec=json_values)
def test_from_dict_gives_a_controller_or_one_line(spec):
    with alarm(10):
        try:
            from_dict(spec)
        except ControllerError as exc:
            assert "\n" not in str(exc) and str(exc)


# --- Study files ---------------------------------------------------------------------------

STUDY_KEYS = list(Study.model_fields)
toml_scalars = st.one_of(st.booleans(), st.integers(min_value=-(2**63), max_value=2**63 - 1),
                         st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20))
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(min_size=1, max_size=8), inner, max_size=3)),
    max_leaves=5)
good_values = {
    "name": st.sampled_from(["fz", "a.b", "x-1", "", "../up", "a/b", "ü"]),
    "target": st.sampled_from(["c1", "c2", "both", "C2", ""]),
    "structure": st.sampled_from(["pid", "pid+notch", "pid+acc", "lqg", "pid+bogus", "", "tf"]),
    "sampler": st.sampled_from(["cmaes", "tpe", "random", "nsga2", "gp", "x"]),
    "seed": st.one_of(st.integers(min_value=-5, max_value=2**40), st.sampled_from([10**23])),
    "n_trials": st.integers(min_value=-2, max_value=10**12),
    "budget": st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-1, 10)),
    "storage": st.sampled_from(["sqlite:///fz.db", "sqlite:///file:m?mode=memory&uri=true",
                                "postgresql://nobody@127.0.0.1:1/x", "nonsense", "",
                                "sqlite:////proc/fz.db", "sqlite:///../fz.db"]),
    "space": st.dictionaries(st.sampled_from(["Kp", "Ki", "Kd", "Tf", "notch_hz", "x"]),
                             st.one_of(st.lists(numbers, max_size=3), toml_values), max_size=4),
    "enqueue": st.lists(st.sampled_from([str(REFERENCE), "missing.json", "", "/dev/zero", "."]),
                        max_size=2),
    "objectives": st.lists(st.sampled_from(["V", "V_C2", "V_nom", "e1", "bogus"]), max_size=3),
    "cluster": st.sampled_from(["tcp://127.0.0.1:1", "nonsense", "tcp://"]),
}
studies = st.fixed_dictionaries(
    {"name": good_values["name"]},
    optional={key: st.one_of(good_values.get(key, toml_scalars), toml_scalars) for key in STUDY_KEYS
              if key != "name"} | {"n_jobs": toml_values})
study_texts = st.one_of(studies.map(lambda s: _toml(s)), st.text(max_size=200),
                        studies.map(lambda s: _toml(s)[:40]))


def _toml(study: dict) -> str:
    try:
        return study_file_text(study)
    except (InputError, TypeError, ValueError):   # not writable as TOML: as text, probably bad
        return "\n".join(f"{key} = {json_text(value)}" for key, value in study.items())


@fuzz(PARSER_EXAMPLES)
@given(text=study_texts)
def test_the_study_loader_gives_a_study_or_one_line(text):
    with tempfile.TemporaryDirectory() as folder, alarm(20):
        path = write(Path(folder), "s.toml", text)
        before = sorted(os.listdir(folder))
        try:
            loaded = load_study_file(path)
        except InputError as exc:
            assert "\n" not in str(exc) and str(exc)
            assert sorted(os.listdir(folder)) == before   # nothing written on a refused input
        else:
            assert loaded.study.name


# --- The command line, in-process, up to its validation ------------------------------------

COMMANDS = ["run", "show", "export", "evaluate", "compare", "report", "dashboard", "refine", "bench"]
OPTIONS = ["--n-trials", "--timeout", "--jobs", "--budget", "--workers", "--cluster", "--port",
           "--out", "--format", "--c-form", "--json", "--role", "--host", "--help", "-h"]
tokens = st.one_of(st.sampled_from(OPTIONS), st.sampled_from(["0", "-1", "99999", "1e400", "nan",
                                                               "x", "", "missing.toml", "s.toml",
                                                               "c.json", "--", "\x00", "a\rb"]),
                   st.text(max_size=8))


@fuzz(PARSER_EXAMPLES)
@given(command=st.sampled_from(COMMANDS), args=st.lists(tokens, max_size=5),
       study=study_texts, controller=controller_files)
def test_the_command_line_answers_bad_input_in_one_line(command, args, study, controller):
    with tempfile.TemporaryDirectory() as folder, alarm(30), contextlib.chdir(folder):
        write(Path(folder), "s.toml", study)
        write(Path(folder), "c.json", controller)
        argv = [command, *args]
        if command == "run" and "--help" not in args and "-h" not in args:
            argv.append("--n-trials=-1")   # up to validation only: no search starts
        if command in ("dashboard", "evaluate", "compare", "refine", "report", "bench"):
            argv.append("--bogus-option")  # refused by the parser before anything starts
        code, err = cli_in_process(argv)
        assert "Traceback" not in err, err
        if code != 0:
            assert code == 2 and len(err.strip().splitlines()) == 1, (argv, code, err)


# --- Through evaluate and run, small orders --------------------------------------------------

small_numbers = st.one_of(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False),
                          st.sampled_from([0.0, 1e-9, 22.9, 97.7, 2.37, 0.0042]))
small_controllers = st.one_of(
    st.fixed_dictionaries({"type": st.just("pid"), "Kp": small_numbers, "Ki": small_numbers,
                           "Kd": small_numbers, "Tf": st.floats(0.0, 0.1)}),
    st.fixed_dictionaries({"type": st.just("tf"), "num": st.lists(small_numbers, min_size=3, max_size=3),
                           "den": st.tuples(st.just(1.0), small_numbers, small_numbers).map(list)}),
    st.fixed_dictionaries({"type": st.just("ss"),
                           "A": st.lists(st.lists(st.floats(-2, 2), min_size=2, max_size=2),
                                         min_size=2, max_size=2),
                           "B": st.lists(small_numbers, min_size=2, max_size=2),
                           "C": st.lists(small_numbers, min_size=2, max_size=2), "D": small_numbers}))


@pytest.mark.slow
@fuzz(RUN_EXAMPLES)
@given(spec=small_controllers)
def test_evaluate_gives_a_result_or_one_line(spec):
    """Any small controller, unstable or huge included, is scored (maybe
    infeasible or diverged) or refused in one line."""
    with tempfile.TemporaryDirectory() as folder, alarm(300):
        path = write(Path(folder), "c.json", json.dumps(spec))
        code, err = cli_in_process(["evaluate", str(path), "--json"])
        assert "Traceback" not in err and "Warning" not in err, err
        assert code == 0 or (code == 2 and len(err.strip().splitlines()) == 1), (spec, code, err)


@pytest.mark.slow
@fuzz(RUN_EXAMPLES)
@given(space=st.dictionaries(st.sampled_from(["Kp", "Ki", "Kd", "Tf"]),
                             st.lists(st.floats(min_value=-1e3, max_value=1e4, allow_nan=False),
                                      min_size=0, max_size=3), max_size=4),
       seed=st.integers(min_value=-3, max_value=2**33), sampler=st.sampled_from(["cmaes", "tpe", "random"]),
       enqueue=st.booleans())
def test_run_gives_a_study_or_one_line(space, seed, sampler, enqueue):
    """A tiny pid study (a budget of a few runs) with generated ranges, seed
    and sampler: it runs, or is refused in one line with nothing stored."""
    with tempfile.TemporaryDirectory() as folder, alarm(300):
        study = {"name": "fz", "storage": f"sqlite:///{folder}/fz.db", "results": folder,
                 "structure": "pid", "sampler": sampler, "seed": seed, "budget": 8.0,
                 "n_jobs": 1, "space": space, "enqueue": [str(REFERENCE)] if enqueue else []}
        path = write(Path(folder), "fz.toml", study_file_text(study))
        code, err = cli_in_process(["run", str(path)])
        assert "Traceback" not in err, err
        if code != 0:
            assert code == 2 and len([line for line in err.splitlines()
                                      if "error" in line]) == 1, (study, code, err)
            assert not (Path(folder) / "fz.db").exists() or "storage failed" in err, err
