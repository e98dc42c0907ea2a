"""The cost against the paper's tables (BENCHMARK.md §5 tolerances)."""

import pytest

from objectives import benchmark as bm
from objectives.cost import total_cost, weighted_sum, worst_case

# Paper Table I: solutions A-D on M1, measures in MEASURE_NAMES order, then V1.
TABLE_I = {
    "A": ([8.22, 2.56, 5.39, 1.58, 7.78, 2.82, 4.88, 1.40, 2.04, 1.25, 1.04, 0.95, 2.67, 12.1, 1.53], 82.5),
    "B": ([8.57, 2.43, 5.56, 1.74, 8.22, 2.82, 5.13, 1.56, 2.13, 1.47, 0.77, 0.55, 1.05, 12.0, 1.52], 80.8),
    "C": ([9.75, 3.41, 5.34, 2.12, 9.37, 4.02, 4.20, 1.90, 1.79, 1.52, 0.71, 0.69, 1.85, 11.0, 1.43], 84.8),
    "D": ([9.11, 3.22, 5.28, 1.77, 8.64, 3.68, 4.59, 1.57, 1.68, 1.05, 0.77, 0.71, 1.66, 11.3, 1.46], 80.5),
}
# Paper Table II: V_nom, V1, V2, V.
TABLE_II = {
    "A": (64.6, 82.5, 82.6, 146.0),
    "B": (58.8, 80.8, 84.2, 141.4),
    "C": (64.8, 84.8, 84.1, 148.9),
    "D": (62.0, 80.5, 81.6, 142.2),
}


# The tables print rounded numbers, so a recomputed value may differ from the
# printed one by the rounding of the inputs propagated through the weights,
# plus the rounding of the printed result: that bound is what a gap may be.
# BENCHMARK.md quotes 0.05 (Table I) and 0.02 (Table II); measured, the
# largest gaps are 0.051 (Table I, D) and 0.06 (Table II, B): see docs/reconstruction.md.
# The tests check each gap against the measured gap plus a margin (tight, so
# a change to the cost shows), and that margin against the rounding bound (so
# the tight tolerance stays explained by the rounding of the printed tables).
HALF_UNIT_TABLE_I = [0.005] * 14 + [0.005]
HALF_UNIT_TABLE_I[13] = 0.05  # T_MAX is printed with one decimal
TOLERANCE_TABLE_I = 0.06  # measured: <= 0.051
TOLERANCE_TABLE_II = 0.07  # measured: <= 0.06


def rounding_bound_table_i():
    """Table I's V1 gap allowed by rounding: 0.246."""
    return sum(w * h for w, h in zip(bm.WEIGHTS, HALF_UNIT_TABLE_I)) + 0.05


def rounding_bound_table_ii():
    """Table II's V gap allowed by rounding: 0.145."""
    return 0.05 * (bm.BETA_NOM + bm.BETA_1 + bm.BETA_2) + 0.05


def test_tolerances_lie_within_the_rounding_of_the_printed_tables():
    assert TOLERANCE_TABLE_I <= rounding_bound_table_i()
    assert TOLERANCE_TABLE_II <= rounding_bound_table_ii()


@pytest.mark.parametrize("solution", sorted(TABLE_I))
def test_table_one_v1_from_measures(solution):
    measures, v1 = TABLE_I[solution]
    assert weighted_sum(measures) == pytest.approx(v1, abs=TOLERANCE_TABLE_I)


@pytest.mark.parametrize("solution", sorted(TABLE_II))
def test_table_two_total_cost(solution):
    v_nom, v1, v2, v = TABLE_II[solution]
    assert total_cost(v_nom, v1, v2) == pytest.approx(v, abs=TOLERANCE_TABLE_II)


def test_weighted_sum_accepts_mapping_and_rejects_wrong_length():
    measures, v1 = TABLE_I["A"]
    assert weighted_sum(dict(zip(bm.MEASURE_NAMES, measures))) == weighted_sum(measures)
    with pytest.raises(ValueError):
        weighted_sum(measures[:-1])


def test_worst_case_is_the_maximum_per_measure():
    a = dict(zip(bm.MEASURE_NAMES, TABLE_I["A"][0]))
    c = dict(zip(bm.MEASURE_NAMES, TABLE_I["C"][0]))
    worst = worst_case([a, c])
    assert worst["e1"] == 9.75 and worst["T_NOISE"] == 2.67 and worst["T_MAX"] == 12.1
