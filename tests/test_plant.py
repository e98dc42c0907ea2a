"""The CasADi plant: gear function, linearization (paper eq. 13-15), resonances."""

import math

import casadi as ca
import numpy as np
import pytest

from objectives import benchmark as bm
from objectives.models import NOMINAL, all_models
from objectives.plant import (
    N_STATES,
    gear_torque,
    linearize,
    linearize_output,
    resonance_frequencies_hz,
    rhs_function,
    tool_acceleration,
)

P = bm.NOMINAL_PARAMETERS
KL, KH, KPOS = P["k1_low"], P["k1_high"], P["k1_pos"]
KM = (KL + KH) / 2


def g(delta, width=None):
    return float(gear_torque(ca.DM(delta), KL, KH, KPOS, width))


def test_gear_is_odd_and_continuous():
    deltas = np.linspace(-0.2, 0.2, 4001)
    values = np.array([g(d) for d in deltas])
    assert np.allclose(values, -values[::-1], atol=1e-12)
    # continuity: no jump larger than the steepest slope allows
    assert np.max(np.abs(np.diff(values))) <= KH * (deltas[1] - deltas[0]) * (1 + 1e-9)


@pytest.mark.parametrize("delta, slope", [(0.01, KL), (0.04, KM), (0.06, KM), (0.1, KH), (-0.1, KH), (-0.02, KL)])
def test_gear_slopes(delta, slope):
    h = 1e-6
    assert (g(delta + h) - g(delta - h)) / (2 * h) == pytest.approx(slope, rel=1e-7)


def test_gear_segment_breakpoints():
    assert g(KPOS / 2) == pytest.approx(KL * KPOS / 2)
    assert g(KPOS) == pytest.approx(KL * KPOS / 2 + KM * KPOS / 2)
    assert g(2 * KPOS) == pytest.approx(KL * KPOS / 2 + KM * KPOS / 2 + KH * KPOS)


@pytest.mark.parametrize("width", [2e-3, 5e-4])
def test_smooth_gear_is_within_its_stated_distance(width):
    """|g_smooth - g| <= max(km - kl, kh - km) * eps * ln 2 (each softplus ramp
    is at most eps ln 2 above max(s, 0), at its own kink)."""
    bound = max(KM - KL, KH - KM) * width * math.log(2)
    deltas = np.concatenate([np.linspace(-0.2, 0.2, 4001), [KPOS / 2, KPOS, -KPOS]])
    gap = max(abs(g(d, width) - g(d)) for d in deltas)
    assert gap <= bound * (1 + 1e-6)
    assert gap >= 0.9 * bound  # attained at the kinks: the bound is tight


def explicit_matrices(params):
    """Paper eq. 4-7 and 13-15, written out as a test oracle."""
    p = dict(zip(bm.PARAMETER_NAMES, params))
    J = np.diag([p["Jm"], p["Ja1"], p["Ja2"], p["Ja3"]])
    d1, d2, d3 = p["d1"], p["d2"], p["d3"]
    D = np.array([[d1, -d1, 0, 0], [-d1, d1 + d2, -d2, 0], [0, -d2, d2 + d3, -d3], [0, 0, -d3, d3]])
    F = np.diag([p["fm"], p["fa1"], p["fa2"], p["fa3"]])

    def stiffness(k1):
        k2, k3 = p["k2"], p["k3"]
        return np.array([[k1, -k1, 0, 0], [-k1, k1 + k2, -k2, 0], [0, -k2, k2 + k3, -k3], [0, 0, -k3, k3]])

    Jinv = np.linalg.inv(J)

    def A(k1):
        return np.block([[np.zeros((4, 4)), np.eye(4)], [-Jinv @ stiffness(k1), -Jinv @ (D + F)]])

    B = np.vstack([np.zeros((4, 4)), Jinv])
    C = np.array([[1, 0, 0, 0, 0, 0, 0, 0]])
    E = np.array([[0, p["l1"] / p["n"], p["l2"] / p["n"], p["l3"] / p["n"], 0, 0, 0, 0]])
    slopes = {"low": p["k1_low"], "mid": (p["k1_low"] + p["k1_high"]) / 2, "high": p["k1_high"]}
    return A, B, C, E, slopes


@pytest.mark.parametrize("model", all_models()[:3] + all_models()[-2:], ids=lambda m: m.name)
@pytest.mark.parametrize("slope", ["low", "mid", "high"])
def test_linearization_matches_equation_13(model, slope):
    A_ref, B_ref, C_ref, E_ref, slopes = explicit_matrices(model.parameters)
    A, B, C, E, Bv = linearize(model.parameter_vector, slope)
    assert np.allclose(A, A_ref(slopes[slope]), rtol=1e-12, atol=1e-9)
    assert np.allclose(B, B_ref[:, [0]], rtol=1e-12)
    assert np.allclose(Bv, B_ref[:, [3]], rtol=1e-12)
    assert np.array_equal(C, C_ref)
    assert np.allclose(E, E_ref, rtol=1e-12)


@pytest.mark.parametrize("slope, expected", [("high", [12.39, 19.10, 54.28]), ("low", [8.76, 14.41, 41.19])])
def test_resonance_frequencies(slope, expected):
    assert resonance_frequencies_hz(NOMINAL.parameter_vector, slope) == pytest.approx(expected, abs=0.006)


@pytest.mark.parametrize("model", [NOMINAL, all_models()[-1]], ids=lambda m: m.name)
def test_tool_acceleration_is_the_derivative_of_the_tool_velocity(model):
    """a (BENCHMARK.md §9) against a central difference of the tool velocity
    (l1 dqa1 + l2 dqa2 + l3 dqa3)/n along an adaptive solution, inputs held."""
    import scipy.integrate

    p = model.parameter_vector
    f = rhs_function()
    x_sym = ca.SX.sym("x", N_STATES)
    um, v = 3.0, -1.5
    a_of = ca.Function("a", [x_sym], [tool_acceleration(x_sym, um, v, p)])
    rng = np.random.default_rng(9)
    x0 = 1e-3 * rng.standard_normal(N_STATES)
    x0[0] = x0[1] + 1.5 * p[bm.PARAMETER_NAMES.index("k1_pos")]   # the gear's outer segment
    solution = scipy.integrate.solve_ivp(lambda t, x: np.asarray(f(x, um, v, p)).ravel(),
                                         (0.0, bm.SAMPLE_TIME), x0, method="DOP853",
                                         rtol=1e-12, atol=1e-14, dense_output=True)
    P_ = dict(zip(bm.PARAMETER_NAMES, p))

    def tool_velocity(t):
        x = solution.sol(t)
        return (P_["l1"] * x[5] + P_["l2"] * x[6] + P_["l3"] * x[7]) / P_["n"]

    for t in (0.1 * bm.SAMPLE_TIME, 0.5 * bm.SAMPLE_TIME):
        h = 1e-7
        difference = (tool_velocity(t + h) - tool_velocity(t - h)) / (2 * h)
        assert float(a_of(solution.sol(t))) == pytest.approx(difference, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("slope", ["low", "mid", "high"])
def test_linearized_tool_acceleration_is_built_from_the_linearized_plant(slope):
    # a = E_v dx/dt, with E_v the tool position's map on the accelerations.
    p = NOMINAL.parameter_vector
    A, B, _, E, Bv = linearize(p, slope)
    Ca, Da, Dav = linearize_output(p, "tool_acceleration", slope)
    on_accelerations = np.concatenate([np.zeros(4), E[0, :4]])   # l_i/n on ddqa_i
    assert np.allclose(Ca, on_accelerations @ A, rtol=1e-12, atol=1e-12)
    assert np.allclose(Da, on_accelerations @ B, rtol=1e-12, atol=1e-15)
    assert np.allclose(Dav, on_accelerations @ Bv, rtol=1e-12, atol=1e-15)
    assert abs(Dav.item()) > 0 and abs(Da.item()) == 0   # the tool torque acts on the arm at once
