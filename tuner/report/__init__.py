"""Paper-style figures and tables for a controller design or a tuning study.

``python -m tuner report CONTROLLER.json [--c1 C1.json] [--out DIR]`` and
``python -m tuner report STUDY.toml [--out DIR]`` write PNG figures, a Markdown
file of tables (``tables.md``) and one HTML page (``index.html``) showing them all.
File names are fixed (:data:`FIGURE_FILES`, :data:`STUDY_FIGURES`): the same input
always writes the same files.

Every frequency response and margin is computed by python-control in
:mod:`objectives.linear_analysis` (benchmark maths; its names are re-exported
here). The package, one concern per module:

* :mod:`~tuner.report.labels`: how channels, sets, criteria and margins are named;
* :mod:`~tuner.report.runs`: the runs shown in time, simulated again;
* :mod:`~tuner.report.figures`: controller figures (time responses, Bode, loop gain, plant);
* :mod:`~tuner.report.study_figures`: optimization history, Pareto set, importances;
* :mod:`~tuner.report.page`: the page model, rendered as Markdown and HTML, and :class:`Report`;
* :mod:`~tuner.report.tables`: the tables;
* :mod:`~tuner.report.reports`: the design and study reports and their entry points.

Figures are drawn with matplotlib's object API (:class:`matplotlib.figure.Figure`,
rendered by Agg; no pyplot, no display, no global state). The HTML page has inline
CSS and references the PNG files beside it by relative path, so the folder can be
copied as is.
"""

from __future__ import annotations

from objectives.linear_analysis import (
                                        CHANNEL_PHASE_FROM,
                                        K1_VALUES,
                                        LOOP_SLOPES,
                                        AnyController,
                                        FrequencyResponse,
                                        LoopAnalysis,
                                        Margins,
                                        analyze_loop,
                                        channel_loop_gains,
                                        controller_parts,
                                        controller_system,
                                        frequency_grid_hz,
                                        frequency_response,
                                        is_multi_sensor,
                                        loop_gain,
                                        margins,
                                        sensitivity,
)
from tuner.report.figures import (
                                        BODE_RANGE_DB,
                                        CHANNEL_COLOR,
                                        CHANNEL_STYLE,
                                        DPI,
                                        SLOPE_STYLE,
                                        WINDOW_SHADES,
                                        channel_figure,
                                        controller_bode_figure,
                                        disturbance_panel,
                                        loop_figure,
                                        margin_label,
                                        plant_figure,
                                        register_channel,
                                        save,
                                        shade_windows,
                                        time_response_figure,
                                        unregister_channel,
)
from tuner.report.labels import (
                                        CHANNELS,
                                        SET_TITLES,
                                        axis_label,
                                        channel_names,
                                        controller_name,
                                        gain_margins_text,
                                        stability_text,
)
from tuner.report.page import (
                                        INDEX,
                                        TABLES,
                                        Block,
                                        Code,
                                        FigureRef,
                                        Heading,
                                        Paragraph,
                                        Report,
                                        Table,
                                        markdown,
                                        prepare_out_dir,
                                        render_html,
                                        write_pages,
)
from tuner.report.reports import (
                                        FIGURE_FILES,
                                        STUDY_FIGURES,
                                        design_report,
                                        optimization_blocks,
                                        report_controller_files,
                                        report_study_file,
                                        study_report,
)
from tuner.report.runs import TimeRun, run_cost, scored_runs, shown_runs, simulate_runs
from tuner.report.study_figures import (
                                        HISTORY_KINDS,
                                        MAX_PAIRS,
                                        best_so_far,
                                        draw_history,
                                        draw_pareto,
                                        history_figure,
                                        history_frame,
                                        importance_figure,
                                        importances,
                                        padded_limits,
                                        pareto_figure,
)
from tuner.report.tables import (
                                        PARETO_ROWS,
                                        SET_COLUMNS,
                                        best_trials_table,
                                        controllers_blocks,
                                        cost_table,
                                        fmt,
                                        margins_table,
                                        measures_table,
                                        pareto_table,
                                        shown_models_table,
                                        structure_text,
                                        study_table,
                                        violations_table,
)

__all__ = ["AnyController", "BODE_RANGE_DB", "Block", "CHANNELS", "CHANNEL_COLOR",
           "CHANNEL_PHASE_FROM", "CHANNEL_STYLE", "Code", "DPI", "FIGURE_FILES", "FigureRef",
           "FrequencyResponse", "HISTORY_KINDS", "Heading", "INDEX", "K1_VALUES", "LOOP_SLOPES",
           "LoopAnalysis", "MAX_PAIRS", "Margins", "PARETO_ROWS", "Paragraph", "Report",
           "SET_COLUMNS", "SET_TITLES", "SLOPE_STYLE", "STUDY_FIGURES", "TABLES", "Table",
           "TimeRun", "WINDOW_SHADES", "analyze_loop", "axis_label", "best_so_far",
           "best_trials_table", "channel_figure", "channel_loop_gains", "channel_names",
           "controller_bode_figure", "controller_name", "controller_parts", "controller_system",
           "controllers_blocks", "cost_table", "design_report", "disturbance_panel",
           "draw_history", "draw_pareto", "fmt", "frequency_grid_hz", "frequency_response",
           "gain_margins_text", "history_figure", "history_frame", "importance_figure",
           "importances", "is_multi_sensor", "loop_figure", "loop_gain", "margin_label", "margins",
           "margins_table", "markdown", "measures_table", "optimization_blocks", "padded_limits",
           "pareto_figure", "pareto_table", "plant_figure", "prepare_out_dir", "register_channel",
           "render_html",
           "report_controller_files", "report_study_file", "run_cost", "save", "scored_runs",
           "sensitivity", "shade_windows", "shown_models_table", "shown_runs", "simulate_runs",
           "stability_text", "structure_text", "study_report", "study_table",
           "time_response_figure", "unregister_channel", "violations_table", "write_pages"]
