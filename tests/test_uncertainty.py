"""The uncertainty sets: the generator reproduces model_sets.csv; CSV and TOML sets files load;
bad ones give one line; write_sets_csv round-trips exactly."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, SHARED

from objectives import benchmark as bm
from objectives.models import model_sets
from objectives.plant_file import Plant, benchmark_plant
from objectives.uncertainty import (
    BENCHMARK_RECIPES,
    DRAWN_PARAMETERS,
    GROUPS,
    SetRecipe,
    SetsFileError,
    draw_set,
    load_sets,
    write_sets_csv,
)

MODEL_SETS = ROOT / "objectives" / "data" / "model_sets.csv"
RECIPE_TEXT = """[M1]
count = 10
seed = 1
Jm = 0.05
J = 0.15
K = 0.15
D = 0.3
F = 0.3

[M2]
count = 10
seed = 2
Jm = 0.10
J = 0.40
K = 0.40
D = 0.6
F = 0.6
"""
KEPT_NOMINAL = ("k1_pos", "n", "l1", "l2", "l3")


def csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def write(tmp_path: Path, text: str, name: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_groups_and_drawn_parameters():
    assert DRAWN_PARAMETERS == ("Jm", "Ja1", "Ja2", "Ja3", "k1_high", "k1_low", "k2", "k3",
                                "d1", "d2", "d3", "fm", "fa1", "fa2", "fa3")
    assert tuple(GROUPS) == ("Jm", "J", "K", "D", "F")
    assert set(DRAWN_PARAMETERS) | set(KEPT_NOMINAL) == set(bm.PARAMETER_NAMES)


def test_benchmark_recipes_are_section_7s():
    m1, m2 = BENCHMARK_RECIPES
    assert (m1.name, m1.count, m1.seed, dict(m1.ranges)) == (
        "M1", 10, 1, {"Jm": 0.05, "J": 0.15, "K": 0.15, "D": 0.3, "F": 0.3})
    assert (m2.name, m2.count, m2.seed, dict(m2.ranges)) == (
        "M2", 10, 2, {"Jm": 0.10, "J": 0.40, "K": 0.40, "D": 0.6, "F": 0.6})


@pytest.mark.parametrize("recipe", BENCHMARK_RECIPES, ids=lambda r: r.name)
def test_generator_reproduces_model_sets_csv(recipe):
    """The key check: every value of M1 and M2 in model_sets.csv, == to the bit."""
    rows = [row for row in csv_rows(MODEL_SETS) if row["set"] == recipe.name]
    drawn = draw_set(benchmark_plant().parameters, recipe)
    assert len(drawn) == len(rows) == 10
    for model, row in zip(drawn, rows):
        assert (model.set_name, model.index) == (row["set"], int(row["index"]))
        assert model.parameters == tuple(float(row[k]) for k in bm.PARAMETER_NAMES), model.name
    assert drawn == model_sets()[recipe.name]


def test_the_package_csv_is_the_shared_one():
    shared = SHARED / "model_sets.csv"
    if not shared.exists():
        pytest.fail(f"missing {shared} (the shared/ folder must sit beside the repo)")
    assert MODEL_SETS.read_bytes() == shared.read_bytes()


def test_draws_stay_in_range_and_follow_the_plant():
    """Another plant's draws scale with its nominal values, within each group's range."""
    nominal = np.array(benchmark_plant().parameters) * 2
    recipe = SetRecipe("M2", 37, 5, {"Jm": 0.1, "J": 0.4, "K": 0.0, "D": 0.6, "F": 0.6})
    models = draw_set(tuple(nominal), recipe)
    assert [m.index for m in models] == list(range(37)) and {m.set_name for m in models} == {"M2"}
    factors = np.array([m.parameters for m in models]) / nominal
    for group, members in GROUPS.items():
        r = recipe.ranges[group]
        for p in members:
            f = factors[:, bm.PARAMETER_NAMES.index(p)]
            assert np.all(f >= 1 / (1 + r) * (1 - 1e-3)) and np.all(f <= (1 + r) * (1 + 1e-3)), p
            assert r == 0 or np.ptp(np.log(f)) > math.log1p(r)   # the design spreads over the range
    for p in KEPT_NOMINAL:
        assert np.all(factors[:, bm.PARAMETER_NAMES.index(p)] == 1.0)
    assert all(float("%.4g" % v) == v for m in models for v in m.parameters)


def test_one_model_and_bad_recipes():
    assert len(draw_set(benchmark_plant().parameters, SetRecipe("M1", 1, 0, dict.fromkeys(GROUPS, 0.1)))) == 1
    with pytest.raises(ValueError, match="missing"):
        SetRecipe("M1", 3, 0, {"Jm": 0.1})
    with pytest.raises(ValueError, match="nominal has 19 values"):
        draw_set(benchmark_plant().parameters[:-1], BENCHMARK_RECIPES[0])
    with pytest.raises(ValueError, match="count 0"):
        SetRecipe("M1", 0, 0, dict.fromkeys(GROUPS, 0.1))


def test_csv_and_toml_sets_load(tmp_path):
    plant = benchmark_plant()
    expected = {name: model_sets()[name] for name in ("M1", "M2")}
    assert load_sets(MODEL_SETS, plant) == expected
    assert load_sets(write(tmp_path, RECIPE_TEXT, "sets.toml"), plant) == expected
    assert load_sets("benchmark", plant) == expected
    # a recipe follows the plant it is given
    heavy = Plant("heavy", tuple(v * 10 for v in plant.parameters))
    drawn = load_sets(write(tmp_path, RECIPE_TEXT.replace("count = 10\nseed = 2", "count = 3\nseed = 7"),
                            "other.toml"), heavy)
    assert len(drawn["M1"]) == 10 and len(drawn["M2"]) == 3
    assert drawn["M2"] == draw_set(heavy.parameters, SetRecipe("M2", 3, 7, BENCHMARK_RECIPES[1].ranges))


def test_write_sets_csv_round_trips_exactly(tmp_path):
    path = tmp_path / "out.csv"
    write_sets_csv(model_sets(), path)   # nom is left out
    assert path.read_bytes() == MODEL_SETS.read_bytes()
    # values that are not short decimals survive too
    odd = draw_set(tuple(v * math.pi for v in benchmark_plant().parameters), BENCHMARK_RECIPES[0])
    odd = tuple(type(m)(m.set_name, m.index, tuple(v / 3 for v in m.parameters)) for m in odd)
    sets = {"M1": odd, "M2": odd[:4]}
    write_sets_csv(sets, path)
    back = load_sets(path, benchmark_plant())
    assert back["M1"] == odd
    assert [m.parameters for m in back["M2"]] == [m.parameters for m in odd[:4]]
    assert [(m.set_name, m.index) for m in back["M2"]] == [("M2", i) for i in range(4)]


def model_csv(*rows: str, header: str = ",".join(("set", "index", *bm.PARAMETER_NAMES))) -> str:
    return "\n".join((header, *rows)) + "\n"


def row(set_name: str = "M1", index: str = "0", **changes: str) -> str:
    values = {k: repr(v) for k, v in bm.NOMINAL_PARAMETERS.items()} | changes
    return ",".join((set_name, index, *(values[k] for k in bm.PARAMETER_NAMES)))


GOOD = (row("M1", "0"), row("M2", "0"))
BAD_CSV = {
    "negative inertia": ((row("M1", "0", Ja2="-0.02"), GOOD[1]), "line 2, column 'Ja2'", "must be > 0"),
    "word": ((GOOD[0], row("M2", "0", k3="stiff")), "line 3, column 'k3'", 'must be a number, got "stiff"'),
    "nan": ((GOOD[0], row("M2", "0", d1="nan")), "line 3, column 'd1'", "must be finite"),
    "gear": ((row("M1", "0", k1_low="200.0"), GOOD[1]), "line 2, column 'k1_low'", "gear breakpoints"),
    "no M2": ((GOOD[0], row("M1", "1")), "column 'set'", "has no model of M2"),
    "set": ((*GOOD, row("M3", "0")), "line 4, column 'set'", 'must be M1 or M2, got "M3"'),
    "nom": ((row("nom", "0"), *GOOD), "line 2, column 'set'", "the nominal model is the plant's own"),
    "index gap": ((*GOOD, row("M1", "2")), "line 4, column 'index'", "must be 1, got \"2\""),
    "fields": ((GOOD[0] + ",1.0", GOOD[1]), "line 2", "has 23 fields, the header 22"),
}


@pytest.mark.parametrize("case", BAD_CSV)
def test_bad_csv_is_one_line(tmp_path, case):
    rows, where, problem = BAD_CSV[case]
    path = write(tmp_path, model_csv(*rows), "sets.csv")
    with pytest.raises(SetsFileError) as info:
        load_sets(path, benchmark_plant())
    message = str(info.value)
    assert message.startswith(f"{path}: {where}: ") and problem in message, message
    assert "\n" not in message


@pytest.mark.parametrize("header, problem", [
    ("set,index," + ",".join(bm.PARAMETER_NAMES[:-1]), "missing the columns l3"),
    ("set,index,JM," + ",".join(bm.PARAMETER_NAMES[1:]), "unknown column \"JM\"; did you mean 'Jm'?"),
    ("set,index,Jm," + ",".join(bm.PARAMETER_NAMES), "column \"Jm\" appears twice"),
])
def test_bad_csv_header(tmp_path, header, problem):
    path = write(tmp_path, model_csv(*GOOD, header=header), "sets.csv")
    with pytest.raises(SetsFileError) as info:
        load_sets(path, benchmark_plant())
    assert str(info.value).startswith(f"{path}: line 1 (the header): ") and problem in str(info.value)


BAD_TOML = {
    "missing group": (("F = 0.3\n", ""), "field 'M1'", "missing F"),
    "unknown key": (("F = 0.3\n", "F = 0.3\nG = 0.1\n"), "field 'M1.G'", "unknown key"),
    "negative range": (("K = 0.15", "K = -0.15"), "field 'M1.K'", "must be >= 0"),
    "inf range": (("K = 0.15", "K = inf"), "field 'M1.K'", "must be finite"),
    "string range": (("K = 0.15", "K = '15%'"), "field 'M1.K'", "must be a number"),
    "count": (("count = 10\nseed = 1", "count = 0\nseed = 1"), "field 'M1.count'", "must be 1..1,000"),
    "float count": (("count = 10\nseed = 1", "count = 10.0\nseed = 1"), "field 'M1.count'", "whole number"),
    "seed": (("seed = 2", "seed = -1"), "field 'M2.seed'", "must be 0..4,294,967,295"),
    "no M2": (("[M2]", "[M3]"), "field 'M3'", "unknown key; did you mean 'M2'?"),
    "not TOML": (("[M2]", "[M2"), "", "not valid TOML"),
    "wide": (("K = 0.15", "K = 1e6"), "field 'M1.K'", "gear breakpoints out of order"),
}


@pytest.mark.parametrize("case", BAD_TOML)
def test_bad_recipe_is_one_line(tmp_path, case):
    (old, new), where, problem = BAD_TOML[case]
    assert old in RECIPE_TEXT
    path = write(tmp_path, RECIPE_TEXT.replace(old, new, 1), "sets.toml")
    with pytest.raises(SetsFileError) as info:
        load_sets(path, benchmark_plant())
    message = str(info.value)
    assert message.startswith(f"{path}: {where}: " if where else f"{path}: ") and problem in message, message
    assert "\n" not in message


def test_bad_sets_paths(tmp_path):
    plant = benchmark_plant()
    with pytest.raises(SetsFileError, match=r"must end \.csv .* or \.toml"):
        load_sets(write(tmp_path, RECIPE_TEXT, "sets.txt"), plant)
    with pytest.raises(SetsFileError, match="cannot read the file"):
        load_sets(tmp_path / "none.csv", plant)
    with pytest.raises(SetsFileError, match="is empty"):
        load_sets(write(tmp_path, "", "empty.csv"), plant)
