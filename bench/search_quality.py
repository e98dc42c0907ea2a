"""Search quality as medians over seeds, at a budget of simulated runs.

Runs shipped studies (``studies/NAME.toml``) for several seeds, each bounded
by the same ``budget`` in simulated run-equivalents (27 s of closed loop
each, the unit of the study files' ``budget`` key), so that a result does
not depend on the machine or the hour. Prints, per study and setting, each
seed's best value, the median, best and worst, beside the plain CMA-ES
script (``bench/cmaes_baseline.py``) at the same budget and seeds.

It takes hours in all, so every study x setting x seed is a study of its own
in ``--out`` (an SQLite file, its copied study file and log), and its
result a JSON file there: running the same command again skips the finished
ones and continues an interrupted one (its budget is the study's total).
``--parallel`` runs that many searches side by side, each with
``cores // parallel`` threads.

A ``--set KEY=VALUE`` (repeatable) changes the copied study files, for
instance ``--set restart=start`` against ``--set restart=best``: the
setting becomes part of each row's name and of its folder names.

    python bench/search_quality.py --studies c2_best --seeds 1 2 3 --budget 100000 --parallel 2
    python bench/search_quality.py --studies acc_cascade --seeds 1 2 3 --budget 200000 --set population=96
    python bench/search_quality.py --studies c2_best --seeds 1 2 3 --budget 100000 --table-only

For target both, ``budget`` is the C2 search's, and the C1 search's too unless
the file sets ``c1_budget``; the value is the total V of the pair. Otherwise it
is the study's first objective (V_C2, or V for ``acc_best``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import re
import statistics
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from search_progress import dump_toml  # noqa: E402

STUDIES = ROOT / "studies"
BASELINE = "cmaes_baseline"


@dataclass(frozen=True)
class Cell:
    """One search: a study with a setting, for one seed."""

    study: str
    setting: str          # "" for the study as shipped, else "key=value,key=value"
    seed: int
    budget: float

    @property
    def label(self) -> str:
        setting = self.setting.replace("=", "-").replace(",", "_")
        setting = re.sub(r"[^A-Za-z0-9._-]+", "", setting)   # a file name: no / of a path value
        return f"{self.study}{'.' + setting if setting else ''}.s{self.seed}"


@dataclass
class Outcome:
    """What one search reached (written as ``LABEL.json``)."""

    study: str
    setting: str
    seed: int
    budget: float
    value: float | None          # best feasible objective (total V for target both)
    objective: str
    trials: int
    simulated_runs: float
    best_trial: int | None       # the best trial's number (the C2 search's for target both)
    wall_s: float
    returncode: int


def parse_setting(pairs: list[str]) -> dict[str, object]:
    """``["restart=best", "population=96"]`` as TOML values."""
    setting: dict[str, object] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"search_quality: --set {pair!r}: use KEY=VALUE")
        try:   # a TOML value (0.06, 96, "best"), or a bare word as a string
            setting[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            setting[key] = value
    return setting


def study_file(cell: Cell, setting: dict[str, object], folder: Path, n_jobs: int) -> Path:
    """The shipped study copied for ``cell``: its own storage, results, seed and budget."""
    source = STUDIES / f"{cell.study}.toml"
    raw = tomllib.loads(source.read_text())
    for key in ("timeout", "n_trials"):
        raw.pop(key, None)
    raw.update(setting)
    raw.update(storage=f"sqlite:///{folder / cell.label}.db", results=str(folder / cell.label),
               seed=cell.seed, budget=cell.budget, n_jobs=n_jobs, refine_top=0)
    if "enqueue" in raw:   # relative to the shipped file's folder
        raw["enqueue"] = [str((source.parent / entry).resolve()) for entry in raw["enqueue"]]
    path = folder / f"{cell.label}.toml"
    path.write_text(f"# {source.relative_to(ROOT)} for bench/search_quality.py\n" + dump_toml(raw))
    return path


def read_outcome(cell: Cell, path: Path, wall_s: float, returncode: int) -> Outcome:
    """The best feasible value of a finished search, read from its storage."""
    from tuner.api import load_study
    from tuner.export import read_studies, total_v

    settings = load_study(path).study
    studies = read_studies(settings.storage_url, settings.name, settings.target)
    trials = sum(sum(s.counts.values()) for s in studies.values())
    simulated = sum(s.simulated_runs for s in studies.values())
    bests = {role: s.best for role, s in studies.items()}
    if settings.target == "both":
        c1, c2 = bests.get("C1"), bests.get("C2")
        value = total_v(c1, c2) if c1 is not None and c2 is not None else None
        objective, best = "total V", c2
    else:
        [(role, best)] = bests.items()
        objective = studies[role].objectives[0]
        value = best.values[0] if best is not None else None
    return Outcome(cell.study, cell.setting, cell.seed, cell.budget, value, objective, trials,
                   simulated, best.number if best is not None else None, wall_s, returncode)


def run_cell(cell: Cell, setting: dict[str, object], folder: Path, n_jobs: int) -> Outcome:
    path = study_file(cell, setting, folder, n_jobs)
    started = time.monotonic()
    with (folder / f"{cell.label}.log").open("a") as log:
        done = subprocess.run([sys.executable, "-m", "tuner", "run", str(path)], cwd=folder,
                              env={**os.environ, "PYTHONPATH": str(ROOT)},
                              stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    outcome = read_outcome(cell, path, time.monotonic() - started, done.returncode)
    if done.returncode == 0:
        (folder / f"{cell.label}.json").write_text(json.dumps(asdict(outcome), indent=1) + "\n")
    return outcome


def run_baseline(seed: int, budget: float, folder: Path, n_jobs: int) -> Outcome:
    """The plain CMA-ES script for one seed, at the same budget."""
    label = f"{BASELINE}.s{seed}"
    started = time.monotonic()
    with (folder / f"{label}.log").open("w") as log:
        done = subprocess.run([sys.executable, str(ROOT / "bench" / "cmaes_baseline.py"),
                               "--budget", repr(float(budget)), "--seed", str(seed),
                               "--jobs", str(n_jobs), "--out", str(folder / f"{label}.csv")],
                              stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    import csv

    with (folder / f"{label}.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    feasible = [float(r["V_C2"]) for r in rows if r["feasible"] == "1"]
    outcome = Outcome(BASELINE, "", seed, budget, min(feasible) if feasible else None, "V_C2",
                      len(rows), budget, None, time.monotonic() - started, done.returncode)
    if done.returncode == 0:
        (folder / f"{label}.json").write_text(json.dumps(asdict(outcome), indent=1) + "\n")
    return outcome


def stored(folder: Path, label: str, budget: float) -> Outcome | None:
    path = folder / f"{label}.json"
    if not path.exists():
        return None
    outcome = Outcome(**json.loads(path.read_text()))
    return outcome if outcome.budget == budget else None


def table(outcomes: list[Outcome]) -> list[str]:
    """One row per study and setting: each seed's value, median, best, worst."""
    rows: dict[tuple[str, str], list[Outcome]] = {}
    for outcome in outcomes:
        rows.setdefault((outcome.study, outcome.setting), []).append(outcome)
    lines = ["| study | setting | budget | objective | per seed (seed: value, trials) | median | best | worst |",
             "|---|---|---|---|---|---|---|---|"]
    for (study, setting), group in rows.items():
        group.sort(key=lambda o: o.seed)
        values = [o.value for o in group if o.value is not None]
        seeds = ", ".join(f"{o.seed}: {'-' if o.value is None else f'{o.value:.3f}'} ({o.trials:,})"
                          for o in group)
        stats = (f"{statistics.median(values):.3f} | {min(values):.3f} | {max(values):.3f}"
                 if values else "- | - | -")
        lines.append(f"| {study} | {setting or 'as shipped'} | {group[0].budget:,.0f} | "
                     f"{group[0].objective} | {seeds} | {stats} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--studies", nargs="+", default=["c2_best"], help="names in studies/")
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--budget", type=float, required=True,
                        help="simulated run-equivalents per search (per role for target both)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="change the copied study files (repeatable)")
    parser.add_argument("--parallel", type=int, default=1, help="searches side by side")
    parser.add_argument("--baseline", action="store_true",
                        help="also the plain CMA-ES script for each seed, at the same budget")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "search_quality",
                        help="where each search's study, log and result are kept")
    parser.add_argument("--table-only", action="store_true", help="print the stored results only")
    args = parser.parse_args(argv)
    if args.parallel < 1 or args.budget <= 0:
        parser.error("--parallel and --budget must be positive")
    for name in args.studies:
        if not (STUDIES / f"{name}.toml").exists():
            parser.error(f"--studies: no studies/{name}.toml")
    setting = parse_setting(args.set)
    setting_text = ",".join(args.set)
    args.out.mkdir(parents=True, exist_ok=True)
    n_jobs = max(1, (os.cpu_count() or 1) // args.parallel)

    cells = [Cell(study, setting_text, seed, args.budget) for study in args.studies
             for seed in args.seeds]
    done = {c.label: stored(args.out, c.label, c.budget) for c in cells}
    done_baselines = {s: stored(args.out, f"{BASELINE}.s{s}", args.budget)
                      for s in args.seeds if args.baseline}
    outcomes = [o for o in (*done.values(), *done_baselines.values()) if o is not None]
    todo = [c for c in cells if done[c.label] is None]
    baselines = [s for s, o in done_baselines.items() if o is None]
    if not args.table_only and (todo or baselines):
        print(f"search_quality: {len(todo) + len(baselines)} searches to run, {args.parallel} "
              f"side by side, {n_jobs} thread(s) each; results in {args.out}", flush=True)
        with concurrent.futures.ThreadPoolExecutor(args.parallel) as pool:
            futures = {pool.submit(run_cell, c, setting, args.out, n_jobs): c.label for c in todo}
            futures.update({pool.submit(run_baseline, s, args.budget, args.out, n_jobs):
                            f"{BASELINE}.s{s}" for s in baselines})
            for future in concurrent.futures.as_completed(futures):
                outcome = future.result()
                outcomes.append(outcome)
                value = "-" if outcome.value is None else f"{outcome.value:.4f}"
                print(f"  {futures[future]}: {outcome.objective} {value}, {outcome.trials:,} trials, "
                      f"{outcome.wall_s:.0f} s, exit {outcome.returncode}", flush=True)
    print(f"\n    python bench/search_quality.py {' '.join(sys.argv[1:] if argv is None else argv)}\n")
    print("\n".join(table(outcomes)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
