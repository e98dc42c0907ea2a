"""The deployable forms of an exported design, written and checked.

:func:`write_forms` writes every part's forms (:mod:`tuner.forms`: ``sos``,
``ss``, ``tf``) to ``forms.json``, reads the file back and scores each form
with the evaluator, in the design with that part replaced by the form
(:func:`check_forms`):

- float64: V within :data:`FLOAT64_RTOL` (relative) of the design's V and the
  same feasibility verdict;
- float32: the coefficients rounded to float32 keep the verdict and V within
  :data:`FLOAT32_RTOL`.

Beside them, the conditioning figure of each form: how far the poles of its
coefficients as written (float64, float32) are from the eigenvalues of the
design's ``A``. The verdicts go to ``deploy.md`` (with the poles, zeros and
DC gain of each part, also in ``parts.csv``), ``checks.csv``, and the python-control and MATLAB
scripts (``controller.py``, ``controller.m``). A part is a role's controller
(``C2``) or, for a two_sensor design, one sensor's (``C2.motor``); an
``ss_multi`` controller is one part, in the ``ss`` form only
(:func:`tuner.forms.forms_of`).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from objectives import benchmark as bm
from objectives.controller import AnyController, MultiSensorController, multi_sensor_controller
from tuner import forms as fm

#: float64 forms reproduce the design's V to this relative difference.
FLOAT64_RTOL = 1e-9
#: float32-rounded forms keep the verdict and V within this relative difference.
FLOAT32_RTOL = 0.005
#: The files :func:`write_forms` writes.
FORMS_FILE, CHECKS_FILE, TABLE_FILE = "forms.json", "checks.csv", "deploy.md"
PARTS_FILE = "parts.csv"
PYTHON_FILE, MATLAB_FILE = "controller.py", "controller.m"
#: The keys of ``forms.json`` with each form's verdict and the lines to show.
CHECKS_KEY, WARNINGS_KEY = "checks", "verdicts"

Design = dict[str, AnyController]


@dataclass(frozen=True)
class FormCheck:
    """One form of one part, scored in the design (V None: a run diverged)."""

    part: str
    form: str
    V: float | None            # the design as exported
    feasible: bool
    V64: float | None          # with the part in this form, float64
    feasible64: bool
    V32: float | None          # ... its coefficients rounded to float32
    feasible32: bool
    shift64: float             # largest pole displacement, coefficients as written
    shift32: float             # ... rounded to float32
    radius64: float            # largest |pole| of the coefficients as written

    @property
    def passed64(self) -> bool:
        return self.feasible64 == self.feasible and _close(self.V64, self.V, FLOAT64_RTOL)

    @property
    def passed32(self) -> bool:
        return self.feasible32 == self.feasible and _close(self.V32, self.V, FLOAT32_RTOL)

    @property
    def passed(self) -> bool:
        return self.passed64 and self.passed32

    def verdict(self) -> str:
        """``passes``, or which precision fails and what it scored."""
        if self.passed:
            return "passes"
        failed = [f"{what} (V {_v(v)}, {'feasible' if f else 'infeasible'})"
                  for what, ok, v, f in (("float64", self.passed64, self.V64, self.feasible64),
                                         ("float32", self.passed32, self.V32, self.feasible32))
                  if not ok]
        return "FAILS " + " and ".join(failed)


def _close(value: float | None, reference: float | None, rtol: float) -> bool:
    if value is None or reference is None:
        return value is None and reference is None
    return abs(value - reference) <= rtol * abs(reference)


def _v(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


def parts_of(design: Design) -> dict[str, fm.Part]:
    """The design's parts by name: ``C2``, or ``C2.motor``, ``C2.tool_acceleration``."""
    parts = {}
    for role, controller in design.items():
        if isinstance(controller, MultiSensorController):
            parts.update({f"{role}.{sensor}": part for sensor, part in controller.parts.items()})
        else:
            parts[role] = controller
    return parts


def substituted(design: Design, part_name: str, part: fm.Part) -> Design:
    """``design`` with the part ``part_name`` replaced by ``part``."""
    role, _, sensor = part_name.partition(".")
    if not sensor:
        return {**design, role: part}
    whole = design[role]
    assert isinstance(whole, MultiSensorController) and not isinstance(part, fm.MultiInputController)
    return {**design, role: multi_sensor_controller(whole.structure, {**whole.parts, sensor: part})}


def score(design: Design, evaluator) -> tuple[float | None, bool]:
    """V and feasibility of the design (C2, and C1 where it has both roles;
    a design of C1 alone is scored as C1 = C2)."""
    c2 = design.get("C2", design.get("C1"))
    result = evaluator.evaluate(c2, design.get("C1") if "C2" in design else None)
    return result.V, bool(result.feasible)


def forms_document(design: Design) -> dict:
    """What ``forms.json`` holds: every part's forms, with ``Ts``."""
    return {"Ts": bm.SAMPLE_TIME,
            "row": "sos rows are [b0, b1, b2, 1, a1, a2] in z^-1; tf num/den in z^-1",
            "parts": {name: {form: fm.form_arrays(part, form) for form in fm.forms_of(part)}
                      for name, part in parts_of(design).items()}}


def check_forms(design: Design, document: dict, evaluator=None) -> list[FormCheck]:
    """Score every form in ``document`` (:func:`forms_document`, read back)
    in ``design``, in float64 and rounded to float32."""
    if evaluator is None:
        from objectives.evaluate import Evaluator

        evaluator = Evaluator()
    V, feasible = score(design, evaluator)
    parts = parts_of(design)
    checks = []
    for name, written in document["parts"].items():
        # a part switched off (C = 0, D = 0) has no poles that show
        true = np.zeros(0, complex) if parts[name].silent else fm.poles(parts[name])
        for form in (f for f in fm.FORMS if f in written):
            arrays, arrays32 = written[form], fm.rounded(written[form])
            V64, feasible64 = score(substituted(design, name, fm.form_controller(form, arrays)),
                                    evaluator)
            V32, feasible32 = score(substituted(design, name, fm.form_controller(form, arrays32)),
                                    evaluator)
            moved = fm.form_poles(form, arrays)
            checks.append(FormCheck(
                name, form, V, feasible, V64, feasible64, V32, feasible32,
                fm.pole_shift(true, moved), fm.pole_shift(true, fm.form_poles(form, arrays32)),
                float(np.max(np.abs(moved))) if moved.size else 0.0))
    return checks


def recommended(checks: list[FormCheck], part: str) -> str | None:
    """The first form of :data:`tuner.forms.FORMS` that passes for ``part``."""
    return next((c.form for c in checks if c.part == part and c.passed), None)


def verdict_lines(checks: list[FormCheck]) -> list[str]:
    """One line per failing form, naming the form to use instead; one line
    if all pass."""
    failing = [c for c in checks if not c.passed]
    if not failing:
        checked = ", ".join(f for f in fm.FORMS if any(c.form == f for c in checks))
        return [f"forms: every form ({checked}) of every part passes the float64 (V to "
                f"{FLOAT64_RTOL:g}) and float32 (verdict, V to {FLOAT32_RTOL:.1%}) checks"]
    lines = []
    for c in failing:
        use = recommended(checks, c.part)
        lines.append(f"WARNING: {c.part} {c.form} form {c.verdict()} against V {_v(c.V)}; "
                     + (f"use the {use} form" if use else "no form passes: deploy with care"))
    return lines


def _complex_list(values: np.ndarray) -> str:
    values = sorted(values, key=lambda v: (-abs(v), v.real, v.imag))
    return ", ".join(f"{v.real:.6g}" if v.imag == 0 else f"{v.real:.6g}{v.imag:+.6g}j" for v in values)


def table_text(name: str, design: Design, checks: list[FormCheck]) -> str:
    """The markdown of ``deploy.md``: the warnings first, then per part its
    poles, zeros and DC gain, and the forms' verdicts."""
    lines = [f"# Deployable forms of {name}", ""]
    lines += [f"**{line}**" if line.startswith("WARNING") else line for line in verdict_lines(checks)]
    lines += ["", f"Checks: each form read back from {FORMS_FILE} and scored with the evaluator "
              f"in the design (the part replaced): float64 must reproduce V to {FLOAT64_RTOL:g} "
              f"relative with the same verdict; rounded to float32, keep the verdict and V "
              f"within {FLOAT32_RTOL:.1%}. Pole shift: the largest distance of the poles of the "
              f"coefficients as written from the eigenvalues of A (the conditioning check)."]
    for part_name, part in parts_of(design).items():
        lines += ["", f"## {part_name}: {part.structure} of order {part.order}", "",
                  f"- poles: {_complex_list(fm.poles(part)) or 'none'}",
                  f"- zeros: {_complex_list(fm.zeros(part)) or 'none'}",
                  f"- DC gain: {_dc_text(part)}", "",
                  "| form | V float64 | V float32 | pole shift float64 | float32 | max abs pole "
                  "| verdict |", "|---|---|---|---|---|---|---|"]
        for c in (c for c in checks if c.part == part_name):
            lines.append(f"| {c.form} | {_v(c.V64)}{'' if c.feasible64 else ' (infeasible)'} "
                         f"| {_v(c.V32)}{'' if c.feasible32 else ' (infeasible)'} "
                         f"| {c.shift64:.2e} | {c.shift32:.2e} | {c.radius64:.8f} "
                         f"| {c.verdict()} |")
    return "\n".join(lines) + "\n"


def _dc_text(part: fm.Part) -> str:
    """The DC gain, one per input of an ``ss_multi`` controller (whose forms
    are ``ss`` alone: said here too)."""
    gains = fm.dc_gains(part)
    if not isinstance(part, fm.MultiInputController):
        return f"{gains[0]:.6g}"
    return (", ".join(f"{g:.6g} ({s})" for g, s in zip(gains, part.sensors))
            + "; ss form only: its inputs share one state, so no sections or transfer "
              "function per input are offered")


def _matrix(values) -> str:
    rows = np.atleast_2d(np.asarray(values, dtype=float))
    return "[" + "; ".join(" ".join(repr(float(v)) for v in row) for row in rows) + "]"


def _stacked(controller: AnyController):
    """``(A, B, C, D)`` with ``B`` order x inputs and ``D`` 1 x inputs."""
    A, B, C, D = controller.realization()
    return A, B, C[None, :], D[None, :]


def python_text(design: Design, document: dict) -> str:
    """``controller.py``: each role as a ``control.ss`` object and each part's cascade."""
    lines = ['"""The exported controllers as python-control objects (u = C(e); '
             'inputs: one error per sensor)."""', "import control", "import numpy as np", "",
             f"Ts = {bm.SAMPLE_TIME!r}"]
    for role, controller in design.items():
        A, B, C, D = _stacked(controller)
        lines += ["", f"# {role}: inputs {', '.join(controller.sensors)}",
                  f"{role} = control.ss(np.array({A.tolist()!r}).reshape({A.shape[0]}, "
                  f"{A.shape[0]}), {B.tolist()!r}, {C.tolist()!r}, {D.tolist()!r}, dt=Ts)"]
    for name, written in ((n, w) for n, w in document["parts"].items() if "sos" in w):
        lines += ["", f"# {name} as second-order sections [b0 b1 b2 1 a1 a2] "
                  "(scipy.signal.sosfilt)", f"sos_{name.replace('.', '_')} = {written['sos']['sos']!r}"]
    return "\n".join(lines) + "\n"


def matlab_text(design: Design, document: dict) -> str:
    """``controller.m``: each role as ``ss(A, B, C, D, Ts)`` and each part's SOS matrix."""
    lines = ["% The exported controllers (u = C(e); inputs: one error per sensor).",
             f"Ts = {bm.SAMPLE_TIME!r};"]
    for role, controller in design.items():
        A, B, C, D = _stacked(controller)
        lines += [f"% {role}: inputs {', '.join(controller.sensors)}",
                  f"{role} = ss({_matrix(A) if A.size else '[]'}, {_matrix(B) if B.size else '[]'}, "
                  f"{_matrix(C) if C.size else '[]'}, {_matrix(D)}, Ts);"]
    for name, written in ((n, w) for n, w in document["parts"].items() if "sos" in w):
        lines += [f"% {name}: SOS matrix for a Biquad Filter block (gain inside, ScaleValues 1)",
                  f"sos_{name.replace('.', '_')} = {_matrix(written['sos']['sos'])};"]
    return "\n".join(lines) + "\n"


def write_forms(name: str, design: Design, out_dir: Path,
                evaluator=None) -> tuple[list[Path], list[FormCheck]]:
    """Write the forms, check them and write the tables and scripts.

    Returns
    -------
    (list[pathlib.Path], list[FormCheck])
        The files written (``forms.json``, ``deploy.md``, ``checks.csv``,
        ``parts.csv``: each part's order, DC gain, poles and zeros,
        ``controller.py``, ``controller.m``) and the checks.
    """
    out_dir = Path(out_dir)
    forms_path = out_dir / FORMS_FILE
    forms_path.write_text(json.dumps(forms_document(design), indent=1) + "\n")
    document = json.loads(forms_path.read_text())   # what is checked is what was written
    checks = check_forms(design, document, evaluator)
    document[CHECKS_KEY] = {f"{c.part} {c.form}": c.verdict() for c in checks}
    document[WARNINGS_KEY] = verdict_lines(checks)
    forms_path.write_text(json.dumps(document, indent=1) + "\n")
    table = out_dir / TABLE_FILE
    table.write_text(table_text(name, design, checks))
    csv_path = out_dir / CHECKS_FILE
    with csv_path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["part", "form", bm.V, "V_float64", "feasible_float64", "V_float32",
                         "feasible_float32", "pole_shift_float64", "pole_shift_float32",
                         "max_abs_pole", "passed_float64", "passed_float32"])
        for c in checks:
            writer.writerow([c.part, c.form, c.V, c.V64, c.feasible64, c.V32, c.feasible32,
                             c.shift64, c.shift32, c.radius64, c.passed64, c.passed32])
    parts_path = out_dir / PARTS_FILE
    with parts_path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["part", "structure", "order", "dc_gain", "poles", "zeros"])
        for part_name, part in parts_of(design).items():
            writer.writerow([part_name, part.structure, part.order,
                             " ".join(map(str, fm.dc_gains(part))),
                             " ".join(map(str, fm.poles(part))), " ".join(map(str, fm.zeros(part)))])
    python_path, matlab_path = out_dir / PYTHON_FILE, out_dir / MATLAB_FILE
    python_path.write_text(python_text(design, document))
    matlab_path.write_text(matlab_text(design, document))
    return [forms_path, table, csv_path, parts_path, python_path, matlab_path], checks


def verdicts_in(out_dir: Path) -> list[str]:
    """The verdict lines (:func:`verdict_lines`) stored in ``out_dir``'s ``forms.json``."""
    return json.loads((Path(out_dir) / FORMS_FILE).read_text())[WARNINGS_KEY]
