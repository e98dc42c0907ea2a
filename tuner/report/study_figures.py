"""Study figures: optimization history, Pareto set, parameter importances."""

from __future__ import annotations

import itertools
import json
import math
import warnings
from pathlib import Path

import numpy as np
import optuna
import pandas as pd
import sqlalchemy
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from tuner.export import objective_names, pareto_criteria, pareto_frame, trials_frame
from tuner.records import DIVERGED_VALUE, FEASIBLE, SOURCE, STOPPED
from tuner.report.figures import save
from tuner.report.labels import axis_label
from tuner.storage import storage_backend

__all__ = ["HISTORY_KINDS", "MAX_PAIRS", "best_so_far", "draw_history", "draw_pareto",
           "history_figure", "history_frame", "importance_figure", "importances",
           "padded_limits", "pareto_figure"]


#: Most criterion pairs drawn in the Pareto figure.
MAX_PAIRS = 6


def _elapsed_s(frame: pd.DataFrame) -> np.ndarray:
    """Completion time of each trial [s] since the first trial started."""
    start = pd.to_datetime(frame["datetime_start"])
    done = start + pd.to_timedelta(frame["duration_s"], unit="s")
    return (done - start.min()).dt.total_seconds().to_numpy(dtype=float)


#: The kinds of trial in :func:`history_frame`.
HISTORY_KINDS = ("complete", "stopped", "diverged")


def _finished_trials(study: optuna.Study) -> pd.DataFrame:
    """Every COMPLETE and PRUNED trial's ``number``, ``state``, ``datetime_start``,
    ``duration_s``, last intermediate value ``bound`` (NaN without one) and ``stopped``
    reason ("" without one).

    On an RDB storage one query of Optuna's tables (loading 17,000 stopped trials
    as Optuna's trials took 30 s); elsewhere through Optuna.
    """
    from optuna.storages import RDBStorage
    from optuna.storages._rdb import models

    states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    backend = storage_backend(study._storage)
    rows = []
    if isinstance(backend, RDBStorage):
        trials = models.TrialModel.__table__.c
        steps = models.TrialIntermediateValueModel.__table__.c
        attrs = models.TrialUserAttributeModel.__table__.c
        query = (sqlalchemy.select(trials.number, trials.state, trials.datetime_start,
                                   trials.datetime_complete, steps.step, steps.intermediate_value,
                                   steps.intermediate_value_type, attrs.value_json)
                 .select_from(models.TrialModel.__table__)
                 .outerjoin(models.TrialIntermediateValueModel.__table__,
                            steps.trial_id == trials.trial_id)
                 .outerjoin(models.TrialUserAttributeModel.__table__,
                            sqlalchemy.and_(attrs.trial_id == trials.trial_id, attrs.key == STOPPED))
                 .where(trials.study_id == study._study_id, trials.state.in_(states)))
        to_value = models.TrialIntermediateValueModel.stored_repr_to_intermediate_value
        with backend.engine.connect() as connection:
            for number, state, start, done, step, value, kind, stopped in connection.execute(query):
                rows.append((number, getattr(state, "name", state), start, done,
                             -1 if step is None else step,
                             math.nan if step is None else to_value(value, kind),
                             "" if stopped is None else json.loads(stopped)))
    else:
        for t in study.get_trials(deepcopy=False, states=states):
            step = max(t.intermediate_values, default=None)
            rows.append((t.number, t.state.name, t.datetime_start, t.datetime_complete,
                         -1 if step is None else step,
                         math.nan if step is None else t.intermediate_values[step],
                         str(t.user_attrs.get(STOPPED, ""))))
    frame = pd.DataFrame(rows, columns=["number", "state", "datetime_start", "datetime_complete",
                                        "step", "bound", STOPPED])
    # A trial's last intermediate value is its bound (one row per trial).
    frame = frame.sort_values(["number", "step"], kind="stable").drop_duplicates("number", keep="last")
    frame["duration_s"] = (pd.to_datetime(frame["datetime_complete"])
                           - pd.to_datetime(frame["datetime_start"])).dt.total_seconds()
    return frame.drop(columns=["datetime_complete", "step"]).reset_index(drop=True)


def history_frame(study: optuna.Study) -> pd.DataFrame:
    """Every finished trial of a study (complete and pruned), by trial number.

    Columns: ``number``, ``kind`` (one of :data:`HISTORY_KINDS`), ``elapsed_s``
    (completion since the first trial started), ``feasible``, ``enqueued`` and one
    ``value_<objective>`` per objective. A complete trial has its values; a trial
    stopped early its lower bound (its last intermediate value, as the search
    stores it) as the first objective's value, NaN elsewhere; a diverged trial
    (no V) NaN.
    """
    names = objective_names(study)
    values = [f"value_{name}" for name in names]
    frame = _finished_trials(study)
    complete = trials_frame(study)
    complete = complete[["number"] + values].assign(**{
        FEASIBLE: complete[FEASIBLE].astype(bool),
        "enqueued": complete[SOURCE].astype(str).str.startswith("enqueued")})
    frame = frame.merge(complete, on="number", how="left")
    pruned = (frame["state"] == "PRUNED").to_numpy()
    diverged = frame[STOPPED].astype(str).str.startswith("diverged").to_numpy()
    frame["kind"] = np.where(~pruned, "complete", np.where(diverged, "diverged", "stopped"))
    frame.loc[pruned, values[0]] = frame.loc[pruned, "bound"]
    frame[FEASIBLE] = frame[FEASIBLE].fillna(False).astype(bool)
    frame["enqueued"] = frame["enqueued"].fillna(False).astype(bool)
    frame["elapsed_s"] = _elapsed_s(frame) if len(frame) else np.zeros(0)
    return frame[["number", "kind", "elapsed_s", FEASIBLE, "enqueued"] + values]


def _value_range(values: np.ndarray, feasible: np.ndarray) -> tuple[float, float]:
    """The y-range of a history panel: from the lowest value up to the highest feasible one
    (or, with fewer than two distinct feasible values, the highest value of a run that did
    not diverge), padded."""
    usable = np.isfinite(values) & (np.abs(values) < DIVERGED_VALUE)
    if not usable.any():
        return 0.0, 1.0
    low = float(values[usable].min())
    pool = values[usable & feasible]
    high = float(pool.max()) if pool.size else low
    if high - low <= 1e-9 * max(abs(high), 1.0):
        high = float(values[usable].max())
    span = high - low
    pad = 0.06 * span if span > 1e-9 * max(abs(high), 1.0) else max(abs(high) * 0.02, 1.0)
    return low - pad, high + pad


def best_so_far(values: np.ndarray, feasible: np.ndarray, sign: float) -> np.ndarray:
    """The best feasible value up to each position (``sign`` -1 for a maximized
    objective), NaN before the first feasible one."""
    ranked = np.where(feasible & np.isfinite(values), sign * values, np.inf)
    best = sign * np.minimum.accumulate(ranked) if ranked.size else ranked
    return np.where(np.isfinite(best), best, np.nan)


def history_figure(study: optuna.Study, title: str, path: Path) -> Path:
    """Write :func:`draw_history`'s figure to ``path``."""
    return save(draw_history(study, title), path)


def draw_history(study: optuna.Study, title: str) -> Figure:
    """Each objective against trial number and against time, over every trial.

    Complete trials at their values (feasible, infeasible), trials stopped early
    at their lower bound, diverged ones (no V) at the top edge; the line is the
    best feasible value so far, drawn to the last trial.
    """
    frame = history_frame(study)
    names = objective_names(study)
    kind = frame["kind"].to_numpy()
    complete, stopped, diverged = (kind == k for k in HISTORY_KINDS)
    feasible = frame[FEASIBLE].to_numpy(dtype=bool) & complete
    enqueued = frame["enqueued"].to_numpy(dtype=bool)
    elapsed = frame["elapsed_s"].to_numpy(dtype=float)
    minutes = elapsed.size and np.nanmax(elapsed) > 180
    time_axis = elapsed / 60 if minutes else elapsed
    time_label = "time since the first trial started [min]" if minutes else \
        "time since the first trial started [s]"
    signs = [1.0 if d == optuna.study.StudyDirection.MINIMIZE else -1.0 for d in study.directions]
    # Many points: smaller and lighter markers, so the line and the best stay readable.
    dense = len(frame) > 2000

    fig = Figure(figsize=(12, 2.2 + 2.9 * len(names)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(names), 2, squeeze=False, sharey="row"))
    fig.suptitle(f"{title}: {complete.sum():,} complete, {stopped.sum():,} stopped early"
                 + (f", {diverged.sum():,} diverged" if diverged.any() else ""), fontsize=13)
    for row, (name, sign) in enumerate(zip(names, signs)):
        values = frame[f"value_{name}"].to_numpy(dtype=float)
        low, high = _value_range(np.where(complete, values, np.nan), feasible)
        best = best_so_far(values, feasible, sign)
        for col, (x, xlabel) in enumerate(((frame["number"].to_numpy(dtype=float), "trial number"),
                                           (time_axis, time_label))):
            ax = axes[row, col]
            shown = np.clip(values, low, high)
            off = ~np.isfinite(values) | (values > high) | (values < low)
            bounds = stopped & np.isfinite(values)
            if bounds.any():
                ax.scatter(x[bounds & ~off], values[bounds & ~off], s=4 if dense else 10,
                           marker=".", color="C1", alpha=0.35 if dense else 0.6, linewidths=0,
                           label="stopped early (lower bound)", zorder=1)
                if (bounds & off).any():
                    ax.scatter(x[bounds & off], shown[bounds & off], s=10, marker="^", color="C1",
                               alpha=0.35, linewidths=0, label="stopped early, bound off scale",
                               zorder=1, clip_on=False)
            ax.scatter(x[feasible], values[feasible], s=16, color="C0", alpha=0.8,
                       label="feasible trial", zorder=3)
            infeasible = complete & ~feasible
            if infeasible.any():
                ax.scatter(x[infeasible & ~off], values[infeasible & ~off], s=18,
                           marker="x", color="0.45", linewidths=1.0, label="infeasible trial",
                           zorder=2)
                if (infeasible & off).any():
                    ax.scatter(x[infeasible & off],
                               np.where(np.isfinite(shown[infeasible & off]),
                                        shown[infeasible & off], high), s=22,
                               marker="^", color="0.45", label="infeasible, off scale", zorder=2,
                               clip_on=False)
            if diverged.any():
                ax.scatter(x[diverged], np.full(diverged.sum(), high), s=22, marker="v",
                           color="C3", label="diverged (no V), at the top edge", zorder=2,
                           clip_on=False)
            if enqueued.any():
                ax.scatter(x[enqueued], shown[enqueued], s=120, marker="*", facecolors="none",
                           edgecolors="black", linewidths=1.0, label="enqueued start", zorder=5)
            order = np.argsort(x, kind="stable")
            if np.isfinite(best).any():
                # The running best over trial numbers; against time, over completion order.
                line = best if col == 0 else best_so_far(values[order], feasible[order], sign)
                ends = np.append(x[order], np.nanmax(x)) if col else np.append(x, np.nanmax(x))
                ax.step(ends, np.append(line, line[-1]), where="post", color="C3", linewidth=2.0,
                        label="best feasible so far", zorder=4)
            ax.set_ylim(low, high)
            ax.ticklabel_format(axis="y", useOffset=False)
            ax.set_xlabel(xlabel)
            ax.grid(True, alpha=0.4)
            if col == 0:
                ax.xaxis.set_major_locator(MaxNLocator(integer=True))
                ax.set_ylabel(axis_label(name))
                legend = ax.legend(fontsize=8.5, loc="upper right")
                for handle in legend.legend_handles:   # the small dense dots, legible
                    if hasattr(handle, "set_sizes"):
                        handle.set_sizes([max(handle.get_sizes()[0], 30.0)])
                        handle.set_alpha(1.0)
    return fig


def pareto_figure(study: optuna.Study, title: str, path: Path) -> Path | None:
    """Write :func:`draw_pareto`'s figure to ``path``; None (nothing written) without one."""
    fig = draw_pareto(study, title)
    return None if fig is None else save(fig, path)


def draw_pareto(study: optuna.Study, title: str) -> Figure | None:
    """Feasible trials and the Pareto set over the export criteria, pairwise, every
    point inside the axes (:func:`padded_limits`).

    Returns None when there is a single criterion or no feasible trial.
    """
    criteria, _ = pareto_criteria(study)
    frame = trials_frame(study)
    feasible = frame[frame[FEASIBLE] & frame[criteria].notna().all(axis=1)]
    if len(criteria) < 2 or feasible.empty:
        return None
    pareto = pareto_frame(study)
    pairs = list(itertools.combinations(criteria, 2))[:MAX_PAIRS]
    columns = min(len(pairs), 3)
    rows = math.ceil(len(pairs) / columns)
    fig = Figure(figsize=(4.6 * columns + 1.0, 4.4 * rows + 0.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, columns, squeeze=False).ravel())
    fig.suptitle(title, fontsize=13)
    for ax, (x, y) in zip(axes, pairs):
        ax.scatter(feasible[x], feasible[y], s=14, color="C0", alpha=0.45,
                   label=f"feasible trials ({len(feasible)})")
        ax.scatter(pareto[x], pareto[y], s=40, color="C3", edgecolors="black", linewidths=0.6,
                   label=f"Pareto set ({len(pareto)})", zorder=3)
        if len(criteria) == 2 and len(pareto) > 1:
            front = pareto.sort_values(x)
            ax.step(front[x], front[y], where="post", color="C3", linewidth=1.2, zorder=2)
        ax.set_xlabel(axis_label(x))
        ax.set_ylabel(axis_label(y))
        ax.grid(True, alpha=0.4)
        ax.legend(fontsize=8.5, loc="best")
        ax.set_xlim(*padded_limits(np.concatenate([feasible[x], pareto[x]]).astype(float)))
        ax.set_ylim(*padded_limits(np.concatenate([feasible[y], pareto[y]]).astype(float)))
    for ax in axes[len(pairs):]:
        ax.set_visible(False)
    return fig


def padded_limits(values: np.ndarray, pad: float = 0.06) -> tuple[float, float]:
    """Axis limits that hold every finite value with a margin of ``pad`` of their
    span on each side (markers at the extremes stay whole)."""
    finite = values[np.isfinite(values)]
    if not finite.size:
        return 0.0, 1.0
    low, high = float(finite.min()), float(finite.max())
    margin = pad * (high - low) if high > low else max(abs(high) * 0.02, 1e-3)
    return low - margin, high + margin


def importances(study: optuna.Study) -> tuple[dict[str, dict[str, float]], str | None]:
    """Optuna's parameter importances per objective over the FEASIBLE complete trials.

    Returns ``(importances, None)``, or ``({}, reason)`` when Optuna cannot
    compute them (too few trials, a single parameter value, ...).
    """
    trials = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
              if t.user_attrs.get(FEASIBLE) is True and t.values
              and all(math.isfinite(v) for v in t.values)]
    if len(trials) < 2:
        return {}, (f"Optuna cannot compute parameter importances from {len(trials)} feasible "
                    "complete trial" + ("" if len(trials) == 1 else "s") + " (it needs at least 2)")
    result = {}
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Optuna warns whenever a target is given
            copy = optuna.create_study(directions=study.directions)
            copy.add_trials(trials)
            for i, (name, direction) in enumerate(zip(objective_names(study), study.directions)):
                # PED-ANOVA (Optuna's default evaluator; deterministic, no extra packages)
                # assumes lower is better.
                sign = 1.0 if direction == optuna.study.StudyDirection.MINIMIZE else -1.0
                result[name] = optuna.importance.get_param_importances(
                    copy, evaluator=optuna.importance.PedAnovaImportanceEvaluator(),
                    target=lambda t, i=i, sign=sign: sign * t.values[i])
    except Exception as exc:  # Optuna's own checks: say why on the page
        problem = " ".join(str(exc).split()) or type(exc).__name__
        return {}, f"Optuna could not compute parameter importances: {problem}"
    finally:
        optuna.logging.set_verbosity(verbosity)
    if not any(result.values()):
        return {}, "Optuna returned no parameter importances (no parameter varies)"
    return result, None


def importance_figure(values: dict[str, dict[str, float]], title: str, path: Path) -> Path:
    """Horizontal bars: importance of each parameter, one group per objective."""
    params = sorted({p for v in values.values() for p in v},
                    key=lambda p: -max(v.get(p, 0.0) for v in values.values()))
    fig = Figure(figsize=(9, 1.6 + 0.45 * len(params) * max(1, len(values)) ** 0.5),
                 layout="constrained")
    ax = fig.subplots()
    height = 0.8 / len(values)
    positions = np.arange(len(params))
    for i, (objective, importance) in enumerate(values.items()):
        bars = [importance.get(p, 0.0) for p in params]
        offset = (i - (len(values) - 1) / 2) * height
        ax.barh(positions + offset, bars, height=height * 0.95, color=f"C{i}",
                label=f"objective {axis_label(objective)}")
        for y, value in zip(positions + offset, bars):
            ax.text(value + 0.01, y, f"{value:.2f}", va="center", fontsize=9)
    ax.set_yticks(positions, params)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.12)
    ax.set_xlabel("importance (Optuna PED-ANOVA, normalized to sum 1) [-]")
    ax.set_title(title, fontsize=12)
    ax.grid(True, axis="x", alpha=0.4)
    ax.legend(fontsize=9, loc="lower right")
    return save(fig, path)
