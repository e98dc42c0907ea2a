"""The reports themselves: a design's (controller files) and a study's.

A design report evaluates C1 and C2, draws their figures and tables; a study
report adds its best feasible controller(s) and the optimization figures.
"""

from __future__ import annotations

from pathlib import Path

import optuna

from objectives import benchmark as bm
from objectives.controller import ControllerError, ControllerFileError, from_dict, load
from objectives.evaluate import Evaluator
from objectives.linear_analysis import (
    K1_VALUES,
    LOOP_SLOPES,
    AnyController,
    LoopAnalysis,
    analyze_loop,
    is_multi_sensor,
)
from tuner.errors import InputError
from tuner.export import best_trial, load_studies, pareto_criteria
from tuner.records import CONTROLLER
from tuner.report.figures import (
    channel_figure,
    controller_bode_figure,
    loop_figure,
    plant_figure,
    time_response_figure,
)
from tuner.report.labels import axis_label, controller_name
from tuner.report.page import (
    TABLES,
    Block,
    FigureRef,
    Heading,
    Paragraph,
    Report,
    Table,
    prepare_out_dir,
    write_pages,
)
from tuner.report.runs import simulate_runs
from tuner.report.study_figures import history_figure, importance_figure, importances, pareto_figure
from tuner.report.tables import (
    best_trials_table,
    controllers_blocks,
    cost_table,
    fmt,
    margins_table,
    measures_table,
    pareto_table,
    shown_models_table,
    study_table,
    violations_table,
)
from tuner.study import load_study_file

__all__ = ["FIGURE_FILES", "STUDY_FIGURES", "design_report", "optimization_blocks",
           "report_controller_files", "report_study_file", "study_report"]


#: Every file name a report can write, by figure.
FIGURE_FILES = {
    "time_nom": "time_nom.png", "time_M1": "time_m1.png", "time_M2": "time_m2.png",
    "controller_bode": "controller_bode.png",
    "loop_gain": "loop_gain.png", "loop_gain_C1": "loop_gain_c1.png",
    "loop_gain_C2": "loop_gain_c2.png",
    # Two-sensor controllers only: the loop gain of each sensor channel.
    "loop_channels": "loop_channels.png", "loop_channels_C1": "loop_channels_c1.png",
    "loop_channels_C2": "loop_channels_c2.png",
    "plant": "plant.png",
}


def design_report(out_dir: Path, c2: AnyController, c1: AnyController | None,
                  names: dict[str, str], comparisons: list[tuple[str, AnyController]] = (),
                  report: Report | None = None,
                  evaluator: Evaluator | None = None) -> tuple[Report, list[Block]]:
    """Evaluate the design (C1, C2) and draw its figures; return the report and page blocks.

    ``names`` maps ``"C1"`` and ``"C2"`` to display names. ``comparisons`` are
    extra controllers overlaid in the controller Bode plot only.
    """
    report = report or Report(out_dir)
    same = c1 is None or c1.key() == c2.key()
    c1 = c2 if c1 is None else c1
    evaluator = evaluator or Evaluator()
    models = evaluator.models   # the plant's: the benchmark's unless a plant file says
    evaluation = evaluator.evaluate(c2, None if same else c1)
    report.evaluation = evaluation
    controllers = {"C1": c1, "C2": c2, "C1=C2": c2}
    if same:
        labels = {"C1=C2": f"C1 = C2 = {names['C2']}", "C2": f"C2 = {names['C2']}",
                  "C1": f"C1 = {names['C2']}"}
        roles = {"C1=C2": c2}
    else:
        labels = {"C1": f"C1 = {names['C1']}", "C2": f"C2 = {names['C2']}", "C1=C2": "C1 = C2"}
        roles = {"C1": c1, "C2": c2}
    blocks: list[Block] = []
    files = report.files

    # Tables first: they are what the figures illustrate.
    column_roles = {"nom": "C1" if not same else "C1=C2", "M1": "C2", "M2": "C2"}
    blocks += [Heading("Results"), measures_table(evaluation, column_roles), cost_table(evaluation)]
    if not evaluation.feasible:
        blocks.append(violations_table(evaluation))
    if any(m is None for m in evaluation.measures.values()):
        blocks.append(Paragraph("A dash marks a set with a diverged run: it has no measures, "
                                "and its V is undefined."))

    runs = simulate_runs(evaluation, controllers, labels)
    blocks += [Heading("Time responses (paper Fig. 8-10)"), shown_models_table(evaluation, runs)]
    for r in runs:
        name = FIGURE_FILES[f"time_{r.key}"]
        files.append(time_response_figure(r, out_dir / name))
        what = "Mnom" if r.key == "nom" else f"{r.model.name}, the worst run of {r.key}"
        blocks.append(FigureRef(name, f"Tool position, motor torque and disturbances for {what} "
                                      f"with {labels[r.run.spec.controller]}. Windows W1..W8 shaded, "
                                      "e_i (peak to peak, dotted) and Ts_i (dashed) marked."))

    bode_items = [(labels[role] if not same else names["C2"], c) for role, c in roles.items()]
    bode_items += list(comparisons)
    name = FIGURE_FILES["controller_bode"]
    files.append(controller_bode_figure(bode_items, out_dir / name))
    inputs = ("per sensor input: the motor part C_m, e_m → u, and the tool-acceleration part "
              "C_a, e_a → u" if any(is_multi_sensor(c) for _, c in bode_items) else "e → u")
    blocks += [Heading("Controller frequency response (paper Fig. 15, 16)"),
               FigureRef(name, "Magnitude and phase of " + ", ".join(l for l, _ in bode_items)
                         + f" ({inputs}).")]

    loops: dict[str, list[LoopAnalysis]] = {}
    blocks.append(Heading("Loop gain, margins and sensitivity (Mnom, linearized)"))
    for role, controller in roles.items():
        analyses = [analyze_loop(models.nominal, controller, s) for s in LOOP_SLOPES]
        loops[role] = analyses
        for a in analyses:
            report.margins[(role, a.slope)] = a.margins
        name = FIGURE_FILES["loop_gain" if same else f"loop_gain_{role}"]
        what = "L = L_m + L_a" if is_multi_sensor(controller) else "L = P(z)·z⁻¹·C(z)"
        files.append(loop_figure(f"Loop gain {what} of Mnom with {labels[role]}", analyses,
                                 K1_VALUES, out_dir / name))
        blocks.append(FigureRef(name, f"Loop gain with {labels[role]}: the plant linearized at "
                                      "k1_low and k1_high, zero-order hold, the 0.5 ms measurement "
                                      "delay; gain and phase margins marked (python-control "
                                      "stability_margins), and the sensitivity S = 1/(1+L)."))
        if is_multi_sensor(controller):
            name = FIGURE_FILES["loop_channels" if same else f"loop_channels_{role}"]
            files.append(channel_figure(
                f"Loop gain per sensor channel of Mnom with {labels[role]}: L = L_m + L_a, "
                "broken at the plant input\nL_m = C_m(z)·z⁻¹·G_qm(z) (motor angle), "
                "L_a = C_a(z)·z⁻¹·G_a(z) (tool acceleration)",
                [(labels[role], analyses)], K1_VALUES, out_dir / name))
            blocks.append(FigureRef(name, f"The loop gain of each sensor channel of {labels[role]} "
                                          "alone beside their sum L (whose margins are above): "
                                          "L_m through the motor angle, L_a through the tool "
                                          "acceleration (G_a: the plant's linearized acceleration "
                                          "output), each behind the one-sample delay."))
    blocks += [margins_table(loops, {role: role.replace("=", " = ") for role in roles}),
               Paragraph("Margins of the linearized loop at one gear slope; the benchmark's "
                         f"robustness runs use gain x{bm.ROBUST_GAIN:g} and Td = "
                         f"{bm.ROBUST_DELAY_SAMPLES * bm.SAMPLE_TIME * 1e3:g} ms, i.e. "
                         f"{(bm.ROBUST_DELAY_SAMPLES - bm.DELAY_SAMPLES) * bm.SAMPLE_TIME * 1e3:g} ms "
                         "beyond the loop's own delay. GM is the gain margin closest to 1 "
                         "(python-control's pick); GM lower is the largest gain factor below 1 "
                         "and GM upper the smallest above 1 at which a -180° crossing reaches -1: "
                         "the linear loop is stable between them (a loop with a lower margin is "
                         "conditionally stable: it goes unstable when its gain drops); the delay margin is the least extra delay that puts a "
                         "gain crossover at -180°.")]

    sets = models.models
    highlight = {r.key: r.model.name for r in runs}
    name = FIGURE_FILES["plant"]
    files.append(plant_figure(models.nominal, {"M1": sets["M1"], "M2": sets["M2"]}, highlight,
                                      out_dir / name))
    blocks += [Heading("Plant frequency responses (paper Fig. 11-13)"),
               FigureRef(name, "Motor torque to motor acceleration of the linearized plant: Mnom in "
                               "its stiff and least stiff gear region, and every model of M1 and M2 "
                               "in the stiff region; the models shown in the time responses drawn "
                               "thick.")]
    blocks.append(Heading("Controllers"))
    blocks += controllers_blocks([(labels[role], c) for role, c in roles.items()])
    return report, blocks


def report_controller_files(c2_path: str | Path, c1_path: str | Path | None = None,
                            out_dir: str | Path | None = None,
                            evaluator: Evaluator | None = None) -> Report:
    """Report of a design given as controller files (``c1_path`` defaults to C2).

    The default folder is ``results/<C2 file stem>/report``.
    """
    try:
        c2 = load(c2_path)
        c1 = load(c1_path) if c1_path else None
    except ControllerFileError as exc:
        raise InputError(str(exc)) from None
    out = prepare_out_dir(Path(out_dir) if out_dir else Path("results") / Path(c2_path).stem / "report")
    names = {"C2": controller_name(c2, Path(c2_path).name)}
    names["C1"] = controller_name(c1, Path(c1_path).name) if c1 is not None else names["C2"]
    report, blocks = design_report(out, c2, c1, names, evaluator=evaluator)
    source = f"`{c2_path}`" + (f" (C2) and `{c1_path}` (C1)" if c1_path else " (C1 = C2)")
    head: list[Block] = [Paragraph(f"Report of the controller file{'s' if c1_path else ''} {source} "
                                   "on the Moberg-Öhr-Gunnarsson flexible-manipulator benchmark."),
                         Paragraph(f"The tables as Markdown: `{TABLES}`.", html_only=True)]
    title = f"Benchmark report: {names['C2']}" if c1 is None else \
        f"Benchmark report: C1 = {names['C1']}, C2 = {names['C2']}"
    write_pages(report, title, head + blocks)
    return report


def report_study_file(study_path: str | Path, out_dir: str | Path | None = None,
                      evaluator: Evaluator | None = None) -> Report:
    """Report of a study: its best feasible controller(s) and the study figures.

    The default folder is ``results/<name>/report``.
    """
    return study_report(Path(study_path), out_dir, evaluator)


#: Study figure files per role; the suffix is "" for one study, "_c1"/"_c2" for target both.
STUDY_FIGURES = ("history{}.png", "pareto{}.png", "importance{}.png")


def _suffix(role: str, n_studies: int) -> str:
    return "" if n_studies == 1 else f"_{role.lower()}"


def optimization_blocks(studies: dict[str, optuna.Study], out: Path, report: Report) -> list[Block]:
    """History, Pareto and importance figures (and tables) of every study."""
    blocks: list[Block] = [Heading("Optimization")]
    for role, study in studies.items():
        suffix = _suffix(role, len(studies))
        history, pareto, importance = (name.format(suffix) for name in STUDY_FIGURES)
        if len(studies) > 1:
            blocks.append(Heading(f"Study {study.study_name} (role {role})", 3))
        report.files.append(history_figure(
            study, f"Optimization history of {study.study_name}", out / history))
        blocks.append(FigureRef(history, "The objective of every trial against trial number "
                                "and against time: complete trials at their value, trials stopped "
                                "early at their lower bound (the value they were proven above), "
                                "diverged ones at the top edge; the line is the best feasible value "
                                "so far. Points off the scale are drawn at its top edge."))
        written = pareto_figure(study, f"Pareto set of {study.study_name}",
                                              out / pareto)
        criteria, _ = pareto_criteria(study)
        if written is None:
            reason = "a single criterion: the Pareto set is the best trial" if len(criteria) < 2 \
                else "no feasible trial yet"
            report.notes.append(f"{study.study_name}: no Pareto figure ({reason})")
            blocks.append(Paragraph(f"No Pareto figure for {study.study_name}: {reason}."))
        else:
            report.files.append(written)
            blocks.append(FigureRef(pareto, "Every feasible trial and the Pareto set over "
                                    + ", ".join(map(axis_label, criteria))
                                    + " (all minimized)."))
            blocks.append(pareto_table(study))
        values, problem = importances(study)
        if problem is not None:
            report.notes.append(f"{study.study_name}: {problem}")
            blocks.append(Paragraph(f"Parameter importances of {study.study_name}: {problem}."))
        else:
            report.files.append(importance_figure(
                values, f"Parameter importances of {study.study_name} (feasible trials)",
                out / importance))
            blocks.append(FigureRef(importance, "Optuna's parameter importances (PED-ANOVA: how much "
                                    "each parameter matters for reaching the best 10 % of the "
                                    "feasible complete trials), per objective."))
            first = next(iter(values.values()))
            params = sorted({p for v in values.values() for p in v},
                            key=lambda p: (-first.get(p, 0.0), p))
            blocks.append(Table(["parameter"] + [f"importance for {o}" for o in values],
                                [[p] + [fmt(v.get(p), 3) for v in values.values()] for p in params],
                                "Parameter importances"))
    return blocks


def study_report(path: Path, out_dir: str | Path | None,
                 evaluator: Evaluator | None = None) -> Report:
    loaded = load_study_file(path)
    settings = loaded.study
    evaluator = evaluator or Evaluator(models=loaded.models)
    try:
        studies = load_studies(settings.storage_url, settings.name, settings.target)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    best = {role: best_trial(study) for role, study in studies.items()}
    controllers = {}
    for role, trial in best.items():
        if trial is None:
            continue
        try:
            controllers[role] = from_dict(trial.user_attrs.get(CONTROLLER))
        except ControllerError as exc:
            raise InputError(f"{path}: trial {trial.number} of study "
                             f"{studies[role].study_name!r} holds no usable controller: {exc}") from None
    out = prepare_out_dir(Path(out_dir) if out_dir else settings.results_dir / "report")
    report = Report(out)

    blocks: list[Block] = [
        Paragraph(f"Report of the study file `{path}` (target {settings.target}, storage "
                  f"`{settings.storage_url}`): its best feasible controller"
                  f"{'s' if len(studies) > 1 else ''} on the benchmark, then the optimization."),
        Paragraph("The tables as Markdown: `tables.md`.", html_only=True),
        study_table(loaded, studies, best)]
    if len(controllers) == len(studies):
        names = {role: f"trial {best[role].number} of {studies[role].study_name}"
                 for role in controllers}
        if settings.target == "both":
            c1, c2 = controllers["C1"], controllers["C2"]
        else:
            (role, c2), = controllers.items()
            c1 = None
            names = {"C1": names[role], "C2": names[role]}
            if role == "C1":
                blocks.append(Paragraph("Target c1 tunes C1 on Mnom only; the M1 and M2 columns "
                                        "show the same controller used as C2."))
        reported = {c2.key()} | ({c1.key()} if c1 is not None else set())
        comparisons = [(f"start: {entry}", c) for entry, c in loaded.enqueued
                       if c.key() not in reported]
        report, design = design_report(out, c2, c1, names, comparisons, report, evaluator)
        blocks.append(best_trials_table(studies, best))
        blocks += design
    else:
        missing = ", ".join(studies[r].study_name for r in studies if r not in controllers)
        note = f"no feasible trial yet in {missing}: no controller figures"
        report.notes.append(note)
        blocks.append(Paragraph(f"No controller report: {note}."))
    blocks += optimization_blocks(studies, out, report)
    title = f"Study report: {settings.name}"
    write_pages(report, title, blocks)
    return report
