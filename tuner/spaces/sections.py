"""The PID and the PID times second-order sections (notch, lowpass, lead):
:class:`PIDStructure`, :data:`SECTION_KINDS`, :class:`Sections`,
:class:`PIDSectionsStructure`.

Part of :mod:`tuner.spaces` (the families and the registry).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from objectives.controller import (
    MAX_MAGNITUDE,
    Controller,
    from_dict,
    pid_state_space,
    state_space_controller,
)
from objectives.design import DISCRETIZATIONS, Prototype, cascade, realize, realize_state_space

if TYPE_CHECKING:
    import optuna


from tuner.spaces.base import (
    MAX_ORDER,
    SpaceError,
    Structure,
    _check_choice,
    _check_range,
    _log_float,
    _parameter,
    _show,
)


class PIDStructure(Structure):
    """The benchmark PID, parameters ``Kp``, ``Ki``, ``Kd``, ``Tf``, each log-uniform.

    Units: Kp [Nm/rad], Ki [Nm/(rad s)], Kd [Nm s/rad], Tf [s]. The defaults
    hold the reference PID (22.9, 97.7, 2.37, 0.0042) well inside.
    """

    name = "pid"
    order = 2
    PARAMETERS = ("Kp", "Ki", "Kd", "Tf")

    def default_space(self) -> dict[str, Any]:
        return {"Kp": [2.0, 200.0], "Ki": [1.0, 2000.0], "Kd": [0.1, 20.0], "Tf": [5e-4, 0.05]}

    def parameter_keys(self, space):
        return {key: key for key in self.PARAMETERS}

    def _check_value(self, key: str, value: Any) -> Any:
        return _check_range(key, value, positive=True)

    def distributions(self, space=None):
        space = self.validate_space(space)
        return {key: _log_float(space[key]) for key in self.PARAMETERS}

    def controller(self, params, space=None, form=None):
        values = {key: _parameter(params, key, self.name) for key in self.PARAMETERS}
        return from_dict({"type": "pid", **values, "description": "pid structure"})

    def realization(self, params: dict[str, float]) -> tuple:
        """``(A, B, C, D)`` of :meth:`controller` (the same entries), without
        building the controller; its errors are the same."""
        Kp, Ki, Kd, Tf = (_parameter(params, key, self.name) for key in self.PARAMETERS)
        if Tf >= 0 and max(abs(Kp), abs(Ki), abs(Kd), Tf) <= MAX_MAGNITUDE:
            return pid_state_space(Kp, Ki, Kd, Tf)
        pid = self.controller(params)   # raises the controller's error
        return pid.A, pid.B, pid.C, pid.D

    def params_of(self, controller, space=None):
        if controller.structure != "pid":
            return None
        params = {key: float(controller.spec[key]) for key in self.PARAMETERS}
        # A log range cannot hold 0 (e.g. a PI with Kd = 0, or Tf = 0).
        if any(value <= 0 for value in params.values()):
            return None
        return params


@dataclass(frozen=True)
class SectionKind:
    """One kind of extra section of a ``pid+...`` structure.

    ``parameters`` are the suffixes of its Optuna parameters (``notch1_hz``,
    ..), each drawn by default from the shared space key ``<kind>_<range>``
    (``notch_hz``, ``notch_damping``) and else from the parameter's own key
    (``notch1_hz``). ``identity`` gives, for one section, the parameter values
    at which it equals 1, from its ranges by parameter suffix and its place
    ``i`` of ``k`` among the sections of its kind (identity frequencies are
    spread log-evenly so the sections of a warm start are not alike).
    ``tied`` are the suffixes that are equal at the identity (a notch's two
    dampings): their ranges must overlap, and ``identity`` gets their overlap.
    """

    name: str
    order: int
    parameters: tuple[tuple[str, str], ...]      # (parameter suffix, space key suffix)
    default_space: dict[str, list[float]]
    formula: str
    prototype: Callable[[dict[str, float]], Prototype]
    identity: Callable[[dict[str, list[float]], int, int], dict[str, float]]
    tied: tuple[str, ...] = ()


def _spread(bounds: list[float], i: int, k: int) -> float:
    """The ``i``-th of ``k`` log-even points inside ``bounds`` (never on them)."""
    low, high = math.log(bounds[0]), math.log(bounds[1])
    return math.exp(low + (high - low) * (i + 1) / (k + 1))


def _middle(bounds: list[float]) -> float:
    return math.sqrt(bounds[0] * bounds[1])


def _overlap(ranges: list[list[float]]) -> list[float] | None:
    """The range common to all ``ranges``, or None if they do not overlap."""
    low, high = max(r[0] for r in ranges), min(r[1] for r in ranges)
    return [low, high] if low <= high else None


def _one_inside(bounds: list[float], key: str) -> float:
    """1.0, the identity ratio, which the range must hold."""
    if not bounds[0] < 1.0 < bounds[1]:
        raise SpaceError(key, f"'{key}' must hold 1 (the identity) strictly inside, got "
                              f"[{bounds[0]:g}, {bounds[1]:g}] (e.g. {key} = [0.3, 20.0])")
    return 1.0


def _notch(p: dict[str, float]) -> Prototype:
    prototype = Prototype(1.0, integrator=False)
    prototype.add_pair(p["hz"], p["zeta_zero"], zero=True)
    prototype.add_pair(p["hz"], p["zeta_pole"], zero=False)
    return prototype


def _lowpass(p: dict[str, float]) -> Prototype:
    prototype = Prototype(1.0, integrator=False)
    prototype.add_pair(p["hz"] * p["ratio"], p["zeta"], zero=True)
    prototype.add_pair(p["hz"], p["zeta"], zero=False)
    return prototype


def _lead(p: dict[str, float]) -> Prototype:
    prototype = Prototype(1.0, integrator=False)
    prototype.add_real(p["hz"] * p["ratio"], zero=True)
    prototype.add_real(p["hz"], zero=False)
    return prototype


#: The section kinds of ``pid+...`` structures, by name.
SECTION_KINDS: dict[str, SectionKind] = {kind.name: kind for kind in (
    SectionKind(
        "notch", 2, (("hz", "hz"), ("zeta_zero", "damping"), ("zeta_pole", "damping")),
        {"notch_hz": [2.0, 300.0], "notch_damping": [0.01, 1.0]},
        "(s^2/w^2 + 2 zeta_zero s/w + 1)/(s^2/w^2 + 2 zeta_pole s/w + 1): a notch "
        "(zeta_zero < zeta_pole) or a resonance peak (zeta_zero > zeta_pole)",
        _notch,
        lambda ranges, i, k: {"hz": _spread(ranges["hz"], i, k),
                              "zeta_zero": _middle(ranges["zeta_zero"]),
                              "zeta_pole": _middle(ranges["zeta_pole"])},
        tied=("zeta_zero", "zeta_pole")),
    SectionKind(
        "lowpass", 2, (("hz", "hz"), ("ratio", "ratio"), ("zeta", "damping")),
        {"lowpass_hz": [20.0, 900.0], "lowpass_ratio": [0.3, 30.0],
         "lowpass_damping": [0.2, 1.5]},
        "(s^2/(r w)^2 + 2 zeta s/(r w) + 1)/(s^2/w^2 + 2 zeta s/w + 1): a second-order "
        "roll-off above w of depth r^2 (r > 1) or a boost (r < 1)",
        _lowpass,
        lambda ranges, i, k: {"hz": _spread(ranges["hz"], i, k), "ratio": 1.0,
                              "zeta": _middle(ranges["zeta"])}),
    SectionKind(
        "lead", 1, (("hz", "hz"), ("ratio", "ratio")),
        {"lead_hz": [1.0, 900.0], "lead_ratio": [0.05, 20.0]},
        "(s/(r w) + 1)/(s/w + 1): a lead (r < 1) or a lag (r > 1)",
        _lead,
        lambda ranges, i, k: {"hz": _spread(ranges["hz"], i, k), "ratio": 1.0}),
)}


class Sections:
    """Extra sections in cascade, as one structure part: their parameters, space and parts.

    Sections are numbered per kind: ``notch1_hz``, .., ``notch2_hz``, ..,
    ``lowpass1_hz``. The shared space keys are per kind (``notch_hz``,
    ``lowpass_ratio``, ..) and every parameter's name is a space key of its
    own that overrides the shared one (``notch2_hz``). ``prefix`` goes before
    every parameter and space key (``"acc_"``: ``acc_lowpass1_hz``,
    ``acc_lowpass_hz``). Every parameter is log-uniform, and each section has
    an identity point inside its ranges.
    """

    def __init__(self, kinds: tuple[str, ...], prefix: str = ""):
        unknown = [k for k in kinds if k not in SECTION_KINDS]
        if unknown:
            raise ValueError(f"unknown section kind(s) {unknown} (use {', '.join(SECTION_KINDS)})")
        self.kinds = tuple(kinds)
        self.prefix = prefix
        self.order = sum(SECTION_KINDS[k].order for k in self.kinds)
        # Per section: its kind and (suffix, parameter name) pairs, fixed by the kinds.
        self._layout = tuple((kind, tuple((suffix, f"{prefix}{name}_{suffix}")
                                          for suffix, _ in kind.parameters))
                             for name, kind, _, _ in self.each())
        #: Parameter name -> the shared space key it defaults to, in parameter order.
        self.shared_keys = {f"{prefix}{name}_{suffix}": f"{prefix}{kind.name}_{key}"
                               for name, kind, _, _ in self.each()
                               for suffix, key in kind.parameters}

    def each(self) -> list[tuple[str, SectionKind, int, int]]:
        """``(name, kind, i, k)`` per section, ``name`` without the prefix:
        ``("notch2", .., 1, 2)``."""
        counts = {name: self.kinds.count(name) for name in self.kinds}
        seen: dict[str, int] = {}
        result = []
        for name in self.kinds:
            i = seen.get(name, 0)
            seen[name] = i + 1
            result.append((f"{name}{i + 1}", SECTION_KINDS[name], i, counts[name]))
        return result

    def default_space(self) -> dict[str, list[float]]:
        return {f"{self.prefix}{key}": list(value) for name in dict.fromkeys(self.kinds)
                for key, value in SECTION_KINDS[name].default_space.items()}

    def check_value(self, key: str, value: Any) -> list[float]:
        """One of :meth:`default_space`'s ranges, checked (a ratio must hold 1)."""
        bounds = _check_range(key, value, positive=True)
        if key.endswith("_ratio"):
            _one_inside(bounds, key)  # the section's identity point
        return bounds

    def ranges(self, space: dict[str, Any]) -> list[dict[str, list[float]]]:
        """Per section, the range of each parameter by suffix: its own key's
        if the space has it, else the shared key's."""
        return [{suffix: space.get(name, space[self.shared_keys[name]]) for suffix, name in names}
                for _, names in self._layout]

    def check_space(self, space: dict[str, Any]) -> None:
        """Each section's tied ranges overlap, so it has its identity point."""
        for (kind, names), ranges in zip(self._layout, self.ranges(space)):
            # (parameter, the key its range came from: its own, else the shared one, range)
            tied = [(name, name if name in space else self.shared_keys[name], ranges[suffix])
                    for suffix, name in names if suffix in kind.tied]
            if tied and _overlap([bounds for _, _, bounds in tied]) is None:
                shown = " and ".join(f"{name} {_show(bounds)}"
                                     + ("" if key == name else f" (from '{key}')")
                                     for name, key, bounds in tied)
                field = next((key for name, key, _ in tied if key == name), tied[0][1])
                raise SpaceError(field, f"'{field}': the ranges of {shown} must overlap: the "
                                        "section equals 1 where they are equal, which makes "
                                        "every PID a point of the structure (widen one)")

    def distributions(self, space: dict[str, Any]) -> dict[str, optuna.distributions.FloatDistribution]:
        return {name: _log_float(ranges[suffix])
                for (_, names), ranges in zip(self._layout, self.ranges(space))
                for suffix, name in names}

    def parts(self, params: dict[str, float], discretization: str,
              structure: str) -> list[Controller]:
        """The sections of one sample, each a cascade ``ss`` controller."""
        return [realize(prototype, discretization, "", form="ss")
                for prototype in self._prototypes(params, structure)]

    def realizations(self, params: dict[str, float], discretization: str,
                     structure: str) -> list[tuple]:
        """``(A, B, C, D)`` of each of :meth:`parts` (the same entries), without
        building the controllers."""
        return [realize_state_space(prototype, discretization)
                for prototype in self._prototypes(params, structure)]

    def _prototypes(self, params: dict[str, float], structure: str) -> list[Prototype]:
        return [kind.prototype({suffix: _parameter(params, key, structure) for suffix, key in names})
                for kind, names in self._layout]

    def identity(self, space: dict[str, Any]) -> dict[str, float]:
        """The parameters at which every section equals 1, inside their ranges
        (a validated ``space``)."""
        result = {}
        for (name, kind, i, k), ranges in zip(self.each(), self.ranges(space)):
            if kind.tied:
                common = _overlap([ranges[suffix] for suffix in kind.tied])
                ranges = {**ranges, **{suffix: common for suffix in kind.tied}}
            result.update({f"{self.prefix}{name}_{suffix}": value
                           for suffix, value in kind.identity(ranges, i, k).items()})
        return result


class PIDSectionsStructure(Structure):
    """The benchmark PID in cascade with extra sections: ``pid+notch+lowpass``, ..

    ``C(z) = PID(z) prod S_j(z)``: the PID exactly as the ``pid`` structure
    (parameters ``Kp``, ``Ki``, ``Kd``, ``Tf``) and each section ``S_j`` a
    unit-DC-gain continuous prototype (see :data:`SECTION_KINDS`) mapped by
    Tustin (default) or pole-zero matching. Sections are numbered per kind:
    ``notch1_hz``, ``notch1_zeta_zero``, ``notch1_zeta_pole``,
    ``notch2_hz``, .., ``lowpass1_hz``, ``lowpass1_ratio``, ``lowpass1_zeta``,
    ``lead1_hz``, ``lead1_ratio``; every parameter is log-uniform, its range
    given by its own space key or else by its kind's (``notch_hz``,
    ``notch_damping``, ``lowpass_hz``, ``lowpass_ratio``,
    ``lowpass_damping``, ``lead_hz``, ``lead_ratio``; :class:`Sections`).
    Each section has an identity point inside its space,
    so every PID with parameters in the space is a point of the structure
    (:meth:`params_of`).

    Realized as a cascade ``ss`` (the PID's states last): its poles are the
    PID's (1 and ``Tf/(Tf + Ts)``) and the sections' (strictly inside the unit
    disk), exactly.
    """

    def __init__(self, kinds: tuple[str, ...]):
        if not kinds:
            raise ValueError(f"unknown section kind(s) [] (use {', '.join(SECTION_KINDS)})")
        self._sections = Sections(kinds)
        self.kinds = self._sections.kinds
        self.name = "+".join(("pid",) + self.kinds)
        self.order = PIDStructure.order + self._sections.order
        if self.order > MAX_ORDER:
            raise ValueError(f"order {self.order} is above {MAX_ORDER}")
        self._settings_of: dict[str, tuple[str, str]] = {}

    def sections(self) -> list[tuple[str, SectionKind, int, int]]:
        """``(prefix, kind, i, k)`` per section: ``("notch2", .., 1, 2)``."""
        return self._sections.each()

    def default_space(self):
        space = PIDStructure().default_space()
        space.update(self._sections.default_space())
        space["discretization"] = "tustin"
        return space

    def parameter_keys(self, space):
        return {**PIDStructure().parameter_keys(space), **self._sections.shared_keys}

    def _check_value(self, key, value):
        if key == "discretization":
            return _check_choice(key, value, DISCRETIZATIONS)
        return self._sections.check_value(key, value)

    def _check_space(self, space):
        self._sections.check_space(space)

    def distributions(self, space=None):
        space = self.validate_space(space)
        result = {key: _log_float(space[key]) for key in PIDStructure.PARAMETERS}
        result.update(self._sections.distributions(space))
        return result

    def controller(self, params, space=None, form=None):
        discretization, description = self._settings(space)
        # series(PID, *sections) of the parts' realizations, entry for entry.
        parts = [PIDStructure().realization(params),
                 *self._sections.realizations(params, discretization, self.name)]
        A, B, C, D = cascade(parts)
        return state_space_controller(A, B, C, float(D), description)

    def _settings(self, space: dict[str, Any] | None) -> tuple[str, str]:
        """The discretization and the controllers' description of ``space``,
        validated once per distinct space (by its ``repr``, which tells
        values and their types apart)."""
        key = repr(space)
        settings = self._settings_of.get(key)
        if settings is None:
            space = self.validate_space(space)
            description = (f"{self.name} structure: the benchmark PID times "
                           + "; ".join(f"{prefix} {kind.formula}"
                                       for prefix, kind, _, _ in self.sections())
                           + f"; {space['discretization']}")
            if len(self._settings_of) >= 16:
                self._settings_of.clear()
            settings = self._settings_of[key] = (space["discretization"], description)
        return settings

    def params_of(self, controller, space=None):
        params = PIDStructure().params_of(controller)
        if params is None:
            return None
        params.update(self._sections.identity(self.validate_space(space)))
        return params


