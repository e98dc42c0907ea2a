"""tuner report and compare on two_sensor controllers (BENCHMARK.md §9): a Bode column per
part, the loop gain per sensor channel against a direct computation, the zero acceleration
part against the motor-only loop, the tables naming both parts, a study's two_sensor best."""

import ast
import json
import re

import numpy as np
import optuna
import pytest
from conftest import ROOT
from test_report import check_page

import tuner.report as rp
from objectives import benchmark as bm
from objectives import constraints
from objectives import linear_analysis as la
from objectives.controller import from_dict, load
from objectives.models import NOMINAL
from objectives.plant import linearize_output

REFERENCE = ROOT / "studies" / "reference_pid.json"
PID = {"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}
# Ka/(s + w0) by Tustin, Ka = 40, w0 = 30 rad/s: BENCHMARK.md §9's check design.
_K = 2 / bm.SAMPLE_TIME
ACC40 = {"type": "two_sensor", "motor": PID,
         "tool_acceleration": {"type": "tf", "num": [40 / (_K + 30), 40 / (_K + 30)],
                               "den": [1.0, (30 - _K) / (_K + 30)]},
         "name": "PID + 40/(s+30)"}
ACC0 = {"type": "two_sensor", "motor": PID,
        "tool_acceleration": {"type": "tf", "num": [0.0], "den": [1.0]}}
TWO_SENSOR_FIGURES = ("time_nom.png", "time_m1.png", "time_m2.png", "controller_bode.png",
                      "loop_gain.png", "loop_channels.png", "plant.png")


def write(folder, spec, name):
    path = folder / name
    path.write_text(json.dumps(spec))
    return path


def tf_lines(text, suffix):
    """The ``num<suffix>`` and ``den<suffix>`` lists of a text."""
    return [ast.literal_eval(re.search(rf"^{kind}{suffix} = (\[.*\])$", text, re.M).group(1))
            for kind in ("num", "den")]


# --- Loop gains (fast) ---------------------------------------------------------


@pytest.mark.parametrize("slope", ["low", "high"])
def test_channel_loop_gains_match_a_direct_computation(slope):
    """L_m = C_m z^-1 G_qm and L_a = C_a z^-1 G_a at a few frequencies, from the benchmark's own
    ZOH plant (objectives.constraints.discrete_plant) and the parts' z^-1 transfer functions."""
    controller = from_dict(ACC40)
    phi, gamma = constraints.discrete_plant(NOMINAL.parameters, slope)
    channels = la.channel_loop_gains(NOMINAL.parameter_vector, controller, slope)
    assert list(channels) == ["motor", "tool_acceleration"]
    total = la.loop_gain(NOMINAL.parameter_vector, controller, slope)
    f_hz = np.array([0.7, 5.3, 12.0, 47.0, 310.0])
    largest_a = 0.0
    for f in f_hz:
        z = np.exp(2j * np.pi * f * bm.SAMPLE_TIME)
        resolvent = np.linalg.solve(z * np.eye(phi.shape[0]) - phi, gamma)
        direct = {}
        for name, output in (("motor", "motor_angle"), ("tool_acceleration", "tool_acceleration")):
            Cy, Dy, _ = linearize_output(NOMINAL.parameter_vector, output, slope)
            G = (Cy @ resolvent).item() + Dy.item()
            num, den = controller.parts[name].transfer_function()
            C = np.polyval(num[::-1], 1 / z) / np.polyval(den[::-1], 1 / z)
            direct[name] = C * G / z
            assert complex(channels[name](z)) == pytest.approx(direct[name], rel=1e-7)
        assert complex(total(z)) == pytest.approx(sum(direct.values()), rel=1e-7)
        largest_a = max(largest_a, abs(direct["tool_acceleration"]))
    # The analysis shows the same numbers: the total's and each channel's magnitude.
    analysis = la.analyze_loop(NOMINAL, controller, slope, f_hz)
    z = np.exp(2j * np.pi * f_hz * bm.SAMPLE_TIME)
    for name in channels:
        np.testing.assert_allclose(analysis.channels[name].magnitude,
                                   np.abs([complex(channels[name](x)) for x in z]), rtol=1e-9)
    np.testing.assert_allclose(analysis.loop.magnitude, np.abs([complex(total(x)) for x in z]),
                               rtol=1e-9)
    # The acceleration channel is not negligible near the resonances (above -14 dB).
    assert largest_a > 0.2


def test_zero_acceleration_part_gives_the_motor_only_loop():
    motor_only, zero = load(REFERENCE), from_dict(ACC0)
    for slope in ("low", "high"):
        want, got = la.analyze_loop(NOMINAL, motor_only, slope), la.analyze_loop(NOMINAL, zero, slope)
        np.testing.assert_allclose(got.loop.magnitude, want.loop.magnitude, rtol=1e-9)
        np.testing.assert_allclose(got.loop.phase_deg, want.loop.phase_deg, atol=1e-7)
        np.testing.assert_allclose(got.sensitivity.magnitude, want.sensitivity.magnitude, rtol=1e-9)
        for field in ("gain", "gain_hz", "phase_deg", "phase_hz", "delay_s", "ms", "ms_hz"):
            assert getattr(got.margins, field) == pytest.approx(getattr(want.margins, field),
                                                                rel=1e-7), field
        assert got.spectral_radius == pytest.approx(want.spectral_radius, rel=1e-12)
        assert not np.any(got.channels["tool_acceleration"].magnitude)
        np.testing.assert_allclose(got.channels["motor"].magnitude, want.loop.magnitude, rtol=1e-9)
        assert not want.channels and not want.channel_margins   # motor-only: no channels


def test_controller_system_has_one_input_per_part():
    controller = from_dict(ACC40)
    system = la.controller_system(controller)
    assert (system.ninputs, system.noutputs, system.nstates) == (2, 1, 3)
    z = np.exp(2j * np.pi * 20.0 * bm.SAMPLE_TIME)
    response = np.asarray(system(z)).reshape(-1)
    for j, part in enumerate(controller.parts.values()):
        assert response[j] == pytest.approx(complex(la.controller_system(part)(z)), rel=1e-12)
    # A motor-only controller keeps its SISO system.
    siso = la.controller_system(load(REFERENCE))
    assert (siso.ninputs, siso.noutputs) == (1, 1)


# --- The report of a controller file ---------------------------------------------


@pytest.fixture(scope="module")
def acc40_report(tmp_path_factory):
    folder = tmp_path_factory.mktemp("acc40")
    path = write(folder, ACC40, "pid_acc40.json")
    report = rp.report_controller_files(path, out_dir=folder / "report")
    return folder / "report", report


def test_two_sensor_report_writes_the_figures_and_names_both_parts(acc40_report):
    out, report = acc40_report
    figures = check_page(out)
    assert figures == sorted(TWO_SENSOR_FIGURES)
    for name in ("controller_bode.png", "loop_gain.png", "loop_channels.png"):
        assert (out / name).stat().st_size < 200_000, name
    # BENCHMARK.md §9's check values.
    assert report.evaluation.feasible
    assert (round(report.evaluation.V_nom, 2), round(report.evaluation.V, 2)) == (73.40, 143.28)
    assert set(report.margins) == {("C1=C2", "low"), ("C1=C2", "high")}

    text = (out / "tables.md").read_text()
    assert "| 73.40 | 76.45 | 75.97 | 143.28 | yes |" in text
    rows = [[c.strip() for c in line.split("|")[1:-1]] for line in text.splitlines()
            if line.startswith("| C1 = C2")]
    parts = [r for r in rows if ": part C_" in r[0]]
    assert [r[1:3] for r in parts] == [["pid", "2"], ["tf", "1"]]
    assert "e_m → u (motor angle qm)" in parts[0][0] and "e_a → u (tool acceleration a)" in parts[1][0]
    controller = from_dict(ACC40)
    for suffix, part in (("_m", controller.parts["motor"]), ("_a", controller.parts["tool_acceleration"])):
        num, den = part.transfer_function()
        assert tf_lines(text, suffix) == [num.tolist(), den.tolist()]
    # Margins: the total per slope (as report.margins), then each channel alone.
    margins = {(r[0], r[1]): r for r in rows if r[1].startswith("k1_")}
    for slope in ("low", "high"):
        k1 = f"k1_{slope} = {la.K1_VALUES[slope]:g}"
        total = margins[("C1 = C2: L = L_m + L_a", k1)]
        assert total[2] == f"{report.margins[('C1=C2', slope)].gain:.3f}"
        assert total[14].split(" (")[0] in ("stable", "conditionally stable")
        assert margins[("C1 = C2: L_m alone (motor angle qm)", k1)][14] == "-"
        assert ("C1 = C2: L_a alone (tool acceleration a)", k1) in margins
    html = (out / "index.html").read_text()
    assert "e_a → u" in html and "loop_channels.png" in html


# --- A study whose best trial is two_sensor ---------------------------------------


def test_study_report_of_a_two_sensor_best(tmp_path):
    storage = f"sqlite:///{tmp_path}/acc.db"
    study = optuna.create_study(storage=storage, study_name="acc", directions=["minimize"])
    study.set_user_attr("definition", {"name": "acc", "target": "c2", "role": "C2",
                                       "structure": "pid+acc", "objectives": ["V"]})
    for V, spec in ((151.42, {**PID, "name": "start"}), (143.28, ACC40)):
        study.add_trial(optuna.trial.create_trial(values=[V], user_attrs={
            "V_nom": 70.0, "V1": 70.0, "V2": 70.0, "V": V, "V_C2": 91.0, "feasible": True,
            "controller": spec, "role": "C2", "source": "sampled"}))
    path = tmp_path / "acc.toml"
    path.write_text(f'name = "acc"\nstorage = "{storage}"\ntarget = "c2"\nobjectives = ["V"]\n'
                    f'structure = "pid+acc"\nn_trials = 2\nenqueue = ["{REFERENCE}"]\n')
    report = rp.report_study_file(path, tmp_path / "report")
    out = tmp_path / "report"
    figures = check_page(out)
    assert set(figures) >= set(TWO_SENSOR_FIGURES) | {"history.png"}
    text = (out / "tables.md").read_text()
    assert "trial 1 of acc: part C_a, e_a → u (tool acceleration a) | tf | 1 |" in text
    assert "| 143.28 | yes |" in text   # the evaluation recomputes V
    assert set(report.margins) == {("C1=C2", "low"), ("C1=C2", "high")}


# --- compare ----------------------------------------------------------------------


def test_compare_a_two_sensor_design_with_the_motor_only_one(tmp_path):
    from tuner.compare import COMPARE_FIGURES, compare_files

    acc = write(tmp_path, ACC40, "acc40.json")
    report = compare_files([REFERENCE, acc], tmp_path / "cmp")
    out = tmp_path / "cmp"
    figures = check_page(out)
    assert figures == sorted(COMPARE_FIGURES.values())
    assert (out / COMPARE_FIGURES["loop_channels"]).stat().st_size < 200_000
    text = (out / "tables.md").read_text()
    assert "| PID + 40/(s+30) | two_sensor (pid + tf) | 3 | 73.40 | 76.45 | 75.97 | 143.28 |" in text
    assert "| PID + 40/(s+30): L = L_m + L_a | k1_high = 100 |" in text
    assert "| reference PID (BENCHMARK.md test vector) | k1_high = 100 | 2.780 |" in text
    assert "num_a = " in text and report.figures
