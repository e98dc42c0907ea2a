"""A motor structure plus a tool-acceleration part:
:class:`ToolAccelerationStructure` (head ``Ka/(s + w0)``) and
:class:`ToolAccelerationBandStructure` (a band-pass head).

Part of :mod:`tuner.spaces` (the families and the registry).
"""

from __future__ import annotations

import math
from typing import Any

from objectives import benchmark as bm
from objectives.controller import (
    Controller,
    MultiSensorController,
    multi_sensor_controller,
    state_space_controller,
)
from objectives.design import Prototype, cascade, realize_state_space
from tuner.spaces.base import (
    NYQUIST_HZ,
    SpaceError,
    Structure,
    _check_range,
    _float_distribution,
    _log_float,
    _parameter,
)
from tuner.spaces.sections import Sections, _middle


class ToolAccelerationStructure(Structure):
    """A motor structure plus a tool-acceleration part (BENCHMARK.md §9).

    ``<motor>+acc[+<section>..]``, e.g. ``pid+acc`` or
    ``pid+notch+lead+acc+lowpass``: the motor part is the structure before
    ``+acc`` with its parameters and space keys; the acceleration part is
    ``Ka/(s + w0) prod S_j(s)`` by Tustin, parameters ``acc_gain`` (Ka
    [Nm/(m/s)], linear, the range must hold 0),
    ``acc_hz`` (w0 / 2 pi, log) and the sections after ``+acc`` (as in
    ``pid+...``, prefixed ``acc_``: ``acc_lowpass1_hz``, shared space key
    ``acc_lowpass_hz``, own key ``acc_lowpass1_hz``). Controllers are
    ``two_sensor``; ``acc_gain = 0``
    gives exactly the motor part's loop, so every controller of the motor
    structure is a point of this one (:meth:`params_of`).
    """

    SUFFIX = "acc"
    PREFIX = "acc_"
    #: The head's formula, order and default ranges (``acc_gain`` first, linear).
    HEAD = "Ka/(s + w0)"
    HEAD_ORDER = 1
    HEAD_SPACE: dict[str, list[float]] = {"acc_gain": [-50.0, 150.0], "acc_hz": [0.3, 100.0]}

    def __init__(self, motor: Structure, kinds: tuple[str, ...] = ()):
        self.motor = motor
        self.sections = Sections(kinds, self.PREFIX)
        self.name = f"{motor.name}+{self.SUFFIX}" + "".join(f"+{k}" for k in kinds)
        self.acceleration_order = self.HEAD_ORDER + self.sections.order
        self.order = motor.order + self.acceleration_order
        self._motor_spaces: dict[str, dict[str, Any]] = {}

    def _motor_space(self, space: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in space.items() if not k.startswith(self.PREFIX)}

    def default_space(self):
        space = self.motor.default_space()
        space.update({key: list(bounds) for key, bounds in self.HEAD_SPACE.items()})
        space.update(self.sections.default_space())
        return space

    def parameter_keys(self, space):
        return {**self.motor.parameter_keys(self._motor_space(space)),
                **{key: key for key in self.HEAD_SPACE}, **self.sections.shared_keys}

    def validate_space(self, space=None):
        merged = super().validate_space(space)
        return {**self.motor.validate_space(self._motor_space(merged)),
                **{k: v for k, v in merged.items() if k.startswith(self.PREFIX)}}

    def _check_value(self, key, value):
        if key == "acc_gain":
            bounds = _check_range(key, value, positive=False)
            if not bounds[0] <= 0.0 <= bounds[1]:
                raise SpaceError(key, f"'acc_gain' must hold 0 (no acceleration feedback), got "
                                      f"[{bounds[0]:g}, {bounds[1]:g}] (e.g. acc_gain = [-50.0, 150.0])")
            return bounds
        if key == "acc_hz":
            return _check_range(key, value, positive=True, high_below=NYQUIST_HZ, unit=" Hz")
        if key.startswith(self.PREFIX):   # a section's key (only those are in the space)
            return self.sections.check_value(key, value)
        # The motor structure's; its validate_space checks it across keys too.
        return self.motor._check_value(key, value)

    def _check_space(self, space):
        self.sections.check_space(space)

    def distributions(self, space=None):
        space = self.validate_space(space)
        result = dict(self.motor.distributions(self._motor_space(space)))
        result["acc_gain"] = _float_distribution(*space["acc_gain"])   # linear: it holds 0
        result.update({key: _log_float(space[key]) for key in self.HEAD_SPACE if key != "acc_gain"})
        result.update(self.sections.distributions(space))
        return result

    def head(self, params: dict[str, float]) -> tuple:
        """``(A, B, C, D)`` of the head ``Ka/(s + w0)`` by Tustin."""
        gain = _parameter(params, "acc_gain", self.name)
        w0_hz = _parameter(params, "acc_hz", self.name)
        base = Prototype(gain / (2 * math.pi * w0_hz), integrator=False)
        base.add_real(w0_hz, zero=False)   # Ka / (s + w0)
        return realize_state_space(base, "tustin")

    def acceleration_part(self, params: dict[str, float]) -> Controller:
        """The tool-acceleration part of one sample, a cascade ``ss`` of order
        :attr:`acceleration_order`."""
        # series(head, *sections.parts(..)) of the realizations, entry for entry.
        parts = [self.head(params), *self.sections.realizations(params, "tustin", self.name)]
        names = "".join(f" times {name}" for name, _, _, _ in self.sections.each())
        A, B, C, D = cascade(parts)
        return state_space_controller(A, B, C, float(D), f"{self.HEAD}{names}, Tustin")

    def controller(self, params, space=None, form=None):
        key = repr(space)
        motor_space = self._motor_spaces.get(key)
        if motor_space is None:   # validated once per distinct space (see PIDSectionsStructure)
            motor_space = self._motor_space(self.validate_space(space))
            if len(self._motor_spaces) >= 16:
                self._motor_spaces.clear()
            self._motor_spaces[key] = motor_space
        motor = self.motor.controller(params, motor_space, form)
        acceleration = self.acceleration_part(params)
        return multi_sensor_controller(
            "two_sensor", {"motor": motor, "tool_acceleration": acceleration},
            f"{self.name} structure: motor part {self.motor.name}, "
            "tool-acceleration part " + acceleration.spec["description"])

    def params_of(self, controller, space=None):
        if isinstance(controller, MultiSensorController):
            part = controller.parts.get("tool_acceleration")
            if part is None or not part.silent:
                return None   # only a zero acceleration part has known parameters
            controller = controller.parts["motor"]
        space = self.validate_space(space)
        params = self.motor.params_of(controller, self._motor_space(space))
        if params is None:
            return None
        # acc_gain = 0 silences the head whatever its other parameters: their middles.
        params.update({key: 0.0 if key == "acc_gain" else _middle(space[key])
                       for key in self.HEAD_SPACE})
        params.update(self.sections.identity(space))
        return params


class ToolAccelerationBandStructure(ToolAccelerationStructure):
    """A motor structure plus a band-pass tool-acceleration part.

    ``<motor>+accband[+<section>..]``: as ``<motor>+acc`` (the motor part,
    ``acc_gain`` holding 0, the ``acc_`` sections), with the head
    ``Ka (s/w^2)/(s^2/w^2 + 2 zeta s/w + 1)`` instead of ``Ka/(s + w0)``,
    by Tustin: zero gain at DC, a peak of ``Ka/(2 zeta w)`` at ``w``, and
    ``Ka/s`` above ``w`` as the first-order head, so ``Ka`` keeps its unit
    Nm/(m/s) and range. Parameters ``acc_gain``, ``acc_hz`` (w / 2 pi) and
    ``acc_zeta`` (log). At ``acc_gain = 0`` the part is silent, as for ``acc``.
    """

    SUFFIX = "accband"
    HEAD = "Ka (s/w^2)/(s^2/w^2 + 2 zeta s/w + 1)"
    HEAD_ORDER = 2
    HEAD_SPACE = {**ToolAccelerationStructure.HEAD_SPACE, "acc_zeta": [0.05, 2.0]}

    def _check_value(self, key, value):
        if key == "acc_zeta":
            return _check_range(key, value, positive=True)
        return super()._check_value(key, value)

    def head(self, params: dict[str, float]) -> tuple:
        """``(A, B, C, D)`` of the band-pass head by Tustin."""
        gain = _parameter(params, "acc_gain", self.name)
        w_hz = _parameter(params, "acc_hz", self.name)
        zeta = _parameter(params, "acc_zeta", self.name)
        base = Prototype(gain / (2 * math.pi * w_hz) ** 2, integrator=False)
        base.add_pair(w_hz, zeta, zero=False)   # (Ka/w^2) / (s^2/w^2 + 2 zeta s/w + 1)
        discrete = base.discretize("tustin")    # zeros (z + 1)^2 over the pair
        # Times s = (2/Ts)(z - 1)/(z + 1): one zero at z = -1 becomes the zero at
        # z = 1, exactly (the Prototype has no pure s factor).
        discrete.zeros = [(1.0,), (-1.0,)]
        discrete.gain *= 2.0 / bm.SAMPLE_TIME
        return discrete.state_space()


