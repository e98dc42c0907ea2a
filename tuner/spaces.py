"""Controller structures and their Optuna search spaces.

A *structure* is a family of fixed-order discrete controllers with named real
parameters; its *space* is a plain (TOML-like) dict of ranges for them::

    structure = get_structure("order5")
    space = structure.validate_space({"frequency_hz": [1.0, 300.0]})
    distributions = structure.distributions(space)
    params = suggest(trial, distributions)
    controller = structure.controller(params, space)

Structures:

``pid``
    The benchmark PID (:func:`objectives.controller.pid_state_space`) with
    log-uniform ``Kp``, ``Ki``, ``Kd``, ``Tf``.
``leadlag``
    ``K (1 + w_i/s) (s/w_z + 1)/(s/w_p + 1)``: a PI with one lead or lag.
``order1`` .. ``order13``
    ``K (1/s) prod(zero factors)/prod(pole factors)`` with ``n`` poles (the
    optional integrator counting as one) and ``n`` zeros, as complex pairs
    ``s^2/w^2 + 2 zeta s/w + 1`` plus one real factor ``s/w + 1`` when odd.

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
from dataclasses import dataclass
from typing import Any

import numpy as np
import optuna
import scipy.optimize

from objectives import benchmark as bm
from objectives.controller import Controller, from_dict

__all__ = ["SpaceError", "Structure", "PIDStructure", "LeadLagStructure", "OrderStructure",
           "STRUCTURE_NAMES", "MAX_ORDER", "NYQUIST_HZ", "DISCRETIZATIONS", "get_structure",
           "suggest"]

MAX_ORDER = 13
STRUCTURE_NAMES: tuple[str, ...] = ("pid", "leadlag") + tuple(
    f"order{n}" for n in range(1, MAX_ORDER + 1))
DISCRETIZATIONS: tuple[str, ...] = ("tustin", "matched")
#: Frequencies of the prototype must stay below this [Hz] (1000 Hz at Ts = 0.5 ms).
NYQUIST_HZ = 0.5 / bm.SAMPLE_TIME

# A tf controller must realize every designed pole and zero r to within this
# fraction of its distance to the unit circle (which sets the peak sensitivity
# of |z - r| on it), and no closer than 1e-4 of it: the integrator to 1e-10.
# Otherwise the controller is written as a cascade state space.
_ROOT_TOLERANCE = 1e-6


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


def _log_float(bounds: list[float]) -> optuna.distributions.FloatDistribution:
    return optuna.distributions.FloatDistribution(bounds[0], bounds[1], log=True)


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
    :meth:`default_space`, :meth:`_check_value`, :meth:`distributions` and
    :meth:`controller`.
    """

    #: Structure name, as in :data:`STRUCTURE_NAMES`.
    name: str
    #: Controller order (number of states) of every controller it produces.
    order: int

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"

    def default_space(self) -> dict[str, Any]:
        """The default ranges and options, as a plain dict (a fresh copy)."""
        raise NotImplementedError

    def validate_space(self, space: dict[str, Any] | None = None) -> dict[str, Any]:
        """Merge ``space`` over :meth:`default_space` and check it.

        Parameters
        ----------
        space : dict or None
            Space settings; keys not given keep their defaults.

        Returns
        -------
        dict
            The full normalized space: ranges as ``[low, high]`` lists of
            floats, options as bool / str. JSON-serializable, and a valid
            input to this method again.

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
        unknown = [key for key in space if key not in merged]
        if unknown:
            key = unknown[0]
            raise SpaceError(str(key), f"unknown key '{key}' in the search space for "
                                       f"'{self.name}' (allowed: {', '.join(merged)})")
        merged.update(space)
        return {key: self._check_value(key, value) for key, value in merged.items()}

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

    def params_of(self, controller: Controller) -> dict[str, float] | None:
        """The parameters of ``controller`` in this structure, or None.

        For enqueueing a controller file as a trial (``study.enqueue_trial``).
        Only a ``pid`` controller in the ``pid`` structure has them.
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

    def _check_value(self, key: str, value: Any) -> Any:
        return _check_range(key, value, positive=True)

    def distributions(self, space=None):
        space = self.validate_space(space)
        return {key: _log_float(space[key]) for key in self.PARAMETERS}

    def controller(self, params, space=None, form=None):
        values = {key: _parameter(params, key, self.name) for key in self.PARAMETERS}
        return from_dict({"type": "pid", **values, "description": "pid structure"})

    def params_of(self, controller):
        if controller.structure != "pid":
            return None
        params = {key: float(controller.spec[key]) for key in self.PARAMETERS}
        # A log range cannot hold 0 (e.g. a PI with Kd = 0, or Tf = 0).
        if any(value <= 0 for value in params.values()):
            return None
        return params


class _TransferFunctionStructure(Structure):
    """Shared checks for the time-constant-form structures."""

    def _check_value(self, key, value):
        if key == "gain":
            return _check_range(key, value, positive=True)
        if key == "frequency_hz":
            return _check_range(key, value, positive=True, high_below=NYQUIST_HZ, unit=" Hz")
        if key == "damping":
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

    def _realize(self, prototype: _Prototype, space: dict[str, Any],
                 form: str | None = None) -> Controller:
        """A ``tf`` controller if its coefficients hold the designed poles and
        zeros, else (high orders, poles near z = 1) a cascade ``ss`` one;
        ``form`` forces either."""
        discrete = prototype.discretize(space["discretization"])
        description = f"{self.name} structure: {self.formula(space)}, {space['discretization']}"
        num, den = discrete.transfer_function()
        if form == "tf" or (form is None and discrete.holds(num, den)):
            return from_dict({"type": "tf", "num": num.tolist(), "den": den.tolist(),
                              "description": description})
        # The float64 coefficients of a high-order polynomial with clustered
        # roots near z = 1 have other roots, often unstable ones.
        A, B, C, D = discrete.state_space()
        return from_dict({"type": "ss", "A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "D": D,
                          "description": description + " (cascade state space: the transfer "
                                         "function's coefficients would move its poles)"})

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

    def distributions(self, space=None):
        space = self.validate_space(space)
        return {"gain": _log_float(space["gain"]),
                **{key: _log_float(space["frequency_hz"]) for key in self.FREQUENCIES}}

    def formula(self, space):
        return "K (1 + w_i/s) (s/w_z + 1)/(s/w_p + 1)"

    def controller(self, params, space=None, form=None):
        space = self.validate_space(space)
        gain = _parameter(params, "gain", self.name)
        f_i, f_z, f_p = (_parameter(params, key, self.name) for key in self.FREQUENCIES)
        # 1 + w_i/s = (s/w_i + 1) / (s/w_i): an integrator with gain w_i and a real zero.
        prototype = _Prototype(gain * 2 * math.pi * f_i, integrator=True)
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

    def distributions(self, space=None):
        space = self.validate_space(space)
        result = {}
        for name in self.parameter_names(space["integrator"]):
            if name == "gain":
                result[name] = _log_float(space["gain"])
            elif name.endswith("_damping"):
                low, high = space["damping"]
                result[name] = optuna.distributions.FloatDistribution(low, high)
            else:
                result[name] = _log_float(space["frequency_hz"])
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
        prototype = _Prototype(_parameter(params, "gain", self.name), space["integrator"])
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


# --- Continuous prototype, discretization, realization -----------------------

class _Prototype:
    """``gain (1/s if integrator) prod(1 - s/z) / prod(1 - s/p)``, kept as roots.

    Roots are kept in groups: ``(r,)`` for a factor ``s/w + 1`` (``r = -w``)
    and ``(r1, r2)`` for ``s^2/w^2 + 2 zeta s/w + 1``. Each factor ``1 - s/r``
    has unit DC gain, so the discrete gain is a product of well-scaled terms.
    """

    def __init__(self, gain: float, integrator: bool):
        self.gain = gain
        self.integrator = integrator
        self.zeros: list[tuple[complex, ...]] = []
        self.poles: list[tuple[complex, ...]] = []

    def add_real(self, frequency_hz: float, zero: bool) -> None:
        """The factor ``s/w + 1``, ``w = 2 pi f``."""
        (self.zeros if zero else self.poles).append((complex(-2 * math.pi * frequency_hz),))

    def add_pair(self, frequency_hz: float, damping: float, zero: bool) -> None:
        """The factor ``s^2/w^2 + 2 zeta s/w + 1`` (two real roots if ``zeta >= 1``)."""
        w = 2 * math.pi * frequency_hz
        if damping < 1:
            root = w * complex(-damping, math.sqrt(1 - damping**2))
            group = (root, root.conjugate())
        else:
            # The small root as w / (zeta + sqrt(..)): no cancellation for large zeta.
            spread = math.sqrt(damping**2 - 1)
            group = (complex(-w * (damping + spread)), complex(-w / (damping + spread)))
        (self.zeros if zero else self.poles).append(group)

    def discretize(self, method: str, Ts: float = bm.SAMPLE_TIME) -> _Discrete:
        """The discrete zeros, poles and gain of ``C(z) = k prod(z - z_i)/prod(z - p_i)``.

        ``"tustin"``: ``s = (2/Ts)(z - 1)/(z + 1)`` exactly, so the discrete
        response at ``w`` is the prototype's at ``(2/Ts) tan(w Ts/2)``.
        ``"matched"``: ``z = exp(s Ts)`` for every root, each factor keeping
        its unit DC gain; the integrator ``1/s`` becomes ``Ts/(z - 1)``.
        """
        if method not in DISCRETIZATIONS:
            raise ValueError(f"unknown discretization {method!r} (use tustin or matched)")
        gain = self.gain
        zeros, poles = [], []
        for groups, out, zero in ((self.zeros, zeros, True), (self.poles, poles, False)):
            for group in groups:
                mapped = [_discrete_factor(r, method, Ts) for r in group]
                out.append(_root_group([root for root, _ in mapped]))
                # A pair's two gains are conjugates: their product is real.
                factor = np.prod([g for _, g in mapped]).real
                gain *= factor if zero else 1 / factor
        if self.integrator:
            # Tustin: 1/s -> (Ts/2)(z + 1)/(z - 1); matched: Ts/(z - 1). Pole exactly 1.
            gain *= Ts / 2 if method == "tustin" else Ts
            poles.append((1.0,))
        if method == "tustin":
            # Each pole factor (and the integrator) brings a (z + 1) above, each
            # zero factor one below; the rest are roots at z = -1.
            extra = sum(map(len, poles)) - sum(map(len, zeros))
            zeros += [(-1.0,)] * max(extra, 0)
            poles += [(-1.0,)] * max(-extra, 0)
        return _Discrete(zeros, poles, float(gain))


def _discrete_factor(r: complex, method: str, Ts: float) -> tuple[complex, complex]:
    """``(root, g)`` with ``1 - s/r  ->  g (z - root) / (z + 1 if tustin else 1)``."""
    if method == "tustin":
        c = 2.0 / Ts
        return (c + r) / (c - r), 1 - c / r
    # Matched: the root exp(r Ts), and g keeps the factor's unit DC gain.
    root = complex(np.exp(r * Ts))
    return root, 1 / (1 - root)


def _root_group(roots: list[complex]) -> tuple:
    """Real roots as floats, a complex pair as exact conjugates."""
    if all(r.imag == 0 for r in roots):
        return tuple(float(r.real) for r in roots)
    return (roots[0], roots[0].conjugate())


@dataclass
class _Discrete:
    """``C(z) = gain prod(z - z_i)/prod(z - p_i)``, roots in groups of one or two."""

    zeros: list[tuple]
    poles: list[tuple]
    gain: float

    def roots(self, zero: bool) -> np.ndarray:
        return np.array([r for group in (self.zeros if zero else self.poles) for r in group],
                        dtype=complex)

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` in powers of z^-1, ``den[0] = 1``, equal length."""
        num = self.gain * _real_poly(self.roots(zero=True))
        den = _real_poly(self.roots(zero=False))
        # Padded to equal length, powers of z become powers of z^-1 (divide by z^n).
        return np.concatenate([np.zeros(len(den) - len(num)), num]), den

    def holds(self, num: np.ndarray, den: np.ndarray) -> bool:
        """Whether ``num/den`` (float coefficients) still has these poles and
        zeros (see ``_ROOT_TOLERANCE``), with every pole but the integrator
        strictly inside the unit disk."""
        designed = self.roots(zero=False)
        poles = _match(designed, np.roots(den))
        zeros = _match(self.roots(zero=True), np.roots(num))
        if poles is None or zeros is None:
            return False
        return bool(np.all(np.abs(poles[np.abs(designed) < 1]) < 1))

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """A cascade of first- and second-order sections, upper block triangular.

        The eigenvalues of ``A`` are those of its diagonal blocks, each
        holding at most two poles exactly (a real pole, or the integrator, as
        a diagonal entry), so the realization is as stable as the design.
        """
        A, B, C, D = np.zeros((0, 0)), np.zeros(0), np.zeros(0), 1.0
        for zeros, poles in zip(_chunks(self.zeros), _chunks(self.poles), strict=True):
            As, Bs, Cs, Ds = _section(zeros, poles)
            # Series connection, the new section's states first: A stays upper
            # block triangular (quasi-triangular, so eigvals reads its blocks).
            n, m = len(Bs), len(B)
            A = np.block([[As, np.outer(Bs, C)], [np.zeros((m, n)), A]])
            B = np.concatenate([Bs * D, B])
            C = np.concatenate([Cs, Ds * C])
            D = Ds * D
        # The gain at the output, so that the states do not scale with it.
        return A, B, self.gain * C, self.gain * D


def _match(designed: np.ndarray, realized: np.ndarray) -> np.ndarray | None:
    """``realized`` in the order of ``designed``, or None if some root is off."""
    if designed.size != realized.size:
        return None
    distance = np.abs(designed[:, None] - realized[None, :])
    rows, cols = scipy.optimize.linear_sum_assignment(distance)
    tolerance = _ROOT_TOLERANCE * np.maximum(1 - np.abs(designed), 1e-4)
    if np.any(distance[rows, cols] > tolerance[rows]):
        return None
    return realized[cols]


def _real_poly(roots: np.ndarray) -> np.ndarray:
    """Monic polynomial with these (conjugate-closed) roots, real coefficients."""
    coefficients = np.atleast_1d(np.poly(roots))
    if np.iscomplexobj(coefficients):
        # np.poly keeps complex type when the pairs are not exact conjugates.
        scale = max(1.0, float(np.max(np.abs(coefficients))))
        if np.max(np.abs(coefficients.imag)) > 1e-12 * scale:
            raise AssertionError(f"roots are not conjugate-closed: {roots}")
        coefficients = coefficients.real
    return coefficients.astype(float)


def _chunks(groups: list[tuple]) -> list[tuple]:
    """Root groups as chunks of two roots (pairs first, then real roots two by
    two) and at most one single real root, last."""
    pairs = [group for group in groups if len(group) == 2]
    singles = [group[0] for group in groups if len(group) == 1]
    return pairs + [tuple(singles[i:i + 2]) for i in range(0, len(singles), 2)]


def _section(zeros: tuple, poles: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """State space of ``prod(z - z_i)/prod(z - p_i)`` for one or two roots each."""
    if len(poles) == 1:
        # (z - z0)/(z - p) = 1 + (p - z0)/(z - p)
        return np.array([[poles[0]]]), np.array([1.0]), np.array([poles[0] - zeros[0]]), 1.0
    p1, p2 = poles
    if isinstance(p1, complex):
        # A complex pair s +- jw: A = [[s, 1], [-w^2, s]].
        a, b, q = p1.real, p1.real, p1.imag**2
    else:
        # Two real poles on the diagonal, exactly: A = [[p1, 1], [0, p2]].
        a, b, q = p1, p2, 0.0
    A = np.array([[a, 1.0], [-q, b]])
    # det(zI - A) = z^2 + a1 z + a2; the numerator z^2 + b1 z + b2.
    a1, a2 = -(a + b), a * b + q
    b1, b2 = -(zeros[0] + zeros[1]).real, (zeros[0] * zeros[1]).real
    # 1 + (r1 z + r0)/det with B = [0, 1]: C adj(zI - A) B = c2 z + (c1 - a c2).
    r1, r0 = b1 - a1, b2 - a2
    return A, np.array([0.0, 1.0]), np.array([r0 + a * r1, r1]), 1.0


# --- Lookup and sampling ------------------------------------------------------

def get_structure(name: str) -> Structure:
    """The structure called ``name``: ``pid``, ``leadlag`` or ``order1`` .. ``order13``."""
    if name == "pid":
        return PIDStructure()
    if name == "leadlag":
        return LeadLagStructure()
    match = re.fullmatch(r"order([1-9]\d*)", name) if isinstance(name, str) else None
    if match and 1 <= int(match.group(1)) <= MAX_ORDER:
        return OrderStructure(int(match.group(1)))
    shown = f"'{name}'" if isinstance(name, str) else _show(name)
    raise SpaceError("structure", f"unknown structure {shown} "
                                  f"(use pid, leadlag or order1..order{MAX_ORDER})")


def suggest(trial: optuna.trial.BaseTrial,
            distributions: dict[str, optuna.distributions.BaseDistribution]) -> dict[str, float]:
    """Sample every distribution with the trial's public ``suggest_*`` API.

    Returns ``{name: value}`` in the order of ``distributions``.
    """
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
