"""The check of a plant before tuning (``python -m tuner plant``): its table and figure.

The modes and responses come from :mod:`objectives.plant_analysis`; this module
lays them out: one table (plain text and ``plant.md``) with a row per gear slope
and mode, the nominal model's natural frequency, damped frequency and damping
beside each set's range, and ``plant.png``, the Bode magnitudes of motor torque
-> motor angle and -> tool position at the low and high gear slopes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FixedLocator, FormatStrFormatter

from objectives import benchmark as bm
from objectives.linear_analysis import frequency_grid_hz
from objectives.models import Model
from objectives.plant import Slope
from objectives.plant_analysis import (
    OUTPUT_UNITS,
    SLOPES,
    Mode,
    ModeSpread,
    frequency_responses,
    modes,
    spread,
)
from tuner.report.figures import save
from tuner.report.page import FigureRef, Paragraph, Table, markdown, prepare_out_dir

__all__ = ["FIGURE_SLOPES", "PLANT_FIGURE", "PLANT_TABLE", "PlantCheck", "PlantReport",
           "check_plant", "mode_table", "plant_figure", "text_table", "write_plant_report"]

PLANT_FIGURE = "plant.png"
PLANT_TABLE = "plant.md"
#: The gear slopes of the figure: the least and the most stiff segment.
FIGURE_SLOPES: tuple[Slope, ...] = ("low", "high")
#: The figure's frequency range [Hz]: below the lowest antiresonance of the
#: benchmark's M2 (about 2 Hz) to above its highest resonance (about 80 Hz).
F_MIN_HZ, F_MAX_HZ = 1.0, 200.0
_TICKS_HZ = (1, 2, 5, 10, 20, 50, 100, 200)
_LABEL_BOX = dict(boxstyle="round,pad=0.12", facecolor="white", edgecolor="none", alpha=0.8)
_MODE_LABEL = {"resonance": "res", "antiresonance": "anti"}
_OUTPUT_TITLE = {"motor_angle": "motor torque → motor angle",
                 "tool_position": "motor torque → tool position"}


@dataclass(frozen=True)
class PlantCheck:
    """The modes of a plant's nominal model and their ranges over its model sets.

    ``spreads[set_name]`` holds :func:`objectives.plant_analysis.spread` of
    the set's models, every slope in turn; ``notes`` say where the sets came from.
    """

    name: str
    nominal: Model
    nominal_modes: tuple[Mode, ...]
    sets: Mapping[str, tuple[Model, ...]]
    spreads: Mapping[str, tuple[ModeSpread, ...]]
    notes: tuple[str, ...] = field(default=())


def check_plant(name: str, nominal: Model, sets: Mapping[str, Sequence[Model]],
                notes: Sequence[str] = ()) -> PlantCheck:
    """The modes of ``nominal`` and their spread over each of ``sets`` at every slope."""
    nominal_modes = tuple(m for slope in SLOPES for m in modes(nominal.parameter_vector, slope))
    spreads = {set_name: tuple(s for slope in SLOPES for s in spread(
                   (m.parameter_vector for m in models), slope,
                   [m for m in nominal_modes if m.slope == slope]))
               for set_name, models in sets.items()}
    return PlantCheck(name, nominal, nominal_modes, {k: tuple(v) for k, v in sets.items()},
                      spreads, tuple(notes))


def _range(low: float, high: float, digits: int) -> str:
    return f"{low:.{digits}f}..{high:.{digits}f}"


def _partial(spread: ModeSpread, models: int) -> str:
    """`` (9/10)`` when some of the set's ``models`` lack the mode (overdamped), else ``""``."""
    return f" ({spread.models}/{models})" if spread.models < models else ""


def mode_table(check: PlantCheck) -> Table:
    """A row per slope and mode: nominal f_n, f_d, zeta and each set's f_n and zeta range."""
    set_names = list(check.spreads)
    header = (["slope", "mode", "f_n [Hz]", "f_d [Hz]"] + [f"{s} f_n [Hz]" for s in set_names]
              + ["zeta"] + [f"{s} zeta" for s in set_names])
    rows = []
    for mode in check.nominal_modes:
        found = {s: next((r for r in check.spreads[s] if (r.kind, r.slope, r.index)
                          == (mode.kind, mode.slope, mode.index)), None) for s in set_names}
        rows.append([mode.slope, f"{_MODE_LABEL[mode.kind]} {mode.index}",
                     f"{mode.natural_hz:.2f}", f"{mode.damped_hz:.2f}"]
                    + [_range(*r.natural_hz, 2) + _partial(r, len(check.sets[s])) if r else "-"
                       for s, r in found.items()]
                    + [f"{mode.damping:.3f}"]
                    + [_range(*r.damping, 3) + _partial(r, len(check.sets[s])) if r else "-"
                       for s, r in found.items()])
    return Table(header, rows, caption=f"Modes of {check.name}, linearized at each gear slope",
                 align="ll" + "r" * (len(header) - 2))


def _legend_lines(check: PlantCheck) -> list[str]:
    """What the table's columns mean, and where the sets came from."""
    lines = ["res: resonance (complex eigenvalue pair of A); anti: antiresonance (complex zero "
             "of motor torque -> motor angle).",
             "f_n = |lambda|/2pi, natural frequency; f_d = Im(lambda)/2pi = f_n sqrt(1 - zeta^2), "
             "damped frequency (BENCHMARK.md's check values); zeta = -Re(lambda)/|lambda|."]
    if check.spreads:
        lines.append("Set columns: min..max over the set's models, the i-th mode of each.")
    return lines + list(check.notes)


def text_table(table: Table) -> str:
    """``table`` as aligned plain text (a header rule, columns two spaces apart)."""
    cells = [list(table.header)] + [list(row) for row in table.rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(table.header))]
    align = table.alignment()

    def line(row: list[str]) -> str:
        return "  ".join(c.ljust(w) if a == "l" else c.rjust(w)
                         for c, w, a in zip(row, widths, align)).rstrip()

    return "\n".join([line(cells[0]), "-" * len(line(cells[0]))] + [line(r) for r in cells[1:]])


def _at(f_hz: np.ndarray, values: np.ndarray, at_hz: float) -> float:
    """``values`` interpolated in log frequency at ``at_hz``."""
    return float(np.interp(math.log10(at_hz), np.log10(f_hz), values))


def plant_figure(check: PlantCheck, path: Path) -> Path:
    """Bode magnitudes of the nominal model and of every set model at the low and high slope.

    Rows: torque -> motor angle (resonances ▼ and antiresonances ▲ of the
    nominal model marked) and torque -> tool position (resonances marked);
    columns: the gear slopes of :data:`FIGURE_SLOPES`.
    """
    f = frequency_grid_hz(F_MIN_HZ, F_MAX_HZ, points=1500)
    others = [m for models in check.sets.values() for m in models]
    fig = Figure(figsize=(12, 8.5), layout="constrained")
    axes = fig.subplots(2, len(FIGURE_SLOPES), sharex=True, sharey="row", squeeze=False)
    fig.suptitle(f"Plant {check.name}: linearized frequency responses", fontsize=13)
    for column, slope in enumerate(FIGURE_SLOPES):
        nominal = frequency_responses(check.nominal.parameter_vector, slope, f)
        models = [frequency_responses(m.parameter_vector, slope, f) for m in others]
        k1 = check.nominal.parameter_vector[bm.PARAMETER_NAMES.index(f"k1_{slope}")]
        for row, output in enumerate(OUTPUT_UNITS):
            ax = axes[row, column]
            for i, responses in enumerate(models):
                ax.semilogx(f, responses[output].magnitude_db, color="0.6", linewidth=0.6,
                            zorder=1, label=f"{', '.join(check.sets)} ({len(others)} models)"
                            if i == 0 else None)
            ax.semilogx(f, nominal[output].magnitude_db, color="C0", linewidth=1.8, zorder=3,
                        label=f"nominal ({check.name})")
            for mode in check.nominal_modes:
                if mode.slope != slope or (mode.kind == "antiresonance" and row == 1):
                    continue
                resonance = mode.kind == "resonance"
                level = _at(f, nominal[output].magnitude_db, mode.natural_hz)
                ax.plot(mode.natural_hz, level, "v" if resonance else "^", zorder=4,
                        color="C3" if resonance else "C2", markersize=7,
                        label=None if mode.index > 1 else
                        (f"{mode.kind} f_n [Hz] (nominal)"))
                ax.annotate(f"{mode.natural_hz:.1f}", (mode.natural_hz, level),
                            textcoords="offset points", xytext=(0, 9 if resonance else -9),
                            ha="center", va="bottom" if resonance else "top", fontsize=8,
                            color="C3" if resonance else "C2", bbox=_LABEL_BOX, zorder=5)
            ax.set_title(f"{_OUTPUT_TITLE[output]}, k1_{slope} = {k1:g} Nm/rad", fontsize=11)
            ax.grid(True, which="both", alpha=0.35)
            if column == 0:
                ax.set_ylabel(f"magnitude [dB re 1 {OUTPUT_UNITS[output]}/Nm]")
            if row == 1:
                ax.set_xlabel("frequency [Hz]")
    axes[0, 0].legend(fontsize=8.5, loc="lower left", framealpha=0.95)   # empty there
    axes[0, 0].set_xlim(f[0], f[-1])
    axes[0, 0].xaxis.set_major_locator(FixedLocator(_TICKS_HZ))
    axes[0, 0].xaxis.set_major_formatter(FormatStrFormatter("%g"))
    return save(fig, path)


@dataclass
class PlantReport:
    """What :func:`write_plant_report` wrote: the printed table and the files."""

    text: str
    files: list[Path] = field(default_factory=list)


def write_plant_report(check: PlantCheck, out_dir: Path) -> PlantReport:
    """Write ``plant.md`` and ``plant.png`` of ``check`` to ``out_dir`` (created).

    Raises
    ------
    tuner.errors.InputError
        If ``out_dir`` cannot be written.
    """
    out_dir = prepare_out_dir(Path(out_dir))
    table = mode_table(check)
    legend = _legend_lines(check)
    figure = plant_figure(check, out_dir / PLANT_FIGURE)
    page = out_dir / PLANT_TABLE
    page.write_text(markdown(f"Plant check: {check.name}",
                             [table, *(Paragraph(line) for line in legend),
                              FigureRef(PLANT_FIGURE, "Bode magnitudes at the low and high "
                                        "gear slopes", html_only=False)]))
    text = "\n".join([table.caption, "", text_table(table), "", *legend])
    return PlantReport(text, [page, figure])
