"""The loop's measurements, described once as data (BENCHMARK.md §2, §3 and §9).

A :class:`Sensor` names the plant output it measures (one of
:data:`objectives.plant.OUTPUTS`), its noise, and the key of its controller
part in a multi-sensor controller file. A loop is the tuple of its sensors,
in the order of the controller's inputs; every sensor is delayed by the
loop's measurement delay. From this tuple the compiled rollout, the exact and
RK4 samples, the surrogate, the adaptive reference loop and the linear
stability check are built:

* loop state ``[x (8), xc (order), one delay line (4) per sensor]``;
* step inputs ``[w, v, one noise per sensor]``;
* controller ``xc+ = A xc + B e``, ``u = C xc + D e`` with ``e = -y``, one
  column of ``B`` and entry of ``D`` per sensor.

A third sensor is registered, not edited in: :func:`register_sensor` (after
:func:`objectives.plant.register_output` if its quantity is new) and a file
type naming it (:func:`objectives.controller.register_controller_type`); the
report and the export read its symbol, label and unit from the
:class:`Sensor`, and the drivers take the sizes from the generated functions.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import TypeVar

import numpy as np

from objectives import benchmark as bm
from objectives.plant import OUTPUTS

T = TypeVar("T")


@dataclass(frozen=True)
class Sensor:
    """One measured output: ``y_k = output(t_{k-d}) + noise_k``.

    ``output`` is a key of :data:`objectives.plant.OUTPUTS`, evaluated at
    the sample instant with that sample's inputs held (so an acceleration is
    the right-hand derivative); ``noise_std`` and ``noise_seed`` give the
    noise ``noise_std * default_rng(noise_seed).standard_normal(N)``. The
    delay ``d`` is the loop's, the same for every sensor.

    ``symbol`` (the subscript of its part and loop gain: ``C_m``, ``L_m``,
    ``num_m``), ``label`` (the quantity, ``"motor angle qm"``) and ``unit``
    (of the measurement) are how the report and the export name it;
    ``phase_from`` is where its channel's loop-gain phase starts
    (:func:`objectives.linear_analysis.frequency_response`).
    """

    name: str            # the controller part's key in a file, e.g. "tool_acceleration"
    output: str          # the plant output, e.g. "motor_angle"
    unit: str            # of the measurement, e.g. "rad", "m/s^2"
    noise_std: float
    noise_seed: int
    symbol: str = ""     # default: the name
    label: str = ""      # default: the name with spaces
    phase_from: float = -360.0

    def __post_init__(self):
        if self.output not in OUTPUTS:
            raise ValueError(f"sensor {self.name!r}: unknown plant output {self.output!r}")
        if not self.name.isidentifier():
            # It ends the names of generated C functions (loop_tag).
            raise ValueError(f"sensor name {self.name!r} must be an identifier")
        object.__setattr__(self, "symbol", self.symbol or self.name)
        object.__setattr__(self, "label", self.label or self.name.replace("_", " "))

    @property
    def gain_unit(self) -> str:
        """The unit of its part's gain (e -> u [Nm]), e.g. ``"Nm/rad"``, ``"Nm/(m/s²)"``."""
        unit = self.unit.replace("^2", "²")
        return f"Nm/({unit})" if "/" in unit else f"Nm/{unit}"

    def noise(self, n_samples: int = bm.N_SAMPLES) -> np.ndarray:
        """The sensor's noise sequence (read-only, the same for every run)."""
        return _noise(self.noise_std, self.noise_seed)[:n_samples]


@lru_cache(maxsize=8)
def _noise(std: float, seed: int) -> np.ndarray:
    noise = std * np.random.default_rng(seed).standard_normal(bm.N_SAMPLES)
    noise.flags.writeable = False
    return noise


MOTOR = Sensor("motor", "motor_angle", "rad", bm.NOISE_STD, bm.NOISE_SEED,
               symbol="m", label="motor angle qm")
# Its channel's L_a does not see the rigid-body double integrator: phase from -180.
TOOL_ACCELERATION = Sensor("tool_acceleration", "tool_acceleration", "m/s^2",
                           bm.TOOL_ACCELERATION_NOISE_STD, bm.TOOL_ACCELERATION_NOISE_SEED,
                           symbol="a", label="tool acceleration a", phase_from=-180.0)

#: The benchmark's loop: the motor angle alone.
MOTOR_ONLY: tuple[Sensor, ...] = (MOTOR,)
#: The variant of BENCHMARK.md §9: motor angle and tool acceleration.
WITH_TOOL_ACCELERATION: tuple[Sensor, ...] = (MOTOR, TOOL_ACCELERATION)
#: Every sensor a controller can read, by name (:func:`register_sensor` adds one).
SENSORS: dict[str, Sensor] = {s.name: s for s in WITH_TOOL_ACCELERATION}
_BUILTIN = frozenset(SENSORS)


def register_sensor(sensor: Sensor) -> Sensor:
    """Make ``sensor`` readable by controllers (a part of a multi-sensor file type).

    Raises ``ValueError`` if another sensor has the name; registering an equal
    one again does nothing. Returns ``sensor``.
    """
    if SENSORS.get(sensor.name, sensor) != sensor:
        raise ValueError(f"a different sensor is registered as {sensor.name!r}")
    SENSORS[sensor.name] = sensor
    return sensor


def unregister_sensor(name: str) -> None:
    """Remove a sensor added by :func:`register_sensor` (the benchmark's stay)."""
    if name in _BUILTIN:
        raise ValueError(f"sensor {name!r} is the benchmark's own")
    SENSORS.pop(name, None)


def get_sensor(name: str) -> Sensor:
    """The registered sensor called ``name`` (``KeyError`` if none is)."""
    try:
        return SENSORS[name]
    except KeyError:
        raise KeyError(f"no sensor is registered as {name!r} "
                       f"(known: {', '.join(SENSORS)})") from None


def loop_of(names: tuple[str, ...]) -> tuple[Sensor, ...]:
    """The loop whose sensors are called ``names``, in order."""
    names = tuple(names)
    if not names or len(set(names)) < len(names) or not set(names) <= SENSORS.keys():
        raise ValueError(f"no loop has the sensors {names} (known sensors: "
                         f"{', '.join(SENSORS)})")
    return tuple(SENSORS[name] for name in names)


def loop_tag(sensors: tuple[Sensor, ...]) -> str:
    """A suffix for generated names: empty for :data:`MOTOR_ONLY`, so the
    benchmark's compiled rollouts keep their names. Sensor names are unique
    and each output name keeps its function (:func:`objectives.plant.register_output`),
    so the names identify the loop's equations."""
    return "" if sensors == MOTOR_ONLY else "_" + "_".join(s.name for s in sensors)


class SensorView(Mapping[str, T]):
    """A read-only mapping from each registered sensor's name to ``attribute(sensor)``,
    always current: tables keyed by sensor (the report's channels, the export's part
    names) read through it instead of keeping their own entries."""

    def __init__(self, attribute: Callable[[Sensor], T]):
        self._attribute = attribute

    def __getitem__(self, name: str) -> T:
        return self._attribute(SENSORS[name])

    def __iter__(self) -> Iterator[str]:
        return iter(SENSORS)

    def __len__(self) -> int:
        return len(SENSORS)


__all__ = ["MOTOR", "MOTOR_ONLY", "SENSORS", "Sensor", "SensorView", "TOOL_ACCELERATION",
           "WITH_TOOL_ACCELERATION", "get_sensor", "loop_of", "loop_tag", "register_sensor",
           "unregister_sensor"]
