"""Controller structures and their Optuna search spaces.

A *structure* is a family of fixed-order discrete controllers with named real
parameters; its *space* is a plain (TOML-like) dict of ranges for them::

    structure = get_structure("order5")
    space = structure.validate_space({"frequency_hz": [1.0, 300.0]})
    distributions = structure.distributions(space)
    params = suggest(trial, distributions)
    controller = structure.controller(params, space)

A space key is either shared by every parameter of a kind (``frequency_hz``,
``notch_hz``, ``notch_damping``) or the name of one parameter (``pole1_hz``,
``notch2_hz``, ``notch1_zeta_zero``), whose own range then overrides the
shared one (:meth:`Structure.parameter_keys`).

Structures (the six families of :data:`STRUCTURES`):

``pid``
    The benchmark PID (:func:`objectives.controller.pid_state_space`) with
    log-uniform ``Kp``, ``Ki``, ``Kd``, ``Tf``.
``pid+<section>+..``
    The PID in cascade with unit-DC-gain sections of :data:`SECTION_KINDS`
    (``notch``, ``lowpass``, ``lead``), e.g. ``pid+notch+notch+lowpass``
    (:class:`PIDSectionsStructure`).
``<motor>+acc+..``
    A motor structure plus tool-acceleration feedback ``Ka/(s + w0)`` times
    sections, e.g. ``pid+acc``, ``pid+notch+acc+lowpass``: ``two_sensor``
    controllers (:class:`ToolAccelerationStructure`).
``leadlag``
    ``K (1 + w_i/s) (s/w_z + 1)/(s/w_p + 1)``: a PI with one lead or lag.
``order1`` .. ``order13``
    ``K (1/s) prod(zero factors)/prod(pole factors)`` with ``n`` poles (the
    optional integrator counting as one) and ``n`` zeros, as complex pairs
    ``s^2/w^2 + 2 zeta s/w + 1`` plus one real factor ``s/w + 1`` when odd.
``lqg``
    A Kalman filter and LQR gain of the nominal plant linearized at one gear
    slope (:mod:`objectives.lqg`), with log-uniform weights; an order-10
    ``ss`` controller (:class:`LQGStructure`).

The transfer-function structures are continuous prototypes in time-constant
form, with every ``w = 2 pi f > 0`` and ``zeta > 0``, mapped to discrete time
by Tustin (default) or pole-zero matching. So every sample is a real, biproper
controller with its poles strictly inside the unit disk, except an integrator
pole at exactly ``z = 1``.

They are written as ``tf`` controllers when the float coefficients of num/den
keep the designed poles and zeros (each to 1e-6 of its distance to the unit
circle): in practice pid-like orders up to 3 or 4. The coefficients of a
higher-order polynomial with roots clustered near ``z = 1`` (0.5 Hz is
1 - 1.6e-3 at Ts = 0.5 ms) have roots elsewhere, often outside the unit disk;
such samples become ``ss`` controllers, a cascade of first- and second-order
sections with the same poles, zeros and gain.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from objectives import benchmark as bm

from objectives.controller import (MAX_MAGNITUDE, Controller, MultiSensorController, from_dict,
                                   multi_sensor_controller, pid_state_space, provenance_of,
                                   state_space_controller)
from objectives.design import DISCRETIZATIONS, Prototype, cascade, realize, realize_state_space

__all__ = ["SpaceError", "Structure", "PIDStructure", "LeadLagStructure", "OrderStructure",
           "PIDSectionsStructure", "Sections", "ToolAccelerationStructure", "LQGStructure", "SECTION_KINDS", "STRUCTURES",
           "MAX_ORDER", "NYQUIST_HZ", "DISCRETIZATIONS", "get_structure", "suggest"]

if TYPE_CHECKING:
    import optuna

# Optuna is imported where a space becomes distributions or samples (a search),
# not to check a study file's space (show, run --help).

MAX_ORDER = 13
#: Frequencies of the prototype must stay below this [Hz] (1000 Hz at Ts = 0.5 ms).
NYQUIST_HZ = 0.5 / bm.SAMPLE_TIME


class SpaceError(ValueError):
    """A bad search-space setting.

    Parameters
    ----------
    field : str
        The space key at fault (e.g. ``"Kp"``, ``"frequency_hz"``, or
        ``"structure"`` for an unknown structure name).
    message : str
        One line saying what is wrong and how to fix it; it names ``field``.
    """

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field
        self.message = message


# --- Checking space values ----------------------------------------------------

def _show(value: Any) -> str:
    """``value`` as the user wrote it, for messages (JSON where possible)."""
    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return repr(value)


def _is_number(value: Any) -> bool:
    # bool is an int subclass; `Kp = [true, 2]` is a typo, not a range.
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_range(key: str, value: Any, *, positive: bool,
                 high_below: float | None = None, unit: str = "") -> list[float]:
    """A ``[low, high]`` range as two floats with ``low < high``."""
    if isinstance(value, tuple):
        value = list(value)
    if not isinstance(value, list) or len(value) != 2 or not all(map(_is_number, value)):
        raise SpaceError(key, f"'{key}' must be a range [low, high] of two numbers, "
                              f"got {_show(value)} (e.g. {key} = [1.0, 100.0])")
    low, high = float(value[0]), float(value[1])
    if not (math.isfinite(low) and math.isfinite(high)):
        raise SpaceError(key, f"'{key}' must have finite bounds, got {_show(value)}")
    if low > high:
        raise SpaceError(key, f"'{key}' range is inverted: low {low:g} > high {high:g} "
                              f"(write it as [{high:g}, {low:g}])")
    if low == high:
        raise SpaceError(key, f"'{key}' range is empty: low = high = {low:g} "
                              "(give low < high; to fix a value, narrow the range around it)")
    if positive and low <= 0:
        raise SpaceError(key, f"'{key}' is searched on a log scale, so its bounds must be > 0, "
                              f"got low {low:g} (use a small positive low bound)")
    if high_below is not None and high >= high_below:
        raise SpaceError(key, f"'{key}' high bound {high:g}{unit} is not below the Nyquist "
                              f"frequency {high_below:g}{unit} (Ts = {bm.SAMPLE_TIME:g} s); "
                              f"use a high bound < {high_below:g}")
    return [low, high]


def _check_bool(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise SpaceError(key, f"'{key}' must be true or false, got {_show(value)}")
    return value


def _check_choice(key: str, value: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        options = " or ".join(f'"{c}"' for c in choices)
        raise SpaceError(key, f"'{key}' must be {options}, got {_show(value)}")
    return value


def _float_distribution(low: float, high: float, log: bool = False) -> optuna.distributions.FloatDistribution:
    from optuna.distributions import FloatDistribution

    return FloatDistribution(low, high, log=log)


def _log_float(bounds: list[float]) -> optuna.distributions.FloatDistribution:
    return _float_distribution(bounds[0], bounds[1], log=True)


def _parameter(params: dict[str, float], name: str, structure: str) -> float:
    """``params[name]`` as a finite float, or a SpaceError naming it."""
    if name not in params:
        raise SpaceError(name, f"missing parameter '{name}' for structure '{structure}' "
                               "(sample with this structure's distributions)")
    value = params[name]
    if not _is_number(value) or not math.isfinite(value):
        raise SpaceError(name, f"parameter '{name}' must be a finite number, got {_show(value)}")
    return float(value)


# --- Structures ---------------------------------------------------------------

class Structure:
    """A controller structure: its parameters, their search space, and the map
    from one sample of the parameters to a :class:`Controller`.

    Subclasses set :attr:`name` and :attr:`order` and implement
    :meth:`default_space`, :meth:`parameter_keys`, :meth:`_check_value`,
    :meth:`distributions` and :meth:`controller`.
    """

    #: Structure name, as the study file spells it (:data:`STRUCTURES`).
    name: str
    #: Controller order (number of states) of every controller it produces.
    order: int

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"

    def default_space(self) -> dict[str, Any]:
        """The default ranges and options, as a plain dict (a fresh copy)."""
        raise NotImplementedError

    def parameter_keys(self, space: dict[str, Any]) -> dict[str, str]:
        """Parameter name -> the shared space key whose range it takes by default.

        Every parameter's own name is a space key too, which overrides the
        shared one for that parameter alone (``notch2_hz`` over ``notch_hz``);
        ``Kp`` of ``pid`` is both. ``space`` holds the checked options
        (``integrator`` decides the parameters of ``order<n>``).
        """
        raise NotImplementedError

    def validate_space(self, space: dict[str, Any] | None = None) -> dict[str, Any]:
        """Merge ``space`` over :meth:`default_space` and check it.

        Parameters
        ----------
        space : dict or None
            Space settings; keys not given keep their defaults. Besides the
            keys of :meth:`default_space` (shared by every parameter of a
            kind), any parameter's name (:meth:`parameter_keys`) sets that
            parameter's own range.

        Returns
        -------
        dict
            The full normalized space: every key of :meth:`default_space`
            and the parameters' own keys that were given, ranges as
            ``[low, high]`` lists of floats, options as bool / str.
            JSON-serializable, and a valid input to this method again. A space
            without parameters' own keys normalizes as before they existed, so
            the definitions of studies stored then still match.

        Raises
        ------
        SpaceError
            For an unknown key, a value of the wrong type, an empty or
            inverted range, a bound <= 0 in a log range, or a frequency at or
            above Nyquist; ``.field`` names the key.
        """
        if space is None:
            space = {}
        if not isinstance(space, dict):
            raise SpaceError("space", f"the search space for '{self.name}' must be a table "
                                      f"of settings, got {_show(space)}")
        merged = self.default_space()
        merged.update({key: value for key, value in space.items() if key in merged})
        normalized = {key: self._check_value(key, value) for key, value in merged.items()}
        own = self.parameter_keys(normalized)
        for key, value in space.items():
            if key in merged:
                continue
            if key not in own:
                allowed = [*merged, *(name for name in own if name not in merged)]
                raise SpaceError(str(key), f"unknown key '{key}' in the search space for "
                                           f"'{self.name}' (allowed: {', '.join(allowed)})")
            normalized[key] = self._check_value(key, value)
        self._check_space(normalized)
        return normalized

    def _check_space(self, space: dict[str, Any]) -> None:
        """Checks across keys of a normalized space (none by default)."""

    def _range(self, space: dict[str, Any], name: str) -> list[float]:
        """The range of parameter ``name``: its own key, else the shared one."""
        return space[name] if name in space else space[self.parameter_keys(space)[name]]

    def _check_value(self, key: str, value: Any) -> Any:
        """One space value, checked and normalized."""
        raise NotImplementedError

    def distributions(self, space: dict[str, Any] | None = None
                      ) -> dict[str, optuna.distributions.BaseDistribution]:
        """The Optuna search space: parameter name -> distribution.

        ``space`` is (re)validated, so a partial space works too.
        """
        raise NotImplementedError

    def controller(self, params: dict[str, float], space: dict[str, Any] | None = None,
                   form: str | None = None) -> Controller:
        """The controller of one sample ``params`` (e.g. ``trial.params``).

        ``form`` ("tf" or "ss") forces the realization where a structure has a
        choice: refinement differentiates one realization across neighbouring
        parameters. Raises :class:`SpaceError` naming a missing or non-numeric
        parameter.
        """
        raise NotImplementedError

    def params_of(self, controller: Controller, space: dict[str, Any] | None = None
                  ) -> dict[str, float] | None:
        """The parameters of ``controller`` in this structure, or None.

        For enqueueing a controller file as a trial (``study.enqueue_trial``)
        and for warm starts: ``self.controller(self.params_of(c, space), space)``
        has the transfer function of ``c``. A ``pid`` controller has them in
        ``pid`` and every ``pid+...`` structure (its sections at their identity
        point, placed within ``space``).
        """
        return None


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

    def __init__(self, motor: Structure, kinds: tuple[str, ...] = ()):
        self.motor = motor
        self.sections = Sections(kinds, self.PREFIX)
        self.name = f"{motor.name}+{self.SUFFIX}" + "".join(f"+{k}" for k in kinds)
        self.acceleration_order = 1 + self.sections.order
        self.order = motor.order + self.acceleration_order
        self._motor_spaces: dict[str, dict[str, Any]] = {}

    def _motor_space(self, space: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in space.items() if not k.startswith(self.PREFIX)}

    def default_space(self):
        space = self.motor.default_space()
        space.update({"acc_gain": [-50.0, 150.0], "acc_hz": [0.3, 100.0]})
        space.update(self.sections.default_space())
        return space

    def parameter_keys(self, space):
        return {**self.motor.parameter_keys(self._motor_space(space)),
                "acc_gain": "acc_gain", "acc_hz": "acc_hz", **self.sections.shared_keys}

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
        result["acc_gain"] = _float_distribution(*space["acc_gain"])
        result["acc_hz"] = _log_float(space["acc_hz"])
        result.update(self.sections.distributions(space))
        return result

    def acceleration_part(self, params: dict[str, float]) -> Controller:
        """The tool-acceleration part of one sample, a cascade ``ss`` of order
        :attr:`acceleration_order`."""
        gain = _parameter(params, "acc_gain", self.name)
        w0_hz = _parameter(params, "acc_hz", self.name)
        base = Prototype(gain / (2 * math.pi * w0_hz), integrator=False)
        base.add_real(w0_hz, zero=False)   # Ka / (s + w0)
        # series(realize(base, ..), *sections.parts(..)) of the realizations, entry for entry.
        parts = [realize_state_space(base, "tustin"),
                 *self.sections.realizations(params, "tustin", self.name)]
        names = "".join(f" times {name}" for name, _, _, _ in self.sections.each())
        A, B, C, D = cascade(parts)
        return state_space_controller(A, B, C, float(D), f"Ka/(s + w0){names}, Tustin")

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
        params.update({"acc_gain": 0.0, "acc_hz": _middle(space["acc_hz"])})
        params.update(self.sections.identity(space))
        return params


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

    def controller(self, params, space=None, form=None):
        from objectives.lqg import lqg_realization

        slope = self.validate_space(space)["slope"]
        values = [_parameter(params, key, self.name) for key in self.PARAMETERS]
        for key, value in zip(self.PARAMETERS, values):
            if value <= 0:
                raise SpaceError(key, f"parameter '{key}' of structure 'lqg' must be > 0, "
                                      f"got {value:g}")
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
        if not (isinstance(controller, Controller) and controller.order == again.order
                and np.allclose(controller.A, again.A) and np.allclose(controller.B, again.B)
                and np.allclose(controller.C, again.C) and np.isclose(controller.D, again.D)):
            return None
        return params


# --- Lookup and sampling ------------------------------------------------------

#: Structure families: (name pattern, label, what it is, factory from the regex
#: match). The study file's allowed names, the CLI help and the error messages
#: derive from this table.
STRUCTURES: tuple[tuple[str, str, str, Callable[[re.Match], Structure]], ...] = (
    (r"pid", "pid", "the benchmark PID (Kp, Ki, Kd, Tf)", lambda m: PIDStructure()),
    (r"pid((?:\+(?:" + "|".join(SECTION_KINDS) + r"))+)", "pid+<section>+..",
     "the PID times sections " + ", ".join(SECTION_KINDS)
     + ", e.g. pid+notch+notch+lowpass; holds every PID",
     lambda m: PIDSectionsStructure(tuple(m.group(1).split("+")[1:]))),
    (r"(.+?)\+acc((?:\+(?:" + "|".join(SECTION_KINDS) + r"))*)", "<motor>+acc+..",
     "a motor structure plus tool-acceleration feedback Ka/(s + w0) times sections, "
     "e.g. pid+acc, pid+notch+acc+lowpass (two_sensor controllers)",
     lambda m: ToolAccelerationStructure(get_structure(m.group(1)),
                                         tuple(m.group(2).split("+")[1:]))),
    (r"leadlag", "leadlag", "a PI times one lead or lag", lambda m: LeadLagStructure()),
    (r"lqg", "lqg", "an LQG controller (Kalman filter and LQR, integral action) of the "
     "nominal plant, searched by its weights", lambda m: LQGStructure()),
    (r"order([1-9]\d*)", f"order1..order{MAX_ORDER}", "n poles and n zeros in time-constant form",
     lambda m: OrderStructure(int(m.group(1)))),
)


def structure_help() -> str:
    """``label: what it is`` for every structure family, one line."""
    return "; ".join(f"{label}: {text}" for _, label, text, _ in STRUCTURES)


def get_structure(name: str) -> Structure:
    """The structure called ``name`` (see :data:`STRUCTURES`)."""
    if isinstance(name, str):
        for pattern, _, _, factory in STRUCTURES:
            match = re.fullmatch(pattern, name)
            if match:
                try:
                    return factory(match)
                except ValueError as exc:
                    raise SpaceError("structure", f"structure '{name}': {exc}") from None
    shown = f"'{name}'" if isinstance(name, str) else _show(name)
    raise SpaceError("structure", f"unknown structure {shown} (use {structure_help()})")


def suggest(trial: optuna.trial.BaseTrial,
            distributions: dict[str, optuna.distributions.BaseDistribution]) -> dict[str, float]:
    """Sample every distribution with the trial's public ``suggest_*`` API.

    Returns ``{name: value}`` in the order of ``distributions``.
    """
    import optuna

    params = {}
    for name, distribution in distributions.items():
        if isinstance(distribution, optuna.distributions.FloatDistribution):
            params[name] = trial.suggest_float(name, distribution.low, distribution.high,
                                               log=distribution.log, step=distribution.step)
        elif isinstance(distribution, optuna.distributions.IntDistribution):
            params[name] = trial.suggest_int(name, distribution.low, distribution.high,
                                             log=distribution.log, step=distribution.step)
        elif isinstance(distribution, optuna.distributions.CategoricalDistribution):
            params[name] = trial.suggest_categorical(name, distribution.choices)
        else:
            raise TypeError(f"unsupported distribution for {name!r}: {distribution!r}")
    return params
