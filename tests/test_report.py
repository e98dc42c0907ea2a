"""tuner report: figures, tables and the HTML page for a controller file and a study;
margins against python-control and the benchmark's linear stability check; bad input."""

import json
import os
import struct
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import control
import numpy as np
import optuna
import pytest
from conftest import ROOT

import tuner.report as rp
from objectives import benchmark as bm
from objectives import constraints
from objectives import linear_analysis as la
from objectives.controller import from_dict, load
from objectives.evaluate import Evaluator
from objectives.models import NOMINAL

REFERENCE = ROOT / "studies" / "reference_pid.json"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
CONTROLLER_FIGURES = ("time_nom.png", "time_m1.png", "time_m2.png", "controller_bode.png",
                      "loop_gain.png", "plant.png")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def tuner(folder, *args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tuner", *map(str, args)], cwd=folder, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def png_size(path):
    """(width, height) of a PNG file, checking its signature and IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR", f"{path.name} has no IHDR chunk"
    assert data[-8:-4] == b"IEND", f"{path.name} is truncated"
    return struct.unpack(">II", data[16:24])


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.sources = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.sources.append(dict(attrs)["src"])


def page_images(index):
    parser = _Images()
    parser.feed(index.read_text())
    return parser.sources


def check_page(out):
    """Every figure is a real PNG, and the page shows each one by a relative path."""
    figures = sorted(p.name for p in out.glob("*.png"))
    for name in figures:
        width, height = png_size(out / name)
        assert width >= 800 and height >= 300, (name, width, height)
        assert (out / name).stat().st_size > 20_000, name   # drawn, not blank
    sources = page_images(out / "index.html")
    assert sorted(sources) == figures and len(set(sources)) == len(sources)
    assert all("/" not in s and not s.startswith("data:") for s in sources)
    return figures


# --- Controller file -------------------------------------------------------------


@pytest.fixture(scope="module")
def reference_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference") / "report"
    done = tuner(ROOT, "report", REFERENCE, "--out", out)
    assert done.returncode == 0, done.stderr
    return out, done


def test_reference_report_writes_every_figure_and_the_page(reference_report):
    out, done = reference_report
    figures = check_page(out)
    assert figures == sorted(CONTROLLER_FIGURES)
    printed = done.stdout.split()
    assert printed == [str(out / n) for n in CONTROLLER_FIGURES] + [str(out / "tables.md"),
                                                                    str(out / "index.html")]
    # The time responses are 13 x 9 in at 100 dpi.
    assert png_size(out / "time_nom.png") == (1300, 900)


def test_reference_tables_hold_the_test_vector(reference_report, reference):
    out, _ = reference_report
    text = (out / "tables.md").read_text()
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in text.splitlines() if line.startswith("| ")}
    for i, name in enumerate(bm.MEASURE_NAMES):
        unit, weight, *values = rows[name]
        assert unit == bm.MEASURE_UNITS[name] and float(weight) == bm.WEIGHTS[i]
        for value, set_name in zip(values, ("nom", "M1", "M2")):
            assert float(value) == pytest.approx(reference[set_name][i], abs=6e-4), (name, set_name)
    cost = next(line for line in text.splitlines() if line.startswith("| 77.68"))
    assert [c.strip() for c in cost.split("|")[1:-1]] == ["77.68", "80.82", "79.97", "151.42", "yes"]
    # The worst models of the figures are those of the largest run cost; margins are listed.
    assert "| worst of M1 | M1[5] | C2 | 80.21 |" in text
    assert "| C1 = C2 | k1_low = 16.7 | 2.851 | 9.1 |" in text
    assert "| C1 = C2 | k1_high = 100 | 2.780 | 8.9 |" in text
    html = (out / "index.html").read_text()
    assert "<table>" in html and "151.42" in html and "M1[5]" in html


def test_two_controllers_are_overlaid_and_get_a_loop_figure_each(tmp_path):
    c1 = tmp_path / "c1.json"
    c1.write_text('{"type": "pid", "Kp": 28.7, "Ki": 157.4, "Kd": 2.33, "Tf": 0.00427, '
                  '"name": "tuned PID"}')
    report = rp.report_controller_files(REFERENCE, c1, tmp_path / "out")
    out = tmp_path / "out"
    figures = check_page(out)
    assert figures == sorted(["time_nom.png", "time_m1.png", "time_m2.png", "controller_bode.png",
                              "loop_gain_c1.png", "loop_gain_c2.png", "plant.png"])
    assert set(report.margins) == {(r, s) for r in ("C1", "C2") for s in ("low", "high")}
    text = (out / "tables.md").read_text()
    assert "Mnom (C1)" in text and "C1 = tuned PID" in text and "C2 = reference PID" in text


# --- Margins -----------------------------------------------------------------------


@pytest.mark.parametrize("k", [600.0, 1000.0])
def test_margins_agree_with_python_control_on_a_known_loop(k):
    # A discrete integrator behind a one-sample delay: L = k Ts / (z (z - 1)).
    Ts = bm.SAMPLE_TIME
    L = control.tf([k * Ts], [1.0, -1.0, 0.0], Ts)
    gm, pm, sm, wpc, wgc, _ = control.stability_margins(L, method="poly")
    m = la.margins(L)
    assert m.gain == pytest.approx(gm, rel=1e-8)
    assert m.phase_deg == pytest.approx(pm, rel=1e-8)
    assert 2 * np.pi * m.gain_hz == pytest.approx(wpc, rel=1e-8)
    assert 2 * np.pi * m.phase_hz == pytest.approx(wgc, rel=1e-8)
    assert m.ms == pytest.approx(1 / sm, rel=1e-5)
    assert m.delay_s == pytest.approx(np.radians(pm) / wgc, rel=1e-8)
    # Known: the loop is stable for gains below k Ts = 1 ... i.e. GM = 1 / (k Ts).
    assert m.gain == pytest.approx(1 / (k * Ts), rel=1e-8)
    # The delay margin separates the stable whole extra delays from the unstable ones.
    def radius(n):
        delayed = L * control.tf([1.0], [1.0] + [0.0] * n, Ts) if n else L
        return max(abs(control.feedback(delayed, 1).poles()))
    n = int(np.floor(m.delay_samples))
    assert radius(n) < 1 < radius(n + 1)


@pytest.mark.parametrize("slope", ["low", "high"])
def test_loop_margins_agree_with_the_benchmark_stability_check(slope):
    """The loop gain's margins predict the spectral radius of the repo's own closed loop."""
    controller = load(REFERENCE)
    m = la.margins(la.loop_gain(NOMINAL.parameter_vector, controller, slope))
    radius = lambda **kw: constraints.spectral_radius(NOMINAL.parameters, controller, slope, **kw)
    assert radius(gain=0.99 * m.gain) < 1 < radius(gain=1.01 * m.gain)
    extra = int(np.floor(m.delay_samples))
    assert 2 < extra < m.delay_samples < extra + 1
    assert radius(delay_samples=1 + extra) < 1 < radius(delay_samples=2 + extra)


def test_controller_system_is_the_transfer_function():
    # The report's controller (its own state space) equals the file's z^-1 transfer function.
    for spec in ({"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042},
                 {"type": "tf", "num": [3.0, -2.9], "den": [1.0, -0.5, 0.06]},
                 {"type": "tf", "num": [4.0], "den": [1.0]}):
        c = from_dict(spec)
        num, den = c.transfer_function()
        size = max(len(num), len(den))
        tf = control.tf(np.pad(num, (0, size - len(num))), np.pad(den, (0, size - len(den))),
                        bm.SAMPLE_TIME)
        f = la.frequency_grid_hz(0.1, points=50)
        got = la.frequency_response(la.controller_system(c), f)
        want = la.frequency_response(tf, f)
        np.testing.assert_allclose(got.magnitude, want.magnitude, rtol=1e-9)
        np.testing.assert_allclose(got.phase_deg, want.phase_deg, atol=1e-7)


# --- Study -------------------------------------------------------------------------


def write_study(folder, name="tiny", n_trials=4):
    path = folder / f"{name}.toml"
    path.write_text(
        f'name = "{name}"\nstorage = "sqlite:///{folder}/{name}.db"\ntarget = "c2"\n'
        f'structure = "pid"\nsampler = "tpe"\nseed = 3\nn_trials = {n_trials}\nn_jobs = 1\n'
        f'enqueue = ["{REFERENCE}"]\n'
        "[space]\nKp = [5.0, 100.0]\nKi = [5.0, 1000.0]\nKd = [0.3, 10.0]\nTf = [0.001, 0.02]\n")
    return path


def test_study_report(tmp_path, capsys, monkeypatch):
    study_file = write_study(tmp_path)
    ran = tuner(tmp_path, "run", study_file)
    assert ran.returncode == 0, ran.stderr
    monkeypatch.chdir(tmp_path)
    from tuner.cli import main

    assert main(["report", str(study_file)]) == 0           # default folder
    printed = capsys.readouterr().out.split()
    out = tmp_path / "results" / "tiny" / "report"
    figures = check_page(out)
    assert set(figures) >= set(CONTROLLER_FIGURES) | {"history.png", "pareto.png"}
    # The study file's results folder (results/ beside it), printed in full.
    assert printed[-2:] == [str(out.resolve() / "tables.md"), str(out.resolve() / "index.html")]
    assert sorted(Path(p).name for p in printed if p.endswith(".png")) == figures
    html = (out / "index.html").read_text()
    # Importances are shown, or the page says why Optuna could not compute them.
    assert ("importance.png" in figures) != ("parameter importances of tiny:" in html.lower())
    text = (out / "tables.md").read_text()
    stored = optuna.load_study(study_name="tiny", storage=f"sqlite:///{tmp_path}/tiny.db")
    complete = len(stored.get_trials(states=(optuna.trial.TrialState.COMPLETE,)))
    # Counted in the database, the same as Optuna's trials say.
    counts = [(label, len(stored.get_trials(states=(state,)))) for label, state in (
        ("complete", optuna.trial.TrialState.COMPLETE), ("failed", optuna.trial.TrialState.FAIL),
        ("running", optuna.trial.TrialState.RUNNING), ("pruned", optuna.trial.TrialState.PRUNED))]
    assert f"| tiny | C2 | pid | tpe | V_C2 | {', '.join(f'{n} {k}' for k, n in counts)} |" in text
    assert complete == counts[0][1]
    assert "Pareto set of tiny over V_nom, V1, V2" in text


# --- Bad input ---------------------------------------------------------------------


def cli(capsys, *args):
    """``python -m tuner ARGS`` in this process: (exit code, stderr lines)."""
    from tuner.cli import main

    code = main([str(a) for a in args])
    return code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize("content, problem", [
    (None, "cannot read the file"),
    ("{not json", "not valid JSON"),
    ('{"type": "pid", "Kp": 1}', "missing keys"),
])
def test_bad_controller_file_exits_2_with_one_line(tmp_path, capsys, content, problem):
    path = tmp_path / "c.json"
    if content is not None:
        path.write_text(content)
    code, lines = cli(capsys, "report", path, "--out", tmp_path / "out")
    assert code == 2
    assert len(lines) == 1 and str(path) in lines[0] and problem in lines[0], lines
    assert not (tmp_path / "out").exists()


def test_bad_input_through_the_command_line(tmp_path):
    done = tuner(tmp_path, "report", tmp_path / "missing.json", "--c1", REFERENCE)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.strip().splitlines() == [
        f"python -m tuner report: error: {tmp_path / 'missing.json'}: cannot read the file "
        "(No such file or directory)"]
    assert not (tmp_path / "results").exists()


def test_bad_study_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, lines = cli(capsys, "report", tmp_path / "nope.toml")
    assert code == 2 and len(lines) == 1 and str(tmp_path / "nope.toml") in lines[0]
    study_file = write_study(tmp_path)                     # never run: no storage
    code, lines = cli(capsys, "report", study_file)
    assert code == 2 and len(lines) == 1
    assert str(study_file) in lines[0] and "does not exist" in lines[0]
    code, lines = cli(capsys, "report", study_file, "--c1", REFERENCE)
    assert code == 2 and len(lines) == 1 and "--c1" in lines[0]
    assert not (tmp_path / "results").exists()
    # An output folder that cannot be made (a file is in the way).
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, lines = cli(capsys, "report", REFERENCE, "--out", blocker / "sub")
    assert code == 2 and len(lines) == 1
    assert str(blocker / "sub") in lines[0] and "cannot write" in lines[0]


def test_parameter_importances_from_feasible_trials_only(tmp_path):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study()
    distributions = {"Kp": optuna.distributions.FloatDistribution(1.0, 100.0, log=True),
                     "Ki": optuna.distributions.FloatDistribution(1.0, 1000.0, log=True)}
    rng = np.random.default_rng(0)
    for i in range(40):
        params = {"Kp": float(np.exp(rng.uniform(0, np.log(100)))),
                  "Ki": float(np.exp(rng.uniform(0, np.log(1000))))}
        feasible = i % 4 != 0
        # Among feasible trials only Kp matters; the infeasible ones follow Ki.
        value = (params["Kp"] - 30.0) ** 2 if feasible else 1e3 / params["Ki"]
        study.add_trial(optuna.trial.create_trial(
            params=params, distributions=distributions, values=[value],
            user_attrs={"feasible": feasible}))
    values, problem = rp.importances(study)
    assert problem is None
    (importance,) = values.values()
    assert importance["Kp"] > 0.8 > importance["Ki"]
    path = rp.importance_figure(values, "importances", tmp_path / "importance.png")
    assert png_size(path)[0] >= 800

    too_few = optuna.create_study()
    too_few.add_trial(optuna.trial.create_trial(
        params={"Kp": 2.0}, distributions={"Kp": distributions["Kp"]}, values=[1.0],
        user_attrs={"feasible": True}))
    assert rp.importances(too_few) == (
        {}, "Optuna cannot compute parameter importances from 1 feasible complete trial "
            "(it needs at least 2)")


# --- compare -----------------------------------------------------------------------


def test_compare_puts_designs_side_by_side(tmp_path, reference):
    tuned = tmp_path / "tuned.json"
    tuned.write_text('{"type": "pid", "Kp": 28.7, "Ki": 157.4, "Kd": 2.33, "Tf": 0.00427, '
                     '"name": "tuned PID"}')
    out = tmp_path / "cmp"
    done = tuner(ROOT, "compare", REFERENCE, tuned, "--out", out)
    assert done.returncode == 0, done.stderr
    figures = check_page(out)
    assert figures == sorted(["compare_time_nom.png", "compare_time_M1.png", "compare_time_M2.png",
                              "compare_controller_bode.png", "compare_loop_gain.png"])
    text = (out / "tables.md").read_text()
    rows = {}   # the first row of each label: Table II's for a design, Mnom's for a measure
    for line in text.splitlines():
        if line.startswith("| "):
            rows.setdefault(line.split("|")[1].strip(), [c.strip() for c in line.split("|")[2:-1]])
    # Table II: the reference PID's row holds the test vector; the other design its own V.
    reference_row = rows["reference PID (BENCHMARK.md test vector)"]
    V_C2 = reference["V1"] + bm.BETA_2 * reference["V2"]
    assert reference_row[2:7] == ["77.68", "80.82", "79.97", "151.42", f"{V_C2:.2f}"]
    tuned_V = Evaluator().evaluate(load(tuned)).V
    assert rows["tuned PID"][5] == f"{tuned_V:.2f}"
    # Table I side by side: one column per design.
    assert len(rows["e1"]) == 1 + 2
    # stdout: a V line per design, then the files written
    printed = done.stdout.splitlines()
    assert printed[0].startswith("reference PID (BENCHMARK.md test vector): V 151.42")
    assert printed[1].startswith(f"tuned PID: V {tuned_V:.2f}")
    assert all(Path(line).exists() for line in printed[2:]) and len(printed) > 2


def test_compare_needs_two_designs(tmp_path):
    done = tuner(ROOT, "compare", REFERENCE)
    assert done.returncode == 2 and "at least two controller files" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.slow
@pytest.mark.parametrize("design", [{"type": "pid", "Kp": 1e50, "Ki": 1e49, "Kd": 1e48, "Tf": 0.001},
                                    {"type": "tf", "num": [1e50, -1e50, 3e49], "den": [1, -1.5, 0.56]}])
def test_report_of_an_extreme_design_that_evaluate_scores(tmp_path, design):
    # Kp = 1e308 or entries of 1e300 crashed the report; finite designs up to
    # the controller file's magnitude limit (1e50) are reported like any other.
    path = tmp_path / "extreme.json"
    path.write_text(__import__("json").dumps(design))
    done = tuner(tmp_path, "report", path, "--out", tmp_path / "report", timeout=600)
    assert done.returncode == 0, done.stderr
    for name in CONTROLLER_FIGURES:
        png_size(tmp_path / "report" / name)
    assert "feasible" in (tmp_path / "report" / "tables.md").read_text()


def test_compare_shows_a_files_provenance(tmp_path):
    spec = json.loads(Path(REFERENCE).read_text())
    spec["name"] = "tagged PID"
    spec["provenance"] = {"structure": "pid+notch", "space": {},
                          "parameters": {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}}
    tagged = tmp_path / "tagged.json"
    tagged.write_text(json.dumps(spec))
    done = tuner(ROOT, "compare", REFERENCE, tagged, "--out", tmp_path / "cmp")
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[1].startswith("tagged PID (pid+notch): V 151.42")
    text = (tmp_path / "cmp" / "tables.md").read_text()
    assert "| tagged PID | pid+notch (as pid) |" in text
    assert "| tagged PID | structure pid+notch: Kp = 22.9, Ki = 97.7, Kd = 2.37, Tf = 0.0042 |" in text
