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

A third sensor is one more :class:`Sensor` here (and, if its quantity is new,
one more entry of :data:`objectives.plant.OUTPUTS`) and one more loop in
:data:`LOOPS`; the drivers take the sizes from the generated functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from objectives import benchmark as bm
from objectives.plant import OUTPUTS


@dataclass(frozen=True)
class Sensor:
    """One measured output: ``y_k = output(t_{k-d}) + noise_k``.

    ``output`` is a key of :data:`objectives.plant.OUTPUTS`, evaluated at
    the sample instant with that sample's inputs held (so an acceleration is
    the right-hand derivative); ``noise_std`` and ``noise_seed`` give the
    noise ``noise_std * default_rng(noise_seed).standard_normal(N)``.
    """

    name: str            # the controller part's key in a file, e.g. "tool_acceleration"
    output: str          # the plant output, e.g. "motor_angle"
    unit: str
    noise_std: float
    noise_seed: int

    def __post_init__(self):
        if self.output not in OUTPUTS:
            raise ValueError(f"sensor {self.name!r}: unknown plant output {self.output!r}")

    def noise(self, n_samples: int = bm.N_SAMPLES) -> np.ndarray:
        """The sensor's noise sequence (read-only, the same for every run)."""
        return _noise(self.noise_std, self.noise_seed)[:n_samples]


@lru_cache(maxsize=8)
def _noise(std: float, seed: int) -> np.ndarray:
    noise = std * np.random.default_rng(seed).standard_normal(bm.N_SAMPLES)
    noise.flags.writeable = False
    return noise


MOTOR = Sensor("motor", "motor_angle", "rad", bm.NOISE_STD, bm.NOISE_SEED)
TOOL_ACCELERATION = Sensor("tool_acceleration", "tool_acceleration", "m/s^2",
                           bm.TOOL_ACCELERATION_NOISE_STD, bm.TOOL_ACCELERATION_NOISE_SEED)

#: The benchmark's loop: the motor angle alone.
MOTOR_ONLY: tuple[Sensor, ...] = (MOTOR,)
#: The variant of BENCHMARK.md §9: motor angle and tool acceleration.
WITH_TOOL_ACCELERATION: tuple[Sensor, ...] = (MOTOR, TOOL_ACCELERATION)
#: Every loop a controller file can describe, by its sensors' names.
LOOPS: dict[tuple[str, ...], tuple[Sensor, ...]] = {
    tuple(s.name for s in loop): loop for loop in (MOTOR_ONLY, WITH_TOOL_ACCELERATION)}


def loop_of(names: tuple[str, ...]) -> tuple[Sensor, ...]:
    """The loop whose sensors are called ``names``, in order."""
    try:
        return LOOPS[tuple(names)]
    except KeyError:
        raise ValueError(f"no loop has the sensors {names} (known: "
                         f"{', '.join(map(str, LOOPS))})") from None


def loop_tag(sensors: tuple[Sensor, ...]) -> str:
    """A suffix for generated names: empty for :data:`MOTOR_ONLY`, so the
    benchmark's compiled rollouts keep their names."""
    return "" if sensors == MOTOR_ONLY else "_" + "_".join(s.name for s in sensors)


__all__ = ["LOOPS", "MOTOR", "MOTOR_ONLY", "Sensor", "TOOL_ACCELERATION",
           "WITH_TOOL_ACCELERATION", "loop_of", "loop_tag"]
