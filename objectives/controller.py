"""Discrete controllers from e to u, and the controller file format (JSON).

Every structure (``pid``, ``tf``, ``ss``) is a way to parametrize one discrete
LTI system with zero initial state; :class:`Controller` keeps the file form
and its state-space realization ``xc+ = A xc + B e``, ``u = C xc + D e``.
This module is the only reader and writer of controller files.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal

from objectives import benchmark as bm

STRUCTURES = ("pid", "tf", "ss")
_REQUIRED = {"pid": ("Kp", "Ki", "Kd", "Tf"), "tf": ("num", "den"), "ss": ("A", "B", "C", "D")}
_OPTIONAL = ("type", "Ts", "name", "description")


class ControllerError(ValueError):
    """A controller description that is not valid; the message says why."""


class ControllerFileError(ControllerError):
    """A controller file that cannot be used; ``str()`` names the file."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


@dataclass(frozen=True, eq=False)
class Controller:
    """A discrete controller, as written in its file and as a state space."""

    spec: dict[str, Any]
    A: np.ndarray = field(repr=False)
    B: np.ndarray = field(repr=False)
    C: np.ndarray = field(repr=False)
    D: float = field(repr=False)

    @property
    def order(self) -> int:
        return self.A.shape[0]

    @property
    def structure(self) -> str:
        return self.spec["type"]

    def to_dict(self) -> dict[str, Any]:
        """The controller-file form, with ``Ts``."""
        return {**self.spec, "Ts": bm.SAMPLE_TIME}

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` in powers of z^-1, ``den[0] = 1``, of equal length.

        The form of a discrete transfer-function block: ``C(z) = (num[0] +
        num[1] z^-1 + ..) / (1 + den[1] z^-1 + ..)``.
        """
        if self.order == 0:
            return np.array([self.D]), np.array([1.0])
        num, den = scipy.signal.ss2tf(self.A, self.B[:, None], self.C[None, :], self.D)
        return num[0] / den[0], den / den[0]

    def key(self) -> tuple:
        """Identity of the realized system (for de-duplicating runs)."""
        return (self.A.tobytes(), self.B.tobytes(), self.C.tobytes(), float(self.D))


def _number(spec: dict, key: str) -> float:
    value = spec[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ControllerError(f"'{key}' must be a number, got {json.dumps(value)}")
    if not math.isfinite(value):
        raise ControllerError(f"'{key}' must be finite, got {value}")
    return float(value)


def _array(spec: dict, key: str) -> np.ndarray:
    value = spec[key]
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ControllerError(f"'{key}' must hold numbers only, got {json.dumps(value)}") from None
    if any(isinstance(v, bool) for v in np.ravel(np.array(value, dtype=object))):
        raise ControllerError(f"'{key}' must hold numbers only, got {json.dumps(value)}")
    if not np.all(np.isfinite(array)):
        raise ControllerError(f"'{key}' must hold finite numbers, got {json.dumps(value)}")
    return array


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
    A, B, C, D = scipy.signal.tf2ss(num, den)
    return A, B[:, 0], C[0, :], float(D[0, 0])


def from_dict(spec: Any) -> Controller:
    """Validate a controller description (the file's JSON object)."""
    if not isinstance(spec, dict):
        raise ControllerError("a controller must be a JSON object like {\"type\": \"pid\", ...}")
    kind = spec.get("type")
    if kind is None:
        raise ControllerError(f"missing key 'type' (one of {', '.join(STRUCTURES)})")
    if kind not in STRUCTURES:
        raise ControllerError(f"unknown type {json.dumps(kind)} (use one of {', '.join(STRUCTURES)})")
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
        ts = _number(spec, "Ts")
        if not math.isclose(ts, bm.SAMPLE_TIME, rel_tol=1e-9):
            raise ControllerError(f"'Ts' is {ts} s but the benchmark samples at {bm.SAMPLE_TIME} s "
                                  "(remove 'Ts' or set it to 0.0005)")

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
        num, den = num / den[0], den / den[0]
        clean = {"type": "tf", "num": num.tolist(), "den": den.tolist()}
        A, B, C, D = tf_state_space(num, den)
    else:
        A = _array(spec, "A")
        B, C, D_arr = _array(spec, "B").ravel(), _array(spec, "C").ravel(), _array(spec, "D")
        n = B.size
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
    for key in ("name", "description"):
        if key in spec:
            clean[key] = spec[key]
    return Controller(clean, np.ascontiguousarray(A, dtype=float), np.asarray(B, dtype=float),
                      np.asarray(C, dtype=float), float(D))


def load(path: str | Path) -> Controller:
    """Read a controller file; raises :class:`ControllerFileError` naming the file."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ControllerFileError(path, f"cannot read the file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ControllerFileError(path, "not a text file (expected a JSON controller)") from None
    try:
        spec = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ControllerFileError(path, f"not valid JSON ({exc.msg} at line {exc.lineno}, "
                                  f"column {exc.colno})") from None
    try:
        return from_dict(spec)
    except ControllerError as exc:
        raise ControllerFileError(path, str(exc)) from None


def save(controller: Controller, path: str | Path) -> None:
    """Write ``controller`` in the controller-file format."""
    Path(path).write_text(json.dumps(controller.to_dict(), indent=1) + "\n")
