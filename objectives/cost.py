"""The cost V (paper eq. 16-19, weights of BENCHMARK.md §5)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from objectives import benchmark as bm


def weighted_sum(measures: Mapping[str, float] | Sequence[float]) -> float:
    """gamma * sum_i alpha_i m_i over the 15 measures (a mapping or a sequence
    in :data:`~objectives.benchmark.MEASURE_NAMES` order)."""
    values = [measures[k] for k in bm.MEASURE_NAMES] if isinstance(measures, Mapping) else measures
    if len(values) != len(bm.WEIGHTS):
        raise ValueError(f"expected {len(bm.WEIGHTS)} measures, got {len(values)}")
    return float(sum(w * m for w, m in zip(bm.WEIGHTS, values)))


def worst_case(measures_per_model: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """The maximum of each measure over a model set (the M1 / M2 columns)."""
    return {k: max(m[k] for m in measures_per_model) for k in bm.MEASURE_NAMES}


def c2_share(v1: float, v2: float) -> float:
    """C2's part of V: beta_1 V1 + beta_2 V2 (what tuning C2 alone minimizes)."""
    return bm.BETA_1 * v1 + bm.BETA_2 * v2


def total_cost(v_nom: float, v1: float, v2: float) -> float:
    """V = beta_nom V_nom + beta_1 V1 + beta_2 V2."""
    return bm.BETA_NOM * v_nom + c2_share(v1, v2)
