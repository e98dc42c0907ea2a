"""A plant file and its uncertainty sets, as what designs are scored on.

:func:`load_model_sets` turns a plant (:mod:`objectives.plant_file`) and its
sets (:mod:`objectives.uncertainty`: explicit models, or a recipe) into the
:class:`~objectives.models.ModelSets` an evaluator takes. Without sets, a plant
other than the benchmark's gets sets drawn around its nominal model by the
benchmark's own recipe (BENCHMARK.md section 7: M1 5 / 15 / 30 %, M2 10 / 40 / 60 %).
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

from objectives.models import ModelSets, benchmark_model_sets
from objectives.plant_file import BENCHMARK, load_plant
from objectives.uncertainty import BENCHMARK_RECIPES, draw_set, load_sets


def load_model_sets(plant: str | os.PathLike = BENCHMARK,
                    sets: str | os.PathLike | None = None) -> ModelSets:
    """The :class:`ModelSets` of a plant file (or ``"benchmark"``) and a sets
    file (CSV of models or TOML recipe; default: the shipped sets for the
    benchmark, the benchmark's recipe around any other plant).

    Raises :class:`~objectives.plant_file.PlantFileError` or
    :class:`~objectives.uncertainty.SetsFileError` (one line each).
    """
    loaded = load_plant(plant)
    if sets is None and loaded.is_benchmark:
        return benchmark_model_sets()
    drawn = (load_sets(sets, loaded) if sets is not None
             else {recipe.name: draw_set(loaded.parameters, recipe) for recipe in BENCHMARK_RECIPES})
    models = ModelSets(loaded.name, {"nom": (loaded.nominal_model(),), **drawn},
                       loaded.torque_limit, loaded.delay_samples)
    return benchmark_model_sets() if models.is_benchmark else models


def models_record(models: ModelSets) -> dict[str, Any] | None:
    """What a stored study keeps of its models, so that it never resumes on
    another plant: None for the benchmark's (studies stored before plant files
    existed have none), else the plant's name, limits and a digest of every
    model's numbers."""
    if models.is_benchmark:
        return None
    numbers = {name: [list(m.parameters) for m in group] for name, group in models.models.items()}
    digest = hashlib.sha256(json.dumps([numbers, models.torque_limit, models.delay_samples],
                                       sort_keys=True).encode()).hexdigest()
    return {"name": models.name, "torque_limit": models.torque_limit,
            "delay_samples": models.delay_samples,
            "models": {name: len(group) for name, group in models.models.items()},
            "sha256": digest}
