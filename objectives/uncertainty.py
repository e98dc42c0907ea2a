"""The uncertainty sets M1 and M2 of a plant: explicit models, or drawn from a recipe.

A sets file is either a CSV of the ``data/model_sets.csv`` form (columns
``set,index,<PARAMETER_NAMES>``) or a TOML recipe like ``plants/benchmark_sets.toml``::

    [M1]
    count = 10        # models, 1..1000
    seed = 1          # the Sobol design's seed, 0..2**32-1
    Jm = 0.05         # each group's relative range r >= 0
    J = 0.15
    K = 0.15
    D = 0.3
    F = 0.3
    [M2]
    ...

:func:`draw_set` draws a recipe exactly as BENCHMARK.md §7 drew ``model_sets.csv``,
so the benchmark's recipe reproduces that file value for value.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

from objectives import benchmark as bm
from objectives.models import Model
from objectives.plant_file import (
    BENCHMARK,
    FileProblem,
    ParameterError,
    Plant,
    check_number,
    check_parameters,
    check_text,
    closest,
    field_name,
    read_text,
    read_toml,
    shown,
)

#: The drawn parameters by group (BENCHMARK.md §7); the others stay nominal.
GROUPS: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "Jm": ("Jm",), "J": ("Ja1", "Ja2", "Ja3"), "K": ("k1_high", "k1_low", "k2", "k3"),
    "D": ("d1", "d2", "d3"), "F": ("fm", "fa1", "fa2", "fa3"),
})
#: The Sobol design's columns, in order.
DRAWN_PARAMETERS: tuple[str, ...] = tuple(p for group in GROUPS.values() for p in group)
SETS: tuple[str, ...] = ("M1", "M2")
MAX_MODELS = 1000
MAX_SEED = 2**32 - 1
RECIPE_KEYS: tuple[str, ...] = ("count", "seed", *GROUPS)
COLUMNS: tuple[str, ...] = ("set", "index", *bm.PARAMETER_NAMES)


class SetsFileError(FileProblem):
    """A sets file that cannot be used; ``str()`` names the file, the field (or row and column) and the fix."""


@dataclass(frozen=True)
class SetRecipe:
    """How to draw one set: ``count`` models, the Sobol ``seed`` and each group's range."""

    name: str                      # "M1" or "M2"
    count: int
    seed: int
    ranges: Mapping[str, float]    # group -> relative range r (factor in [1/(1+r), 1+r], log-uniform)

    def __post_init__(self) -> None:
        missing = [g for g in GROUPS if g not in self.ranges]
        if missing or self.count < 1:
            raise ValueError(f"SetRecipe {self.name!r}: needs count >= 1 and a range for every group "
                             f"({', '.join(GROUPS)}); missing {missing}, count {self.count}")


def draw_set(nominal: Sequence[float], recipe: SetRecipe) -> tuple[Model, ...]:
    """The ``recipe.count`` models of ``recipe`` around the ``nominal`` parameters.

    Model ``i``'s parameter ``p`` is ``nominal_p * exp((2u - 1) ln(1 + r))`` for the
    draw ``u`` of row ``i``, column ``DRAWN_PARAMETERS.index(p)`` of a scrambled
    Sobol design, rounded to four significant digits; k1_pos, n and l1..l3 stay nominal.
    """
    if len(nominal) != len(bm.PARAMETER_NAMES):
        raise ValueError(f"draw_set: nominal has {len(nominal)} values; give the "
                         f"{len(bm.PARAMETER_NAMES)} of PARAMETER_NAMES in that order")
    n = 2 ** math.ceil(math.log2(recipe.count))   # a power of two keeps Sobol's balance
    from scipy.stats import qmc  # 0.8 s to import: only where sets are drawn (not for show)

    draws = qmc.Sobol(d=len(DRAWN_PARAMETERS), scramble=True, seed=recipe.seed).random(n)[:recipe.count]
    column = {p: j for j, p in enumerate(DRAWN_PARAMETERS)}
    spread = {p: math.log1p(recipe.ranges[g]) for g, group in GROUPS.items() for p in group}
    models = []
    for i, row in enumerate(draws):
        values = [float("%.4g" % (v * math.exp((2 * float(row[column[p]]) - 1) * spread[p])))
                  if p in column else float(v) for p, v in zip(bm.PARAMETER_NAMES, nominal)]
        models.append(Model(recipe.name, i, tuple(values)))
    return tuple(models)


def load_sets(path: str | os.PathLike, plant: Plant) -> dict[str, tuple[Model, ...]]:
    """``{"M1": (...), "M2": (...)}`` from a sets file (``.csv`` models or ``.toml`` recipes).

    A recipe is drawn around ``plant``'s nominal parameters; ``"benchmark"`` is the
    package's ``plants/benchmark_sets.toml``.

    Raises
    ------
    SetsFileError
        The file cannot be read or is not valid (one line: file, field or row and column, fix).
    """
    if os.fspath(path) == BENCHMARK:
        with resources.as_file(_BENCHMARK_SETS) as file:
            return {r.name: _drawn(file, r, plant) for r in recipes_from_toml(file)}
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return _sets_from_csv(path)
    if suffix == ".toml":
        return {r.name: _drawn(path, r, plant) for r in recipes_from_toml(path)}
    raise SetsFileError(path, "", "must end .csv (explicit models) or .toml (recipes); rename it")


def write_sets_csv(sets: Mapping[str, Sequence[Model]], path: str | os.PathLike) -> None:
    """Write ``sets`` in the ``model_sets.csv`` form, values as ``repr(float)`` so they read back exactly.

    Each model's row takes its set's key and its position in the set as ``set`` and
    ``index``; a ``nom`` set (the plant's own model) is left out, as in ``model_sets.csv``.
    """
    out = io.StringIO()
    writer = csv.writer(out)   # csv's \r\n line ends, as model_sets.csv has
    writer.writerow(COLUMNS)
    for name, models in sets.items():
        if name != "nom":
            writer.writerows([name, i, *map(repr, map(float, m.parameters))] for i, m in enumerate(models))
    Path(path).write_text(out.getvalue(), encoding="utf-8", newline="")


def _drawn(path: str | os.PathLike, recipe: SetRecipe, plant: Plant) -> tuple[Model, ...]:
    """``draw_set`` of ``recipe``, each model checked as a plant's parameters are."""
    models = draw_set(plant.parameters, recipe)
    for model in models:
        try:
            check_parameters(dict(zip(bm.PARAMETER_NAMES, model.parameters)))
        except ParameterError as exc:
            group = next((g for g, members in GROUPS.items() if exc.name in members), None)
            where = field_name(f"{recipe.name}.{group}" if group else recipe.name)
            raise SetsFileError(path, where, f"draws model {model.index}, not a valid plant ({exc.name}: "
                                f"{exc}); narrow the range") from None
    return models


def recipes_from_toml(path: str | os.PathLike) -> tuple[SetRecipe, ...]:
    """The checked recipes of M1 and M2 in the TOML file at ``path``."""
    raw = read_toml(path, SetsFileError, "a sets file (.toml recipes)")
    for key in raw:
        if key not in (*SETS, "description"):
            raise SetsFileError(path, field_name(key), "unknown key" + closest(key, SETS)
                                + " (allowed: M1, M2, description)")
    if "description" in raw:
        try:
            check_text(raw["description"], 2000)
        except ValueError as exc:
            raise SetsFileError(path, "field 'description'", str(exc)) from None
    return tuple(_recipe(path, name, raw.get(name)) for name in SETS)


def _recipe(path: str | os.PathLike, name: str, table: Any) -> SetRecipe:
    if not isinstance(table, dict):
        got = "missing" if table is None else f"got {shown(table)}"
        raise SetsFileError(path, field_name(name), f"must be a table [{name}] with count, seed and the "
                            f"ranges {', '.join(GROUPS)} ({got})")
    for key in table:
        if key not in RECIPE_KEYS:
            raise SetsFileError(path, field_name(f"{name}.{key}"), "unknown key" + closest(key, RECIPE_KEYS)
                                + f" (allowed: {', '.join(RECIPE_KEYS)})")
    missing = [k for k in RECIPE_KEYS if k not in table]
    if missing:
        raise SetsFileError(path, field_name(name), f"missing {', '.join(missing)} (every one is required)")
    count = _whole(path, f"{name}.count", table["count"], 1, MAX_MODELS, "models")
    seed = _whole(path, f"{name}.seed", table["seed"], 0, MAX_SEED, "a seed")
    ranges = {}
    for group in GROUPS:
        try:
            r = check_number(table[group])
        except ValueError as exc:
            raise SetsFileError(path, field_name(f"{name}.{group}"), str(exc)) from None
        if r < 0:
            raise SetsFileError(path, field_name(f"{name}.{group}"), f"must be >= 0 (a relative range: "
                                f"factors in [1/(1+r), 1+r]), got {shown(r)}")
        ranges[group] = r
    return SetRecipe(name, count, seed, MappingProxyType(ranges))


def _whole(path: str | os.PathLike, key: str, value: Any, low: int, high: int, what: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise SetsFileError(path, field_name(key), f"must be a whole number ({what}), got {shown(value)}")
    if not low <= value <= high:
        raise SetsFileError(path, field_name(key), f"must be {low}..{high:,} ({what}), got {shown(value)}")
    return value


def _sets_from_csv(path: str | os.PathLike) -> dict[str, tuple[Model, ...]]:
    """The checked models of a CSV of the ``model_sets.csv`` form."""
    text = read_text(path, SetsFileError, "a sets file (.csv models)")
    reader = csv.reader(io.StringIO(text, newline=""))
    sets: dict[str, list[Model]] = {name: [] for name in SETS}
    try:
        header = next(reader, None)
        if header is None:
            raise SetsFileError(path, "", f"is empty; expected the header {','.join(COLUMNS)}")
        _check_header(path, header)
        for row in reader:
            if any(cell.strip() for cell in row):   # blank lines are passed over
                model = _row_model(path, reader.line_num, dict(zip(header, row)), len(row) - len(header), sets)
                sets[model.set_name].append(model)
    except csv.Error as exc:
        raise SetsFileError(path, f"line {reader.line_num}", f"not valid CSV ({exc})") from None
    for name, models in sets.items():
        if not models:
            raise SetsFileError(path, "column 'set'", f"has no model of {name}; M1 and M2 need one at least")
    return {name: tuple(models) for name, models in sets.items()}


def _check_header(path: str | os.PathLike, header: list[str]) -> None:
    where = "line 1 (the header)"
    for i, column in enumerate(header):
        if column not in COLUMNS:
            raise SetsFileError(path, where, f"unknown column {shown(column)}" + closest(column, COLUMNS)
                                + f" (the columns: {','.join(COLUMNS)})")
        if column in header[:i]:
            raise SetsFileError(path, where, f"column {shown(column)} appears twice; keep one")
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise SetsFileError(path, where, f"missing the columns {', '.join(missing)} (all 20 parameters "
                            "of Table III are required)")


def _row_model(path: str | os.PathLike, line: int, row: dict[str, str], extra: int,
               sets: Mapping[str, list[Model]]) -> Model:
    """The model of the CSV row at ``line`` (the next of its set)."""
    if extra:
        raise SetsFileError(path, f"line {line}", f"has {len(COLUMNS) + extra} fields, the header "
                            f"{len(COLUMNS)}; one value a column")
    name = row["set"]
    if name not in sets:
        raise SetsFileError(path, f"line {line}, column 'set'", f"must be M1 or M2, got {shown(name)}"
                            + (" (the nominal model is the plant's own)" if name == "nom" else ""))
    expected = len(sets[name])
    if row["index"].strip() != str(expected):
        raise SetsFileError(path, f"line {line}, column 'index'", f"must be {expected}, got "
                            f"{shown(row['index'])} (each set's indices run 0..n-1 in file order)")
    if expected >= MAX_MODELS:
        raise SetsFileError(path, f"line {line}", f"{name} has more than {MAX_MODELS} models; drop some")
    values: dict[str, float] = {}
    for key in bm.PARAMETER_NAMES:
        try:
            values[key] = float(row[key])
        except ValueError:
            raise SetsFileError(path, f"line {line}, column '{key}'",
                                f"must be a number, got {shown(row[key])}") from None
    try:
        parameters = check_parameters(values)
    except ParameterError as exc:
        raise SetsFileError(path, f"line {line}, column '{exc.name}'", str(exc)) from None
    return Model(name, expected, parameters)


_BENCHMARK_SETS = resources.files("objectives").joinpath("plants/benchmark_sets.toml")
with resources.as_file(_BENCHMARK_SETS) as _file:
    #: M1 and M2 of BENCHMARK.md §7, from ``plants/benchmark_sets.toml``.
    BENCHMARK_RECIPES: tuple[SetRecipe, ...] = recipes_from_toml(_file)
