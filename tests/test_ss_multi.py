"""The ``ss_multi`` controller type: one state space with an input per sensor.

Its file loads, validates and round-trips like an ``ss`` file; a ``two_sensor``
design written as ``ss_multi`` (its block-diagonal realization) evaluates bit
for bit as the original; the linear analysis, export, deploy checks, report
and compare take it, and the C code refuses it in one line.
"""

import json
import re

import numpy as np
import optuna
import pytest
from conftest import ROOT
from test_report import check_page
from test_report_two_sensor import ACC40

import tuner.report as rp
from objectives import linear_analysis as la
from objectives.controller import (
    MAX_ORDER,
    ControllerError,
    ControllerFileError,
    MultiInputController,
    from_dict,
    load,
    multi_input_controller,
    register_controller_type,
    save,
)
from objectives.evaluate import Evaluator
from objectives.models import NOMINAL
from tuner import ccode, deploy
from tuner.export import ExportError, export

optuna.logging.set_verbosity(optuna.logging.WARNING)

ACC_CASCADE = ROOT / "results" / "designs" / "acc_cascade" / "controller.json"
BOTH = ["motor", "tool_acceleration"]
SMALL = {"type": "ss_multi", "sensors": BOTH, "A": [[0.5, 0.1], [0.0, 0.9]],
         "B": [[1.0, 0.01], [0.5, -0.02]], "C": [2.0, 3.0], "D": [20.0, 0.03]}


def as_ss_multi(controller) -> MultiInputController:
    """A two_sensor controller as ``ss_multi``: its block-diagonal realization."""
    A, B, C, D = controller.realization()
    return multi_input_controller(controller.sensors, A, B, C, D, "acc_cascade as ss_multi")


@pytest.fixture(scope="module")
def acc_cascade():
    two = load(ACC_CASCADE)
    return two, as_ss_multi(two)


# --- The file -------------------------------------------------------------------


def test_file_round_trip_is_exact(tmp_path):
    controller = from_dict(SMALL)
    path = tmp_path / "c.json"
    save(controller, path)
    loaded = load(path)
    assert isinstance(loaded, MultiInputController)
    assert loaded.to_dict() == controller.to_dict() == {**SMALL, "Ts": 0.0005}
    save(loaded, tmp_path / "again.json")
    assert (tmp_path / "again.json").read_text() == path.read_text()
    assert loaded.sensors == tuple(BOTH) and loaded.order == 2 and loaded.structure == "ss_multi"
    A, B, C, D = loaded.realization()
    assert (A.shape, B.shape, C.shape, D.shape) == ((2, 2), (2, 2), (2,), (2,))
    np.testing.assert_array_equal(B, SMALL["B"])
    assert loaded.key() == controller.key()
    # The columns are the inputs' channels: their responses sum to the whole's.
    z = np.exp(0.3j)
    whole = C @ np.linalg.solve(z * np.eye(2) - A, B) + D
    columns = loaded.columns()
    assert list(columns) == BOTH
    for j, part in enumerate(columns.values()):
        assert part.C @ np.linalg.solve(z * np.eye(2) - part.A, part.B) + part.D == \
            pytest.approx(whole[j], rel=1e-14)


def test_static_gain_has_no_states():
    controller = from_dict({**SMALL, "A": [], "B": [], "C": [], "D": [1.0, 2.0]})
    A, B, C, D = controller.realization()
    assert (A.shape, B.shape, C.shape, list(D)) == ((0, 0), (0, 2), (0,), [1.0, 2.0])


@pytest.mark.parametrize("change, fragment", [
    ({"B": [[1.0], [0.5]]}, "'B' must be 2x2 (a row per state, a column per sensor"),
    ({"B": [1.0, 0.5]}, "'B' must be 2x2"),
    ({"D": [20.0]}, "'D' must be a list of 2 numbers (one per sensor: motor, tool_acceleration)"),
    ({"D": 20.0}, "'D' must be a list of 2 numbers"),
    ({"A": [[0.5, 0.1]]}, "'A' must be 2x2 to match 'C' of length 2"),
    ({"C": [[2.0, 3.0]]}, "'C' must be a list of numbers"),
    ({"A": [[0.5, 1e60], [0.0, 0.9]]}, "'A' must hold numbers of at most 1e+50"),
    ({"C": [2.0, "x"]}, "'C' must hold numbers only"),
    ({"sensors": ["motor", "gyro"]}, "'sensors': no loop has the sensors"),
    ({"sensors": ["motor", "motor"]}, "'sensors': no loop has the sensors"),
    ({"sensors": "motor"}, "'sensors' must be a non-empty list of sensor names"),
    ({"sensors": []}, "'sensors' must be a non-empty list"),
    ({"Ts": 0.001}, "'Ts' is 0.001 s"),
    ({"num": [1.0]}, "unknown key 'num' for type 'ss_multi'"),
])
def test_bad_file_is_one_line_naming_the_field(tmp_path, change, fragment):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**SMALL, **change}))
    with pytest.raises(ControllerFileError) as info:
        load(path)
    assert fragment in str(info.value) and "\n" not in str(info.value)
    assert str(info.value).startswith(str(path))


def test_missing_keys_order_cap_nan_and_nesting_are_refused():
    with pytest.raises(ControllerError, match="missing key 'sensors' for type 'ss_multi'"):
        from_dict({k: v for k, v in SMALL.items() if k != "sensors"})
    n = MAX_ORDER + 1
    with pytest.raises(ControllerError, match=f"order {n} is above the maximum {MAX_ORDER}"):
        from_dict({**SMALL, "A": np.eye(n).tolist(), "B": np.ones((n, 2)).tolist(),
                   "C": [1.0] * n})
    with pytest.raises(ControllerError, match="'B' must hold finite numbers"):
        multi_input_controller(tuple(BOTH), np.eye(2), [[1.0, np.nan], [0.0, 0.0]], [1, 1], [0, 0])
    with pytest.raises(ControllerError, match="'motor': type 'ss_multi' cannot be a part"):
        from_dict({"type": "two_sensor", "motor": SMALL, "tool_acceleration": SMALL})
    with pytest.raises(ValueError, match="'ss_multi' is taken"):
        register_controller_type("ss_multi", ("motor",))


# --- Evaluation and the linear analysis -----------------------------------------------


def test_evaluation_equals_the_two_sensor_one_bit_for_bit(acc_cascade):
    two, multi = acc_cascade
    assert multi.order == two.order == 12 and multi.sensors == two.sensors
    for ours, theirs in zip(multi.realization(), two.realization()):
        np.testing.assert_array_equal(ours, theirs)
    evaluator = Evaluator()
    want, got = evaluator.evaluate(two), evaluator.evaluate(multi)
    assert got.to_dict() == want.to_dict()          # every number, bit for bit
    for a, b in zip(want.runs, got.runs):
        assert a.spectral_radii == b.spectral_radii
    assert want.feasible and 124.0 < want.V < 124.7


def test_loop_gain_is_the_sum_of_its_columns(acc_cascade):
    two, multi = acc_cascade
    f = la.frequency_grid_hz(1.0, points=40)
    for slope in ("low", "high"):
        want = la.frequency_response(la.loop_gain(NOMINAL.parameter_vector, two, slope), f)
        got = la.frequency_response(la.loop_gain(NOMINAL.parameter_vector, multi, slope), f)
        np.testing.assert_allclose(got.magnitude, want.magnitude, rtol=1e-7)
        channels = la.channel_loop_gains(NOMINAL.parameter_vector, multi, slope)
        assert list(channels) == BOTH
    system = la.controller_system(multi)
    assert (system.ninputs, system.noutputs, system.nstates) == (2, 1, 12)


# --- Export, deploy, C code, report ------------------------------------------------


def _study_with(storage: str, spec: dict) -> None:
    study = optuna.create_study(storage=storage, study_name="lqg_acc", directions=["minimize"])
    study.set_user_attr("definition", {"name": "lqg_acc", "target": "c2", "role": "C2",
                                       "structure": "lqg+acc", "space": {},
                                       "objectives": ["V"], "directions": ["minimize"]})
    study.add_trial(optuna.trial.create_trial(values=[124.58], user_attrs={
        "V_nom": 63.08, "V1": 66.25, "V2": 68.28, "V": 124.58, "V_C2": 86.73, "feasible": True,
        "violations": [], "n_violations": 0, "controller": spec, "role": "C2",
        "source": "sampled"}))


def test_export_writes_the_ss_form_only_and_checks_it(tmp_path, acc_cascade):
    _, multi = acc_cascade
    storage = f"sqlite:///{tmp_path}/s.db"
    _study_with(storage, multi.to_dict())
    out = tmp_path / "out"
    export(storage, "lqg_acc", "c2", out)
    loaded = load(out / "best_controller.json")
    assert isinstance(loaded, MultiInputController) and loaded.key() == multi.key()
    text = (out / "coefficients.txt").read_text()
    assert "structure: ss_multi (order 12)" in text
    assert "# ss_multi: one state space, (e_m, e_a) -> u [Nm]" in text
    assert "a transfer function or sections per input are not offered" in text
    assert re.search(r"^(num|den|sos)\w* = ", text, re.M) is None   # no form per input
    assert "# ss form: passes" in text
    document = json.loads((out / deploy.FORMS_FILE).read_text())
    assert list(document["parts"]) == ["C2"] and list(document["parts"]["C2"]) == ["ss"]
    assert document["checks"]["C2 ss"] == "passes"   # float64 exact, float32 within 0.5 %
    assert document["verdicts"][0].startswith("forms: every form (ss) of every part passes")
    table = (out / deploy.TABLE_FILE).read_text()
    assert "## C2: ss_multi of order 12" in table and "ss form only" in table
    namespace: dict = {}
    exec((out / deploy.PYTHON_FILE).read_text(), namespace)
    assert namespace["C2"].ninputs == 2
    # C code is refused in one line, before anything is written.
    with pytest.raises(ExportError, match="C code for an ss_multi controller is not offered"):
        export(storage, "lqg_acc", "c2", tmp_path / "c", c_form="ss")
    assert not (tmp_path / "c").exists()
    with pytest.raises(ValueError, match="C code for an ss_multi controller is not offered"):
        ccode.c_code(multi, "x", "ss")


def test_report_and_compare_name_the_inputs_of_the_shared_state(tmp_path):
    """BENCHMARK.md §9's check design written as ss_multi: its report gives the
    check values, a row per input and a transfer function per input."""
    path = tmp_path / "acc40.json"
    save(as_ss_multi(from_dict(ACC40)), path)
    report = rp.report_controller_files(path, out_dir=tmp_path / "report")
    check_page(tmp_path / "report")
    assert (round(report.evaluation.V_nom, 2), round(report.evaluation.V, 2)) == (73.40, 143.28)
    text = (tmp_path / "report" / "tables.md").read_text()
    assert "column 1 of its B, entry 1 of D (A, C shared)" in text
    assert "num_a = " in text and "L = L_m + L_a" in text
    from tuner.compare import compare_files

    compare_files([ROOT / "studies" / "reference_pid.json", path], tmp_path / "cmp")
    assert "ss_multi (motor, tool_acceleration) | 3 | 73.40 | 76.45 | 75.97 | 143.28 |" in \
        (tmp_path / "cmp" / "tables.md").read_text()
