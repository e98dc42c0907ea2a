"""C code of an exported controller: a header and a source file.

For a controller of one or more parts (one per sensor, their outputs summed)
in one form (``sos`` or ``ss``, :mod:`tuner.forms`) the code has, in a double
and a float variant (suffix ``_f``)::

    typedef struct { ... } PREFIX_state;      /* the controller's memory */
    void PREFIX_reset(PREFIX_state *state);   /* zero state */
    double PREFIX_step(PREFIX_state *state, double e_motor, ...);

``step`` takes one error per sensor (e = reference - measurement, the inputs
the controller file's parts read) and returns the controller output u [Nm]
before saturation: clamping u to +-20 Nm (the benchmark's torque limit) is
left to the caller. The operations are those of :func:`tuner.forms.step_sos`
and :func:`tuner.forms.step_ss`, in the same order. Build with
``-ffp-contract=off`` to get the same doubles as them (no fused multiply-add).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from objectives.controller import (
    SS_MULTI,
    AnyController,
    Controller,
    MultiInputController,
    MultiSensorController,
)

#: The forms the C code can be written in.
C_FORMS = ("sos", "ss")
_TYPES = (("double", ""), ("float", "_f"))


def c_identifier(text: str) -> str:
    """``text`` as a C identifier (letters, digits and _)."""
    name = re.sub(r"\W", "_", text, flags=re.ASCII)
    return name if name and not name[0].isdigit() else f"c_{name}"


def _literal(value: float, ctype: str) -> str:
    # Exponent forms: always a floating constant, and exactly the value
    # (9 and 17 significant digits round-trip float and double).
    if ctype == "float":
        return f"{np.float32(value).item():.8e}f"
    return f"{float(value):.16e}"


def _array(values, ctype: str) -> str:
    return "{" + ", ".join(_literal(v, ctype) for v in np.ravel(values)) + "}"


def _parts(controller: AnyController) -> dict[str, Controller]:
    if isinstance(controller, MultiInputController):
        raise ValueError(f"C code for an {SS_MULTI} controller is not offered (its inputs share "
                         "one state); deploy its A, B, C, D (best_controller.json)")
    if isinstance(controller, MultiSensorController):
        return dict(controller.parts)
    return {controller.sensors[0]: controller}


def _part_code(prefix: str, sensor: str, part: Controller, form: str, ctype: str,
               suffix: str) -> tuple[list[str], list[str], list[str]]:
    """The part's constants, state members and step statements (which set
    ``y_<sensor>`` from ``e_<sensor>``)."""
    from tuner.forms import sos_of

    tag = c_identifier(sensor)
    consts, members, body = [], [], []
    if form == "sos":
        sos = sos_of(part)
        n = len(sos)
        consts.append(f"static const {ctype} {prefix}{suffix}_{tag}_sos[{n}][6] = {{\n    "
                      + ",\n    ".join(_array(row, ctype) for row in sos) + "\n};")
        members.append(f"    {ctype} {tag}[{n}][2];   /* {sensor}: transposed direct form II */")
        body += [f"    {ctype} x = e_{tag};",
                 f"    for (int i = 0; i < {n}; ++i) {{",
                 f"        const {ctype} *c = {prefix}{suffix}_{tag}_sos[i];",
                 f"        {ctype} *s = state->{tag}[i];",
                 f"        {ctype} y = c[0] * x + s[0];",
                 "        s[0] = c[1] * x - c[4] * y + s[1];",
                 "        s[1] = c[2] * x - c[5] * y;",
                 "        x = y;", "    }", "    u += x;"]
        return consts, members, ["{", *body, "}"]
    n = part.order
    if n == 0:
        return [], [], ["(void)state;   /* a gain has no state */",
                        f"u += {_literal(part.D, ctype)} * e_{tag};"]
    for name, values in (("A", part.A), ("B", part.B), ("C", part.C)):
        shape = f"[{n}][{n}]" if name == "A" else f"[{n}]"
        rows = (",\n    ".join(_array(row, ctype) for row in values) if name == "A"
                else _array(values, ctype)[1:-1])
        consts.append(f"static const {ctype} {prefix}{suffix}_{tag}_{name}{shape} = "
                      f"{{\n    {rows}\n}};")
    members.append(f"    {ctype} {tag}[{n}];   /* {sensor}: x */")
    body += [f"    {ctype} *x = state->{tag};",
             f"    {ctype} y = {_literal(part.D, ctype)} * e_{tag};",
             f"    {ctype} next[{n}];",
             f"    for (int i = 0; i < {n}; ++i) y += {prefix}{suffix}_{tag}_C[i] * x[i];",
             f"    for (int i = 0; i < {n}; ++i) {{",
             f"        {ctype} acc = {prefix}{suffix}_{tag}_B[i] * e_{tag};",
             f"        for (int j = 0; j < {n}; ++j) acc += {prefix}{suffix}_{tag}_A[i][j] * x[j];",
             "        next[i] = acc;", "    }",
             f"    for (int i = 0; i < {n}; ++i) x[i] = next[i];",
             "    u += y;"]
    return consts, members, ["{", *body, "}"]


def c_code(controller: Controller | MultiSensorController, prefix: str,
           form: str = "sos", description: str = "") -> tuple[str, str]:
    """The header and source text of ``controller`` in ``form``.

    Parameters
    ----------
    controller : Controller or MultiSensorController
        The controller (its parts' inputs are the step function's arguments).
    prefix : str
        The names' prefix (made a C identifier), also the file names'.
    form : str
        ``"sos"`` (second-order sections) or ``"ss"`` (state space).
    description : str
        A comment line for both files (where the controller came from).
    """
    if form not in C_FORMS:
        raise ValueError(f"unknown C form {form!r} (use one of {', '.join(C_FORMS)})")
    prefix = c_identifier(prefix)
    parts = _parts(controller)
    args = ", ".join(f"{{t}} e_{c_identifier(s)}" for s in parts)
    guard = f"{prefix.upper()}_H"
    header = [f"/* {prefix}: controller u = C(e), sample time 0.0005 s, {form} form. {description}",
              " * step(): one error per sensor in (e = reference - measurement), u [Nm] out,",
              " * NOT saturated: clamp u to +-20 Nm before the actuator. reset(): zero state.",
              " * Double and float (_f) variants. Generated by python -m tuner export --format c. */",
              f"#ifndef {guard}", f"#define {guard}", "", "#ifdef __cplusplus", 'extern "C" {',
              "#endif", ""]
    source = [f"/* {prefix}: see {prefix}.h. {description} */", f'#include "{prefix}.h"', ""]
    for ctype, suffix in _TYPES:
        name = f"{prefix}{suffix}"
        code = [_part_code(prefix, s, p, form, ctype, suffix) for s, p in parts.items()]
        members = [m for _, part_members, _ in code for m in part_members]
        header += ["typedef struct {", *(members or [f"    {ctype} unused;"]),
                   f"}} {name}_state;", "",
                   f"void {name}_reset({name}_state *state);",
                   f"{ctype} {name}_step({name}_state *state, {args.format(t=ctype)});", ""]
        source += [c for consts, _, _ in code for c in consts]
        source += ["", f"void {name}_reset({name}_state *state)", "{",
                   f"    *state = ({name}_state){{0}};", "}", "",
                   f"{ctype} {name}_step({name}_state *state, {args.format(t=ctype)})", "{",
                   f"    {ctype} u = 0;", *[f"    {line}" for _, _, body in code for line in body],
                   "    return u;", "}", ""]
    header += ["#ifdef __cplusplus", "}", "#endif", "", f"#endif /* {guard} */", ""]
    return "\n".join(header), "\n".join(source)


def write_c(controller: Controller | MultiSensorController, out_dir: Path, prefix: str,
            form: str = "sos", description: str = "") -> list[Path]:
    """Write ``PREFIX.h`` and ``PREFIX.c`` (:func:`c_code`) to ``out_dir``."""
    header, source = c_code(controller, prefix, form, description)
    prefix = c_identifier(prefix)
    paths = [Path(out_dir) / f"{prefix}.h", Path(out_dir) / f"{prefix}.c"]
    paths[0].write_text(header)
    paths[1].write_text(source)
    return paths
