"""Discrete controllers from e to u, and the controller file format (JSON).

Every structure (``pid``, ``tf``, ``ss``) is a way to parametrize one discrete
LTI system with zero initial state; :class:`Controller` keeps the file form
and its state-space realization ``xc+ = A xc + B e``, ``u = C xc + D e``.
A ``two_sensor`` file (BENCHMARK.md §9) holds one such controller per sensor
of the tool-acceleration loop, ``u = Cm(e_m) + Ca(e_a)``:
:class:`MultiSensorController`. An ``ss_multi`` file is one state space with
an input per sensor and a shared state, ``xc+ = A xc + B e``, ``u = C xc + D e``
with ``e = (e_m, e_a, ..)``: :class:`MultiInputController` (e.g. an observer
reading both sensors). This module is the only reader and writer of
controller files.
"""

from __future__ import annotations

import json
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from objectives import benchmark as bm
from objectives.sensors import loop_of

STRUCTURES = ("pid", "tf", "ss")
#: Multi-sensor file types: the sensors (:mod:`objectives.sensors`) whose
#: parts they hold, in the order of the controller's inputs
#: (:func:`register_controller_type` adds one).
MULTI_SENSOR_TYPES: dict[str, tuple[str, ...]] = {"two_sensor": ("motor", "tool_acceleration")}
#: The general multi-input state-space file type (:class:`MultiInputController`).
SS_MULTI = "ss_multi"
_BUILTIN_TYPES = frozenset(MULTI_SENSOR_TYPES) | {SS_MULTI}
#: The highest controller order accepted. The compiled loop's size and build
#: time grow with it (order 60 takes 20 s to build, order 500 over 400 s and
#: 3 GB); the benchmark's own designs are of order 3 to 13.
MAX_ORDER = 40
#: The largest coefficient magnitude accepted: far above the entries of the
#: realizations the search makes (up to ~1e18 for the order-13 structure's
#: cascade), far below where products in the loop, the frequency responses
#: and the report's figures overflow (Kp = 1e308 crashed the report).
MAX_MAGNITUDE = 1e50
#: The largest controller file read, bytes (an order-40 ss file is ~40 kB).
MAX_FILE_BYTES = 1_000_000
#: The longest ``name`` or ``description`` accepted, characters.
MAX_TEXT_CHARS = 10_000
_REQUIRED = {"pid": ("Kp", "Ki", "Kd", "Tf"), "tf": ("num", "den"), "ss": ("A", "B", "C", "D"),
             SS_MULTI: ("sensors", "A", "B", "C", "D")}
_OPTIONAL = ("type", "Ts", "name", "description", "provenance")
#: The key of a controller file's provenance (:class:`Provenance`): the
#: structure and parameters it was realized from. Only the matrices (or the
#: pid/tf coefficients) are evaluated; tuner checks the two agree on load.
PROVENANCE = "provenance"


@dataclass(frozen=True)
class Provenance:
    """Where a realized controller came from: the tuner structure's name
    (``tuner.spaces``), the design parameters of the sample and the search
    space that maps them (as the study stored it)."""

    structure: str
    parameters: dict[str, float]
    space: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"structure": self.structure, "parameters": dict(self.parameters),
                "space": self.space}


def provenance_of(controller: AnyController) -> Provenance | None:
    """The controller file's :class:`Provenance`, None if it has none."""
    value = controller.spec.get(PROVENANCE)
    if value is None:
        return None
    return Provenance(value["structure"], dict(value["parameters"]), value.get("space", {}))


def _provenance(value: Any) -> dict[str, Any]:
    """The checked ``provenance`` object of a file."""
    if not isinstance(value, dict) or not isinstance(value.get("structure"), str) \
            or not isinstance(value.get("parameters"), dict):
        raise ControllerError(f"'{PROVENANCE}' must be an object like {{\"structure\": \"pid\", "
                              f"\"parameters\": {{\"Kp\": 20.0, ..}}, \"space\": {{..}}}}, "
                              f"got {_shown(value)}")
    unknown = [k for k in value if k not in ("structure", "parameters", "space")]
    if unknown:
        raise ControllerError(f"'{PROVENANCE}': unknown key {unknown[0]!r} (allowed: structure, "
                              "parameters, space)")
    parameters = value["parameters"]
    for name in parameters:
        try:
            _number(parameters, name)
        except ControllerError as exc:
            raise ControllerError(f"'{PROVENANCE}': parameter {exc}") from None
    space = value.get("space", {})
    if not isinstance(space, dict):
        raise ControllerError(f"'{PROVENANCE}': 'space' must be an object, got {_shown(space)}")
    return {"structure": value["structure"],
            "parameters": {k: float(v) for k, v in parameters.items()}, "space": space}


class ControllerError(ValueError):
    """A controller description that is not valid; the message says why."""


class ControllerFileError(ControllerError):
    """A controller file that cannot be used; ``str()`` names the file."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


class _StateSpaceFile:
    """What a controller held as one state space (``spec`` and ``A``) shares:
    its order, its file type and its file form."""

    spec: dict[str, Any]
    A: np.ndarray

    @property
    def order(self) -> int:
        return self.A.shape[0]

    @property
    def structure(self) -> str:
        return self.spec["type"]

    def to_dict(self) -> dict[str, Any]:
        """The controller-file form, with ``Ts``."""
        return {**self.spec, "Ts": bm.SAMPLE_TIME}


@dataclass(frozen=True, eq=False)
class Controller(_StateSpaceFile):
    """A discrete controller, as written in its file and as a state space."""

    spec: dict[str, Any]
    A: np.ndarray = field(repr=False)
    B: np.ndarray = field(repr=False)
    C: np.ndarray = field(repr=False)
    D: float = field(repr=False)

    #: The sensors it reads (:mod:`objectives.sensors`), in input order.
    sensors = ("motor",)

    def realization(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C, D)`` with one column of ``B`` (order x 1) and entry of ``D``
        per sensor: the form the loop is built from."""
        return self.A, self.B[:, None], self.C, np.array([self.D])

    @property
    def silent(self) -> bool:
        """Whether its output is identically zero (``C = 0``, ``D = 0``), whatever its input."""
        return self.D == 0 and not np.any(self.C)

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` in powers of z^-1, ``den[0] = 1``, of equal length.

        The form of a discrete transfer-function block: ``C(z) = (num[0] +
        num[1] z^-1 + ..) / (1 + den[1] z^-1 + ..)``.
        """
        if self.order == 0:
            return np.array([self.D]), np.array([1.0])
        import scipy.signal

        num, den = scipy.signal.ss2tf(self.A, self.B[:, None], self.C[None, :], self.D)
        return num[0] / den[0], den / den[0]

    def key(self) -> tuple:
        """Identity of the realized system (for de-duplicating runs)."""
        return (self.A.tobytes(), self.B.tobytes(), self.C.tobytes(), float(self.D))


@dataclass(frozen=True, eq=False)
class MultiSensorController:
    """One controller part per sensor, their outputs summed: ``u = sum_j C_j(e_j)``.

    ``parts`` maps each sensor's name (:attr:`sensors`, in input order) to a
    :class:`Controller`; the realization stacks their states in that order.
    """

    spec: dict[str, Any]
    parts: dict[str, Controller]

    @property
    def sensors(self) -> tuple[str, ...]:
        return tuple(self.parts)

    @property
    def order(self) -> int:
        return sum(part.order for part in self.parts.values())

    @property
    def structure(self) -> str:
        return self.spec["type"]

    def realization(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C, D)``: the parts' block-diagonal realization, ``B`` order x
        sensors, ``D`` one entry per sensor."""
        parts = list(self.parts.values())
        import scipy.linalg

        A = scipy.linalg.block_diag(*(p.A for p in parts)) if self.order else np.zeros((0, 0))
        B = np.zeros((self.order, len(parts)))
        first = 0
        for j, part in enumerate(parts):
            B[first:first + part.order, j] = part.B
            first += part.order
        C = np.concatenate([p.C for p in parts])
        return np.ascontiguousarray(A, dtype=float), B, C, np.array([p.D for p in parts])

    def to_dict(self) -> dict[str, Any]:
        """The controller-file form, each part with ``Ts``."""
        extra = {k: self.spec[k] for k in ("name", "description", PROVENANCE) if k in self.spec}
        return {"type": self.structure, **{name: part.to_dict() for name, part in self.parts.items()},
                **extra}

    def key(self) -> tuple:
        return (self.structure,) + tuple(part.key() for part in self.parts.values())


@dataclass(frozen=True, eq=False)
class MultiInputController(_StateSpaceFile):
    """One state space with an input per sensor: ``xc+ = A xc + B e``,
    ``u = C xc + D e``, ``e = (e_j)`` in the order of :attr:`sensors` (an
    ``ss_multi`` file). Unlike :class:`MultiSensorController` the inputs share
    one state, so it has no separate parts; :meth:`columns` gives each input's
    SISO system (all of the full order)."""

    spec: dict[str, Any]
    A: np.ndarray = field(repr=False)
    B: np.ndarray = field(repr=False)    # order x sensors
    C: np.ndarray = field(repr=False)
    D: np.ndarray = field(repr=False)    # one entry per sensor

    @property
    def sensors(self) -> tuple[str, ...]:
        return tuple(self.spec["sensors"])

    @property
    def silent(self) -> bool:
        """Whether its output is identically zero (``C = 0``, ``D = 0``)."""
        return not (np.any(self.C) or np.any(self.D))

    def realization(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C, D)`` as stored: ``B`` order x sensors, ``D`` one entry per sensor."""
        return self.A, self.B, self.C, self.D

    def columns(self) -> dict[str, Controller]:
        """Each sensor's channel ``e_j -> u`` alone, an ``ss`` :class:`Controller`
        of the full order (their outputs sum to this controller's)."""
        return {name: state_space_controller(self.A, self.B[:, j], self.C, self.D[j])
                for j, name in enumerate(self.sensors)}

    def key(self) -> tuple:
        """Identity of the realized system (for de-duplicating runs)."""
        return (self.structure, self.sensors, self.A.tobytes(), self.B.tobytes(),
                self.C.tobytes(), self.D.tobytes())


#: Any controller a file describes.
AnyController = Controller | MultiSensorController | MultiInputController


def _shown(value: Any, limit: int = 60) -> str:
    text = json.dumps(value)
    return text if len(text) <= limit else text[:limit - 4] + " .."


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(spec: dict, key: str) -> float:
    value = spec[key]
    if not _is_number(value):
        raise ControllerError(f"'{key}' must be a number, got {_shown(value)}")
    value = float(value)   # a JSON integer is read as a float already, inf if too large
    if not math.isfinite(value):
        raise ControllerError(f"'{key}' must be finite, got {value}")
    if abs(value) > MAX_MAGNITUDE:
        raise ControllerError(f"'{key}' must be at most {MAX_MAGNITUDE:g} in magnitude, got {value:g}")
    return value


def _array(spec: dict, key: str) -> np.ndarray:
    """A number, a list of numbers or a list of lists of numbers (a matrix)."""
    value = spec[key]
    rows = value if isinstance(value, list) else [value]
    for row in rows:
        if isinstance(row, list) and any(isinstance(v, list) for v in row):
            raise ControllerError(f"'{key}' must be a number, a list of numbers or a list of "
                                  f"such lists, got {_shown(value)}")
        if not all(_is_number(v) for v in (row if isinstance(row, list) else [row])):
            raise ControllerError(f"'{key}' must hold numbers only, got {_shown(value)}")
    try:
        array = np.array(value, dtype=float)
    except ValueError:   # rows of different lengths
        raise ControllerError(f"'{key}': rows must have equal lengths, got {_shown(value)}") from None
    if not np.all(np.isfinite(array)):
        raise ControllerError(f"'{key}' must hold finite numbers, got {_shown(value)}")
    if np.any(np.abs(array) > MAX_MAGNITUDE):
        raise ControllerError(f"'{key}' must hold numbers of at most {MAX_MAGNITUDE:g} in "
                              f"magnitude, got {_shown(value)}")
    return array


def _check_order(order: int) -> None:
    if order > MAX_ORDER:
        raise ControllerError(f"order {order} is above the maximum {MAX_ORDER} "
                              "(objectives.controller.MAX_ORDER)")


def pid_state_space(Kp: float, Ki: float, Kd: float, Tf: float, Ts: float = bm.SAMPLE_TIME):
    """State space of the benchmark PID (BENCHMARK.md §2), states [I_k, p_k].

    ``p_k = a D_{k-1} - b e_{k-1}`` with ``a = Tf/(Tf+Ts)``, ``b = Kd/(Tf+Ts)``,
    so that ``D_k = p_k + b e_k``.
    """
    a = Tf / (Tf + Ts)
    b = Kd / (Tf + Ts)
    A = np.diag([1.0, a])
    B = np.array([Ki * Ts, b * (a - 1.0)])
    C = np.array([1.0, 1.0])
    return A, B, C, Kp + b


def tf_state_space(num: np.ndarray, den: np.ndarray):
    """State space of ``(b0 + b1 z^-1 + ..)/(1 + a1 z^-1 + ..)``."""
    length = max(len(num), len(den))
    num = np.concatenate([num, np.zeros(length - len(num))])
    den = np.concatenate([den, np.zeros(length - len(den))])
    if length == 1:
        return np.zeros((0, 0)), np.zeros(0), np.zeros(0), num[0] / den[0]
    # Padded to equal length, z^-1 coefficients are positive-power ones too.
    import scipy.signal

    A, B, C, D = scipy.signal.tf2ss(num, den)
    return A, B[:, 0], C[0, :], float(D[0, 0])


def state_space_controller(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: float,
                           description: str | None = None) -> Controller:
    """The ``ss`` controller ``(A, B, C, D)``, as ``from_dict`` of its file form
    would give it (the same spec and arrays), without reading the form back.

    For realizations computed here (structures, cascades): the checks of
    :func:`from_dict` (finite, magnitude, order) run on the arrays, and a
    realization that fails one goes through :func:`from_dict`, which raises
    its usual error. ``A`` is kept (not copied); ``description`` is stored
    unless None.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).ravel()
    C = np.asarray(C, dtype=float).ravel()
    D = float(D)
    n = B.size
    spec = {"type": "ss", "A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "D": D}
    if description is not None:
        spec["description"] = description
    if not (A.shape == (n, n) and C.size == n and n <= MAX_ORDER and math.isfinite(D)
            and abs(D) <= MAX_MAGNITUDE and _bounded(A) and _bounded(B) and _bounded(C)):
        return cast(Controller, from_dict(spec))   # raises the error a file of it would give
    if n == 0:
        A = np.zeros((0, 0))
    return Controller(spec, np.ascontiguousarray(A), B, C, D)


def multi_input_controller(sensors: tuple[str, ...], A: np.ndarray, B: np.ndarray, C: np.ndarray,
                           D: np.ndarray, description: str | None = None) -> MultiInputController:
    """The ``ss_multi`` controller ``(A, B, C, D)`` reading ``sensors``, as
    ``from_dict`` of its file form would give it (``B`` order x sensors, ``D``
    one entry per sensor). Goes through :func:`from_dict`, so every check of
    a file applies."""
    spec: dict[str, Any] = {"type": SS_MULTI, "sensors": list(sensors),
                            "A": np.asarray(A, dtype=float).tolist(),
                            "B": np.asarray(B, dtype=float).tolist(),
                            "C": np.asarray(C, dtype=float).ravel().tolist(),
                            "D": np.asarray(D, dtype=float).ravel().tolist()}
    if description is not None:
        spec["description"] = description
    return cast(MultiInputController, from_dict(spec))


def register_controller_type(kind: str, sensors: tuple[str, ...]) -> None:
    """Make ``kind`` a controller-file type with one part per sensor of ``sensors``.

    Parameters
    ----------
    kind : str
        The file's ``type``, e.g. ``"three_sensor"``; not a structure's name.
    sensors : tuple of str
        Registered sensors (:func:`objectives.sensors.register_sensor`), in the
        order of the controller's inputs; their names are the file's part keys.

    Raises
    ------
    ValueError
        If ``kind`` is taken by a structure or another file type, or a sensor
        is unknown or given twice.
    """
    sensors = tuple(sensors)
    if kind in STRUCTURES or kind == SS_MULTI or MULTI_SENSOR_TYPES.get(kind, sensors) != sensors:
        raise ValueError(f"controller type {kind!r} is taken")
    loop_of(sensors)    # raises for an unknown or repeated sensor
    MULTI_SENSOR_TYPES[kind] = sensors


def unregister_controller_type(kind: str) -> None:
    """Remove a file type added by :func:`register_controller_type` (``two_sensor`` stays)."""
    if kind in _BUILTIN_TYPES:
        raise ValueError(f"controller type {kind!r} is the benchmark's own")
    MULTI_SENSOR_TYPES.pop(kind, None)


def multi_sensor_controller(kind: str, parts: dict[str, Controller],
                            description: str | None = None) -> MultiSensorController:
    """The ``kind`` (e.g. ``two_sensor``) controller of ``parts``, as
    ``from_dict`` of its file form would give it, without reading the parts'
    forms back (a part's controller is what its spec reads as). A set of parts
    ``from_dict`` would refuse (names, total order) goes through it, which
    raises its usual error."""
    spec = {"type": kind, **{name: part.spec for name, part in parts.items()}}
    if description is not None:
        spec["description"] = description
    if (tuple(parts) != MULTI_SENSOR_TYPES.get(kind)
            or sum(part.order for part in parts.values()) > MAX_ORDER
            or not all(type(part) is Controller for part in parts.values())):
        return cast(MultiSensorController, from_dict(spec))
    return MultiSensorController(spec, dict(parts))


def _bounded(array: np.ndarray) -> bool:
    """Every entry finite and at most :data:`MAX_MAGNITUDE` in magnitude."""
    if not array.size:
        return True
    with np.errstate(invalid="ignore"):
        return bool(np.max(np.abs(array)) <= MAX_MAGNITUDE)


def _text(spec: dict, key: str) -> str:
    """The checked ``name`` or ``description`` of a file: a string of at most
    :data:`MAX_TEXT_CHARS` characters that can be written as UTF-8."""
    value = spec[key]
    if not isinstance(value, str):
        raise ControllerError(f"'{key}' must be a string, got {_shown(value)}")
    if len(value) > MAX_TEXT_CHARS:
        raise ControllerError(f"'{key}' has {len(value):,} characters; at most "
                              f"{MAX_TEXT_CHARS:,} are allowed (shorten it)")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ControllerError(f"'{key}' holds a lone surrogate ({_shown(value)}); "
                              "write it as valid Unicode text") from None
    return value


def _texts(spec: dict) -> dict[str, str]:
    """The checked ``name`` and ``description`` of a file, those present."""
    return {key: _text(spec, key) for key in ("name", "description") if key in spec}


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object's keys and values (``object_pairs_hook``); a key given
    twice is refused (JSON would keep the last one silently)."""
    obj: dict[str, Any] = {}
    for key, value in pairs:
        if key in obj:
            raise ControllerError(f"key {json.dumps(key)} appears twice in one object "
                                  "(keep one)")
        obj[key] = value
    return obj


def from_dict(spec: Any) -> AnyController:
    """Validate a controller description (the file's JSON object)."""
    if isinstance(spec, dict) and isinstance(spec.get("type"), str):
        if spec["type"] in MULTI_SENSOR_TYPES:
            return _multi_sensor_from_dict(spec)
        if spec["type"] == SS_MULTI:
            return _multi_input_from_dict(spec)
    return _single_from_dict(spec)


def _sensor_names(spec: dict) -> list[str]:
    """The checked ``sensors`` of an ``ss_multi`` file: registered, none twice."""
    names = spec["sensors"]
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise ControllerError(f"'sensors' must be a non-empty list of sensor names like "
                              f"[\"motor\", \"tool_acceleration\"], got {_shown(names)}")
    try:
        loop_of(tuple(names))
    except ValueError as exc:
        raise ControllerError(f"'sensors': {exc}") from None
    return list(names)


def _multi_input_from_dict(spec: dict) -> MultiInputController:
    _check_keys(spec, SS_MULTI)
    names = _sensor_names(spec)
    k = len(names)
    A, B, C, D = (_array(spec, key) for key in ("A", "B", "C", "D"))
    n = C.size
    if C.ndim > 1:
        raise ControllerError(f"'C' must be a list of numbers (one per state), "
                              f"got shape {'x'.join(map(str, C.shape))}")
    _check_order(n)
    if n == 0:   # a static gain: no states
        A, B = A.reshape(0, 0) if A.size == 0 else A, B.reshape(0, k) if B.size == 0 else B
    if A.shape != (n, n):
        raise ControllerError(f"'A' must be {n}x{n} to match 'C' of length {n}, "
                              f"got shape {'x'.join(map(str, A.shape))}")
    if B.shape != (n, k):
        raise ControllerError(f"'B' must be {n}x{k} (a row per state, a column per sensor: "
                              f"{', '.join(names)}), got shape {'x'.join(map(str, B.shape))}")
    if D.shape != (k,):
        raise ControllerError(f"'D' must be a list of {k} numbers (one per sensor: "
                              f"{', '.join(names)}), got {_shown(spec['D'])}")
    clean: dict[str, Any] = {"type": SS_MULTI, "sensors": names, "A": A.tolist(),
                             "B": B.tolist(), "C": C.tolist(), "D": D.tolist(), **_texts(spec)}
    if PROVENANCE in spec:
        clean[PROVENANCE] = _provenance(spec[PROVENANCE])
    return MultiInputController(clean, np.ascontiguousarray(A), np.ascontiguousarray(B),
                                np.ascontiguousarray(C), np.ascontiguousarray(D))


def _check_keys(spec: dict, kind: str) -> None:
    """Refuse a file of ``kind`` with a missing or an unknown key, check its ``Ts``."""
    missing = [k for k in _REQUIRED[kind] if k not in spec]
    if missing:
        raise ControllerError(f"missing key{'s' if len(missing) > 1 else ''} "
                              f"{', '.join(repr(k) for k in missing)} for type '{kind}'")
    unknown = [k for k in spec if k not in _REQUIRED[kind] and k not in _OPTIONAL]
    if unknown:
        raise ControllerError(f"unknown key{'s' if len(unknown) > 1 else ''} "
                              f"{', '.join(repr(k) for k in unknown)} for type '{kind}' "
                              f"(allowed: {', '.join(_REQUIRED[kind] + _OPTIONAL)})")
    if "Ts" in spec:
        _check_sample_time(spec)


def _multi_sensor_from_dict(spec: dict) -> MultiSensorController:
    kind = spec["type"]
    names = MULTI_SENSOR_TYPES[kind]
    missing = [k for k in names if k not in spec]
    if missing:
        raise ControllerError(
            f"missing key{'s' if len(missing) > 1 else ''} {', '.join(repr(k) for k in missing)} "
            f"for type '{kind}' (one controller per sensor: {', '.join(names)})")
    allowed = ("type", *names, "Ts", "name", "description", PROVENANCE)
    unknown = [k for k in spec if k not in allowed]
    if unknown:
        raise ControllerError(f"unknown key{'s' if len(unknown) > 1 else ''} "
                              f"{', '.join(repr(k) for k in unknown)} for type '{kind}' "
                              f"(allowed: {', '.join(allowed)})")
    if "Ts" in spec:
        _check_sample_time(spec)
    parts = {}
    for name in names:
        part = spec[name]
        if not isinstance(part, dict):
            raise ControllerError(f"'{name}' must be a controller object like "
                                  f"{{\"type\": \"pid\", ...}}, got {_shown(part)}")
        try:
            parts[name] = _single_from_dict(part)
        except ControllerError as exc:
            raise ControllerError(f"'{name}': {exc}") from None
    _check_order(sum(p.order for p in parts.values()))
    clean = {"type": kind, **{name: part.spec for name, part in parts.items()}, **_texts(spec)}
    if PROVENANCE in spec:
        clean[PROVENANCE] = _provenance(spec[PROVENANCE])
    return MultiSensorController(clean, parts)


def _check_sample_time(spec: dict) -> None:
    ts = _number(spec, "Ts")
    if not math.isclose(ts, bm.SAMPLE_TIME, rel_tol=1e-9):
        raise ControllerError(f"'Ts' is {ts} s but the benchmark samples at {bm.SAMPLE_TIME} s "
                              "(remove 'Ts' or set it to 0.0005)")


def _single_from_dict(spec: Any) -> Controller:
    types = ", ".join(STRUCTURES + tuple(MULTI_SENSOR_TYPES) + (SS_MULTI,))
    if not isinstance(spec, dict):
        raise ControllerError("a controller must be a JSON object like {\"type\": \"pid\", ...}")
    kind = spec.get("type")
    if kind is None:
        raise ControllerError(f"missing key 'type' (one of {types})")
    if not isinstance(kind, str):
        raise ControllerError(f"'type' must be a string, one of {types}; got {_shown(kind)}")
    if kind in MULTI_SENSOR_TYPES or kind == SS_MULTI:
        raise ControllerError(f"type '{kind}' cannot be a part of another controller "
                              f"(use one of {', '.join(STRUCTURES)})")
    if kind not in STRUCTURES:
        raise ControllerError(f"unknown type {json.dumps(kind)} (use one of {types})")
    _check_keys(spec, kind)

    if kind == "pid":
        Kp, Ki, Kd, Tf = (_number(spec, k) for k in _REQUIRED["pid"])
        if Tf < 0:
            raise ControllerError(f"'Tf' must be >= 0 s, got {Tf}")
        clean = {"type": "pid", "Kp": Kp, "Ki": Ki, "Kd": Kd, "Tf": Tf}
        A, B, C, D = pid_state_space(Kp, Ki, Kd, Tf)
    elif kind == "tf":
        num, den = _array(spec, "num"), _array(spec, "den")
        for key, array in (("num", num), ("den", den)):
            if array.ndim != 1 or array.size == 0:
                raise ControllerError(f"'{key}' must be a non-empty list of numbers")
        if den[0] == 0:
            raise ControllerError("'den[0]' must not be 0 (den = [1, a1, .., an])")
        _check_order(max(num.size, den.size) - 1)
        with np.errstate(over="ignore"):
            num, den = num / den[0], den / den[0]
        if not (_bounded(num) and _bounded(den)):   # the cap holds after the division too
            raise ControllerError(f"'den[0]' = {spec['den'][0]!r} is too small to divide the "
                                  f"coefficients by: they would exceed {MAX_MAGNITUDE:g} in "
                                  "magnitude (write den = [1, a1, .., an])")
        clean = {"type": "tf", "num": num.tolist(), "den": den.tolist()}
        A, B, C, D = tf_state_space(num, den)
    else:
        A = _array(spec, "A")
        B, C, D_arr = _array(spec, "B"), _array(spec, "C"), _array(spec, "D")
        for key, array in (("B", B), ("C", C)):   # one input, one output
            if array.ndim > 1:
                raise ControllerError(f"'{key}' must be a list of numbers (one per state), "
                                      f"got shape {'x'.join(map(str, array.shape))}")
        B, C = B.ravel(), C.ravel()
        n = B.size
        _check_order(n)
        if A.size == 0 and n == 0:
            A = np.zeros((0, 0))
        if A.ndim != 2 or A.shape != (n, n):
            raise ControllerError(f"'A' must be {n}x{n} to match 'B' of length {n}, "
                                  f"got shape {'x'.join(map(str, A.shape))}")
        if C.size != n:
            raise ControllerError(f"'C' must have length {n} to match 'A', got {C.size}")
        if D_arr.size != 1:
            raise ControllerError(f"'D' must be a single number, got {json.dumps(spec['D'])}")
        D = float(D_arr.ravel()[0])
        clean = {"type": "ss", "A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "D": D}
    clean.update(_texts(spec))
    if PROVENANCE in spec:
        clean[PROVENANCE] = _provenance(spec[PROVENANCE])
    return Controller(clean, np.ascontiguousarray(A, dtype=float), np.asarray(B, dtype=float),
                      np.asarray(C, dtype=float), float(D))


def load(path: str | Path) -> AnyController:
    """Read a controller file; raises :class:`ControllerFileError` naming the file."""
    if "\0" in str(path):   # os.stat would raise ValueError
        raise ControllerFileError(str(path).replace("\0", "\\x00"),
                                  "a file name cannot hold a NUL byte")
    try:
        # Devices and FIFOs are never opened (/dev/zero never ends, a FIFO
        # without a writer blocks); a file is read up to the size limit.
        if not stat.S_ISREG(os.stat(path).st_mode):
            raise ControllerFileError(path, "not a regular file (expected a JSON controller file)")
        with open(path, "rb") as file:
            data = file.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise ControllerFileError(path, f"more than the {MAX_FILE_BYTES:,} bytes a "
                                      "controller file may have")
        text = data.decode("utf-8")
    except OSError as exc:
        raise ControllerFileError(path, f"cannot read the file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ControllerFileError(path, "not a text file (expected a JSON controller)") from None
    try:
        # Integers as floats: no digit limit, and a too large one becomes inf.
        spec = json.loads(text, parse_int=float, object_pairs_hook=_unique_keys)
    except ControllerError as exc:   # a key given twice
        raise ControllerFileError(path, str(exc)) from None
    except json.JSONDecodeError as exc:
        raise ControllerFileError(path, f"not valid JSON ({exc.msg} at line {exc.lineno}, "
                                  f"column {exc.colno})") from None
    except RecursionError:
        raise ControllerFileError(path, "not a controller: its JSON is nested too deeply") from None
    try:
        return from_dict(spec)
    except ControllerError as exc:
        raise ControllerFileError(path, str(exc)) from None


def save(controller: AnyController, path: str | Path) -> None:
    """Write ``controller`` in the controller-file format."""
    Path(path).write_text(json.dumps(controller.to_dict(), indent=1) + "\n")
