"""Transfer-function families: :class:`LeadLagStructure` and
:class:`OrderStructure`.

Part of :mod:`tuner.spaces` (the families and the registry).
"""

from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING, Any

from objectives.controller import (
    Controller,
)
from objectives.design import DISCRETIZATIONS, Prototype, realize

if TYPE_CHECKING:
    pass


from tuner.spaces.base import (
    MAX_ORDER,
    NYQUIST_HZ,
    SpaceError,
    Structure,
    _check_bool,
    _check_choice,
    _check_range,
    _float_distribution,
    _log_float,
    _parameter,
)


class _TransferFunctionStructure(Structure):
    """Shared checks for the time-constant-form structures."""

    def _check_value(self, key, value):
        # The shared keys and the parameters' own (pole1_hz, zero1_damping, ..).
        if key == "gain":
            return _check_range(key, value, positive=True)
        if key.endswith("_hz"):
            return _check_range(key, value, positive=True, high_below=NYQUIST_HZ, unit=" Hz")
        if key.endswith("damping"):
            # Damping is linear, but must stay > 0 so the poles are strictly stable.
            bounds = _check_range(key, value, positive=False)
            if bounds[0] <= 0:
                raise SpaceError(key, f"'{key}' bounds must be > 0 so that poles stay strictly "
                                      f"stable, got low {bounds[0]:g} (e.g. damping = [0.05, 1.5])")
            return bounds
        if key == "integrator":
            return _check_bool(key, value)
        if key == "discretization":
            return _check_choice(key, value, DISCRETIZATIONS)
        raise AssertionError(key)  # validate_space rejected unknown keys already

    def _realize(self, prototype: Prototype, space: dict[str, Any],
                 form: str | None = None) -> Controller:
        description = f"{self.name} structure: {self.formula(space)}, {space['discretization']}"
        return realize(prototype, space["discretization"], description, form)

    def formula(self, space: dict[str, Any]) -> str:
        """The continuous prototype, in words (for the controller description)."""
        raise NotImplementedError


class LeadLagStructure(_TransferFunctionStructure):
    """``K (1 + w_i/s) (s/w_z + 1)/(s/w_p + 1)``: a PI times one lead or lag (order 2).

    Parameters ``gain`` (K [Nm/rad], the mid-band gain of the PI) and
    ``integral_hz``, ``zero_hz``, ``pole_hz`` (``w = 2 pi f``), all log-uniform;
    ``zero_hz < pole_hz`` is a lead, ``zero_hz > pole_hz`` a lag.
    """

    name = "leadlag"
    order = 2
    FREQUENCIES = ("integral_hz", "zero_hz", "pole_hz")

    def default_space(self):
        return {"gain": [0.5, 500.0], "frequency_hz": [0.5, 400.0], "discretization": "tustin"}

    def parameter_keys(self, space):
        return {"gain": "gain", **{key: "frequency_hz" for key in self.FREQUENCIES}}

    def distributions(self, space=None):
        space = self.validate_space(space)
        return {key: _log_float(self._range(space, key)) for key in self.parameter_keys(space)}

    def formula(self, space):
        return "K (1 + w_i/s) (s/w_z + 1)/(s/w_p + 1)"

    def controller(self, params, space=None, form=None):
        space = self.validate_space(space)
        gain = _parameter(params, "gain", self.name)
        f_i, f_z, f_p = (_parameter(params, key, self.name) for key in self.FREQUENCIES)
        # 1 + w_i/s = (s/w_i + 1) / (s/w_i): an integrator with gain w_i and a real zero.
        prototype = Prototype(gain * 2 * math.pi * f_i, integrator=True)
        prototype.add_real(f_i, zero=True)
        prototype.add_real(f_z, zero=True)
        prototype.add_real(f_p, zero=False)
        return self._realize(prototype, space, form)


class OrderStructure(_TransferFunctionStructure):
    """A biproper controller of order ``n`` in time-constant form.

    ``C(s) = K (1/s if integrator) prod(zero factors) / prod(pole factors)``
    with ``n`` poles (the integrator counting as one) and ``n`` zeros, each set
    as complex pairs ``s^2/w^2 + 2 zeta s/w + 1`` plus one real factor
    ``s/w + 1`` if its count is odd.

    Parameters (all log-uniform except the dampings, which are uniform):
    ``gain`` (K: the DC gain [Nm/rad], or with the integrator the integral
    gain [Nm/(rad s)], since then ``C(s) ~ K/s`` at low frequency),
    ``pole1_hz``, ``pole1_damping``, ``pole2_hz``, .., ``pole_real_hz``,
    ``zero1_hz``, ``zero1_damping``, .., ``zero_real_hz``.
    """

    def __init__(self, order: int):
        if not 1 <= order <= MAX_ORDER:
            raise ValueError(f"order must be 1..{MAX_ORDER}, got {order}")
        self.order = order
        self.name = f"order{order}"

    def default_space(self):
        return {"gain": [1.0, 2000.0], "frequency_hz": [0.5, 400.0], "damping": [0.05, 1.5],
                "integrator": True, "discretization": "tustin"}

    def layout(self, integrator: bool) -> tuple[int, bool, int, bool]:
        """``(pole pairs, real pole?, zero pairs, real zero?)`` for this order."""
        free_poles = self.order - int(integrator)
        return free_poles // 2, free_poles % 2 == 1, self.order // 2, self.order % 2 == 1

    def parameter_names(self, integrator: bool = True) -> list[str]:
        """Optuna parameter names, in the order of :meth:`distributions`."""
        pole_pairs, real_pole, zero_pairs, real_zero = self.layout(integrator)
        names = ["gain"]
        for kind, pairs, real in (("pole", pole_pairs, real_pole), ("zero", zero_pairs, real_zero)):
            for i in range(1, pairs + 1):
                names += [f"{kind}{i}_hz", f"{kind}{i}_damping"]
            if real:
                names.append(f"{kind}_real_hz")
        return names

    def parameter_keys(self, space):
        return {name: "gain" if name == "gain" else "damping" if name.endswith("_damping")
                else "frequency_hz" for name in self.parameter_names(space["integrator"])}

    def distributions(self, space=None):
        space = self.validate_space(space)
        result = {}
        for name, key in self.parameter_keys(space).items():
            bounds = self._range(space, name)
            # The dampings are linear, the rest log-uniform.
            result[name] = _float_distribution(*bounds) if key == "damping" else _log_float(bounds)
        return result

    def formula(self, space):
        pole_pairs, real_pole, zero_pairs, real_zero = self.layout(space["integrator"])

        def factors(pairs: int, real: bool) -> str:
            parts = [f"{pairs} pair{'s' if pairs != 1 else ''}"] if pairs else []
            return ", ".join(parts + (["1 real"] if real else [])) or "none"

        return (f"K{'/s' if space['integrator'] else ''} * zeros ({factors(zero_pairs, real_zero)})"
                f" / poles ({factors(pole_pairs, real_pole)})")

    def controller(self, params, space=None, form=None):
        space = self.validate_space(space)
        prototype = Prototype(_parameter(params, "gain", self.name), space["integrator"])
        for name in self.parameter_names(space["integrator"]):
            match = re.fullmatch(r"(pole|zero)(\d+|_real)_hz", name)
            if match is None:
                continue  # gain and the dampings are read with their frequency
            kind, index = match.groups()
            frequency = _parameter(params, name, self.name)
            if index == "_real":
                prototype.add_real(frequency, zero=kind == "zero")
            else:
                damping = _parameter(params, f"{kind}{index}_damping", self.name)
                prototype.add_pair(frequency, damping, zero=kind == "zero")
        return self._realize(prototype, space, form)


