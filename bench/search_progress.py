"""Best feasible objective against wall time: every shipped study and a plain CMA-ES.

Runs each study of ``studies/*.toml`` (a copy of it: its own storage in a
fresh folder under ``results/``, ``timeout`` = the given minutes per search,
no trial limit, no refinement) and the plain-CMA-ES baseline
``bench/cmaes_baseline.py`` for the same wall time, then prints one row per
search: the best feasible objective reached by each checkpoint and the
trials finished by then. By default the searches run one after another, each
with the whole machine; ``--parallel P`` runs P at a time with
``cores // P`` threads each.

    python bench/search_progress.py [--minutes 3] [--checkpoints 1 2 3]
        [--studies quick c2_pid baseline] [--parallel 1] [--jobs N]

The objective is the study's role's: V_C2 = V1 + 0.3 V2 for target c2 (and
the baseline), V_nom for c1, and for target both the total
V = 0.6 V_nom(C1) + V_C2(C2) of its two searches, which run one after the
other (``timeout`` is per search, so a ``both`` study takes twice the time).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from objectives.benchmark import BETA_NOM  # noqa: E402
from tuner.records import FEASIBLE  # noqa: E402

STUDIES = ROOT / "studies"
BASELINE = "baseline"
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)


# --- A TOML writer for study files ----------------------------------------------------

def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a valid TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} to a study file")


def _toml_key(key: str) -> str:
    bare = key and all(c.isalnum() and c.isascii() or c in "_-" for c in key)
    return key if bare else json.dumps(key)


def dump_toml(data: dict[str, Any]) -> str:
    """TOML text of a study file: top-level values, then one table per dict value."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for name, table in data.items():
        if isinstance(table, dict):
            lines += ["", f"[{_toml_key(name)}]"]
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
    text = "\n".join(lines) + "\n"
    if tomllib.loads(text) != data:  # the writer covers what study files hold; check it
        raise ValueError(f"study file does not survive writing as TOML: {data}")
    return text


# --- The searches ---------------------------------------------------------------------

@dataclass
class Search:
    """One search to run: a copied study file or the baseline."""

    name: str                      # the Optuna study name
    target: str
    structure: str
    sampler: str
    command: list[str]
    log: Path
    storage: str | None = None     # Optuna storage URL (studies)
    csv: Path | None = None        # evaluations (baseline)
    returncode: int | None = None
    wall_s: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    label: str = ""                # the row's name, e.g. c2_pid-tpe


def study_search(spec: str, folder: Path, minutes: float, n_jobs: int) -> Search:
    """Copy ``studies/NAME.toml`` into ``folder`` for a timed run and describe it.

    ``spec`` is ``NAME`` or ``NAME:SAMPLER`` (the study with another sampler;
    a CMA-ES-only ``sigma0`` is then dropped).
    """
    from tuner.study import Study

    name, _, sampler = spec.partition(":")
    source = STUDIES / f"{name}.toml"
    raw = tomllib.loads(source.read_text())
    copy = dict(raw)
    if sampler:
        copy["sampler"] = sampler
        copy.pop("sigma0", None)
    label = name + (f"-{sampler}" if sampler else "")
    copy["storage"] = f"sqlite:///{folder / label}.db"
    copy.pop("results", None)   # its results/ next to the copy, in the folder
    copy["timeout"] = float(minutes * 60)
    copy.pop("n_trials", None)
    copy["refine_top"] = 0
    copy["n_jobs"] = n_jobs
    if "enqueue" in copy:  # relative to the original file's folder
        copy["enqueue"] = [str((source.parent / entry).resolve()) for entry in copy["enqueue"]]
    path = folder / f"{label}.toml"
    path.write_text(f"# {source.relative_to(ROOT)} for bench/search_progress.py\n" + dump_toml(copy))
    return Search(name=raw["name"], target=raw.get("target", "c2"),
                  structure=raw.get("structure", "pid"),
                  sampler=Study.model_validate(copy).sampler_name,
                  command=[sys.executable, "-m", "tuner", "run", str(path)],
                  log=folder / f"{label}.log", storage=copy["storage"], label=label)


def baseline_search(folder: Path, minutes: float, n_jobs: int) -> Search:
    out = folder / f"{BASELINE}.csv"
    return Search(name=BASELINE, target="c2", structure="pid", sampler="cma(plain)",
                  command=[sys.executable, str(ROOT / "bench" / "cmaes_baseline.py"),
                           "--seconds", repr(float(minutes * 60)), "--jobs", str(n_jobs),
                           "--out", str(out)],
                  log=folder / f"{BASELINE}.log", csv=out)


def run_all(searches: list[Search], parallel: int) -> None:
    """Run the searches, ``parallel`` at a time, in order."""
    waiting = list(searches)
    running: list[tuple[Search, subprocess.Popen, Any, float]] = []
    while waiting or running:
        while waiting and len(running) < parallel:
            search = waiting.pop(0)
            handle = search.log.open("w")
            print(f"  running {search.label or search.name} (log {search.log.name})", flush=True)
            # In the search's folder, so its results/<name>/run.log lands there,
            # not in the project's results/ (every path in the copy is absolute).
            process = subprocess.Popen(search.command, cwd=search.log.parent, stdin=subprocess.DEVNULL,
                                       stdout=handle, stderr=subprocess.STDOUT)
            running.append((search, process, handle, time.monotonic()))
        time.sleep(0.5)
        for entry in list(running):
            search, process, handle, started = entry
            if process.poll() is not None:
                search.returncode = process.returncode
                search.wall_s = time.monotonic() - started
                handle.close()
                running.remove(entry)


# --- Reading the results ----------------------------------------------------------------

@dataclass
class Point:
    """What one search had reached by one checkpoint."""

    best: float | None = None      # best feasible objective
    v: float | None = None         # V (C1 = C2) of that trial, target c2
    finished: int = 0              # COMPLETE + PRUNED
    completed: int = 0             # COMPLETE


def _role_points(storage: str, study_name: str, key: str, checkpoints: list[float]) -> list[Point]:
    study = optuna.load_study(study_name=study_name, storage=storage)
    trials = study.get_trials(deepcopy=False)
    starts = [t.datetime_start for t in trials if t.datetime_start is not None]
    if not starts:
        return [Point() for _ in checkpoints]
    origin = min(starts)
    done = [((t.datetime_complete - origin).total_seconds(), t) for t in trials
            if t.state in FINISHED and t.datetime_complete is not None]
    points = []
    for minutes in checkpoints:
        within = [t for s, t in done if s <= minutes * 60]
        feasible = [t for t in within if t.state == TrialState.COMPLETE
                    and t.user_attrs.get(FEASIBLE) and t.user_attrs.get(key) is not None]
        best = min(feasible, key=lambda t: t.user_attrs[key], default=None)
        points.append(Point(best=None if best is None else best.user_attrs[key],
                            v=None if best is None else best.user_attrs.get("V"),
                            finished=len(within),
                            completed=sum(t.state == TrialState.COMPLETE for t in within)))
    return points


def study_points(search: Search, checkpoints: list[float]) -> list[Point]:
    if search.target == "c1":
        return _role_points(search.storage, search.name, "V_nom", checkpoints)
    if search.target == "c2":
        return _role_points(search.storage, search.name, "V_C2", checkpoints)
    c1 = _role_points(search.storage, f"{search.name}.c1", "V_nom", checkpoints)
    c2 = _role_points(search.storage, f"{search.name}.c2", "V_C2", checkpoints)
    points = []
    for p1, p2 in zip(c1, c2):
        total = None if p1.best is None or p2.best is None else BETA_NOM * p1.best + p2.best
        points.append(Point(best=total, finished=p1.finished + p2.finished,
                            completed=p1.completed + p2.completed))
    return points


def baseline_points(search: Search, checkpoints: list[float]) -> list[Point]:
    with search.csv.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    points = []
    for minutes in checkpoints:
        within = [r for r in rows if float(r["elapsed_s"]) <= minutes * 60]
        feasible = [r for r in within if r["feasible"] in ("1", "True", "true") and r["V_C2"]]
        best = min(feasible, key=lambda r: float(r["V_C2"]), default=None)
        points.append(Point(best=None if best is None else float(best["V_C2"]),
                            v=None if best is None or not best["V"] else float(best["V"]),
                            finished=len(within), completed=len(within)))
    return points


def points_of(search: Search, checkpoints: list[float]) -> list[Point] | str:
    """The search's checkpoints, or why there are none."""
    try:
        if search.csv is not None:
            return baseline_points(search, checkpoints)
        return study_points(search, checkpoints)
    except Exception as exc:  # a run that failed before storing anything
        return f"no results ({type(exc).__name__}: {exc}); see {search.log}"


# --- The table -----------------------------------------------------------------------------

def _cell(point: Point) -> str:
    best = "-" if point.best is None else f"{point.best:.3f}"
    return f"{best} ({point.finished}/{point.completed})"


def table(searches: list[Search], checkpoints: list[float]) -> list[str]:
    rows = []
    for search in searches:
        points = points_of(search, checkpoints)
        if isinstance(points, str):
            cells = [points]
            v = ""
        else:
            cells = [_cell(p) for p in points]
            last = points[-1]
            v = f"{last.v:.3f}" if search.target == "c2" and last.v is not None else "-"
        if search.returncode not in (0, None):
            v += f"  (exit {search.returncode}, see {search.log.name})"
        rows.append((search.label or search.name, search.target, search.structure, search.sampler, cells, v))
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in
              enumerate(("study", "target", "structure", "sampler"))]
    cell_width = max([len(f"at {c:g} min") for c in checkpoints]
                     + [len(c) for r in rows for c in r[4] if not c.startswith("no results")])
    head = "  ".join(h.ljust(w) for h, w in zip(("study", "target", "structure", "sampler"), widths))
    head += "".join(f"  {f'at {c:g} min':>{cell_width}}" for c in checkpoints) + "  V (C1 = C2)"
    lines = [head, "-" * len(head)]
    for name, target, structure, sampler, cells, v in rows:
        line = "  ".join(x.ljust(w) for x, w in zip((name, target, structure, sampler), widths))
        line += "".join(f"  {c:>{cell_width}}" for c in cells)
        lines.append(f"{line}  {v:>12}".rstrip())
    return lines


def main(argv: list[str] | None = None) -> int:
    shipped = sorted(p.stem for p in STUDIES.glob("*.toml"))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=3.0, help="wall time per search (default 3)")
    parser.add_argument("--checkpoints", type=float, nargs="+",
                        help="minutes, each <= --minutes (default: a third, two thirds, all)")
    parser.add_argument("--studies", nargs="+", metavar="NAME", default=shipped + [BASELINE],
                        help=f"studies/NAME.toml, NAME:SAMPLER (that study with another sampler) "
                             f"or {BASELINE} (default: all of them and {BASELINE})")
    parser.add_argument("--parallel", type=int, default=1,
                        help="searches at the same time (default 1, one after another)")
    parser.add_argument("--jobs", type=int, help="threads per evaluation (default: cores // parallel)")
    args = parser.parse_args(argv)
    if args.minutes <= 0:
        parser.error("--minutes must be positive")
    checkpoints = args.checkpoints or [args.minutes / 3, 2 * args.minutes / 3, args.minutes]
    if any(c <= 0 or c > args.minutes for c in checkpoints):
        parser.error(f"--checkpoints must be in (0, --minutes = {args.minutes:g}]")
    checkpoints = sorted(checkpoints)
    unknown = [s for s in args.studies if s != BASELINE and s.partition(":")[0] not in shipped]
    if unknown:
        parser.error(f"unknown study {unknown[0]!r} (use {', '.join(shipped)} or {BASELINE})")
    if args.parallel < 1 or (args.jobs is not None and args.jobs < 1):
        parser.error("--parallel and --jobs must be at least 1")
    cores = os.cpu_count() or 1
    n_jobs = args.jobs or max(1, cores // args.parallel)

    folder = Path(tempfile.mkdtemp(prefix="search_progress_", dir=ROOT / "results"))
    searches = [baseline_search(folder, args.minutes, n_jobs) if name == BASELINE
                else study_search(name, folder, args.minutes, n_jobs) for name in args.studies]
    started = datetime.datetime.now()
    load_start = os.getloadavg()[0]
    print(f"{len(searches)} searches of {args.minutes:g} min each ('both': two), "
          f"{args.parallel} at a time, in {folder}", flush=True)
    run_all(searches, args.parallel)
    load_end = os.getloadavg()[0]

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    print()
    print(f"{started:%Y-%m-%d %H:%M}, {cores} cores (load {load_start:.1f} at start, "
          f"{load_end:.1f} at end), {args.minutes:g} min per search, parallel {args.parallel}, "
          f"n_jobs {n_jobs}")
    print("cells: best feasible objective by then (trials finished = complete + stopped early / "
          "complete); objective: c2 V_C2 = V1 + 0.3 V2, c1 V_nom, both V = 0.6 V_nom(C1) + "
          "V_C2(C2)")
    print("clock: from each search's first trial; for 'both', C1 and C2 each at t on their own "
          "clock (C2 starts after C1), trials summed; V (C1 = C2): of the best c2 design at the "
          "last checkpoint")
    for line in table(searches, checkpoints):
        print(line)
    print(f"(studies, logs and the baseline's CSV in {folder})")
    return 0 if all(s.returncode == 0 for s in searches) else 1


if __name__ == "__main__":
    sys.exit(main())
