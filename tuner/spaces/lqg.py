"""The observer-based family: :class:`LQGStructure`.

Part of :mod:`tuner.spaces` (the families and the registry).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from objectives import benchmark as bm
from objectives.controller import (
    MultiInputController,
    multi_input_controller,
    provenance_of,
    state_space_controller,
)

if TYPE_CHECKING:
    pass


from tuner.spaces.base import SpaceError, Structure, _check_choice, _check_range, _log_float, _parameter


class LQGStructure(Structure):
    """An observer-based LQG controller of the nominal plant (issue 21, item 2).

    Computed by :func:`objectives.lqg.lqg_realization` from the plant
    linearized at one gear slope (space option ``slope``, default ``"mid"``)
    and discretized, with the 0.5 ms measurement delay as a state and a
    constant input-disturbance state for integral action: a Kalman filter
    (current-estimate form) and an LQR gain, realized as an ``ss`` controller
    of order 10. Parameters, all log-uniform: the LQR weights ``tool_weight``
    (on the tool position per mm^2) and ``velocity_weight`` (on the motor
    velocity per (rad/s)^2), relative to the input's (per Nm^2); the Kalman
    filter's torque noise levels ``motor_noise`` and ``tool_noise`` [Nm] and
    ``drift_noise`` [Nm per sample] (the disturbance's random walk), against
    the benchmark's measurement noise (3e-4 rad).
    """

    name = "lqg"
    PARAMETERS = ("tool_weight", "velocity_weight", "motor_noise", "tool_noise", "drift_noise")
    SLOPES = ("low", "mid", "high")

    #: objectives.lqg.ORDER (8 plant states, the delay line, the disturbance),
    #: without importing the plant to read a study file (tests/test_lqg.py).
    order = 8 + bm.DELAY_SAMPLES + 1

    def default_space(self):
        return {"tool_weight": [1e-4, 100.0], "velocity_weight": [1e-4, 100.0],
                "motor_noise": [1e-4, 10.0], "tool_noise": [1e-3, 100.0],
                "drift_noise": [1e-4, 1.0], "slope": "mid"}

    def parameter_keys(self, space):
        return {key: key for key in self.PARAMETERS}

    def _check_value(self, key, value):
        if key == "slope":
            return _check_choice(key, value, self.SLOPES)
        return _check_range(key, value, positive=True)

    def distributions(self, space=None):
        space = self.validate_space(space)
        return {key: _log_float(space[key]) for key in self.PARAMETERS}

    def _values(self, params) -> list[float]:
        """The parameters in :attr:`PARAMETERS` order, each checked > 0."""
        values = [_parameter(params, key, self.name) for key in self.PARAMETERS]
        for key, value in zip(self.PARAMETERS, values):
            if value <= 0:
                raise SpaceError(key, f"parameter '{key}' of structure '{self.name}' must be "
                                      f"> 0, got {value:g}")
        return values

    def controller(self, params, space=None, form=None):
        from objectives.lqg import lqg_realization

        slope = self.validate_space(space)["slope"]
        values = self._values(params)
        description = (f"lqg structure: Kalman filter and LQR of the plant at k1_{slope}, "
                       "delay and input-disturbance states")
        try:
            A, B, C, D = lqg_realization(*values, slope=slope)
        except ValueError as exc:   # no stabilizing Riccati solution: a zero controller
            n = self.order
            return state_space_controller(np.zeros((n, n)), np.zeros(n), np.zeros(n), 0.0,
                                          f"{description}; design failed ({exc}): zero output")
        return state_space_controller(A, B, C, D, description)

    def params_of(self, controller, space=None):
        """The parameters of an ``lqg`` controller file of this space (its
        provenance, checked by rebuilding it); None for any other controller,
        which no LQG weights represent."""
        record = provenance_of(controller)
        if record is None or record.structure != self.name \
                or not set(self.PARAMETERS) <= set(record.parameters):
            return None
        space = self.validate_space(space)
        if self.validate_space(record.space) != space:
            return None
        params = {key: float(record.parameters[key]) for key in self.PARAMETERS}
        again = self.controller(params, space)
        if not (type(controller) is type(again) and controller.order == again.order
                and all(np.allclose(m, n) for m, n in zip(controller.realization(),
                                                          again.realization()))):
            return None
        return params


class LQGAccStructure(LQGStructure):
    """The LQG controller reading both sensors (BENCHMARK.md §9), ``lqg+acc``.

    :func:`objectives.lqg.lqg_acc_realization`: the filter of
    :class:`LQGStructure` also reads the tool acceleration, behind its own
    one-sample delay line; realized as an ``ss_multi`` controller (sensors
    ``motor``, ``tool_acceleration``) of order 11. One more log-uniform
    parameter, ``acceleration_noise``: the filter's acceleration noise as a
    multiple of the benchmark's 0.05 m/s^2 (large: the filter leans on the
    motor angle; the motor-only design in the limit).
    """

    name = "lqg+acc"
    PARAMETERS = LQGStructure.PARAMETERS + ("acceleration_noise",)
    #: objectives.lqg.ACC_ORDER: a delay line per sensor.
    order = 8 + 2 * bm.DELAY_SAMPLES + 1

    def default_space(self):
        # Centred at 10: at 1 (the true noise) the middle's loop is unstable at
        # k1_low (radius 1.0011), the design model being at k1_mid.
        return {**super().default_space(), "acceleration_noise": [0.1, 1000.0]}

    def controller(self, params, space=None, form=None) -> MultiInputController:
        from objectives.lqg import BOTH_SENSORS, lqg_acc_realization

        slope = self.validate_space(space)["slope"]
        values = self._values(params)
        description = (f"lqg+acc structure: Kalman filter (motor angle and tool acceleration) "
                       f"and LQR of the plant at k1_{slope}, delay and input-disturbance states")
        try:
            A, B, C, D = lqg_acc_realization(*values, slope=slope)
        except ValueError as exc:   # no stabilizing Riccati solution: a zero controller
            n, k = self.order, len(BOTH_SENSORS)
            return multi_input_controller(BOTH_SENSORS, np.zeros((n, n)), np.zeros((n, k)),
                                          np.zeros(n), np.zeros(k),
                                          f"{description}; design failed ({exc}): zero output")
        return multi_input_controller(BOTH_SENSORS, A, B, C, D, description)


# --- Lookup and sampling ------------------------------------------------------

#: Structure families: (name pattern, label, what it is, factory from the regex
#: match). The study file's allowed names, the CLI help and the error messages
#: derive from this table.
