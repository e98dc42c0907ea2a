"""The model sets: Mnom (Table III) and M1, M2 (``data/model_sets.csv``), and
:class:`ModelSets`, what a design is scored on (the benchmark's, or a user's plant)."""

from __future__ import annotations

import csv
from collections.abc import Mapping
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


@dataclass(frozen=True)
class ModelSets:
    """What a design is scored on: a plant's nominal model and its sets, with the
    loop's torque limit [Nm] and measurement delay [samples of 0.5 ms].

    ``models`` maps ``"nom"`` (one model), ``"M1"`` and ``"M2"`` to their models.
    The robustness runs keep the benchmark's gain x2.5 and 2-ms delay.
    """

    name: str
    models: Mapping[str, tuple[Model, ...]]
    torque_limit: float = bm.TORQUE_LIMIT
    delay_samples: int = bm.DELAY_SAMPLES

    @property
    def nominal(self) -> Model:
        return self.models["nom"][0]

    @property
    def is_benchmark(self) -> bool:
        """The benchmark's own models and limits (numbers compared, not names)."""
        return (self.torque_limit == bm.TORQUE_LIMIT and self.delay_samples == bm.DELAY_SAMPLES
                and dict(self.models) == model_sets())


@lru_cache(maxsize=1)
def benchmark_model_sets() -> ModelSets:
    """The benchmark's :class:`ModelSets`: Mnom, the shipped M1 and M2, 20 Nm, 0.5 ms."""
    return ModelSets("benchmark", model_sets())
