"""The deployable forms of a controller part, and the controllers they read as.

A controller part (a :class:`objectives.controller.Controller`, one sensor in,
u out) is exported in three forms:

- ``sos``: a cascade of second-order sections in z^-1, one row
  ``[b0, b1, b2, 1, a1, a2]`` per section (scipy.signal.sosfilt's and
  Simulink's Biquad Filter's form), the gain spread over the sections;
- ``ss``: ``A``, ``B``, ``C``, ``D`` as in the controller file;
- ``tf``: ``num``/``den`` in z^-1 (``den[0] = 1``).

An ``ss_multi`` controller (one state shared by an input per sensor) is
exported in the ``ss`` form only (:func:`forms_of`): sections or a transfer
function per input are not offered.

Each form reads back as a controller (:func:`form_controller`, an ``ss``
controller for a cascade: its sections in series), so the evaluator can score
exactly what was written; :func:`rounded` rounds a form's coefficients to
float32 to score coefficient quantization. :func:`step_sos` and
:func:`step_ss` step a form sample by sample in the same order of operations
as the generated C code (:mod:`tuner.ccode`). Controller algebra only: no
plant here.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from objectives import benchmark as bm
from objectives.controller import (
    SS_MULTI,
    Controller,
    MultiInputController,
    from_dict,
    state_space_controller,
)

#: The exported forms, in the order they are recommended.
FORMS = ("sos", "ss", "tf")
#: Where a cascade's gain is computed (``H(z0)``, real, outside the unit
#: circle and away from every pole and zero of a benchmark controller).
_GAIN_POINT = 1.5
#: A part of a design: one input, or the inputs of an ``ss_multi`` controller.
Part = Controller | MultiInputController


def forms_of(part: Part) -> tuple[str, ...]:
    """The forms ``part`` is exported in: :data:`FORMS`; ``ss`` alone for an
    ``ss_multi`` controller, whose inputs share one state."""
    return ("ss",) if isinstance(part, MultiInputController) else FORMS


def poles(part: Part) -> np.ndarray:
    """The eigenvalues of ``A``."""
    return np.linalg.eigvals(part.A) if part.order else np.zeros(0, complex)


def zeros(part: Part) -> np.ndarray:
    """The invariant zeros of ``(A, B, C, D)`` (python-control's, from the
    state space, not from the badly conditioned numerator polynomial); none
    listed for an ``ss_multi`` controller (one output, several inputs)."""
    if isinstance(part, MultiInputController) or part.order == 0 or part.silent:
        return np.zeros(0, complex)
    import control

    return np.asarray(control.ss(part.A, part.B[:, None], part.C[None, :], part.D,
                                 dt=bm.SAMPLE_TIME).zeros(), dtype=complex)


def response(part: Controller, z: complex) -> complex:
    """``C (z I - A)^-1 B + D``."""
    if part.order == 0:
        return complex(part.D)
    return complex(part.C @ np.linalg.solve(z * np.eye(part.order) - part.A, part.B) + part.D)


def dc_gain(part: Controller) -> float:
    """``H(1)``; ``inf`` with a pole at z = 1 (an integrator) that shows in the output."""
    if part.silent:
        return 0.0
    if part.order and np.min(np.abs(poles(part) - 1.0)) < 1e-9:
        return float("inf")
    return response(part, 1.0).real


def sos_of(part: Controller) -> np.ndarray:
    """The cascade of second-order sections of ``part``, rows ``[b0 b1 b2 1 a1 a2]``.

    From the poles (eigenvalues of ``A``) and the invariant zeros, paired by
    scipy.signal.zpk2sos (``nearest``). A pole at z = 1 (an integrator, within
    1e-9) gets a first-order section of its own, ``[b0 b1 0 1 -1 0]`` with the
    real zero nearest to it: its -1 stays exact in float32, where ``1 - (1 +
    p)`` rounded moves the pole off the unit circle (the pid's float32 cascade
    was then unstable at Td = 2 ms). The gain is taken from ``H(1.5)`` and
    spread evenly over the sections (its sign on the first). A zero missing
    against the poles (relative degree) is a delay z^-1 in a section's
    numerator. An odd order has a first-order section (``b2 = a2 = 0``).
    """
    if part.order == 0 or part.silent:   # a gain (0 for a part switched off)
        return np.array([[part.D, 0.0, 0.0, 1.0, 0.0, 0.0]])
    import scipy.signal

    p, z = poles(part), zeros(part)
    ratio = np.prod(_GAIN_POINT - z) / np.prod(_GAIN_POINT - p)
    k = (response(part, _GAIN_POINT) / ratio).real
    delays = len(p) - len(z)
    integrators = np.abs(p - 1.0) < 1e-9
    rows = []
    for _ in range(int(np.sum(integrators))):
        real = np.flatnonzero(np.abs(z.imag) == 0)
        if real.size:
            nearest = real[np.argmin(np.abs(z[real] - 1.0))]
            rows.append([1.0, -z[nearest].real, 0.0, 1.0, -1.0, 0.0])
            z = np.delete(z, nearest)
        else:   # no zero for it: z / (z - 1), one of the delays below if any
            rows.append([1.0, 0.0, 0.0, 1.0, -1.0, 0.0])
    rest = p[~integrators]
    if rest.size:
        # zpk2sos pads the missing zeros at the origin, which in z^-1 is an
        # advance; each is turned into a delay below.
        padded = np.concatenate([z, np.zeros(max(len(rest) - len(z), 0))])
        rows += scipy.signal.zpk2sos(padded, rest, 1.0, pairing="nearest").tolist()
    sos = np.array(rows)
    for _ in range(delays):
        sos[_delay_row(sos), :3] = [0.0, *sos[_delay_row(sos), :2]]
    sos[:, :3] *= abs(k) ** (1.0 / len(sos))
    sos[0, :3] *= np.sign(k) if k else 0.0
    return sos


def _delay_row(sos: np.ndarray) -> int:
    """The section whose numerator takes a delay z^-1 without raising its
    order (``b2 = 0`` and a second-order denominator, or ``b1 = b2 = 0``),
    else the last with ``b2 = 0``."""
    free = [i for i, row in enumerate(sos) if row[2] == 0 and (row[5] != 0 or row[1] == 0)]
    return free[-1] if free else max(i for i, row in enumerate(sos) if row[2] == 0)


def _section_matrices(row: np.ndarray):
    """The state space of one section, transposed direct form II (the form
    :func:`step_sos` and the C code step): one state if first order."""
    b0, b1, b2, _, a1, a2 = row
    if b2 == 0 and a2 == 0:
        return np.array([[-a1]]), np.array([b1 - a1 * b0]), np.array([1.0]), b0
    A = np.array([[-a1, 1.0], [-a2, 0.0]])
    B = np.array([b1 - a1 * b0, b2 - a2 * b0])
    return A, B, np.array([1.0, 0.0]), b0


def sos_state_space(sos: np.ndarray):
    """``(A, B, C, D)`` of the sections in series (the first one reads e)."""
    A = np.zeros((0, 0))
    B, C, D = np.zeros(0), np.zeros(0), 1.0
    for row in np.asarray(sos, dtype=float):
        As, Bs, Cs, Ds = _section_matrices(row)
        n, m = len(B), len(Bs)
        # x+ = A x + B e, y = C x + D e feeds the section: xs+ = As xs + Bs y.
        A = np.block([[A, np.zeros((n, m))], [np.outer(Bs, C), As]])
        B = np.concatenate([B, Bs * D])
        C = np.concatenate([Ds * C, Cs])
        D = Ds * D
    return A, B, C, D


def dc_gains(part: Part) -> list[float]:
    """:func:`dc_gain` of each input's channel (one entry for one input)."""
    if isinstance(part, MultiInputController):
        return [dc_gain(column) for column in part.columns().values()]
    return [dc_gain(part)]


def form_arrays(part: Part, form: str) -> dict[str, list]:
    """The coefficients of ``part`` in ``form``, as plain lists (the file's
    form; an ``ss_multi`` controller's with its ``sensors``)."""
    if isinstance(part, MultiInputController):
        if form != "ss":
            raise ValueError(f"an {SS_MULTI} controller has the ss form only, not {form!r}")
        return {key: part.spec[key] for key in ("sensors", "A", "B", "C", "D")}
    if form == "sos":
        return {"sos": sos_of(part).tolist()}
    if form == "ss":
        return {key: part.spec[key] for key in ("A", "B", "C", "D")} if part.structure == "ss" \
            else {"A": part.A.tolist(), "B": part.B.tolist(), "C": part.C.tolist(), "D": part.D}
    if form == "tf":
        if part.silent:   # 0 (scipy's ss2tf and tf2ss warn of a zero numerator)
            return {"num": [0.0], "den": [1.0]}
        num, den = part.transfer_function()
        return {"num": num.tolist(), "den": den.tolist()}
    raise ValueError(f"unknown form {form!r} (use one of {', '.join(FORMS)})")


def form_controller(form: str, arrays: dict) -> Part:
    """The controller that ``arrays`` (:func:`form_arrays`, maybe read back
    from a file) of ``form`` is."""
    if form == "sos":
        return state_space_controller(*sos_state_space(np.asarray(arrays["sos"], dtype=float)))
    kind = SS_MULTI if "sensors" in arrays else form
    return cast(Part, from_dict({"type": kind, **arrays}))


def rounded(arrays: dict, dtype: type = np.float32) -> dict[str, list]:
    """``arrays`` with every coefficient rounded to ``dtype`` (and back to float)."""
    return {key: value if key == "sensors"
            else np.asarray(value, dtype=float).astype(dtype).astype(float).tolist()
            for key, value in arrays.items()}


def form_poles(form: str, arrays: dict) -> np.ndarray:
    """The poles a form's coefficients have as written: the eigenvalues of
    ``A``, the roots of ``den``, or of each section's denominator."""
    if form == "ss":
        A = np.asarray(arrays["A"], dtype=float)
        return np.linalg.eigvals(A) if A.size else np.zeros(0, complex)
    if form == "tf":
        return np.roots(np.asarray(arrays["den"], dtype=float)).astype(complex)
    return poles(form_controller(form, arrays))


def pole_shift(true: np.ndarray, moved: np.ndarray) -> float:
    """The largest distance from a pole in ``true`` to its match in ``moved``
    (matched one to one; a cascade may have an extra pole at 0, left out)."""
    if len(true) == 0:
        return 0.0
    if len(moved) == 0:
        return float("inf")
    import scipy.optimize

    cost = np.abs(true[:, None] - moved[None, :])
    rows, cols = scipy.optimize.linear_sum_assignment(cost)
    return float(np.max(cost[rows, cols]))


def step_sos(sos: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``u`` of the cascade for the error sequence ``e``, from zero state,
    transposed direct form II, operation for operation as the C code."""
    sos = np.asarray(sos, dtype=float).tolist()
    s = [[0.0, 0.0] for _ in sos]
    out = []
    for x in np.asarray(e, dtype=float).tolist():
        for (b0, b1, b2, _, a1, a2), state in zip(sos, s):
            y = b0 * x + state[0]
            state[0] = b1 * x - a1 * y + state[1]
            state[1] = b2 * x - a2 * y
            x = y
        out.append(x)
    return np.array(out)


def step_ss(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: float, e: np.ndarray) -> np.ndarray:
    """``u = C x + D e; x = A x + B e`` for the error sequence ``e``, from
    zero state, summed in index order as the C code."""
    A = np.asarray(A, dtype=float).reshape(len(np.ravel(B)), -1).tolist()
    B, C, D = np.ravel(B).tolist(), np.ravel(C).tolist(), float(D)
    n = len(B)
    x = [0.0] * n
    out = []
    for ek in np.asarray(e, dtype=float).tolist():
        u = D * ek
        for i in range(n):
            u += C[i] * x[i]
        nxt = []
        for i in range(n):
            acc = B[i] * ek
            for j in range(n):
                acc += A[i][j] * x[j]
            nxt.append(acc)
        x = nxt
        out.append(u)
    return np.array(out)
