"""Closed-loop pieces: disturbance sequence, measures, the VM fallback, the compiled cache."""

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from objectives import benchmark as bm
from objectives.controller import from_dict
from objectives.disturbances import disturbances
from objectives.loop import Response, benchmark_inputs, loop_parameters, rollout
from objectives.measures import measures, settling_time
from objectives.models import NOMINAL, all_models, model_sets
from objectives.sensors import MOTOR, TOOL_ACCELERATION


def test_disturbance_sequence_in_sample_indices():
    d = disturbances()
    v, w = d.tool_torque, d.motor_torque
    assert v[1999] == 0 and v[2000] == 10 and v[25999] == 10 and v[26000] == 0
    assert v[14000] == 20 and v[14089] == 20 and v[14090] == 10          # pulse on the step
    assert w[7999] == 0 and w[8000] == -7 and w[31999] == -7 and w[32000] == 0
    assert w[20000] == 3 and w[20049] == 3 and w[20050] == -7
    # chirps: zero before, sin(0) at the start, 2 Nm amplitude, zero after
    assert v[38499] == 0 and v[38500] == 0 and np.max(np.abs(v[38500:43500])) == pytest.approx(2, abs=1e-3)
    assert v[43500] == 0 and w[44499] == 0 and w[49500] == 0
    tau = 0.001
    assert v[38502] == pytest.approx(2 * np.sin(2 * np.pi * (tau + 29 * tau**2 / 5)))
    assert np.array_equal(MOTOR.noise(), 3e-4 * np.random.default_rng(2008).standard_normal(54000))
    assert np.array_equal(TOOL_ACCELERATION.noise(),
                          0.05 * np.random.default_rng(2009).standard_normal(54000))
    assert d.static_torque[2000] == -10 and d.static_torque[8000] == -3 and d.static_torque[26000] == 7


def test_model_sets_loaded_unchanged():
    sets = model_sets()
    assert [len(sets[s]) for s in ("nom", "M1", "M2")] == [1, 10, 10]
    assert len(all_models()) == 21
    assert sets["M1"][0].parameters[:2] == (0.004835, 0.00205)
    shipped = (ROOT / "objectives" / "data" / "model_sets.csv").read_bytes()
    original = ROOT.parent / "shared" / "benchmark" / "model_sets.csv"
    if original.exists():
        assert shipped == original.read_bytes()


def test_settling_time_definition():
    window = np.zeros(6000)
    window[999] = 0.2          # last sample outside the 0.1 mm band: index 999
    assert settling_time(window, 0.1) == pytest.approx(1000 * bm.SAMPLE_TIME)
    assert settling_time(np.zeros(6000), 0.1) == 0.0
    # the final value is the mean of the last 0.2 s, not the last sample
    window = np.zeros(6000)
    window[-400:] = 1.0
    assert settling_time(window, 0.1) == pytest.approx(5600 * bm.SAMPLE_TIME)


def test_measures_of_a_synthetic_response():
    z = np.zeros(bm.N_SAMPLES)
    z[2000:8000] = 1e-3 * np.sin(np.arange(6000) / 100)   # 2 mm peak to peak in W1
    u = np.zeros(bm.N_SAMPLES)
    u[1500] = 3.0
    u[1600] = -1.0
    result = measures(Response(z, u), np.zeros(bm.N_SAMPLES), 0.1)
    assert result["e1"] == pytest.approx(2.0, rel=1e-3) and result["e2"] == 0
    assert result["T_NOISE"] == 4.0 and result["T_MAX"] == 3.0
    assert result["T_RMS"] == pytest.approx(np.sqrt(10 / bm.N_SAMPLES))


def test_vm_fallback_matches_compiled(reference_controller):
    params = loop_parameters(NOMINAL.parameter_vector, reference_controller, gain=2.5, delay_samples=4)
    inputs = benchmark_inputs(2500)
    compiled = rollout(reference_controller.order)
    assert compiled.compiled, "a C compiler is expected on the test machines"
    z, u = compiled.run(params, inputs)
    z_vm, u_vm = rollout(reference_controller.order, compiled=False).run(params, inputs)
    assert np.allclose(z, z_vm, rtol=0, atol=1e-12 * np.ptp(z) + 1e-18)
    assert np.allclose(u, u_vm, rtol=0, atol=1e-9)


def test_delay_selects_the_tap(reference_controller):
    inputs = benchmark_inputs(3000)
    runs = {d: rollout(2).run(loop_parameters(NOMINAL.parameter_vector, reference_controller,
                                              delay_samples=d), inputs) for d in (1, 4)}
    # With no measured motion yet, u depends on the noise only and is the same
    assert runs[1][1][0] == runs[4][1][0]
    assert not np.allclose(runs[1][0], runs[4][0])


def test_without_compiler_the_evaluator_still_works(tmp_path):
    """No C compiler: a warning, the VM, and the same answer (short horizon)."""
    script = (
        "import numpy as np\n"
        "from objectives.controller import from_dict\n"
        "from objectives.loop import simulate\n"
        "from objectives.models import NOMINAL\n"
        "c = from_dict({'type': 'pid', 'Kp': 22.9, 'Ki': 97.7, 'Kd': 2.37, 'Tf': 0.0042})\n"
        "r = simulate(NOMINAL.parameter_vector, c, n_samples=2500)\n"
        "print(repr(float(np.ptp(r.tool_position[2000:]))))\n")
    env = {**os.environ, "CC": str(tmp_path / "no-such-compiler"), "TUNER_CACHE_DIR": str(tmp_path)}
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    params = loop_parameters(NOMINAL.parameter_vector, from_dict(
        {"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}))
    z, _ = rollout(2).run(params, benchmark_inputs(2500))
    assert float(done.stdout) == pytest.approx(float(np.ptp(z[2000:])), rel=1e-12)
    assert not list(tmp_path.glob("*.so"))
