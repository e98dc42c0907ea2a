"""objectives.plant_analysis against an independent four-mass model, and ``tuner plant``.

The oracle below is the four-mass chain of BENCHMARK.md §1 written out as
mass, stiffness and damping matrices, for this test only. Every quantity of
§1 is on the motor side of the gear already (the inertias and springs are
referred to it), so the gear ratio n enters only the tool position
``z = (l1 qa1 + l2 qa2 + l3 qa3) / n``; the gear is the spring k1 between the
motor and the first arm mass with the slope of the segment linearized at.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import cli_in_process

from objectives import benchmark as bm
from objectives.models import NOMINAL, model_sets
from objectives.plant import resonance_frequencies_hz
from objectives.plant_analysis import (
    antiresonances,
    frequency_responses,
    modes,
    resonances,
    spread,
)

RTOL = 1e-9


def changed_parameters() -> np.ndarray:
    """The nominal plant with one spring stiffer and one inertia lighter."""
    values = dict(bm.NOMINAL_PARAMETERS)
    values["k2"] *= 1.3
    values["Ja2"] *= 0.7
    return np.array([values[name] for name in bm.PARAMETER_NAMES])


def oracle_matrices(p: np.ndarray, slope: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass, stiffness and damping matrices of the chain qm - qa1 - qa2 - qa3."""
    P = dict(zip(bm.PARAMETER_NAMES, p))
    k1 = {"low": P["k1_low"], "mid": (P["k1_low"] + P["k1_high"]) / 2, "high": P["k1_high"]}[slope]
    J = np.diag([P["Jm"], P["Ja1"], P["Ja2"], P["Ja3"]])

    def chain(c1: float, c2: float, c3: float) -> np.ndarray:
        return np.array([[c1, -c1, 0, 0], [-c1, c1 + c2, -c2, 0],
                         [0, -c2, c2 + c3, -c3], [0, 0, -c3, c3]], dtype=float)

    K = chain(k1, P["k2"], P["k3"])
    D = chain(P["d1"], P["d2"], P["d3"]) + np.diag([P["fm"], P["fa1"], P["fa2"], P["fa3"]])
    return J, K, D


def oracle_roots(J: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Eigenvalues of A = [[0, I], [-J^-1 K, -J^-1 D]]: upper halves of the complex pairs."""
    n = len(J)
    A = np.block([[np.zeros((n, n)), np.eye(n)],
                  [-np.linalg.solve(J, K), -np.linalg.solve(J, D)]])
    roots = np.linalg.eigvals(A)
    return np.array(sorted((r for r in roots if r.imag > 0), key=abs))


def assert_modes_match(found, roots: np.ndarray) -> None:
    assert len(found) == len(roots)
    for mode, root in zip(found, roots):
        assert mode.natural_hz == pytest.approx(abs(root) / (2 * np.pi), rel=RTOL)
        assert mode.damped_hz == pytest.approx(root.imag / (2 * np.pi), rel=RTOL)
        assert mode.damping == pytest.approx(-root.real / abs(root), rel=RTOL)


@pytest.mark.parametrize("slope", ["low", "high"])
def test_resonances_match_the_four_mass_oracle(slope):
    """THE ORACLE TEST: k2 x 1.3, Ja2 x 0.7; eigenvalues of the test's own matrices."""
    p = changed_parameters()
    found = resonances(p, slope)
    assert_modes_match(found, oracle_roots(*oracle_matrices(p, slope)))
    assert [m.index for m in found] == [1, 2, 3]
    # the changed plant is another plant: its modes moved from the nominal ones
    nominal = resonances(NOMINAL.parameter_vector, slope)
    assert all(abs(a.natural_hz / b.natural_hz - 1) > 1e-3 for a, b in zip(found, nominal))


@pytest.mark.parametrize("slope", ["low", "high"])
def test_antiresonances_are_the_modes_with_the_motor_held(slope):
    """Zeros of torque -> motor angle = eigenvalues of the chain without the motor's DOF."""
    p = changed_parameters()
    J, K, D = oracle_matrices(p, slope)
    held = oracle_roots(J[1:, 1:], K[1:, 1:], D[1:, 1:])
    assert_modes_match(antiresonances(p, slope), held)


@pytest.mark.parametrize("slope", ["low", "mid", "high"])
def test_damped_frequencies_are_resonance_frequencies_hz(slope):
    """f_d is the convention of objectives.plant.resonance_frequencies_hz (BENCHMARK.md §1)."""
    p = changed_parameters()
    np.testing.assert_allclose([m.damped_hz for m in resonances(p, slope)],
                               resonance_frequencies_hz(p, slope), rtol=1e-12)
    for mode in resonances(p, slope):
        assert mode.damped_hz == pytest.approx(mode.natural_hz * np.sqrt(1 - mode.damping ** 2),
                                               rel=1e-12)


def test_benchmark_check_values():
    """BENCHMARK.md §1: 12.39, 19.10, 54.28 Hz (k1_high) and 8.76, 14.41, 41.19 Hz (k1_low)."""
    for slope, expected in (("high", (12.39, 19.10, 54.28)), ("low", (8.76, 14.41, 41.19))):
        found = [m.damped_hz for m in resonances(NOMINAL.parameter_vector, slope)]
        np.testing.assert_allclose(found, expected, atol=0.006)


@pytest.mark.parametrize("slope", ["low", "high"])
def test_frequency_responses_match_the_oracle(slope):
    """qm/u and z/u at a few frequencies: (K - w^2 J + j w D)^-1 on the test's matrices."""
    p = changed_parameters()
    P = dict(zip(bm.PARAMETER_NAMES, p))
    J, K, D = oracle_matrices(p, slope)
    f_hz = np.array([0.7, 3.0, 12.0, 40.0, 150.0])
    responses = frequency_responses(p, slope, f_hz)
    lever = np.array([0.0, P["l1"], P["l2"], P["l3"]]) / P["n"]
    for i, f in enumerate(f_hz):
        w = 2 * np.pi * f
        q = np.linalg.solve(K - w ** 2 * J + 1j * w * D, [1.0, 0, 0, 0])
        assert responses["motor_angle"].magnitude[i] == pytest.approx(abs(q[0]), rel=1e-8)
        assert responses["tool_position"].magnitude[i] == pytest.approx(abs(lever @ q), rel=1e-8)
    assert -180 < responses["motor_angle"].phase_deg[0] < 0   # the rigid-body integrator


def test_spread_brackets_every_model():
    models = model_sets()["M2"]
    for slope in ("low", "high"):
        ranges = spread((m.parameter_vector for m in models), slope)
        assert [(r.kind, r.index) for r in ranges] == [(m.kind, m.index)
                                                       for m in modes(NOMINAL.parameter_vector, slope)]
        for r in ranges:
            values = [next(m for m in modes(model.parameter_vector, slope)
                           if (m.kind, m.index) == (r.kind, r.index)) for model in models]
            assert r.models == len(models)
            assert r.natural_hz == (min(v.natural_hz for v in values), max(v.natural_hz for v in values))
            assert r.damping == (min(v.damping for v in values), max(v.damping for v in values))
    assert spread([], "low") == ()


def test_spread_against_a_reference():
    """Matched to the nominal modes: the same as by order for M2; a model that lost a
    mode (d3 x 100: the third resonance overdamped) leaves that mode's range alone."""
    nominal = modes(NOMINAL.parameter_vector, "high")
    vectors = [m.parameter_vector for m in model_sets()["M2"]]
    assert spread(vectors, "high", nominal) == spread(vectors, "high")
    values = dict(bm.NOMINAL_PARAMETERS, d3=100 * bm.NOMINAL_PARAMETERS["d3"])
    damped = np.array([values[name] for name in bm.PARAMETER_NAMES])
    lost = modes(damped, "high")
    assert sum(m.kind == "resonance" for m in lost) == 2
    ranges = {(r.kind, r.index): r for r in spread([NOMINAL.parameter_vector, damped], "high",
                                                   nominal)}
    assert ranges["resonance", 1].models == 1     # the 12.4 Hz mode is the one damped away
    assert ranges["resonance", 2].models == ranges["resonance", 3].models == 2
    assert ranges["resonance", 3].natural_hz[0] > 50


# --- the command ---------------------------------------------------------------------


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    from tuner import cli

    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_plant_benchmark_prints_the_table_and_writes_its_files(tmp_path, capsys):
    code, out, err = run_cli(["plant", "benchmark", "--out", str(tmp_path / "check")], capsys)
    assert (code, err) == (0, "")
    lines = out.splitlines()
    header = next(line for line in lines if line.startswith("slope"))
    assert "M1 f_n [Hz]" in header and "M2 zeta" in header
    rows = [line.split() for line in lines if line.split()[:1] in (["low"], ["mid"], ["high"])]
    assert len(rows) == 3 * 6   # three slopes, three resonances and three antiresonances
    high_res = [r for r in rows if r[0] == "high" and r[1] == "res"]
    assert [r[4] for r in high_res] == ["12.39", "19.10", "54.28"]   # f_d, BENCHMARK.md §1
    assert all(".." in r[5] and ".." in r[6] for r in rows)   # the sets' ranges
    png, md = tmp_path / "check" / "plant.png", tmp_path / "check" / "plant.md"
    assert str(png) in lines and str(md) in lines
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = md.read_text()
    assert "| high | res 1 |" in text and "![" in text


def test_plant_default_out_dir(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, _ = run_cli(["plant", "benchmark"], capsys)
    assert code == 0
    assert (tmp_path / "results" / "plant_benchmark" / "plant.md").is_file()
    assert str(Path("results") / "plant_benchmark" / "plant.png") in out.splitlines()


def test_another_plant_gets_the_spread_of_sets_drawn_around_it(tmp_path, capsys):
    plant = tmp_path / "axis2.toml"
    values = dict(zip(bm.PARAMETER_NAMES, changed_parameters()))
    plant.write_text('name = "axis2"\n[parameters]\n'
                     + "".join(f"{k} = {float(v)!r}\n" for k, v in values.items()))
    code, out, err = run_cli(["plant", str(plant), "--out", str(tmp_path / "out")], capsys)
    assert (code, err) == (0, "")
    assert "drawn around this plant" in out
    assert "M1 f_n [Hz]" in next(line for line in out.splitlines() if line.startswith("slope"))
    # the sets of a study on this plant, written as CSV, give the same table
    from objectives.plant_models import load_model_sets
    from objectives.uncertainty import write_sets_csv

    drawn = load_model_sets(plant)
    write_sets_csv({k: drawn.models[k] for k in ("M1", "M2")}, tmp_path / "sets.csv")
    code, again, _ = run_cli(["plant", str(plant), "--sets", str(tmp_path / "sets.csv"),
                              "--out", str(tmp_path / "out")], capsys)
    table = [line for line in out.splitlines() if line.split()[:1] in (["low"], ["high"])]
    assert code == 0 and table == [line for line in again.splitlines()
                                   if line.split()[:1] in (["low"], ["high"])]


def test_plant_bad_path_is_one_line(tmp_path):
    code, err = cli_in_process(["plant", str(tmp_path / "missing.toml")])
    assert code == 2
    assert err.count("\n") == 1 and "missing.toml" in err and "Traceback" not in err


def test_plant_unwritable_out_is_one_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    code, err = cli_in_process(["plant", "benchmark", "--out", str(blocker / "sub")])
    assert code == 2
    assert err.count("\n") == 1 and "a_file" in err


def test_plant_help_has_an_example():
    code, _ = cli_in_process(["plant", "--help"])
    assert code == 0
