"""The model sets: Mnom (Table III) and M1, M2 (``data/model_sets.csv``)."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from objectives import benchmark as bm

SET_NAMES: tuple[str, ...] = ("nom", "M1", "M2")


@dataclass(frozen=True)
class Model:
    """One plant: its set (``nom``, ``M1`` or ``M2``), index and parameters."""

    set_name: str
    index: int
    parameters: tuple[float, ...]  # in benchmark.PARAMETER_NAMES order

    @property
    def name(self) -> str:
        return "Mnom" if self.set_name == "nom" else f"{self.set_name}[{self.index}]"

    @property
    def parameter_vector(self) -> np.ndarray:
        return np.array(self.parameters, dtype=float)


NOMINAL = Model("nom", 0, tuple(bm.NOMINAL_PARAMETERS[k] for k in bm.PARAMETER_NAMES))


@lru_cache(maxsize=1)
def model_sets() -> dict[str, tuple[Model, ...]]:
    """``{"nom": (Mnom,), "M1": (10 models), "M2": (10 models)}``."""
    sets: dict[str, list[Model]] = {"nom": [NOMINAL], "M1": [], "M2": []}
    text = resources.files("objectives").joinpath("data/model_sets.csv").read_text()
    for row in csv.DictReader(text.splitlines()):
        values = tuple(float(row[k]) for k in bm.PARAMETER_NAMES)
        sets[row["set"]].append(Model(row["set"], int(row["index"]), values))
    return {name: tuple(models) for name, models in sets.items()}


def all_models() -> tuple[Model, ...]:
    """Mnom, then M1 and M2 in file order: the 21 models."""
    sets = model_sets()
    return sets["nom"] + sets["M1"] + sets["M2"]
