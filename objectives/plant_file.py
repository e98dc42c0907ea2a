"""Plant files: a plant's 20 parameters (Table III's names), torque limit and delay, in TOML.

The form (``plants/benchmark.toml`` is the benchmark's own)::

    name = "benchmark"            # optional, default: the file's stem
    description = "..."           # optional
    torque_limit = 20.0           # [Nm], optional, default the benchmark's
    delay_samples = 1             # samples of 0.5 ms, optional, default 1; 1..4
    [parameters]                  # all 20 of Table III, every one required
    Jm = 5e-3
    ...

:func:`load_plant` checks everything and raises :class:`PlantFileError`, whose
``str()`` is one line naming the file, the field and the fix.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import tomllib
import unicodedata
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from objectives import benchmark as bm
from objectives.models import Model

#: The name :func:`load_plant` reads as the package's ``plants/benchmark.toml``.
BENCHMARK = "benchmark"
#: The loop's delay line (:data:`objectives.loop.DELAY_LINE`) holds this many samples:
#: the delay check's 2 ms, the longest delay of any run.
MAX_DELAY_SAMPLES = bm.ROBUST_DELAY_SAMPLES
#: A plant or sets file larger than this [bytes] is refused before it is parsed.
MAX_FILE_BYTES = 1 << 20
MAX_NAME_CHARS = 200
MAX_DESCRIPTION_CHARS = 2000
TOP_LEVEL_KEYS: tuple[str, ...] = ("name", "description", "torque_limit", "delay_samples", "parameters")

# What each parameter is and its lower bound: (description, strict?).
_INERTIA, _SPRING = "an inertia, kg m^2", "a spring, Nm/rad"
_DAMPER, _FRICTION = "a damper, Nm s/rad", "a viscous friction, Nm s/rad"
_DISTANCE = "a distance, m"
_BOUNDS: Mapping[str, tuple[str, bool]] = {
    **{k: (_INERTIA, True) for k in ("Jm", "Ja1", "Ja2", "Ja3")},
    "k1_high": (_SPRING, True), "k1_low": (_SPRING, True), "k1_pos": ("the gear's kink, rad", True),
    "k2": (_SPRING, True), "k3": (_SPRING, True),
    **{k: (_DAMPER, False) for k in ("d1", "d2", "d3")},
    **{k: (_FRICTION, False) for k in ("fm", "fa1", "fa2", "fa3")},
    "n": ("the gear ratio", True),
    **{k: (_DISTANCE, False) for k in ("l1", "l2", "l3")},
}
assert tuple(_BOUNDS) == bm.PARAMETER_NAMES


class FileProblem(ValueError):
    """A file's problem: ``str()`` is ``"FILE: WHERE: PROBLEM"`` on one line.

    ``where`` names the field (or row and column); empty for the file as a whole.
    """

    def __init__(self, path: str | os.PathLike, where: str, problem: str):
        self.path, self.where, self.problem = os.fspath(path), where, problem
        super().__init__(f"{self.path}: {where}: {problem}" if where else f"{self.path}: {problem}")


class PlantFileError(FileProblem):
    """A plant file that cannot be used; ``str()`` names the file, the field and the fix."""


class ParameterError(ValueError):
    """A parameter value that is not valid: ``name`` is the parameter, ``str()`` the problem."""

    def __init__(self, name: str, problem: str):
        super().__init__(problem)
        self.name = name


@dataclass(frozen=True)
class Plant:
    """A plant: its nominal parameters, torque limit [Nm] and measurement delay [samples]."""

    name: str
    parameters: tuple[float, ...]      # nominal, in bm.PARAMETER_NAMES order
    torque_limit: float = bm.TORQUE_LIMIT
    delay_samples: int = bm.DELAY_SAMPLES
    source: str = BENCHMARK            # "benchmark" or the file's resolved path
    description: str = ""

    def __post_init__(self) -> None:
        if len(self.parameters) != len(bm.PARAMETER_NAMES):
            raise ValueError(f"Plant {self.name!r}: parameters has {len(self.parameters)} values; give the "
                             f"{len(bm.PARAMETER_NAMES)} of PARAMETER_NAMES in that order")

    @property
    def parameter_vector(self) -> np.ndarray:
        return np.array(self.parameters, dtype=float)

    @property
    def is_benchmark(self) -> bool:
        """Whether its numbers are the built-in plant's (name and source aside)."""
        return (self.parameters == tuple(bm.NOMINAL_PARAMETERS[k] for k in bm.PARAMETER_NAMES)
                and self.torque_limit == bm.TORQUE_LIMIT and self.delay_samples == bm.DELAY_SAMPLES)

    def nominal_model(self) -> Model:
        return Model("nom", 0, self.parameters)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able: name, torque_limit, delay_samples and parameters by name."""
        return {"name": self.name, "torque_limit": self.torque_limit, "delay_samples": self.delay_samples,
                "parameters": dict(zip(bm.PARAMETER_NAMES, self.parameters))}

    def to_toml(self) -> str:
        """The plant file of this plant; :func:`load_plant` reads it back exactly."""
        lines = [f"name = {_toml_string(self.name)}"]
        if self.description:
            lines.append(f"description = {_toml_string(self.description)}")
        lines += [f"torque_limit = {self.torque_limit!r}   # [Nm]",
                  f"delay_samples = {self.delay_samples}   # samples of 0.5 ms", "", "[parameters]"]
        lines += [f"{k} = {v!r}" for k, v in zip(bm.PARAMETER_NAMES, self.parameters)]
        return "\n".join(lines) + "\n"


def _toml_string(text: str) -> str:
    # JSON's escapes are TOML's for text without control characters (refused on load).
    return json.dumps(text, ensure_ascii=False)


def shown(value: Any, limit: int = 60) -> str:
    """``value`` for a one-line message: JSON-like, non-ASCII escaped, cut at ``limit``."""
    text = repr(value) if isinstance(value, float) else json.dumps(value, default=str)
    return text if len(text) <= limit else text[:limit - 4] + " .."


def field_name(name: str, limit: int = 60) -> str:
    """``"field 'NAME'"``, NAME escaped to printable ASCII and cut at ``limit``."""
    text = json.dumps(str(name))[1:-1]
    return f"field '{text if len(text) <= limit else text[:limit - 3] + '..'}'"


def closest(name: str, allowed: tuple[str, ...]) -> str:
    """``"; did you mean 'X'?"`` for the closest of ``allowed``, or ``""``."""
    match = difflib.get_close_matches(name, allowed, n=1, cutoff=0.5)
    return f"; did you mean '{match[0]}'?" if match else ""


def read_toml(path: str | os.PathLike, error: type[FileProblem], what: str) -> dict[str, Any]:
    """The TOML table of the file at ``path``; any failure is an ``error`` naming the file."""
    text = read_text(path, error, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(path, "", f"not valid TOML ({' '.join(str(exc).split())}); expected {what}") from None


def read_text(path: str | os.PathLike, error: type[FileProblem], what: str) -> str:
    """The UTF-8 text of the file at ``path`` (at most MAX_FILE_BYTES); else an ``error``."""
    try:
        with open(path, "rb") as file:
            data = file.read(MAX_FILE_BYTES + 1)
    except (OSError, ValueError) as exc:   # ValueError: a NUL byte in the path
        reason = getattr(exc, "strerror", None) or str(exc)
        raise error(path, "", f"cannot read the file ({reason}); give the path of {what}") from None
    if len(data) > MAX_FILE_BYTES:
        raise error(path, "", f"larger than {MAX_FILE_BYTES:,} bytes; expected {what}")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise error(path, "", f"not UTF-8 text; expected {what}") from None


def check_text(value: Any, limit: int) -> str:
    """A name or description: a string of at most ``limit`` characters, no control character."""
    if not isinstance(value, str):
        raise ValueError(f"must be a string, got {shown(value)}")
    if len(value) > limit:
        raise ValueError(f"has {len(value):,} characters; at most {limit:,} are allowed (shorten it)")
    bad = next((c for c in value if unicodedata.category(c) in ("Cc", "Cs")), None)
    if bad is not None:
        raise ValueError(f"holds the control character U+{ord(bad):04X}; remove it")
    return value


def check_number(value: Any) -> float:
    """A finite number (a bool is not one); ValueError otherwise."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise ValueError(f"must be a number, got {shown(value)}")
    try:
        number = float(value)
    except OverflowError:   # a TOML integer beyond float
        number = math.inf
    if not math.isfinite(number):
        raise ValueError(f"must be finite, got {shown(value)}")
    return number


def check_parameters(values: Mapping[str, Any]) -> tuple[float, ...]:
    """The 20 parameters of ``values`` in PARAMETER_NAMES order, each checked.

    Raises
    ------
    ParameterError
        ``name`` the parameter at fault (or ``""`` for missing ones), ``str()`` the problem.
    """
    for key in values:
        if key not in _BOUNDS:
            raise ParameterError(str(key), "unknown parameter" + closest(str(key), bm.PARAMETER_NAMES)
                                 + f" (Table III's: {', '.join(bm.PARAMETER_NAMES)})")
    missing = [k for k in bm.PARAMETER_NAMES if k not in values]
    if missing:
        raise ParameterError("", f"missing {', '.join(missing)} (all 20 of Table III are required)")
    numbers = []
    for key, (what, strict) in _BOUNDS.items():
        try:
            number = check_number(values[key])
        except ValueError as exc:
            raise ParameterError(key, str(exc)) from None
        if number < 0 or (strict and number == 0):
            raise ParameterError(key, f"must be {'>' if strict else '>='} 0 ({what}), got {shown(number)}")
        numbers.append(number)
    p = dict(zip(bm.PARAMETER_NAMES, numbers))
    if p["k1_low"] > p["k1_high"]:
        raise ParameterError("k1_low", f"gear breakpoints out of order: k1_low ({shown(p['k1_low'])}) must "
                             f"be <= k1_high ({shown(p['k1_high'])}), the gear soft near zero and stiff "
                             "beyond k1_pos")
    return tuple(numbers)


def check_delay(value: Any) -> int:
    """A delay in samples: an int (not a float, not a bool) in 1..MAX_DELAY_SAMPLES."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"must be a whole number of samples (0.5 ms each), e.g. 1, got {shown(value)}")
    if not 1 <= value <= MAX_DELAY_SAMPLES:
        raise ValueError(f"must be 1..{MAX_DELAY_SAMPLES} samples (the loop's delay line holds "
                         f"{MAX_DELAY_SAMPLES}), got {shown(value)}")
    return value


def check_torque_limit(value: Any) -> float:
    number = check_number(value)
    if number <= 0:
        raise ValueError(f"must be > 0 (the motor torque saturation, Nm), got {shown(number)}")
    return number


def plant_from_dict(raw: Mapping[str, Any], path: str | os.PathLike, source: str) -> Plant:
    """The checked :class:`Plant` of a plant file's table ``raw`` (read from ``path``)."""
    for key in raw:
        if key not in TOP_LEVEL_KEYS:
            raise PlantFileError(path, field_name(key), "unknown key" + closest(key, TOP_LEVEL_KEYS)
                                 + f" (allowed: {', '.join(TOP_LEVEL_KEYS)})")
    checks = {"name": lambda v: check_text(v, MAX_NAME_CHARS),
              "description": lambda v: check_text(v, MAX_DESCRIPTION_CHARS),
              "torque_limit": check_torque_limit, "delay_samples": check_delay}
    fields: dict[str, Any] = {}
    for key, check in checks.items():
        if key in raw:
            try:
                fields[key] = check(raw[key])
            except ValueError as exc:
                raise PlantFileError(path, field_name(key), str(exc)) from None
    if not fields.setdefault("name", Path(path).stem):
        raise PlantFileError(path, "field 'name'", "must not be empty; give the plant a name")
    table = raw.get("parameters")
    if not isinstance(table, dict):
        got = "missing" if table is None else f"got {shown(table)}"
        raise PlantFileError(path, "field 'parameters'", f"must be a table [parameters] holding all 20 of "
                             f"Table III ({got})")
    try:
        parameters = check_parameters(table)
    except ParameterError as exc:
        where = field_name(f"parameters.{exc.name}" if exc.name else "parameters")
        raise PlantFileError(path, where, str(exc)) from None
    return Plant(parameters=parameters, source=source, **fields)


def load_plant(path: str | os.PathLike) -> Plant:
    """The plant of the file at ``path``; ``"benchmark"`` is the package's ``plants/benchmark.toml``.

    Raises
    ------
    PlantFileError
        The file cannot be read or is not a valid plant file (one line: file, field, fix).
    """
    if os.fspath(path) == BENCHMARK:
        resource = resources.files("objectives").joinpath("plants/benchmark.toml")
        with resources.as_file(resource) as file:
            return plant_from_dict(read_toml(file, PlantFileError, "a plant file"), file, BENCHMARK)
    raw = read_toml(path, PlantFileError, "a plant TOML file or 'benchmark'")
    try:
        source = str(Path(path).resolve())
    except (OSError, RuntimeError):   # a link loop: keep the path as given
        source = os.fspath(path)
    return plant_from_dict(raw, path, source)


@lru_cache(maxsize=1)
def benchmark_plant() -> Plant:
    """The benchmark's plant (``plants/benchmark.toml``), read once."""
    return load_plant(BENCHMARK)
