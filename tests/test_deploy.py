"""Deployable forms (tuner.forms, tuner.deploy), the C code (tuner.ccode) and
provenance (tuner.provenance), on the committed designs."""

import csv
import ctypes
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest

from objectives.controller import ControllerError, from_dict, load, provenance_of
from objectives.evaluate import Evaluator
from tuner import ccode, deploy, forms
from tuner.cli import main
from tuner.provenance import mismatch

optuna.logging.set_verbosity(optuna.logging.WARNING)

ROOT = Path(__file__).resolve().parents[1]
DESIGNS = ROOT / "results" / "designs"
PID = ROOT / "studies" / "reference_pid.json"


def design_file(name: str) -> Path:
    return DESIGNS / name / "controller.json"


@pytest.fixture(scope="module")
def evaluator():
    return Evaluator()


def parts(controller):
    return getattr(controller, "parts", None) or {controller.sensors[0]: controller}


@pytest.mark.parametrize("name", ["reference_pid", "c2_best", "acc_cascade"])
def test_sections_have_the_response_of_the_state_space(name):
    for part in parts(load(design_file(name))).values():
        sos = forms.sos_of(part)
        assert sos.shape[1] == 6 and np.all(sos[:, 3] == 1.0)
        cascade = forms.form_controller("sos", {"sos": sos.tolist()})
        for z in np.exp(1j * np.geomspace(1e-3, 3.0, 9)):
            assert abs(forms.response(cascade, z) - forms.response(part, z)) \
                <= 1e-9 * abs(forms.response(part, z))
        integrators = np.sum(np.abs(forms.poles(part) - 1.0) < 1e-9)
        # an integrator has a first-order section of its own: -1 exact in float32
        assert np.sum((sos[:, 4] == -1.0) & (sos[:, 5] == 0.0)) == integrators


def test_c2_best_tf_form_fails_and_the_export_says_to_use_sos(evaluator, tmp_path):
    """The known bad case: the order-9 transfer function's denominator, rounded,
    moves the integrator outside the unit circle (on this design only just, but
    V moves by 0.3 %, and in float32 a run diverges); the sections and the state
    space reproduce V."""
    design = {"C2": load(design_file("c2_best"))}
    files, checks = deploy.write_forms("c2_best", design, tmp_path, evaluator)
    verdict = {c.form: c for c in checks}
    assert verdict["sos"].passed and verdict["ss"].passed
    assert verdict["ss"].V64 == verdict["ss"].V   # the same matrices, read back
    assert abs(verdict["sos"].V64 / verdict["sos"].V - 1) < deploy.FLOAT64_RTOL
    tf = verdict["tf"]
    assert not tf.passed64 and not tf.passed and tf.radius64 > 1.0
    assert abs(tf.V64 / tf.V - 1) > 1e-3 and tf.V32 is None
    warnings = [line for line in deploy.verdict_lines(checks) if line.startswith("WARNING")]
    assert warnings == [f"WARNING: C2 tf form {tf.verdict()} against V 135.2734; use the sos form"]
    assert deploy.verdicts_in(tmp_path) == deploy.verdict_lines(checks)
    table = (tmp_path / deploy.TABLE_FILE).read_text()
    assert f"**{warnings[0]}**" in table and "DC gain: inf" in table
    assert "| sos | 135.2734 |" in table and "- zeros: 0.995428+0.00269639j" in table
    with (tmp_path / deploy.PARTS_FILE).open() as file:
        (row,) = csv.DictReader(file)
    assert row["part"] == "C2" and row["order"] == "9" and row["dc_gain"] == "inf"
    assert len(row["poles"].split()) == 9 and len(row["zeros"].split()) == 9
    document = json.loads((tmp_path / deploy.FORMS_FILE).read_text())
    assert document["checks"]["C2 ss"] == "passes" and document["checks"]["C2 tf"].startswith("FAILS")


def test_every_form_of_a_low_order_part_passes(evaluator, tmp_path):
    """acc_cascade's order-3 tool-acceleration part passes in every form (its
    motor part's tf fails, named per part)."""
    design = {"C2": load(design_file("acc_cascade"))}
    _, checks = deploy.write_forms("acc_cascade", design, tmp_path, evaluator)
    acceleration = [c for c in checks if c.part == "C2.tool_acceleration"]
    assert [c.form for c in acceleration] == list(forms.FORMS)
    assert all(c.passed for c in acceleration)
    assert deploy.recommended(checks, "C2.motor") == "sos"
    assert [line.split(" form ")[0] for line in deploy.verdict_lines(checks)] == ["WARNING: C2.motor tf"]
    namespace = {}
    exec((tmp_path / deploy.PYTHON_FILE).read_text(), namespace)
    A, B, C, D = design["C2"].realization()
    assert np.array_equal(namespace["C2"].A, A) and namespace["C2"].ninputs == 2
    assert namespace["C2"].dt == 0.0005
    matlab = (tmp_path / deploy.MATLAB_FILE).read_text()
    assert "C2 = ss([" in matlab and "sos_C2_motor = [" in matlab and "Ts = 0.0005;" in matlab


def compiled(source: Path, tmp_path: Path) -> ctypes.CDLL:
    compiler = shutil.which("cc")
    if compiler is None:
        pytest.skip("no C compiler (cc) on PATH to build the generated controller")
    library = tmp_path / f"{source.stem}.so"
    subprocess.run([compiler, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2",
                    "-ffp-contract=off", "-shared", "-fPIC", "-o", str(library), str(source)],
                   check=True, capture_output=True)
    return ctypes.CDLL(str(library))


def stepped_in_c(library, prefix: str, errors: list[np.ndarray], ctype=ctypes.c_double):
    step = getattr(library, f"{prefix}_step")
    step.restype, step.argtypes = ctype, [ctypes.c_void_p] + [ctype] * len(errors)
    state = ctypes.create_string_buffer(1 << 16)   # larger than any state struct
    getattr(library, f"{prefix}_reset")(state)
    return np.array([step(state, *(float(e[k]) for e in errors)) for k in range(len(errors[0]))])


def stepped_in_python(controller, form: str, errors: list[np.ndarray]) -> np.ndarray:
    u = np.zeros(len(errors[0]))
    for part, e in zip(parts(controller).values(), errors):
        u += (forms.step_sos(forms.sos_of(part), e) if form == "sos"
              else forms.step_ss(part.A, part.B, part.C, part.D, e))
    return u


@pytest.mark.parametrize("path", [PID, design_file("c2_best"), design_file("acc_cascade")],
                         ids=["pid", "c2_best", "acc_cascade"])
@pytest.mark.parametrize("form", ccode.C_FORMS)
def test_c_code_matches_the_form_stepped_in_python(path, form, tmp_path):
    controller = load(path)
    header, source = ccode.write_c(controller, tmp_path, f"ctl_{form}", form, "test")
    library = compiled(source, tmp_path)
    rng = np.random.default_rng(7)   # error signals of the size the loop sees
    errors = [rng.normal(0.0, 1e-3 if s == "motor" else 1.0, 3000) for s in parts(controller)]
    expected = stepped_in_python(controller, form, errors)
    assert np.max(np.abs(stepped_in_c(library, f"ctl_{form}", errors) - expected)) <= 1e-12
    single = stepped_in_c(library, f"ctl_{form}_f", errors, ctypes.c_float)
    assert np.max(np.abs(single - expected)) <= 1e-2 * np.max(np.abs(expected))
    assert "NOT saturated" in header.read_text()


def make_study(tmp_path: Path, trials: list[tuple[dict, dict]]) -> Path:
    """A target-c2 study file whose stored trials hold ``(controller, params)``,
    the first the best."""
    storage = f"sqlite:///{tmp_path / 'deploy.db'}"
    study = optuna.create_study(storage=storage, study_name="deploy")
    study.set_user_attr("definition", {
        "name": "deploy", "target": "c2", "role": "C2", "structure": "pid", "space": {},
        "objectives": ["V_C2"], "directions": ["minimize"]})
    for value, (controller, params) in enumerate(trials):
        distributions = {k: optuna.distributions.FloatDistribution(1e-6, 1e6, log=True)
                         for k in params}
        attrs = {"V_nom": 1.0, "V1": 1.0, "V2": 1.0, "V": 1.0, "V_C2": 1.0 + value,
                 "feasible": True, "violations": [], "n_violations": 0, "controller": controller,
                 "role": "C2", "source": "sampled"}
        study.add_trial(optuna.trial.create_trial(params=params, distributions=distributions,
                                                  values=[1.0 + value], user_attrs=attrs))
    path = tmp_path / "deploy.toml"
    path.write_text(f'name = "deploy"\nstorage = "{storage}"\nresults = "{tmp_path}"\n'
                    'target = "c2"\nstructure = "pid"\nn_trials = 10\n')
    return path


def test_export_format_c_writes_code_that_matches(tmp_path, capsys):
    """python -m tuner export --format c on a study whose best is acc_cascade (two_sensor):
    one C controller with an input per sensor, and the failing tf named on stderr."""
    spec = json.loads(design_file("acc_cascade").read_text())
    study = make_study(tmp_path, [(spec, {})])
    out = tmp_path / "out"
    assert main(["export", str(study), "--out", str(out), "--format", "c"]) == 0
    printed = capsys.readouterr()
    assert str(out / "deploy_c2.h") in printed.out and str(out / "deploy_c2.c") in printed.out
    assert "WARNING: C2.motor tf form FAILS" in printed.err and "use the sos form" in printed.err
    text = (out / "coefficients.txt").read_text()
    assert "# WARNING: do not deploy num_m/den_m: use the sos form" in text
    assert "sos_a = [[" in text
    assert "WARNING" not in (out / "deploy_c2.h").read_text()   # its sections pass
    library = compiled(out / "deploy_c2.c", tmp_path)
    errors = [np.sin(np.arange(2000) * 0.01) * 1e-3, np.cos(np.arange(2000) * 0.003)]
    expected = stepped_in_python(load(out / "best_controller.json"), "sos", errors)
    assert np.max(np.abs(stepped_in_c(library, "deploy_c2", errors) - expected)) <= 1e-12


def test_provenance_is_kept_shown_and_checked(tmp_path, capsys):
    """Export keeps the structure and parameters; evaluate prints them; a file
    whose matrices are not its parameters' gets a one-line warning."""
    params = {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}
    study = make_study(tmp_path, [({"type": "pid", **params}, params)])
    assert main(["export", str(study), "--out", str(tmp_path / "out")]) == 0
    path = tmp_path / "out" / "best_controller.json"
    exported = load(path)
    record = provenance_of(exported)
    assert record.structure == "pid" and record.parameters == params and record.space == {}
    assert mismatch(exported) is None
    capsys.readouterr()
    assert main(["evaluate", str(path)]) == 0
    printed = capsys.readouterr()
    assert printed.out.startswith(f"{path}: structure pid: Kp = 22.9, Ki = 97.7, Kd = 2.37, Tf = 0.0042\n")
    assert "warning" not in printed.err

    changed = json.loads(path.read_text())
    changed["Kp"] = 30.0
    path.write_text(json.dumps(changed))
    assert main(["evaluate", str(path), "--json"]) == 0
    printed = capsys.readouterr()
    json.loads(printed.out)   # stdout: the JSON object only
    warning = [line for line in printed.err.splitlines() if line.startswith("warning")]
    assert warning == [f"warning: {path}: its matrices are not what its provenance (structure pid) "
                       f"realizes: frequency responses differ by {warning[0].split('differ by ')[1]}"]


def test_provenance_of_another_realization_of_the_same_controller_matches():
    """A realization in another form (a refined trial's tf) matches its parameters' response."""
    params = {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}
    num, den = from_dict({"type": "pid", **params}).transfer_function()
    as_tf = from_dict({"type": "tf", "num": num.tolist(), "den": den.tolist(),
                       "provenance": {"structure": "pid", "parameters": params}})
    assert mismatch(as_tf) is None


@pytest.mark.parametrize("value, message", [
    ("pid", "'provenance' must be an object like"),
    ({"structure": "pid", "parameters": {"Kp": "x"}}, "'provenance': parameter 'Kp' must be a number"),
    ({"structure": "pid", "parameters": {}, "extra": 1}, "unknown key 'extra'"),
])
def test_a_bad_provenance_is_one_clear_error(value, message):
    with pytest.raises(ControllerError, match=message):
        from_dict({"type": "pid", "Kp": 1.0, "Ki": 1.0, "Kd": 0.1, "Tf": 0.01, "provenance": value})


def test_every_committed_design_has_a_form_that_passes(tmp_path):
    """The table of docs/deploy.md (bench/deploy_forms.py): every part of every
    committed design (orders 2 to 9, both two_sensor parts) passes in the ss
    form; c2_best's tf fails, and so do the pid's sections in float32."""
    printed = subprocess.run([sys.executable, str(ROOT / "bench" / "deploy_forms.py"),
                              "--out", str(tmp_path)], check=True, capture_output=True,
                             text=True).stdout
    rows = [line.strip("|").split(" | ") for line in printed.splitlines()[2:]]
    verdicts = {(r[0].strip(), r[1], r[3]): r[-1].strip() for r in rows}
    designs = {p.name for p in DESIGNS.iterdir() if p.is_dir()}
    assert {d for d, _, _ in verdicts} == designs
    for design, part, _ in verdicts:
        assert verdicts[design, part, "ss"] == "passes", (design, part)
    assert verdicts["c2_best", "C2", "tf"].startswith("FAILS float64")
    assert verdicts["c2_pid", "C2", "sos"].startswith("FAILS float32")
    assert {part for d, part, _ in verdicts if d == "acc_cascade"} == {"C2.motor", "C2.tool_acceleration"}


def test_a_part_switched_off_is_a_zero_gain_section(evaluator, tmp_path):
    """acc_cascade's start: the reference PID in the motor part, the tool-acceleration
    part at gain 0 (C = 0, D = 0): one section [0 0 0 1 0 0], every form passes."""
    import tomllib

    from tuner.spaces import get_structure

    settings = tomllib.loads((ROOT / "studies" / "acc_cascade.toml").read_text())
    structure = get_structure(settings["structure"])
    space = structure.validate_space(settings.get("space"))
    start = structure.controller(structure.params_of(load(PID), space), space)
    off = start.parts["tool_acceleration"]
    assert off.silent and off.order > 0
    assert forms.sos_of(off).tolist() == [[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]]
    assert forms.dc_gain(off) == 0.0 and forms.zeros(off).size == 0
    _, checks = deploy.write_forms("start", {"C2": start}, tmp_path, evaluator)
    assert all(c.passed for c in checks if c.part == "C2.tool_acceleration")


def test_c_code_in_a_failing_form_says_so(tmp_path):
    """c2_pid's sections fail in float32: its C code in sections says so in both files."""
    params = json.loads(design_file("c2_pid").read_text())
    study = make_study(tmp_path, [(params, {})])
    assert main(["export", str(study), "--out", str(tmp_path / "out"), "--format", "c"]) == 0
    header = (tmp_path / "out" / "deploy_c2.h").read_text()
    assert "WARNING: C2 sos form FAILS float32" in header.splitlines()[0]


@pytest.mark.parametrize("form", ccode.C_FORMS)
def test_c_code_of_a_pure_gain(form, tmp_path):
    """An order-0 controller (no state) compiles warning-free and is its gain."""
    gain = from_dict({"type": "tf", "num": [2.5], "den": [1.0]})
    _, source = ccode.write_c(gain, tmp_path, "gain", form)
    e = np.linspace(-1.0, 1.0, 11)
    assert np.array_equal(stepped_in_c(compiled(source, tmp_path), "gain", [e]), 2.5 * e)
