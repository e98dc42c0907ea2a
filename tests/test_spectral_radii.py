"""spectral_radii and spectral_radii_many give spectral_radius's values bit for bit:
PIDs, cascaded structures and two-sensor controllers (acting and silent parts),
stable and unstable, every run of an evaluation, in one call or many."""

import math

import numpy as np
import pytest
from conftest import ROOT

from objectives import benchmark as bm
from objectives.constraints import GEAR_SLOPES, spectral_radii, spectral_radii_many, spectral_radius
from objectives.controller import Controller, from_dict, load
from objectives.evaluate import run_specs
from tuner.spaces import get_structure

CASES = [(s.model.parameters, s.gain, s.delay_samples) for s in run_specs(same_controller=False)]
# Other gains and delays (sizes) too, and a copy of a parameter tuple (not the model's own).
EXTRA = [(CASES[0][0], 0.4, 2), (CASES[-1][0], 1.7, 3), (tuple(CASES[5][0]), 1.0, 1),
         (CASES[3][0], 0.0, 1)]


def random_controllers(name, n, seed, spread, space=None):
    """Designs around the reference PID (log-normal, ``spread``), as
    tests/test_early_stopping.py's neighbours: stable and unstable ones."""
    structure = get_structure(name)
    space = structure.validate_space(space or {})
    start = structure.params_of(load(ROOT / "studies" / "reference_pid.json"), space)
    rng = np.random.default_rng(seed)
    controllers = []
    for _ in range(n):
        params = {k: v * math.exp(spread * rng.standard_normal()) for k, v in start.items()}
        if "acc_gain" in params:   # linear, holds 0: a gain of either sign
            params["acc_gain"] = float(rng.uniform(-60.0, 160.0))
        controllers.append(structure.controller(params, space))
    return controllers


def reference_radii(cases, controller):
    return [{slope: spectral_radius(p, controller, slope, g, d) for slope in GEAR_SLOPES}
            for p, g, d in cases]


def assert_identical(controller, cases=CASES + EXTRA):
    expected = reference_radii(cases, controller)
    many = spectral_radii_many(cases, controller)
    assert many == expected   # exact equality of floats (inf == inf)
    for case, radii in zip(cases, expected):
        single = spectral_radii(*case[:1], controller, *case[1:])
        assert single == radii and list(single) == list(GEAR_SLOPES)
        assert all(type(r) is float for r in single.values())
    return expected


@pytest.mark.parametrize("name, spread", [
    ("pid", 0.15), ("pid", 0.8), ("pid+notch", 0.15), ("pid+notch+notch+lead+lowpass", 0.3),
    ("pid+notch+notch+lead+lowpass", 1.0), ("pid+lowpass+lead", 0.5)])
def test_random_designs(name, spread):
    unstable = stable = 0
    for controller in random_controllers(name, 12, seed=len(name) + int(10 * spread), spread=spread):
        radii = assert_identical(controller)
        worst = max(r for case in radii[:len(CASES)] for r in case.values())
        stable += worst < bm.SPECTRAL_RADIUS_LIMIT
        unstable += worst >= bm.SPECTRAL_RADIUS_LIMIT
    if spread >= 0.8:
        assert unstable > 0   # the check was exercised on both sides
    if spread <= 0.3:
        assert stable > 0


@pytest.mark.parametrize("name", ["pid+acc", "pid+notch+acc+lowpass"])
def test_two_sensor_controllers(name):
    for controller in random_controllers(name, 8, seed=3, spread=0.3):
        assert controller.structure == "two_sensor"
        assert not controller.parts["tool_acceleration"].silent
        assert_identical(controller)


def test_silent_parts_leave_the_motor_only_radius():
    structure = get_structure("pid+notch+acc+lowpass")
    space = structure.validate_space({})
    reference = load(ROOT / "studies" / "reference_pid.json")
    params = structure.params_of(reference, space)   # acc_gain = 0: a silent part
    controller = structure.controller(params, space)
    assert controller.parts["tool_acceleration"].silent
    radii = assert_identical(controller)
    # The motor part's radius, or the acceleration part's own poles where larger.
    motor = reference_radii(CASES + EXTRA, controller.parts["motor"])
    own = float(np.max(np.abs(np.linalg.eigvals(controller.parts["tool_acceleration"].A))))
    assert radii == [{slope: max(own, r) for slope, r in case.items()} for case in motor]
    # A silent motor part: both parts do not act as one, the full loop is used.
    silent_motor = from_dict({"type": "two_sensor",
                              "motor": {"type": "ss", "A": [[0.5]], "B": [1.0], "C": [0.0], "D": 0.0},
                              "tool_acceleration": controller.parts["tool_acceleration"].spec})
    assert_identical(silent_motor)
    order_zero = from_dict({"type": "two_sensor", "motor": reference.spec,
                            "tool_acceleration": {"type": "tf", "num": [0.0], "den": [1.0]}})
    assert_identical(order_zero)


def test_other_structures_and_edge_controllers():
    structure = get_structure("order5")
    space = structure.validate_space({})
    rng = np.random.default_rng(1)
    for form in ("tf", "ss"):
        for _ in range(4):
            params = {name: math.exp(rng.uniform(math.log(d.low), math.log(d.high))) if d.log
                      else rng.uniform(d.low, d.high)
                      for name, d in structure.distributions(space).items()}
            assert_identical(structure.controller(params, space, form=form))
    assert_identical(from_dict({"type": "tf", "num": [60.0], "den": [1.0]}))   # order 0
    assert_identical(from_dict({"type": "tf", "num": [1e45, 1.0], "den": [1.0, -0.5]}))
    nan = Controller({"type": "ss"}, np.array([[np.nan]]), np.array([1.0]), np.array([1.0]), 0.0)
    radii = assert_identical(nan)
    assert all(r == math.inf for case in radii for r in case.values())


def test_empty_and_mixed_orders():
    pid = load(ROOT / "studies" / "reference_pid.json")
    assert spectral_radii_many([], pid) == []
    # The same batch twice (cached) and in another order.
    assert spectral_radii_many(CASES[::-1], pid) == reference_radii(CASES[::-1], pid)
    assert spectral_radii_many(CASES[::-1], pid) == spectral_radii_many(CASES, pid)[::-1]
