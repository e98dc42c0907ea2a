"""The pieces every structure family shares: :class:`Structure`, :class:`SpaceError`
and the checks of a study file's ``[space]`` values.

Part of :mod:`tuner.spaces` (the families and the registry).
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

from objectives import benchmark as bm
from objectives.controller import (
    Controller,
)

if TYPE_CHECKING:
    import optuna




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


