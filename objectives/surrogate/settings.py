"""The surrogate's smoothing and penalty parameters, and the objectives it has
(the mathematics: ``docs/surrogate.md``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from objectives import benchmark as bm

__all__ = ["C2_OBJECTIVES", "N", "OBJECTIVES", "SurrogateSettings"]


#: Samples of the full benchmark run.
N = bm.N_SAMPLES
#: The objectives a surrogate can minimize: the V's and the measures (the
#: table of objectives, :mod:`objectives.benchmark`).
OBJECTIVES = (bm.V_NOM, bm.V1, bm.V2, bm.V_C2, bm.V) + bm.MEASURE_NAMES
#: The objectives only role C2 has (they need the model sets M1 and M2).
C2_OBJECTIVES = tuple(name for name in OBJECTIVES if name not in bm.OBJECTIVES["C1"])


@dataclass(frozen=True)
class SurrogateSettings:
    """Smoothing parameters of the surrogate; each recovers the true cost as it goes to 0.

    Attributes
    ----------
    gear_width : float
        Softplus width of the gear's ramps [rad] (kinks at 32 and 64 mrad).
        Default 2e-3.
    window_temperature_mm : float
        Temperature of the smooth max/min of z in e1..e8 [mm]. Default 2e-3.
    band_temperature_mm : float
        Logistic width of "outside the settling band" [mm] (bands 0.1 and
        0.3 mm). Default 5e-3.
    band_offset : float
        Shift of that logistic, in units of ``band_temperature_mm``: a sample
        on the band counts ``sigma(band_offset)`` (95 % at the default 3).
    time_temperature_s : float
        Temperature of the smooth last exit of Ts1..Ts4 [s]. Default 2e-3.
    torque_temperature_nm : float
        Temperature of the smooth max/min of u in T_NOISE and T_MAX [Nm].
        Default 1e-2.
    limit_cycle_temperature_um : float
        Temperature of the smooth peak-to-peak of z over [26 s, 27 s) [um].
        Default 0.05.
    model_temperature : float
        Temperature of the smooth worst model of a set, in cost units (per
        weighted measure). Default 1e-2.
    penalty_weight : float
        Weight of each squared relative constraint excess, in cost units.
        Default 1e3.
    constraint_margin : float
        Penalties start at ``(1 - margin)`` times each limit. Default 0.1.
    spectral_margin_per_s : float or None
        The spectral-radius penalty starts at ``rho = exp(-margin Ts)``, a
        closed-loop decay rate of ``margin`` [1/s] (the reference PID's
        slowest is about 1.2 /s, feasible neighbours' down to 0.15 /s); it is
        ``penalty_weight`` at ``rho = 1``. None: no spectral penalty.
        Default 0.05.
    robustness_runs : bool
        Also roll out the robustness runs (gain x2.5, Td = 2 ms) for their
        limit-cycle penalty and divergence. Default True.
    """

    gear_width: float = bm.SMOOTH_GEAR_WIDTH
    window_temperature_mm: float = 2e-3
    band_temperature_mm: float = 5e-3
    band_offset: float = 3.0
    time_temperature_s: float = 2e-3
    torque_temperature_nm: float = 1e-2
    limit_cycle_temperature_um: float = 0.05
    model_temperature: float = 1e-2
    penalty_weight: float = 1e3
    constraint_margin: float = 0.1
    spectral_margin_per_s: float | None = 0.05
    robustness_runs: bool = True

    #: The fields :meth:`scaled` multiplies: the smoothing, not the penalty.
    SMOOTHING = ("gear_width", "window_temperature_mm", "band_temperature_mm",
                 "time_temperature_s", "torque_temperature_nm", "limit_cycle_temperature_um",
                 "model_temperature")

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "robustness_runs" or value is None and f.name == "spectral_margin_per_s":
                continue
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{f.name} must be finite and >= 0, got {value}")
            if f.name in self.SMOOTHING and value == 0:
                raise ValueError(f"{f.name} must be > 0 (the limit itself is the true evaluator)")
        if self.constraint_margin >= 1:
            raise ValueError(f"constraint_margin must be < 1, got {self.constraint_margin}")

    def scaled(self, factor: float) -> SurrogateSettings:
        """These settings with every smoothing parameter multiplied by ``factor``."""
        return replace(self, **{name: getattr(self, name) * factor for name in self.SMOOTHING})
