"""The cost of a trial: the engine of commit f6aff78 against this one, side by side.

Runs copies of ``studies/c2_best.toml`` (seed 1, the same file for both
engines, bounded by wall time only) in alternating pairs: the old engine from
a git worktree of ``f6aff78``, this one from the checkout. Prints, per engine,
the medians over the pairs of

* trials per second (finished trials over the span of their start times),
* simulated run-equivalents per trial (this engine: the trials' own
  ``simulated_runs``; f6aff78: from each stopped trial's "after N of 23 runs"),
* ms per trial outside simulation (one thread: wall time per trial minus the
  simulated run-equivalents times one run's rollout time, each engine's own),
* the best feasible V_C2 after the equal wall time,

and the ratios new / old. ``--jobs 2`` (both cores) is the issue's setting
for trials/s; ms outside simulation is measured with one thread.

    python bench/trial_cost.py [--seconds 60] [--pairs 3] [--jobs 2] [--jobs-only]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import statistics
import subprocess
import sys
import tempfile
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import optuna
from optuna.trial import TrialState

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

from search_progress import dump_toml  # noqa: E402

from tuner.records import FEASIBLE, SIMULATED_RUNS, STOPPED  # noqa: E402

BASELINE = "f6aff78"
STUDY = "c2_best"


@dataclass
class Outcome:
    trials: int
    trials_per_s: float
    runs_per_trial: float
    outside_ms: float
    best: float | None


@contextlib.contextmanager
def baseline_worktree(folder: Path) -> Iterator[Path]:
    """A git worktree of :data:`BASELINE` in ``folder`` (removed afterwards)."""
    path = folder / BASELINE
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(path),
                    BASELINE], check=True)
    try:
        yield path
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)],
                       check=False)


RUN_TIME = """
import statistics, time, tomllib
from objectives.controller import load
from objectives.loop import simulate
from objectives.models import model_sets
from tuner.spaces import get_structure
study = tomllib.loads(open("studies/c2_best.toml").read())
structure = get_structure(study["structure"])
space = structure.validate_space(study["space"])
# The reference PID as a point of c2_best's structure: an order-9 rollout, as its trials'.
controller = structure.controller(
    structure.params_of(load("studies/reference_pid.json"), space), space)
model = model_sets()["nom"][0]
simulate(model.parameter_vector, controller)   # build, load
times = []
for _ in range({repeats}):
    started = time.perf_counter()
    simulate(model.parameter_vector, controller)
    times.append(time.perf_counter() - started)
print(statistics.median(times))
"""


def run_time_s(engine: Path, repeats: int = 21) -> float:
    """One full-length run on Mnom of an order-9 controller of c2_best's structure with
    ``engine``'s compiled rollout (median), in a process of its own."""
    done = subprocess.run([sys.executable, "-c", RUN_TIME.format(repeats=repeats)], cwd=engine,
                          env={**os.environ, "PYTHONPATH": str(engine)}, check=True,
                          capture_output=True, text=True)
    return float(done.stdout.strip())


def simulated_runs(trial: optuna.trial.FrozenTrial) -> float:
    if SIMULATED_RUNS in trial.user_attrs:
        return trial.user_attrs[SIMULATED_RUNS]
    reason = trial.user_attrs.get(STOPPED)   # f6aff78: "stopped after 4 of 23 runs: .."
    found = re.search(r"after (\d+) of (\d+) runs", reason or "")
    return float(found.group(1)) if found else 23.0


def run(engine: Path, label: str, folder: Path, seconds: float, jobs: int,
        run_s: float) -> Outcome:
    source = ROOT / "studies" / f"{STUDY}.toml"
    raw = tomllib.loads(source.read_text())
    raw.update(storage=f"sqlite:///{folder / label}.db", timeout=float(seconds), n_jobs=jobs,
               results=str(folder / label), seed=1)
    for key in ("n_trials", "budget"):
        raw.pop(key, None)
    raw["enqueue"] = [str((source.parent / e).resolve()) for e in raw.get("enqueue", [])]
    path = folder / f"{label}.toml"
    path.write_text(dump_toml(raw))
    env = {**os.environ, "PYTHONPATH": str(engine)}
    subprocess.run([sys.executable, "-m", "tuner", "run", str(path)], cwd=engine, env=env,
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    study = optuna.load_study(study_name=raw["name"], storage=raw["storage"])
    trials = [t for t in study.get_trials(deepcopy=False,
                                          states=(TrialState.COMPLETE, TrialState.PRUNED))
              if t.datetime_start is not None]
    span = (max(t.datetime_complete for t in trials)
            - min(t.datetime_start for t in trials)).total_seconds()
    runs = statistics.fmean(simulated_runs(t) for t in trials)
    feasible = [t.values[0] for t in trials
                if t.state == TrialState.COMPLETE and t.user_attrs.get(FEASIBLE)]
    per_trial_s = span / len(trials)
    return Outcome(len(trials), len(trials) / span, runs,
                   1e3 * (per_trial_s - runs * run_s), min(feasible, default=None))


def medians(rows: list[Outcome]) -> Outcome:
    best = [r.best for r in rows if r.best is not None]
    return Outcome(round(statistics.median(r.trials for r in rows)),
                   statistics.median(r.trials_per_s for r in rows),
                   statistics.median(r.runs_per_trial for r in rows),
                   statistics.median(r.outside_ms for r in rows),
                   statistics.median(best) if best else None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="wall time of each run")
    parser.add_argument("--pairs", type=int, default=3, help="alternating pairs per setting")
    parser.add_argument("--jobs", type=int, default=2, help="threads per evaluation")
    parser.add_argument("--jobs-only", action="store_true",
                        help="measure n_jobs = --jobs alone (skip the one-thread setting)")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    folder = Path(tempfile.mkdtemp(prefix="trial_cost_"))
    with baseline_worktree(folder) as baseline:
        engines = {"f6aff78": baseline, "new": ROOT}
        for name, engine in engines.items():   # each builds its rollout once, not in a timed run
            run(engine, f"{name}-warm-up", folder, 5.0, 1, 0.0)
        run_s = {name: run_time_s(engine) for name, engine in engines.items()}
        print(f"{STUDY}, seed 1, {args.seconds:g} s per run, {args.pairs} alternating pairs "
              f"per setting; one run (54,000 samples, compiled): "
              + ", ".join(f"{name} {t * 1e3:.2f} ms" for name, t in run_s.items()))
        for jobs in [args.jobs] if args.jobs_only else sorted({1, args.jobs}):
            rows: dict[str, list[Outcome]] = {name: [] for name in engines}
            for pair in range(args.pairs):
                names = list(engines) if pair % 2 == 0 else list(reversed(engines))
                for name in names:
                    rows[name].append(run(engines[name], f"{name}-j{jobs}-{pair}", folder,
                                          args.seconds, jobs, run_s[name]))
            old, new = medians(rows["f6aff78"]), medians(rows["new"])
            print(f"\nn_jobs {jobs} (medians of {args.pairs})")
            print(f"{'':<34}{'f6aff78':>12}{'new':>12}{'new/old':>10}")
            for label, a, b, digits in (
                    ("trials", old.trials, new.trials, 0),
                    ("trials per second", old.trials_per_s, new.trials_per_s, 1),
                    ("run-equivalents per trial", old.runs_per_trial, new.runs_per_trial, 2),
                    ("ms per trial outside simulation", old.outside_ms, new.outside_ms, 2),
                    ("best V_C2 after equal wall time", old.best, new.best, 3)):
                ratio = f"{b / a:>10.2f}" if a and b else f"{'-':>10}"
                print(f"{label:<34}{a:>12.{digits}f}{b:>12.{digits}f}{ratio}"
                      if a is not None and b is not None else f"{label:<34}{a!s:>12}{b!s:>12}")
            if jobs == 1:
                print("(ms outside simulation: wall time per trial minus its simulated "
                      "run-equivalents x one run; meaningful with one thread)")


if __name__ == "__main__":
    main()
