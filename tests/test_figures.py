"""The figures show what the numbers say (issue 20, item 5): both gain margins of a
conditionally stable loop, the history of every trial with the stopped ones at their
bounds, the stopped trials' bounds in the dashboard, compare's time figure with the
windows and disturbances, Pareto axes that hold every point, and compare's V summary.

Checked on the figures' data (axes, artists, legend texts), not on pixels. The
studies are real runs of ``python -m tuner run`` (a few seconds each).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import threading
import urllib.request
import wsgiref.simple_server
from pathlib import Path

import numpy as np
import optuna
import pytest
from conftest import ROOT
from matplotlib.collections import PathCollection
from optuna.trial import TrialState
from test_dashboard import _chromium, _render

import tuner.report as rp
from objectives import benchmark as bm
from objectives import constraints
from objectives import linear_analysis as la
from objectives.controller import load
from objectives.disturbances import disturbances
from objectives.models import NOMINAL
from tuner.compare import draw_time_overlay, evaluate_designs, summary_line
from tuner.dashboard import dashboard_app

REFERENCE = ROOT / "studies" / "reference_pid.json"
# c2_best's design of 2026-12-15 (trial 15,549), the case the figures' margin
# issue was about; results/designs/c2_best/ holds a later one.
C2_BEST = ROOT / "tests" / "data" / "c2_best_2026-12-15.json"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}

STUDY = """name = "{name}"
storage = "sqlite:///{folder}/{name}.db"
target = "c2"
structure = "pid"
sampler = "{sampler}"
seed = 1
n_trials = {n_trials}
n_jobs = 1
early_stopping = {early_stopping}
enqueue = ["{reference}"]
[space]
Kp = [5.0, 100.0]
Ki = [5.0, 1000.0]
Kd = [0.3, 10.0]
Tf = [0.001, 0.02]
"""


def run_study(folder: Path, name: str, sampler: str, n_trials: int,
              early_stopping: bool) -> optuna.Study:
    """``python -m tuner run`` of a small pid study; the stored study."""
    path = folder / f"{name}.toml"
    path.write_text(STUDY.format(name=name, folder=folder.as_posix(), sampler=sampler,
                                 n_trials=n_trials, early_stopping=str(early_stopping).lower(),
                                 reference=REFERENCE.as_posix()))
    done = subprocess.run([sys.executable, "-m", "tuner", "run", str(path)], cwd=folder, env=ENV,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return optuna.load_study(study_name=name, storage=f"sqlite:///{folder.as_posix()}/{name}.db")


@pytest.fixture(scope="module")
def stopped_study(tmp_path_factory):
    """40 CMA-ES trials with early stopping: most are stopped at a bound."""
    study = run_study(tmp_path_factory.mktemp("stopped"), "stopped", "cmaes", 40, True)
    states = [t.state for t in study.get_trials(deepcopy=False)]
    assert states.count(TrialState.PRUNED) >= 10 and TrialState.COMPLETE in states
    return study


# --- Loop gain: both gain margins ---------------------------------------------------


def test_c2_best_is_conditionally_stable_with_both_margins_in_the_legend():
    controller = load(C2_BEST)
    analysis = la.analyze_loop(NOMINAL, controller, "low")
    m = analysis.margins
    # The numbers: lower GM 0.476 (the legend said only "GM -6.4 dB").
    assert m.lower_gain == pytest.approx(0.4763, abs=5e-4)
    assert m.upper_gain == pytest.approx(2.633, abs=5e-3)
    assert m.lower_gain < 1 < m.upper_gain
    # The benchmark's own linear closed loop is stable just inside both margins and
    # unstable just outside them.
    radius = lambda gain: constraints.spectral_radius(NOMINAL.parameters, controller, "low",
                                                      gain=gain)
    assert radius(0.98 * m.lower_gain) > 1 > radius(1.02 * m.lower_gain)
    assert radius(0.98 * m.upper_gain) < 1 < radius(1.02 * m.upper_gain)
    assert analysis.conditionally_stable
    label = rp.margin_label(analysis, la.K1_VALUES["low"])
    assert "conditionally stable" in label
    assert "GM lower 0.476 (-6.4 dB) at 26.4 Hz, upper 2.63 (+8.4 dB)" in label


def test_a_loop_without_a_lower_margin_is_plainly_stable():
    # A discrete integrator behind a one-sample delay: one crossing, GM = 1 / (k Ts).
    import control

    k = 600.0
    L = control.tf([k * bm.SAMPLE_TIME], [1.0, -1.0, 0.0], bm.SAMPLE_TIME)
    m = la.margins(L)
    assert np.isnan(m.lower_gain)
    assert m.upper_gain == pytest.approx(1 / (k * bm.SAMPLE_TIME), rel=1e-8)
    assert rp.gain_margins_text(m, at=False) == f"GM lower none, upper {m.upper_gain:.3g} " \
                                                f"({20 * np.log10(m.upper_gain):+.1f} dB)"


# --- History over every trial --------------------------------------------------------


def test_history_frame_holds_every_trial_with_the_stopped_ones_at_their_bounds(stopped_study):
    frame = rp.history_frame(stopped_study)
    trials = stopped_study.get_trials(deepcopy=False)
    assert frame["number"].tolist() == [t.number for t in trials]
    for t, (_, row) in zip(trials, frame.iterrows()):
        if t.state == TrialState.COMPLETE:
            assert row["kind"] == "complete" and row["value_V_C2"] == t.values[0]
        elif t.intermediate_values:
            assert row["kind"] == "stopped"
            assert row["value_V_C2"] == t.intermediate_values[max(t.intermediate_values)]
        else:
            assert row["kind"] == "diverged" and np.isnan(row["value_V_C2"])
    assert np.all(np.diff(frame["elapsed_s"].to_numpy()) > -1.0)   # in completion order, roughly


def test_history_figure_draws_every_trial_and_the_best_to_the_last(stopped_study):
    fig = rp.draw_history(stopped_study, "history")
    ax = fig.axes[0]                                  # against trial number
    drawn = {}
    for collection in ax.collections:
        if isinstance(collection, PathCollection):
            drawn[collection.get_label()] = collection.get_offsets()[:, 0]
    frame = rp.history_frame(stopped_study)
    stopped = frame[frame["kind"] == "stopped"]["number"].to_numpy(float)
    shown = np.concatenate([v for k, v in drawn.items() if k.startswith("stopped early")])
    assert sorted(shown) == sorted(stopped)
    numbers = np.concatenate([v for k, v in drawn.items() if k != "enqueued start"])
    assert sorted(numbers) == sorted(frame["number"].to_numpy(float))
    assert "stopped early (lower bound)" in [t.get_text() for t in ax.get_legend().get_texts()]
    best = next(line for line in ax.lines if line.get_label() == "best feasible so far")
    assert best.get_xdata()[-1] == frame["number"].max()    # not the last complete trial
    complete = frame[(frame["kind"] == "complete") & frame["feasible"]]
    assert best.get_ydata()[-1] == complete["value_V_C2"].min()


# --- The bounds in the dashboard -----------------------------------------------------


@contextlib.contextmanager
def served(study: optuna.Study):
    """``python -m tuner dashboard``'s app on the study's storage; its base address."""
    server = wsgiref.simple_server.make_server(
        "127.0.0.1", 0, dashboard_app(study._storage._backend.url))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_port}"
    finally:
        server.shutdown()
        server.server_close()


def test_dashboard_api_gives_each_stopped_trial_its_bound(stopped_study):
    with served(stopped_study) as base:
        with urllib.request.urlopen(f"{base}/api/studies/{stopped_study._study_id}",
                                    timeout=60) as response:
            body = json.load(response)
    assert body["has_intermediate_values"]
    api = {t["number"]: t for t in body["trials"]}
    stored = [t for t in stopped_study.get_trials(deepcopy=False) if t.intermediate_values]
    assert stored
    for trial in stored:
        (step, bound), = trial.intermediate_values.items()   # one row per stopped trial
        assert api[trial.number]["intermediate_values"] == [{"step": step, "value": bound}]
        # The dashboard plots a pruned trial only with a value: its bound.
        assert api[trial.number]["state"] == "Pruned"
        assert api[trial.number]["values"] == [bound]
        assert trial.values is None                          # the stored trial has no V


@pytest.mark.skipif(_chromium() is None,
                    reason="no Chromium (.ci/run installs Debian's chromium; apt install chromium)")
def test_rendered_intermediate_value_plot_draws_the_stopped_trials(stopped_study):
    """optuna-dashboard's plot draws a pruned trial only with a value: plain
    optuna-dashboard draws none of these, ``python -m tuner dashboard`` each."""
    with served(stopped_study) as base:
        page = _render(f"{base}/dashboard/studies/{stopped_study._study_id}")
    assert "Intermediate values" in page
    drawn = {int(n) for n in re.findall(r'class="legendtext"[^>]*>trial #(\d+)', page)}
    assert drawn == {t.number for t in stopped_study.get_trials(deepcopy=False)
                     if t.intermediate_values}


# --- Pareto axes ---------------------------------------------------------------------


def test_pareto_axes_hold_every_point(tmp_path):
    study = run_study(tmp_path, "spread", "tpe", 12, False)
    fig = rp.draw_pareto(study, "pareto")
    assert fig is not None
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        for collection in ax.collections:
            points = collection.get_offsets()
            assert len(points)
            assert np.all((x0 < points[:, 0]) & (points[:, 0] < x1)), ax.get_xlabel()
            assert np.all((y0 < points[:, 1]) & (points[:, 1] < y1)), ax.get_ylabel()


def test_padded_limits_keep_an_outlier():
    values = np.array([1.0] * 20 + [2.0] * 5 + [100.0])
    low, high = rp.padded_limits(values)
    assert low < 1.0 and high > 100.0 and high - 100.0 == pytest.approx(0.06 * 99.0)
    assert rp.padded_limits(np.array([np.nan])) == (0.0, 1.0)


# --- compare: the time figure and the V summary ----------------------------------------


@pytest.fixture(scope="module")
def designs():
    paths = [REFERENCE, C2_BEST]
    return evaluate_designs(paths, [load(p) for p in paths])


def test_compare_time_figure_has_windows_disturbances_and_distinct_torques(designs):
    fig = draw_time_overlay(designs, "nom")
    ax_z, ax_u, ax_d = fig.axes
    # W1..W8 shaded and named above the tool position.
    labels = [t.get_text() for t in ax_z.texts]
    assert labels == [f"W{i + 1}" for i in range(len(bm.WINDOW_STARTS))]
    assert len(ax_z.patches) == len(ax_u.patches) == len(bm.WINDOW_STARTS)
    # The disturbance panel: the benchmark's tool and motor torque disturbances.
    d = disturbances()
    curves = {line.get_label(): line.get_ydata() for line in ax_d.lines}
    np.testing.assert_array_equal(curves["v: tool torque"], d.tool_torque)
    np.testing.assert_array_equal(curves["w: motor torque"], d.motor_torque)
    # One torque per design, each its own line style, translucent.
    torques = [line for line in ax_u.lines if line.get_label() in {x.label for x in designs}]
    assert len(torques) == len(designs)
    assert len({line.get_linestyle() for line in torques}) == len(designs)
    assert all(line.get_alpha() < 1 for line in torques)


def test_compare_summary_is_one_line_per_design(designs):
    reference, best = (summary_line(d) for d in designs)
    e = designs[0].evaluation
    assert reference == (f"{designs[0].label}: V {e.V:.2f}, V_nom {e.V_nom:.2f}, V1 {e.V1:.2f}, "
                         f"V2 {e.V2:.2f}, V_C2 {e.V_C2:.2f}, feasible yes")
    assert reference.startswith("reference PID") and "V 151.42," in reference
    assert best.startswith("c2_best") and best.endswith("feasible yes") and "\n" not in best
    # The loop legends of compare say both margins too.
    for d in designs:
        for a in d.loops:
            assert rp.stability_text(a) == "conditionally stable"
            assert rp.gain_margins_text(a.margins, at=False).startswith("GM lower ")
