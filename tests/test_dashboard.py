"""The dashboard tells the truth: best trial feasible, infeasible trials marked,
diverged trials without a value, measures as flat numbers.

One small TPE study (no penalty: stored values are the raw V_C2) with three
trials run through the real objective: the reference PID (feasible), a PID
with a lower V_C2 that is infeasible (8 violations), and one whose runs
diverge. Plain Optuna storage would call the infeasible one best; the
dashboard served by ``python -m tuner dashboard`` must not, checked on its
API and on the page rendered by headless Chromium.
"""

from __future__ import annotations

import http.client
import importlib.util
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import wsgiref.simple_server

import optuna
import pytest
from conftest import ROOT
from optuna.trial import TrialState

from objectives import benchmark as bm
from objectives.evaluate import Evaluator
from tuner.dashboard import FeasibleBestStorage, dashboard_app
from tuner.objective import CONSTRAINTS_KEY, Objective
from tuner.study import load_study_file

FEASIBLE = {"Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}     # the reference PID
INFEASIBLE = {"Kp": 30.0, "Ki": 97.7, "Kd": 3.5, "Tf": 0.0042}   # V_C2 103.57 < 104.82
DIVERGED = {"Kp": 5.0, "Ki": 1000.0, "Kd": 0.3, "Tf": 0.02}

STUDY_FILE = """
name = "truth"
target = "c2"
structure = "pid"
sampler = "tpe"
early_stopping = false
n_trials = 3
n_jobs = 2
storage = "sqlite:///{db}"

[space]
Kp = [5.0, 150.0]
Ki = [5.0, 2000.0]
Kd = [0.3, 15.0]
Tf = [0.0005, 0.02]
"""


@pytest.fixture(scope="module")
def truth_study(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dashboard")
    path = folder / "truth.toml"
    path.write_text(STUDY_FILE.format(db=(folder / "truth.db").as_posix()))
    loaded = load_study_file(path)
    storage = loaded.study.open_storage()
    study = optuna.create_study(study_name="truth", storage=storage,
                                sampler=optuna.samplers.RandomSampler(seed=0))
    with pytest.warns(optuna.exceptions.ExperimentalWarning):   # run hides it from users
        study.set_metric_names(["V_C2"])   # as run does: the dashboard's axis label
    for params in (FEASIBLE, INFEASIBLE, DIVERGED):
        study.enqueue_trial(params)
    objective = Objective(loaded, "C2", Evaluator(n_jobs=2), study)
    study.optimize(objective, n_trials=3)
    return loaded, study


def test_trials_store_what_the_dashboard_reads(truth_study):
    _, study = truth_study
    feasible, infeasible, diverged = study.get_trials(deepcopy=False)
    assert feasible.state == infeasible.state == TrialState.COMPLETE
    assert feasible.user_attrs["feasible"] and not infeasible.user_attrs["feasible"]
    # The list form of constraints: what optuna-dashboard reads (and Optuna too).
    assert feasible.system_attrs[CONSTRAINTS_KEY] == [0.0]
    assert infeasible.system_attrs[CONSTRAINTS_KEY][0] > 0
    assert infeasible.values[0] < feasible.values[0]      # the trap: raw V is lower
    # A diverged design has no V: pruned, no value, the reason stored.
    assert diverged.state == TrialState.PRUNED and diverged.values is None
    assert diverged.intermediate_values == {}
    assert diverged.user_attrs["stopped"].startswith("diverged: ")
    # Measures and V's are flat numbers (sortable columns in the dashboard).
    for key in ("V_C2", "V_nom", "V1", "V2", "V", "M1_e1", "M2_T_MAX", "nom_T_RMS"):
        assert isinstance(feasible.user_attrs[key], float), key
    assert len([k for k in feasible.user_attrs if k.startswith(("nom_", "M1_", "M2_"))]) \
        == 3 * len(bm.MEASURE_NAMES)
    assert feasible.user_attrs["V_C2"] == pytest.approx(104.8, abs=0.1)


def test_feasible_best_storage(truth_study):
    loaded, study = truth_study
    storage = optuna.storages.get_storage(loaded.study.storage_url)
    feasible, infeasible, _ = study.get_trials(deepcopy=False)
    assert storage.get_best_trial(study._study_id).number == infeasible.number  # Optuna's
    assert FeasibleBestStorage(storage).get_best_trial(study._study_id).number == feasible.number
    assert study.best_trial.number == feasible.number


@pytest.fixture(scope="module")
def dashboard(truth_study):
    loaded, _ = truth_study
    server = wsgiref.simple_server.make_server("127.0.0.1", 0, dashboard_app(loaded.study.storage_url))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_port}"
    server.shutdown()
    server.server_close()


def test_dashboard_api_best_trial_is_feasible(truth_study, dashboard):
    _, study = truth_study
    feasible, infeasible, diverged = study.get_trials(deepcopy=False)
    with urllib.request.urlopen(f"{dashboard}/api/studies/{study._study_id}", timeout=30) as r:
        body = json.load(r)
    assert [t["number"] for t in body["best_trials"]] == [feasible.number]
    trials = {t["number"]: t for t in body["trials"]}
    assert trials[infeasible.number]["constraints"][0] > 0
    assert "values" not in trials[diverged.number]


def test_dashboard_without_feasible_trials_shows_no_best(tmp_path):
    url = f"sqlite:///{(tmp_path / 'none.db').as_posix()}"
    study = optuna.create_study(study_name="none", storage=url)
    study.add_trial(optuna.trial.create_trial(value=1.0, system_attrs={CONSTRAINTS_KEY: [3.0]}))
    server = wsgiref.simple_server.make_server("127.0.0.1", 0, dashboard_app(url))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.server_port}/api/studies/1",
                                    timeout=30) as r:
            assert json.load(r)["best_trials"] == []
    finally:
        server.shutdown()
        server.server_close()


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def _render(url: str) -> str:
    """The DOM of ``url`` after its scripts ran, from headless Chromium."""
    command = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
               "--virtual-time-budget=15000", "--dump-dom", url]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=True).stdout


@pytest.mark.skipif(_chromium() is None,
                    reason="no Chromium (.ci/run installs Debian's chromium; apt install chromium)")
def test_rendered_page_shows_the_feasible_best(truth_study, dashboard):
    _, study = truth_study
    feasible, infeasible, _ = study.get_trials(deepcopy=False)
    page = _render(f"{dashboard}/dashboard/studies/{study._study_id}")
    shown = re.findall(r"Best Trial \(number=(\d+)\)", page)
    assert shown == [str(feasible.number)], page[:2000]
    # The infeasible trial is drawn gray (#cccccc) in the history plot, and
    # the timeline's legend has an "Infeasible" entry.
    gray_points = re.findall(r'class="point"[^>]*fill: rgb\(204, 204, 204\)', page)
    assert len(gray_points) == 1
    assert re.search(r'class="legendtext"[^>]*>Infeasible<', page)
    # Its axis is named after the objective, not "Objective 0".
    assert "V_C2" in page


def test_trial_attributes_written_at_once(tmp_path):
    """TunerStorage.set_trial_attrs: the same stored attributes as one
    set_user_attr / set_trial_system_attr call each, in one statement."""
    from tuner.objective import _set_attrs
    from tuner.storage import TunerStorage

    storage = TunerStorage(f"sqlite:///{(tmp_path / 'attrs.db').as_posix()}")
    study = optuna.create_study(study_name="attrs", storage=storage)
    trial = study.ask()
    trial.set_user_attr("M1_e1", "to be replaced")
    attrs = {"M1_e1": 7.5, "V_C2": 94.5, "feasible": True, "violations": [{"model": "M1[3]"}]}
    _set_attrs(trial, attrs, {CONSTRAINTS_KEY: [0.25]})
    study.tell(trial, 1.0)
    stored = study.trials[0]
    assert stored.user_attrs == attrs and stored.constraints == {"0": 0.25}
    with pytest.raises(RuntimeError):   # a finished trial stays as it is
        storage.set_trial_attrs(stored._trial_id, {"M1_e1": 0.0}, {})
    assert study.trials[0].user_attrs["M1_e1"] == 7.5


def test_finished_trials_written_at_once_as_optuna_writes_them(tmp_path):
    """TunerStorage's one-flush ``add_trial``: the trials Optuna's own
    RDBStorage stores, field by field, and its distribution check kept."""
    from tuner.storage import TunerStorage

    a = optuna.distributions.FloatDistribution(0.1, 10.0, log=True)
    b = optuna.distributions.FloatDistribution(-1.0, 1.0)
    made = [optuna.trial.create_trial(params={"a": 2.0, "b": -0.5}, distributions={"a": a, "b": b},
                                      value=1.5, user_attrs={"V_C2": 1.5, "violations": []},
                                      system_attrs={CONSTRAINTS_KEY: [0.0]}),
            optuna.trial.create_trial(params={"a": 3.0, "b": 0.5}, distributions={"a": a, "b": b},
                                      state=TrialState.PRUNED, intermediate_values={4: 2.25},
                                      user_attrs={"stopped": "bound"}),
            optuna.trial.create_trial(value=math.inf, user_attrs={"source": "no parameters"})]
    stored = {}
    for kind in (optuna.storages.RDBStorage, TunerStorage):
        study = optuna.create_study(study_name="s", storage=kind(
            f"sqlite:///{(tmp_path / (kind.__name__ + '.db')).as_posix()}"))
        for trial in made:
            study.add_trial(trial)
        with pytest.raises(ValueError):   # a parameter's distribution cannot change
            study.add_trial(optuna.trial.create_trial(
                params={"a": 2.0}, distributions={"a": optuna.distributions.IntDistribution(1, 9)},
                value=0.0))
        stored[kind] = [(t.number, t.state, t.values, t.params, t.distributions, t.user_attrs,
                         t.system_attrs, t.intermediate_values, t.datetime_start, t.datetime_complete)
                        for t in optuna.load_study(study_name="s", storage=study._storage).trials]
    assert stored[TunerStorage] == stored[optuna.storages.RDBStorage]
    assert len(stored[TunerStorage]) == 3


def test_dashboard_command_errors_are_one_line(tmp_path):
    study_file = tmp_path / "none.toml"
    study_file.write_text('name = "none"\ntimeout = 1\n')
    done = subprocess.run([sys.executable, "-m", "tuner", "dashboard", str(study_file)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "no study stored yet" in done.stderr
    assert f"python -m tuner run {study_file}" in done.stderr


def _bench(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_dashboard_serves_a_team_with_an_idle_connection_open(tmp_path):
    """``python -m tuner dashboard`` (waitress): 8 concurrent clients and one
    connection that sent a request line and stays open; every request is
    answered in time (the single-threaded wsgiref server stalled them all
    behind the idle one), and bad client input gets a 4xx."""
    bench = _bench("dashboard_requests")
    study_file = bench.make_study(tmp_path, trials=40)
    started = time.monotonic()
    with bench.dashboard(study_file) as base:
        answers = bench.measure(base, clients=8, idle=1, rounds=3, timeout=30)
    assert time.monotonic() - started < 120
    assert len(answers) == 8 * 3 * len(bench.REQUESTS)
    for path, bad, status, _ in answers:
        assert (400 <= status < 500) if bad else status == 200, (path, status)
    assert max(seconds for *_, seconds in answers) < 30


@pytest.mark.parametrize("path", ["/api/studies/1?after=zz", "/api/studies/1?after=-1",
                                  "/api/studies/1?after=%C2%B2", "/static/../..",
                                  "/static/..%2f..", "/static/nothing", "/favicon.ico"])
def test_bad_client_input_is_4xx_not_500(truth_study, dashboard, path):
    # Sent without an Accept-Encoding header (as curl sends): static files failed on it.
    connection = http.client.HTTPConnection(dashboard.removeprefix("http://"), timeout=30)
    try:
        connection.putrequest("GET", path, skip_accept_encoding=True)
        connection.endheaders()
        status = connection.getresponse().status
    finally:
        connection.close()
    if path == "/favicon.ico":
        assert status == 200
    else:
        assert 400 <= status < 500, (path, status)


def _post(base: str, path: str, body: bytes, content_type: str | None) -> int:
    request = urllib.request.Request(base + path, data=body, method="POST")
    if content_type is not None:
        request.add_header("Content-Type", content_type)
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            return response.status
    except urllib.error.HTTPError as exc:
        return exc.code


def test_post_body_not_a_json_object_is_400(tmp_path):
    url = f"sqlite:///{(tmp_path / 'post.db').as_posix()}"
    study = optuna.create_study(study_name="post", storage=url)
    study.add_trial(optuna.trial.create_trial(value=1.0))
    server = wsgiref.simple_server.make_server("127.0.0.1", 0, dashboard_app(url))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{server.server_port}"
    try:
        for body, kind in ((b"abc", None), (b"abc", "application/json"), (b"[]", "application/json"),
                           (b"\xff", "application/json")):
            assert _post(base, "/api/studies", body, kind) == 400, body
        assert _post(base, "/api/trials/1/tell", b"", None) == 400     # empty: {}, no "state"
        assert _post(base, "/api/studies", b'{"study_name": "new", "directions": ["minimize"]}',
                     "application/json") == 201
    finally:
        server.shutdown()
        server.server_close()
