"""The sensor recipe (docs/architecture.md, "A new sensor"): a third sensor, the motor
velocity, added through the public extension points alone, no package file edited.

With its part and the tool-acceleration part zero, a ``three_sensor`` controller is
evaluated bit for bit like the motor-only reference PID, as
``tests/test_tool_acceleration.py`` checks for the two-sensor zero part. Every
registration is undone after each test, so no other test sees the third sensor.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from types import SimpleNamespace

import numpy as np
import pytest

from objectives import benchmark as bm
from objectives import controller as controller_files
from objectives import plant, sensors
from objectives.controller import (
    MultiSensorController,
    from_dict,
    register_controller_type,
    unregister_controller_type,
)
from objectives.evaluate import Evaluator
from objectives.linear_analysis import CHANNEL_PHASE_FROM, analyze_loop
from objectives.models import model_sets
from objectives.plant import register_output, unregister_output
from objectives.sensors import Sensor, register_sensor, unregister_sensor
from tuner.export import coefficients_text, part_name
from tuner.report import CHANNELS, channel_names, register_channel, unregister_channel
from tuner.report import figures as report_figures

THREE = ("motor", "tool_acceleration", "motor_velocity")
ZERO = {"type": "tf", "num": [0.0], "den": [1.0]}     # order 0, D = 0: no feedback


def motor_velocity(x, motor_torque, tool_torque, p, smooth_width=None):
    """dqm [rad/s]: already a state of the plant, so the output just picks it."""
    return x[4]


def motor_velocity_sensor() -> Sensor:
    """The motor's noise level with its own seed: the noise reaches the part's input,
    which a zero part must ignore. Delayed by the loop's delay, as every sensor.
    (A sensor needs its output registered first.)"""
    return Sensor("motor_velocity", "motor_velocity", "rad/s", bm.NOISE_STD, 12345,
                  symbol="dqm", label="motor velocity dqm", phase_from=-270.0)


def snapshot() -> tuple:
    """Every registry the extension points write to."""
    return (dict(plant.OUTPUTS), dict(sensors.SENSORS), dict(controller_files.MULTI_SENSOR_TYPES),
            dict(report_figures.CHANNEL_COLOR), dict(report_figures.CHANNEL_STYLE))


@contextlib.contextmanager
def motor_velocity_registered() -> Iterator[None]:
    """The third sensor's recipe: output, sensor, controller-file type, report channel."""
    try:
        register_output("motor_velocity", motor_velocity)
        register_sensor(motor_velocity_sensor())
        register_controller_type("three_sensor", THREE)
        register_channel("motor_velocity", color="C4", style="--")
        yield
    finally:
        unregister_channel("motor_velocity")
        unregister_controller_type("three_sensor")
        unregister_sensor("motor_velocity")
        unregister_output("motor_velocity")


@pytest.fixture
def three_sensor():
    with motor_velocity_registered():
        yield


@pytest.fixture(scope="module")
def evaluator():
    return Evaluator()


def zero_parts(reference_controller) -> MultiSensorController:
    controller = from_dict({"type": "three_sensor", "motor": reference_controller.spec,
                            "tool_acceleration": ZERO, "motor_velocity": ZERO})
    assert isinstance(controller, MultiSensorController) and controller.sensors == THREE
    return controller


def test_zero_extra_parts_reproduce_the_motor_only_evaluation_exactly(
        three_sensor, reference, reference_controller, evaluator):
    motor_only = evaluator.evaluate(reference_controller)
    with_zero = evaluator.evaluate(zero_parts(reference_controller))
    assert with_zero.to_dict() == motor_only.to_dict()     # every V and measure, bit for bit
    for a, b in zip(motor_only.runs, with_zero.runs, strict=True):
        assert a.spectral_radii == b.spectral_radii and a.limit_cycle_um == b.limit_cycle_um
    assert motor_only.to_dict()["V"] == pytest.approx(reference["V"], rel=5e-3)


def test_the_third_sensor_is_named_from_its_registration(three_sensor, reference_controller):
    controller = zero_parts(reference_controller)
    assert from_dict(controller.to_dict()).key() == controller.key()     # the file round trip
    assert CHANNELS["motor_velocity"] == ("dqm", "motor velocity dqm", "Nm/(rad/s)")
    assert CHANNEL_PHASE_FROM["motor_velocity"] == -270.0
    assert part_name("motor_velocity") == (
        "dqm", "e_dqm = -(motor velocity dqm delayed) [rad/s]")
    text = coefficients_text("three", "c2", "sqlite:///three.db", {"C2": (
        SimpleNamespace(study_name="three"),
        SimpleNamespace(number=1, user_attrs={"source": "sampled"}), controller)})
    assert "# u = C_m(e_m) + C_a(e_a) + C_dqm(e_dqm):" in text and "\nnum_dqm = [0.0]" in text
    analysis = analyze_loop(model_sets()["nom"][0], controller, "high")
    assert list(analysis.channels) == list(THREE)
    assert channel_names(analysis) == "L = L_m + L_a + L_dqm"
    assert not np.any(analysis.channels["motor_velocity"].magnitude)    # a zero part


def test_registration_is_undone_and_names_keep_their_meaning():
    before = snapshot()
    with motor_velocity_registered():
        assert snapshot() != before
        with pytest.raises(ValueError, match="taken"):
            register_controller_type("three_sensor", ("motor", "motor_velocity"))
        with pytest.raises(ValueError, match="different sensor"):
            register_sensor(Sensor("motor_velocity", "motor_angle", "rad", 0.0, 0))
    assert snapshot() == before
    assert "motor_velocity" not in CHANNELS and part_name("motor_velocity")[0] == "motor_velocity"
    with pytest.raises(Exception, match="unknown type"):
        from_dict({"type": "three_sensor"})
    # A name once bound keeps its function: the compiled loops are cached by it.
    with pytest.raises(ValueError, match="another function"):
        register_output("motor_velocity", lambda x, um, v, p, smooth_width=None: x[5])
    with pytest.raises(ValueError, match="benchmark's own"):
        unregister_sensor("motor")
