"""The tables of a report: measures, cost, violations, margins, controllers, studies."""

from __future__ import annotations

import json
import math

import optuna

from objectives import benchmark as bm
from objectives.controller import Controller, MultiInputController
from objectives.evaluate import Evaluation
from objectives.linear_analysis import (
    K1_VALUES,
    AnyController,
    LoopAnalysis,
    Margins,
    controller_parts,
    is_multi_sensor,
)
from tuner.export import V_COLUMNS, objective_names, pareto_criteria, pareto_frame
from tuner.records import FEASIBLE, SOURCE
from tuner.report.labels import CHANNELS, axis_label, channel_names, stability_text
from tuner.report.page import Block, Code, Paragraph, Table
from tuner.report.runs import TimeRun, run_cost, scored_runs
from tuner.storage import count_in_state, trials_in_states

__all__ = ["PARETO_ROWS", "SET_COLUMNS", "best_trials_table", "controllers_blocks", "cost_table",
           "fmt", "margins_table", "measures_table", "pareto_table", "shown_models_table",
           "structure_text", "study_table", "violations_table"]


#: The column title of each set in Table I and the shown-models table.
SET_COLUMNS = {"nom": "Mnom", "M1": "worst of M1", "M2": "worst of M2"}


def fmt(value: float | None, digits: int = 3) -> str:
    """A table cell: ``digits`` decimals, ``-`` for None or NaN, ``∞`` for inf."""
    if value is None:
        return "-"
    value = float(value)
    if math.isnan(value):
        return "-"
    if math.isinf(value):
        return "∞" if value > 0 else "-∞"
    return f"{value:.{digits}f}"


def measures_table(evaluation: Evaluation, column_roles: dict[str, str]) -> Table:
    header = ["measure", "unit", "weight γα_i"] + [f"{SET_COLUMNS[s]} ({column_roles[s]})"
                                                   for s in ("nom", "M1", "M2")]
    rows = []
    for name, weight in zip(bm.MEASURE_NAMES, bm.WEIGHTS):
        cells = [name, bm.MEASURE_UNITS[name], f"{weight:g}"]
        for s in ("nom", "M1", "M2"):
            m = evaluation.measures.get(s)
            cells.append("-" if m is None else fmt(m[name]))
        rows.append(cells)
    return Table(header, rows, "Table I: performance measures (worst case over each set)", "llr" + "rrr")


def cost_table(evaluation: Evaluation) -> Table:
    row = [fmt(evaluation.V_nom, 2), fmt(evaluation.V1, 2), fmt(evaluation.V2, 2),
           fmt(evaluation.V, 2), "yes" if evaluation.feasible else
           f"no ({len(evaluation.violations)} violation{'s' if len(evaluation.violations) != 1 else ''})"]
    return Table([bm.V_NOM, bm.V1, bm.V2, f"V = {bm.BETA_NOM} V_nom + {bm.BETA_1:g} V1 + {bm.BETA_2} V2",
                  "feasible"], [row], "Table II: cost and feasibility", "rrrrl")


def violations_table(evaluation: Evaluation) -> Table:
    rows = [[v.constraint, v.model, v.controller, v.case, fmt(v.value, 4), fmt(v.limit, 4),
             fmt(v.amount, 4)] for v in evaluation.violations]
    return Table(["constraint", "model", "controller", "case", "value", "limit", "amount"], rows,
                 "Violated constraints", "llllrrr")


def shown_models_table(evaluation: Evaluation, runs: list[TimeRun]) -> Table:
    rows = []
    for r in runs:
        costs = [run_cost(x) for x in scored_runs(evaluation, r.key)]
        finite = [c for c in costs if math.isfinite(c)]
        spread = "-" if not finite else f"{min(finite):.2f} .. {max(finite):.2f}"
        rows.append([SET_COLUMNS[r.key], r.model.name, r.run.spec.controller,
                     fmt(run_cost(r.run), 2), spread, str(len(costs))])
    return Table(["set", "model shown", "controller", "its run cost", "run costs in the set",
                  "models"], rows, "Models in the time-response figures (the worst run of each set)",
                 "lllrrr")


def _crossings(values, freqs, pattern: str) -> str:
    return ", ".join(pattern.format(v, f) for v, f in zip(values, freqs)) or "none"


def _margin_cells(m: Margins) -> list[str]:
    return [fmt(m.gain, 3), fmt(m.gain_db, 1), fmt(m.gain_hz, 1),
            fmt(m.lower_gain, 3), fmt(m.upper_gain, 3), fmt(m.phase_deg, 1), fmt(m.phase_hz, 1),
            fmt(m.delay_s * 1e3, 3), fmt(m.delay_samples, 2),
            fmt(m.ms, 2), fmt(m.ms_db, 1), fmt(m.ms_hz, 1)]


def _crossing_cells(m: Margins) -> list[str]:
    return [_crossings(m.all_gains, m.all_gain_hz, "{:.3g} at {:.3g} Hz"),
            _crossings(m.all_phases_deg, m.all_phase_hz, "{:.1f}° at {:.3g} Hz")]


def margins_table(loops: dict[str, list[LoopAnalysis]], labels: dict[str, str]) -> Table:
    """The margins of every loop analysed, one row per controller and gear slope.

    A multi-sensor controller's row holds the margins of its total loop gain
    ``L = L_m + L_a`` (the closed loop's); a row per channel follows with the
    margins of that channel's loop gain alone (the other part removed), whose
    closed-loop column is ``-``.
    """
    rows = []
    for role, analyses in loops.items():
        for a in analyses:
            m = a.margins
            slope = f"k1_{a.slope} = {K1_VALUES[a.slope]:g}"
            label = f"{labels[role]}: {channel_names(a)}" if a.channels else labels[role]
            rows.append([label, slope] + _margin_cells(m)
                        + [f"{stability_text(a)} ({a.spectral_radius:.5f})"]
                        + _crossing_cells(m))
            for name, channel in a.channel_margins.items():
                sub, what, _ = CHANNELS[name]
                rows.append([f"{labels[role]}: L_{sub} alone ({what})", slope]
                            + _margin_cells(channel) + ["-"] + _crossing_cells(channel))
    header = ["controller", "gear slope [Nm/rad]", "GM [-]", "GM [dB]", "at [Hz]",
              "GM lower [-]", "GM upper [-]", "PM [deg]",
              "at [Hz]", "delay margin [ms]", "[samples]", "Ms [-]", "Ms [dB]", "at [Hz]",
              "closed loop (spectral radius)", "all gain crossings of -180°", "all phase margins"]
    caption = "Loop margins: Mnom linearized, L = P(z) z^-1 C(z)"
    if any(a.channels for analyses in loops.values() for a in analyses):
        caption += ("; two-sensor: L = L_m + L_a, L_m = C_m(z) z^-1 G_qm(z), "
                    "L_a = C_a(z) z^-1 G_a(z), each channel also alone")
    return Table(header, rows, caption, "ll" + "r" * 12 + "lll")


def structure_text(controller: AnyController) -> str:
    """``"pid"``; a multi-sensor controller with its parts: ``"two_sensor (pid + tf)"``;
    an ``ss_multi`` one with its inputs: ``"ss_multi (motor, tool_acceleration)"``."""
    if not is_multi_sensor(controller):
        return controller.structure
    if isinstance(controller, MultiInputController):
        return f"{controller.structure} ({', '.join(controller.sensors)})"
    parts = " + ".join(part.structure for part in controller_parts(controller).values())
    return f"{controller.structure} ({parts})"


def _tf_code(title: str, controller: Controller, suffix: str = "") -> str:
    num, den = controller.transfer_function()
    return (f"# {title}\nnum{suffix} = [{', '.join(repr(float(v)) for v in num)}]\n"
            f"den{suffix} = [{', '.join(repr(float(v)) for v in den)}]")


def controllers_blocks(controllers: list[tuple[str, AnyController]]) -> list[Block]:
    """The controllers table (structure, order, file) and their transfer functions.

    A multi-sensor controller gets a row for the file and one per part (its
    structure and order), and one transfer function per part, ``num_m``/``den_m``
    (e_m -> u) and ``num_a``/``den_a`` (e_a -> u).
    """
    rows, code = [], []
    for label, c in controllers:
        rows.append([label, c.structure, str(c.order), json.dumps(c.to_dict())])
        if not is_multi_sensor(c):
            code.append(_tf_code(label, c))
            continue
        shared = isinstance(c, MultiInputController)   # its parts: the inputs' columns
        for j, (name, part) in enumerate(controller_parts(c).items()):
            sub, what, unit = CHANNELS[name]
            rows.append([f"{label}: part C_{sub}, e_{sub} → u ({what})", part.structure,
                         str(part.order),
                         f"column {j} of its B, entry {j} of D (A, C shared)" if shared
                         else f'its "{name}" entry'])
            code.append(_tf_code(f"{label}: part C_{sub}(z), e_{sub} = -({what}) -> u [Nm], "
                                 f"gain {unit}", part, f"_{sub}"))
    text = f"As discrete transfer functions in powers of z^-1 (Ts = {bm.SAMPLE_TIME} s):"
    if any(is_multi_sensor(c) for _, c in controllers):
        text = (f"As discrete transfer functions in powers of z^-1 (Ts = {bm.SAMPLE_TIME} s), "
                "a two-sensor controller one per part, u = C_m(e_m) + C_a(e_a):")
    return [Table(["controller", "structure", "order", "controller file"], rows, "Controllers",
                  "llrl"),
            Paragraph(text),
            Code("\n\n".join(code))]


#: Most rows of a Pareto table.
PARETO_ROWS = 25
#: The trial states the study table counts, in its order.
_STATES = (("complete", optuna.trial.TrialState.COMPLETE), ("failed", optuna.trial.TrialState.FAIL),
           ("running", optuna.trial.TrialState.RUNNING), ("pruned", optuna.trial.TrialState.PRUNED),
           ("waiting", optuna.trial.TrialState.WAITING))


def study_table(loaded, studies: dict[str, optuna.Study],
                best: dict[str, optuna.trial.FrozenTrial | None]) -> Table:
    """One row per study: structure, sampler, objectives, trial counts by state,
    the feasible share and the best feasible trial (``loaded``: the study file)."""
    rows = []
    for role, study in studies.items():
        # Counted in the database: most trials were stopped early and are not loaded.
        counts = {label: count_in_state(study, state) for label, state in _STATES}
        complete = trials_in_states(study, (optuna.trial.TrialState.COMPLETE,))
        feasible = sum(t.user_attrs.get(FEASIBLE) is True for t in complete)
        share = f" ({100 * feasible / len(complete):.0f} %)" if complete else ""
        trial = best[role]
        values = "-" if trial is None else ", ".join(
            f"{n} = {v:.4f}" for n, v in zip(objective_names(study), trial.values))
        rows.append([study.study_name, role, loaded.study.structure, loaded.study.sampler_name,
                     ", ".join(objective_names(study)),
                     ", ".join(f"{counts[k]} {k}" for k, _ in _STATES if counts[k] or k != "waiting"),
                     f"{feasible}/{len(complete)}{share}",
                     "none feasible" if trial is None else f"trial {trial.number} "
                     f"({trial.user_attrs.get(SOURCE, '?')}): {values}"])
    return Table(["study", "role", "structure", "sampler", "objectives", "trials", "feasible",
                  "best feasible"], rows, "Study", "llllllrl")


def best_trials_table(studies: dict[str, optuna.Study],
                      best: dict[str, optuna.trial.FrozenTrial | None]) -> Table:
    """The V's each study's best feasible trial stored."""
    rows = []
    for role, study in studies.items():
        trial = best[role]
        if trial is None:
            continue
        rows.append([study.study_name, str(trial.number), str(trial.user_attrs.get(SOURCE, "?"))]
                    + [fmt(trial.user_attrs.get(k), 4) for k in V_COLUMNS])
    return Table(["study", "trial", SOURCE] + list(V_COLUMNS), rows,
                 "Best feasible trials as stored (the evaluation above recomputes them)", "lll"
                 + "r" * len(V_COLUMNS))


def pareto_table(study: optuna.Study) -> Table:
    """The first :data:`PARETO_ROWS` trials of the Pareto set over the export criteria."""
    criteria, _ = pareto_criteria(study)
    frame = pareto_frame(study)
    extra = [c for c in (bm.V_NOM, bm.V1, bm.V2, bm.V) if c not in criteria]
    rows = [[str(int(r["number"])), str(r[SOURCE])] + [fmt(r[c], 4) for c in criteria + extra]
            for _, r in frame.head(PARETO_ROWS).iterrows()]
    more = f" (first {PARETO_ROWS} of {len(frame)})" if len(frame) > PARETO_ROWS else ""
    return Table(["trial", SOURCE] + [axis_label(c) for c in criteria + extra], rows,
                 f"Pareto set of {study.study_name} over {', '.join(map(axis_label, criteria))}"
                 f"{more}", "ll" + "r" * (len(criteria) + len(extra)))
