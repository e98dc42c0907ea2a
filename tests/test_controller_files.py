"""Controller files: structures agree, and every bad file is one clear line, exit 2."""

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.signal
from conftest import ROOT

from objectives.controller import from_dict, load, save
from objectives.loop import simulate
from objectives.models import NOMINAL
from objectives.sensors import MOTOR
from tuner.cli import main

PID = {"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}

BAD_FILES = {
    "missing_key": ({"type": "pid", "Kp": 1, "Ki": 1, "Kd": 1}, "missing key 'Tf'"),
    "no_type": ({"Kp": 1}, "missing key 'type'"),
    "unknown_type": ({"type": "fuzzy"}, 'unknown type "fuzzy"'),
    "unknown_key": ({**PID, "Kq": 1}, "unknown key 'Kq'"),
    "non_numeric": ({**PID, "Kp": "fast"}, "'Kp' must be a number"),
    "boolean": ({**PID, "Ki": True}, "'Ki' must be a number"),
    "nan": ('{"type": "pid", "Kp": NaN, "Ki": 1, "Kd": 1, "Tf": 0.01}', "'Kp' must be finite"),
    "inf": ('{"type": "pid", "Kp": 1, "Ki": Infinity, "Kd": 1, "Tf": 0.01}', "'Ki' must be finite"),
    "tf_nan": ('{"type": "tf", "num": [1, NaN], "den": [1, -0.5]}', "'num' must hold finite numbers"),
    "tf_text": ({"type": "tf", "num": [1, "a"], "den": [1, -0.5]}, "'num' must hold numbers only"),
    "den0_zero": ({"type": "tf", "num": [1, 0.5], "den": [0, 1]}, "'den[0]' must not be 0"),
    "empty_den": ({"type": "tf", "num": [1], "den": []}, "'den' must be a non-empty list"),
    "wrong_ts": ({**PID, "Ts": 0.001}, "'Ts' is 0.001 s"),
    "ss_A_shape": ({"type": "ss", "A": [[1, 0]], "B": [1, 0], "C": [1, 0], "D": 0}, "'A' must be 2x2"),
    "ss_C_length": ({"type": "ss", "A": [[0.5]], "B": [1], "C": [1, 2], "D": 0}, "'C' must have length 1"),
    "ss_D_matrix": ({"type": "ss", "A": [[0.5]], "B": [1], "C": [1], "D": [1, 2]}, "'D' must be a single number"),
    "negative_tf": ({**PID, "Tf": -0.001}, "'Tf' must be >= 0"),
    "not_object": ([1, 2, 3], "must be a JSON object"),
    "bad_json": ("{type: pid", "not valid JSON"),
    # Found in a hostile trial: each was a traceback, a hang or silently accepted.
    "int_beyond_float": ('{"type": "pid", "Kp": 1' + "0" * 400 + ', "Ki": 1, "Kd": 1, "Tf": 0.01}',
                         "'Kp' must be finite"),
    "int_of_5000_digits": ('{"type": "tf", "num": [1' + "0" * 5000 + '], "den": [1]}',
                           "'num' must hold finite numbers"),
    "deep_nesting": ('{"type": "tf", "num": ' + "[" * 100_000 + "]" * 100_000 + ', "den": [1]}',
                     "nested too deeply"),
    "ss_deep_nesting": ({"type": "ss", "A": [[[0.5]]], "B": [1], "C": [1], "D": 0},
                        "'A' must be a number, a list of numbers or a list of such lists"),
    "text_in_array": ({"type": "tf", "num": ["1", "2"], "den": [1, -0.5]}, "'num' must hold numbers only"),
    "text_as_D": ({"type": "ss", "A": [[0.5]], "B": [1], "C": [1], "D": "0"}, "'D' must hold numbers only"),
    "tiny_den0": ({"type": "tf", "num": [1, 1], "den": [1e-320, 1]}, "'den[0]' = 1e-320 is too small"),
    "huge_coefficient": ({**PID, "Kp": 1e308}, "'Kp' must be at most 1e+50 in magnitude"),
    "huge_entry": ({"type": "tf", "num": [1e300, 1], "den": [1, -0.5]}, "'num' must hold numbers of at most 1e+50"),
    "order_too_high": ({"type": "tf", "num": [1], "den": [1] + [0.0] * 100},
                       "order 100 is above the maximum 40"),
    "ss_order_too_high": ({"type": "ss", "A": np.diag(np.full(60, 0.5)).tolist(), "B": [1] * 60,
                           "C": [1] * 60, "D": 0}, "order 60 is above the maximum 40"),
    # two_sensor files (BENCHMARK.md §9): a missing part, a part of the wrong type.
    "two_sensor_missing_part": ({"type": "two_sensor", "motor": PID},
                                "missing key 'tool_acceleration' for type 'two_sensor'"),
    "two_sensor_part_not_object": ({"type": "two_sensor", "motor": PID, "tool_acceleration": 3},
                                   "'tool_acceleration' must be a controller object"),
    "two_sensor_part_unknown_type": ({"type": "two_sensor", "motor": {"type": "fuzzy"},
                                      "tool_acceleration": PID}, "'motor': unknown type \"fuzzy\""),
    "two_sensor_nested": ({"type": "two_sensor", "motor": PID,
                           "tool_acceleration": {"type": "two_sensor", "motor": PID}},
                          "'tool_acceleration': type 'two_sensor' cannot be a part"),
    "two_sensor_bad_value": ({"type": "two_sensor", "motor": {**PID, "Kp": "fast"},
                              "tool_acceleration": PID}, "'motor': 'Kp' must be a number"),
    "two_sensor_unknown_part": ({"type": "two_sensor", "motor": PID, "tool_acceleration": PID,
                                 "camera": PID}, "unknown key 'camera' for type 'two_sensor'"),
    "too_large": ('{"type": "tf", "num": [' + ", ".join(["0.5"] * 300_000) + '], "den": [1]}',
                  "more than the 1,000,000 bytes a controller file may have"),
}


def write(tmp_path, name, content):
    path = tmp_path / f"{name}.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file_is_one_line_exit_2(tmp_path, capsys, case):
    content, message = BAD_FILES[case]
    path = write(tmp_path, case, content)
    assert main(["evaluate", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert str(path) in lines[0] and message in lines[0], lines[0]


@pytest.mark.parametrize("kind", ["device", "fifo", "folder"])
def test_not_a_regular_file_is_one_line(tmp_path, capsys, kind):
    # /dev/zero and a FIFO without a writer hung the command; nothing is read now.
    import os

    path = {"device": "/dev/zero", "fifo": tmp_path / "pipe.json", "folder": tmp_path}[kind]
    if kind == "fifo":
        os.mkfifo(path)
    assert main(["evaluate", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{path}: not a regular file" in err, err


def test_bad_c1_file_is_named(tmp_path, capsys):
    good = write(tmp_path, "good", PID)
    bad = write(tmp_path, "bad_c1", {**PID, "Kd": None})
    assert main(["evaluate", str(good), "--c1", str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err


def test_unreadable_file(tmp_path, capsys):
    path = tmp_path / "nowhere.json"
    assert main(["evaluate", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot read the file" in err and str(path) in err


def test_binary_file(tmp_path, capsys):
    path = tmp_path / "binary.json"
    path.write_bytes(b"\xff\xfe\x00\x81")
    assert main(["evaluate", str(path)]) == 2
    assert "not a text file" in capsys.readouterr().err


def test_no_traceback_from_the_real_command(tmp_path):
    path = write(tmp_path, "nan", BAD_FILES["nan"][0])
    done = subprocess.run([sys.executable, "-m", "tuner", "evaluate", str(path), "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stdout == ""
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "x.json", "--repeat", "0"])
    assert exc.value.code == 2


def test_round_trip(tmp_path):
    for spec in (PID, {"type": "tf", "num": [2.0, -1.0], "den": [1.0, -0.5]},
                 {"type": "ss", "A": [[0.5, 0.1], [0.0, 0.9]], "B": [1.0, 0.5], "C": [1.0, -1.0], "D": 0.2}):
        path = tmp_path / "c.json"
        save(from_dict(spec), path)
        loaded = load(path)
        assert json.loads(path.read_text())["Ts"] == 0.0005
        assert {k: v for k, v in loaded.spec.items()} == {k: float(v) if isinstance(v, int) else v
                                                          for k, v in spec.items()}


def test_denominator_is_normalized():
    c = from_dict({"type": "tf", "num": [2.0, 1.0], "den": [2.0, -1.0]})
    assert c.spec["den"] == [1.0, -0.5] and c.spec["num"] == [1.0, 0.5]


def test_structures_realize_the_same_system():
    """The PID as a transfer function and as a state space gives the same run."""
    pid = from_dict(PID)
    num, den = scipy.signal.ss2tf(pid.A, pid.B[:, None], pid.C[None, :], pid.D)
    tf = from_dict({"type": "tf", "num": num[0].tolist(), "den": den.tolist()})
    ss = from_dict({"type": "ss", "A": pid.A.tolist(), "B": pid.B.tolist(), "C": pid.C.tolist(), "D": pid.D})
    runs = [simulate(NOMINAL.parameter_vector, c, n_samples=12000) for c in (pid, tf, ss)]
    for other in runs[1:]:
        assert np.allclose(other.tool_position, runs[0].tool_position, rtol=0, atol=1e-9)
        assert np.allclose(other.torque, runs[0].torque, rtol=0, atol=1e-6)


def test_pure_gain_has_order_zero():
    c = from_dict({"type": "tf", "num": [3.0], "den": [1.0]})
    assert c.order == 0 and c.D == 3.0
    run = simulate(NOMINAL.parameter_vector, c, n_samples=3000)
    noise = MOTOR.noise()
    # u_k = -3 (qm(t_k - Ts) + n_k); the plant is at rest at zero up to t_1
    assert run.torque[0] == pytest.approx(-3.0 * noise[0], rel=1e-12)
    assert run.torque[1] == pytest.approx(-3.0 * noise[1], rel=1e-12)
    assert np.all(np.isfinite(run.tool_position))
