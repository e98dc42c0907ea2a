"""Plant files: the benchmark's own, a round trip, and each bad file's one-line error."""

import json
import math
import tomllib
from pathlib import Path

import pytest
from conftest import ROOT

from objectives import benchmark as bm
from objectives.models import NOMINAL
from objectives.plant_file import (
    BENCHMARK,
    Plant,
    PlantFileError,
    benchmark_plant,
    load_plant,
)

PLANT_FILE = ROOT / "objectives" / "plants" / "benchmark.toml"
#: Table III as printed (BENCHMARK.md §1), independent of the file under test.
TABLE_III = {"Jm": 5e-3, "Ja1": 2e-3, "Ja2": 0.02, "Ja3": 0.02, "k1_high": 100.0, "k1_low": 16.7,
             "k1_pos": 0.064, "k2": 110.0, "k3": 80.0, "d1": 0.08, "d2": 0.06, "d3": 0.08,
             "fm": 6e-3, "fa1": 1e-3, "fa2": 1e-3, "fa3": 1e-3, "n": 220.0,
             "l1": 0.020, "l2": 0.600, "l3": 1.530}


def benchmark_text(**changes: str | None) -> str:
    """The benchmark file with ``key = value`` lines replaced (``None`` drops the line)."""
    lines = []
    for line in PLANT_FILE.read_text().splitlines():
        key = line.split("=")[0].strip()
        if key in changes:
            if changes[key] is None:
                continue
            line = f"{key} = {changes[key]}"
        lines.append(line)
    return "\n".join(lines) + "\n"


def write(tmp_path: Path, text: str, name: str = "plant.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_benchmark_file_gives_the_benchmark_numbers():
    plant = load_plant(BENCHMARK)
    assert plant.parameters == tuple(TABLE_III[k] for k in bm.PARAMETER_NAMES)
    assert (plant.torque_limit, plant.delay_samples) == (20.0, 1)
    assert plant.name == "benchmark" and plant.source == BENCHMARK and plant.is_benchmark
    assert plant.nominal_model() == NOMINAL
    assert (plant.parameter_vector == NOMINAL.parameter_vector).all()
    assert benchmark_plant() is benchmark_plant() and benchmark_plant() == plant


def test_benchmark_module_reads_the_file():
    """benchmark.py's numbers are the file's, with their types and order."""
    raw = tomllib.loads(PLANT_FILE.read_text())
    assert list(bm.NOMINAL_PARAMETERS) == list(bm.PARAMETER_NAMES)
    assert dict(bm.NOMINAL_PARAMETERS) == TABLE_III == raw["parameters"]
    assert all(type(v) is float for v in bm.NOMINAL_PARAMETERS.values())
    assert type(bm.TORQUE_LIMIT) is float and bm.TORQUE_LIMIT == 20.0
    assert type(bm.DELAY_SAMPLES) is int and bm.DELAY_SAMPLES == 1
    with pytest.raises(TypeError):
        bm.NOMINAL_PARAMETERS["Jm"] = 1.0   # type: ignore[index]


def test_plant_files_are_package_data():
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "plants/*.toml" in setup["package-data"]["objectives"]


def test_modified_plant_round_trips(tmp_path):
    path = write(tmp_path, benchmark_text(Jm="6e-3", k2="120", torque_limit="15.5", delay_samples="3",
                                          name=None, description=None), "heavy_motor.toml")
    plant = load_plant(path)
    expected = tuple(6e-3 if k == "Jm" else 120.0 if k == "k2" else TABLE_III[k] for k in bm.PARAMETER_NAMES)
    assert plant.parameters == expected and all(type(v) is float for v in plant.parameters)
    assert (plant.name, plant.torque_limit, plant.delay_samples) == ("heavy_motor", 15.5, 3)
    assert plant.source == str(path.resolve()) and not plant.is_benchmark
    # to_toml writes it back exactly; to_dict is JSON
    again = load_plant(write(tmp_path, plant.to_toml(), "again.toml"))
    assert (again.name, again.parameters, again.torque_limit, again.delay_samples) == (
        plant.name, plant.parameters, plant.torque_limit, plant.delay_samples)
    data = json.loads(json.dumps(plant.to_dict()))
    assert data == {"name": "heavy_motor", "torque_limit": 15.5, "delay_samples": 3,
                    "parameters": dict(zip(bm.PARAMETER_NAMES, expected))}


def test_defaults_and_a_copy_of_the_benchmark(tmp_path):
    """A copy with only [parameters] takes the defaults and still counts as the benchmark."""
    params = "\n".join(f"{k} = {v!r}" for k, v in TABLE_III.items())
    plant = load_plant(write(tmp_path, f"[parameters]\n{params}\n", "copy.toml"))
    assert plant.name == "copy" and plant.torque_limit == bm.TORQUE_LIMIT
    assert plant.delay_samples == bm.DELAY_SAMPLES and plant.is_benchmark
    assert not Plant("x", plant.parameters, delay_samples=2).is_benchmark
    with pytest.raises(ValueError, match="parameters has 19 values"):
        Plant("short", plant.parameters[:-1])


BAD_FILES = {
    "missing": ({"k2": None}, "field 'parameters'", "missing k2"),
    "unknown": ({"k2": "110.0\nkk3 = 1.0"}, "field 'parameters.kk3'", "did you mean 'k3'?"),
    "unknown top": ({"delay_samples": "1\ndelay = 2"}, "field 'delay'", "did you mean 'delay_samples'?"),
    "inertia": ({"Jm": "-0.001"}, "field 'parameters.Jm'", "must be > 0 (an inertia, kg m^2), got -0.001"),
    "zero spring": ({"k3": "0"}, "field 'parameters.k3'", "must be > 0"),
    "kink": ({"k1_pos": "0.0"}, "field 'parameters.k1_pos'", "must be > 0"),
    "damper": ({"d2": "-1e-3"}, "field 'parameters.d2'", "must be >= 0"),
    "distance": ({"l1": "-0.02"}, "field 'parameters.l1'", "must be >= 0"),
    "gear": ({"k1_low": "120.0"}, "field 'parameters.k1_low'", "gear breakpoints out of order"),
    "half sample": ({"delay_samples": "1.5"}, "field 'delay_samples'",
                    "a whole number of samples (0.5 ms each), e.g. 1, got 1.5"),
    "float sample": ({"delay_samples": "2.0"}, "field 'delay_samples'", "a whole number of samples"),
    "long delay": ({"delay_samples": "9"}, "field 'delay_samples'", "delay line holds 4"),
    "zero delay": ({"delay_samples": "0"}, "field 'delay_samples'", "must be 1..4"),
    "nan": ({"d1": "nan"}, "field 'parameters.d1'", "must be finite, got nan"),
    "inf": ({"torque_limit": "inf"}, "field 'torque_limit'", "must be finite"),
    "huge int": ({"n": "1" + "0" * 400}, "field 'parameters.n'", "must be finite"),
    "no torque": ({"torque_limit": "0.0"}, "field 'torque_limit'", "must be > 0"),
    "string": ({"k2": '"110"'}, "field 'parameters.k2'", 'must be a number, got "110"'),
    "bool": ({"fm": "true"}, "field 'parameters.fm'", "must be a number, got true"),
    "NUL": ({"name": '"a\\u0000b"'}, "field 'name'", "control character U+0000"),
    "control": ({"description": '"a\\u001bb"'}, "field 'description'", "control character U+001B"),
    "name type": ({"name": "3"}, "field 'name'", "must be a string"),
    "empty name": ({"name": '""'}, "field 'name'", "must not be empty"),
}


@pytest.mark.parametrize("case", BAD_FILES)
def test_bad_plant_file_is_one_line(tmp_path, case):
    changes, where, problem = BAD_FILES[case]
    path = write(tmp_path, benchmark_text(**changes))
    with pytest.raises(PlantFileError) as info:
        load_plant(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {where}: ") and problem in message, message
    assert "\n" not in message and info.value.path == str(path)


@pytest.mark.parametrize("text, problem", [
    ("Jm = = 1", "not valid TOML"),
    ("name = 'x'", "field 'parameters': must be a table [parameters]"),
    ("parameters = 3", "field 'parameters': must be a table [parameters]"),
])
def test_not_a_plant_file(tmp_path, text, problem):
    path = write(tmp_path, text)
    with pytest.raises(PlantFileError, match=f"^{path}: ") as info:
        load_plant(path)
    assert problem in str(info.value) and "\n" not in str(info.value)


def test_unreadable_files(tmp_path):
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe name")
    for path, problem in [(tmp_path / "none.toml", "cannot read the file (No such file"),
                          (tmp_path, "cannot read the file"), (binary, "not UTF-8")]:
        with pytest.raises(PlantFileError) as info:
            load_plant(path)
        assert str(info.value).startswith(f"{path}: ") and problem in str(info.value)
    with pytest.raises(PlantFileError, match="cannot read the file"):
        load_plant("bad\0path.toml")


def test_values_are_kept_to_the_bit(tmp_path):
    """Values that are not short decimals still read back exactly (repr in to_toml)."""
    odd = {**TABLE_III, "Jm": math.pi / 600, "k1_low": 1 / 3 * 50}
    plant = Plant("odd", tuple(odd[k] for k in bm.PARAMETER_NAMES), torque_limit=0.1 + 0.2)
    again = load_plant(write(tmp_path, plant.to_toml()))
    assert again.parameters == plant.parameters and again.torque_limit == 0.1 + 0.2


def test_a_huge_file_is_refused_unread(tmp_path):
    path = write(tmp_path, "# " + "x" * (1 << 20))
    with pytest.raises(PlantFileError, match=r"larger than 1,048,576 bytes"):
        load_plant(path)
