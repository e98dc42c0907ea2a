"""Several designs side by side: ``python -m tuner compare A.json B.json ...``.

Each controller file is a design with C1 = C2. The page (the same HTML and
Markdown format as ``report``, default folder ``results/compare``) has Table
II and Table I of every design side by side, their loop margins, and
overlaid figures: the tool position and torque on Mnom and on each design's
worst model of M1 and M2 (windows shaded, the disturbances below, a line
style per design), the controllers' Bode plots, and the loop gains with the
sensitivity. :attr:`Report.summary` holds one line of V's per design
(:func:`summary_line`) for the terminal. A two-sensor design (BENCHMARK.md §9) shows its parts
in the Bode plot per sensor input, its total loop gain ``L = L_m + L_a`` with
each channel beside it, and its parts in the tables.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from objectives import benchmark as bm
from objectives.controller import ControllerFileError, load, provenance_of
from objectives.evaluate import Evaluation, Evaluator
from objectives.linear_analysis import (
    K1_VALUES,
    LOOP_SLOPES,
    AnyController,
    LoopAnalysis,
    analyze_loop,
    is_multi_sensor,
)
from tuner.errors import InputError
from tuner.provenance import describe
from tuner.report import (
    SET_TITLES,
    Block,
    FigureRef,
    Heading,
    Paragraph,
    Report,
    Table,
    TimeRun,
    channel_figure,
    controller_bode_figure,
    controller_name,
    controllers_blocks,
    disturbance_panel,
    fmt,
    gain_margins_text,
    margins_table,
    prepare_out_dir,
    save,
    shade_windows,
    simulate_runs,
    stability_text,
    structure_text,
    write_pages,
)

__all__ = ["COMPARE_FIGURES", "Design", "compare_files", "draw_time_overlay", "evaluate_designs",
           "summary_line"]

#: Figure files of a comparison.
COMPARE_FIGURES = {"time_nom": "compare_time_nom.png", "time_M1": "compare_time_M1.png",
                   "time_M2": "compare_time_M2.png", "controller_bode": "compare_controller_bode.png",
                   "loop_gain": "compare_loop_gain.png",
                   # Written only when a design is two-sensor: its loop gain per channel.
                   "loop_channels": "compare_loop_channels.png"}


@dataclass
class Design:
    """One compared design: its label, controller (C1 = C2) and evaluation."""

    label: str
    controller: AnyController
    evaluation: Evaluation
    runs: list[TimeRun]
    loops: list[LoopAnalysis]


def _labels(paths: Sequence[Path], controllers: Sequence[AnyController]) -> list[str]:
    labels = [controller_name(c, p.stem) for p, c in zip(paths, controllers)]
    # Same names (e.g. two best_controller.json): tell them apart by their folder.
    return [label if labels.count(label) == 1 else f"{label} ({p.parent.name or p.stem})"
            for label, p in zip(labels, paths)]


#: Line style of each compared design (by its index), so that overlaid curves of
#: the same colour family stay apart; torques are also drawn translucent.
DESIGN_STYLES = ("-", "--", "-.", ":")


def design_style(index: int) -> dict:
    """Colour, line style and width of the ``index``-th design in the overlaid figures."""
    return dict(color=f"C{index % 10}", linestyle=DESIGN_STYLES[index % len(DESIGN_STYLES)],
                linewidth=1.1 if index == 0 else 0.9)


def time_overlay_figure(designs: Sequence[Design], key: str, path: Path) -> Path:
    """Write :func:`draw_time_overlay`'s figure to ``path``."""
    return save(draw_time_overlay(designs, key), path)


def draw_time_overlay(designs: Sequence[Design], key: str) -> Figure:
    """Tool position and motor torque of each design's run ``key`` overlaid, over the
    windows W1..W8, above the load disturbances.

    Each design has its colour and line style (:func:`design_style`); the torques are
    translucent, the first design's drawn on top, so no design hides another.
    """
    fig = Figure(figsize=(13, 9), layout="constrained")
    ax_z, ax_u, ax_d = fig.subplots(3, 1, sharex=True, height_ratios=(3, 2, 1.2))
    shade_windows(ax_z, label=True)
    shade_windows(ax_u, label=False)
    n = bm.N_SAMPLES
    for i, d in enumerate(designs):
        run = next((r for r in d.runs if r.key == key), None)
        if run is None:
            continue
        n = run.response.tool_position.size
        t = np.arange(n) * bm.SAMPLE_TIME
        z_mm = np.array(run.response.tool_position, dtype=float) * 1e3
        z_mm[~np.isfinite(z_mm) | (np.abs(z_mm) >= bm.Z_BOUND * 1e3)] = np.nan
        where = "" if key == "nom" else f" on {run.model.name}"
        style = design_style(i)
        order = len(designs) - i + 2   # the first design on top
        ax_z.plot(t, z_mm, label=f"{d.label}{where}", zorder=order, **style)
        ax_u.plot(t, np.array(run.response.torque, dtype=float), alpha=0.65, zorder=order,
                  label=d.label, **style)
    fig.suptitle(f"Time responses on {SET_TITLES[key]}" + ("" if key == "nom" else
                 " (each design's own worst model)"), fontsize=13)
    ax_z.set_ylabel("tool position z [mm]")
    ax_u.set_ylabel("motor torque u [Nm]")
    saturation = designs[0].evaluation.runs[0].spec.torque_limit   # the plant's, one for all
    for limit in (saturation, -saturation):
        ax_u.axhline(limit, color="0.4", linestyle=":", linewidth=1.0)
    disturbance_panel(ax_d, n)
    for ax in (ax_z, ax_u):
        ax.grid(True, alpha=0.4)
        ax.tick_params(labelbottom=False)
    ax_z.legend(fontsize=9, loc="lower right", framealpha=0.9)
    ax_u.legend(fontsize=8.5, loc="upper right", ncols=len(designs), framealpha=0.9,
                title=f"saturation ±{saturation:g} Nm dotted", title_fontsize=8.5)
    return fig


def loop_overlay_figure(designs: Sequence[Design], path: Path) -> Path:
    """|L|, arg L and |S| of every design, both gear slopes (stiff solid, soft dashed).

    A two-sensor design's L is the total ``L_m + L_a`` (its channels are in
    :data:`COMPARE_FIGURES` ``"loop_channels"``).
    """
    fig = Figure(figsize=(11, 10.5), layout="constrained")
    ax_m, ax_p, ax_s = fig.subplots(3, 1, sharex=True, height_ratios=(1.2, 1.2, 1.0))
    for i, d in enumerate(designs):
        for a in d.loops:
            style = dict(color=f"C{i % 10}", linestyle="-" if a.slope == "high" else "--",
                         linewidth=1.4)
            label = f"{d.label}, k1_{a.slope}"
            f = a.loop.f_hz
            ax_m.semilogx(f, a.loop.magnitude_db,
                          label=f"{label}: {stability_text(a)}, PM {fmt(a.margins.phase_deg, 1)}°,"
                                f"\n{gain_margins_text(a.margins, at=False)}", **style)
            ax_p.semilogx(f, a.loop.phase_deg, label=label, **style)
            ax_s.semilogx(f, a.sensitivity.magnitude_db,
                          label=f"{label}: Ms {fmt(a.margins.ms, 2)}", **style)
    title = "Loop gain L = P(z)·z⁻¹·C(z) of Mnom and sensitivity S = 1/(1+L)"
    if any(is_multi_sensor(d.controller) for d in designs):
        title += "\n(two-sensor designs: L = L_m + L_a, L_m = C_m·z⁻¹·G_qm, L_a = C_a·z⁻¹·G_a)"
    fig.suptitle(title, fontsize=13)
    ax_m.axhline(0.0, color="0.4", linewidth=0.8)
    ax_p.axhline(-180.0, color="0.4", linewidth=0.8)
    ax_m.set_ylabel("|L| [dB]")
    ax_p.set_ylabel("arg L [deg]")
    ax_s.set_ylabel("|S| [dB]")
    ax_s.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p, ax_s):
        ax.grid(True, which="both", alpha=0.35)
        ax.legend(fontsize=8, loc="best")
    return save(fig, path)


def design_structure(controller: AnyController) -> str:
    """The structure a design was tuned in (its file's provenance), else its type:
    ``"pid+notch (as ss)"``, ``"pid"``."""
    record = provenance_of(controller)
    realized = structure_text(controller)
    return realized if record is None else f"{record.structure} (as {realized})"


def provenance_table(designs: Sequence[Design]) -> Table | None:
    """Each design's structure and design parameters, for the files that keep them."""
    rows = [[d.label, describe(record)] for d in designs
            if (record := provenance_of(d.controller)) is not None]
    if not rows:
        return None
    return Table(["design", "provenance (the matrices evaluated come from these)"], rows,
                 "Where the designs come from", "ll")


def cost_comparison_table(designs: Sequence[Design]) -> Table:
    rows = []
    for d in designs:
        e = d.evaluation
        rows.append([d.label, design_structure(d.controller), str(d.controller.order), fmt(e.V_nom, 2),
                     fmt(e.V1, 2), fmt(e.V2, 2), fmt(e.V, 2), fmt(e.V_C2, 2),
                     "yes" if e.feasible else f"no ({len(e.violations)} violations)"])
    return Table(["design", "structure", "order", bm.V_NOM, bm.V1, bm.V2,
                  f"V = {bm.BETA_NOM} V_nom + V1 + {bm.BETA_2} V2", bm.V_C2, "feasible"], rows,
                 "Table II: cost and feasibility (C1 = C2)", "llr" + "r" * 5 + "l")


def measures_comparison_table(designs: Sequence[Design], set_name: str) -> Table:
    rows = []
    for name in bm.MEASURE_NAMES:
        cells = [name, bm.MEASURE_UNITS[name]]
        for d in designs:
            table = d.evaluation.measures.get(set_name)
            cells.append("-" if table is None else fmt(table[name]))
        rows.append(cells)
    title = {"nom": "Mnom", "M1": "M1 (worst over the set)", "M2": "M2 (worst over the set)"}
    return Table(["measure", "unit"] + [d.label for d in designs], rows,
                 f"Table I: performance measures, {title[set_name]}", "ll" + "r" * len(designs))


def evaluate_designs(paths: Sequence[Path], controllers: Sequence[AnyController],
                     evaluator: Evaluator | None = None) -> list[Design]:
    """Each controller (C1 = C2) evaluated, its shown runs simulated and its loop analysed."""
    evaluator = evaluator or Evaluator()
    nominal = evaluator.models.nominal
    designs = []
    for label, controller in zip(_labels(paths, controllers), controllers):
        evaluation = evaluator.evaluate(controller)
        runs = simulate_runs(evaluation, {"C1": controller, "C2": controller, "C1=C2": controller},
                             {"C1": label, "C2": label, "C1=C2": label})
        loops = [analyze_loop(nominal, controller, s) for s in LOOP_SLOPES]
        designs.append(Design(label, controller, evaluation, runs, loops))
    return designs


def summary_line(design: Design) -> str:
    """One line of a design's V's and feasibility, e.g. ``"reference PID: V 151.42,
    V_nom 77.68, V1 80.82, V2 79.97, V_C2 104.82, feasible yes"``."""
    e = design.evaluation
    cells = ", ".join(f"{name} {fmt(getattr(e, name), 2)}" for name in (bm.V, bm.V_NOM, bm.V1, bm.V2, bm.V_C2))
    feasible = "yes" if e.feasible else \
        f"no ({len(e.violations)} violation{'s' if len(e.violations) != 1 else ''})"
    record = provenance_of(design.controller)
    tuned = "" if record is None else f" ({record.structure})"
    return f"{design.label}{tuned}: {cells}, feasible {feasible}"


def compare_files(paths: Sequence[str | Path], out_dir: str | Path | None = None,
                  evaluator: Evaluator | None = None) -> Report:
    """Evaluate every controller file (C1 = C2) and write the comparison page."""
    if len(paths) < 2:
        raise InputError("compare needs at least two controller files "
                         "(e.g. studies/reference_pid.json results/c2_best/best_controller.json)")
    paths = [Path(p) for p in paths]
    try:
        controllers = [load(p) for p in paths]
    except ControllerFileError as exc:
        raise InputError(str(exc)) from None
    out = prepare_out_dir(Path(out_dir) if out_dir else Path("results") / "compare")
    designs = evaluate_designs(paths, controllers, evaluator)

    report = Report(out, summary=[summary_line(d) for d in designs])
    files = report.files
    blocks: list[Block] = [
        Paragraph("Designs compared on the Moberg-Öhr-Gunnarsson flexible-manipulator benchmark, "
                  "each with C1 = C2: " + ", ".join(f"{d.label} (`{p}`)" for d, p in zip(designs, paths))
                  + "."),
        Heading("Results"), cost_comparison_table(designs)]
    provenance = provenance_table(designs)
    if provenance is not None:
        blocks.append(provenance)
    blocks += [measures_comparison_table(designs, s) for s in ("nom", "M1", "M2")]
    blocks.append(Heading("Time responses (paper Fig. 8-10)"))
    for key in ("nom", "M1", "M2"):
        name = COMPARE_FIGURES[f"time_{key}"]
        files.append(time_overlay_figure(designs, key, out / name))
        blocks.append(FigureRef(name, f"Tool position and motor torque on {SET_TITLES[key]}"
                                      + ("" if key == "nom" else ", for each design its own")
                                      + "."))
    name = COMPARE_FIGURES["controller_bode"]
    files.append(controller_bode_figure([(d.label, d.controller) for d in designs], out / name))
    multi = any(is_multi_sensor(d.controller) for d in designs)
    inputs = ("per sensor input: motor part C_m, e_m → u; tool-acceleration part C_a, e_a → u"
              if multi else "e → u")
    blocks += [Heading("Controller frequency responses (paper Fig. 15, 16)"),
               FigureRef(name, f"Magnitude and phase of the controllers ({inputs}).")]
    name = COMPARE_FIGURES["loop_gain"]
    files.append(loop_overlay_figure(designs, out / name))
    loops = {d.label: d.loops for d in designs}
    channels = " A two-sensor design's L is the sum L_m + L_a of its channels." if multi else ""
    blocks += [Heading("Loop gain, margins and sensitivity (Mnom, linearized)"),
               FigureRef(name, f"Loop gains at k1_high = {K1_VALUES['high']:g} (solid) and "
                               f"k1_low = {K1_VALUES['low']:g} Nm/rad (dashed).{channels}")]
    if multi:
        name = COMPARE_FIGURES["loop_channels"]
        files.append(channel_figure(
            "Loop gain per sensor channel of Mnom, two-sensor designs: L = L_m + L_a\n"
            "L_m = C_m(z)·z⁻¹·G_qm(z) (motor angle), L_a = C_a(z)·z⁻¹·G_a(z) (tool acceleration)",
            [(d.label, d.loops) for d in designs], K1_VALUES, out / name))
        blocks.append(FigureRef(name, "The loop gain of each sensor channel alone, L_m through "
                                      "the motor angle and L_a through the tool acceleration, "
                                      "beside their sum L, for each two-sensor design."))
    blocks.append(margins_table(loops, {label: label for label in loops}))
    blocks.append(Heading("Controllers"))
    blocks += controllers_blocks([(d.label, d.controller) for d in designs])
    write_pages(report, "Benchmark comparison: " + " vs ".join(d.label for d in designs), blocks)
    return report
