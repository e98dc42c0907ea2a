"""Search quality at equal simulation work: the engine of commit f6aff78 against this one.

For each seed, runs ``studies/c2_best.toml`` with f6aff78's engine (a git
worktree) for ``--trials`` trials, counts the run-equivalents it simulated
(a trial stopped "after N of 23 runs" simulated N, any other 23), then runs
this engine with exactly that ``budget``. Both runs use one thread (the
trajectories do not depend on it) and may run side by side; wall time plays
no part. Prints each seed's best feasible V_C2 and trials, and the medians.

    python bench/equal_budget.py [--trials 5000] [--seeds 1 2 3] [--parallel 2]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import statistics
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import optuna
from optuna.trial import TrialState

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

from search_progress import dump_toml  # noqa: E402
from trial_cost import baseline_worktree, simulated_runs  # noqa: E402


def search(engine: Path, label: str, folder: Path, seed: int, limit: dict) -> tuple[int, float, float | None]:
    """(trials, run-equivalents simulated, best feasible V_C2) of one c2_best search."""
    source = ROOT / "studies" / "c2_best.toml"
    raw = tomllib.loads(source.read_text())
    for key in ("timeout", "budget", "n_trials"):
        raw.pop(key, None)
    raw.update(storage=f"sqlite:///{folder / label}.db", seed=seed, n_jobs=1,
               results=str(folder / label), **limit)
    raw["enqueue"] = [str((source.parent / e).resolve()) for e in raw.get("enqueue", [])]
    path = folder / f"{label}.toml"
    path.write_text(dump_toml(raw))
    subprocess.run([sys.executable, "-m", "tuner", "run", str(path)], cwd=engine,
                   env={**os.environ, "PYTHONPATH": str(engine)}, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    study = optuna.load_study(study_name=raw["name"], storage=raw["storage"])
    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED))
    feasible = [t.values[0] for t in trials
                if t.state == TrialState.COMPLETE and t.user_attrs.get("feasible")]
    return len(trials), sum(simulated_runs(t) for t in trials), min(feasible, default=None)


def pair(baseline: Path, folder: Path, seed: int, trials: int) -> tuple:
    old = search(baseline, f"old-{seed}", folder, seed, {"n_trials": trials})
    new = search(ROOT, f"new-{seed}", folder, seed, {"budget": old[1]})
    return seed, old, new


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=5000, help="f6aff78's trials per seed")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--parallel", type=int, default=2, help="seeds at once")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    folder = Path(tempfile.mkdtemp(prefix="equal_budget_"))
    with baseline_worktree(folder) as baseline, \
            concurrent.futures.ThreadPoolExecutor(args.parallel) as pool:
        rows = list(pool.map(lambda s: pair(baseline, folder, s, args.trials), args.seeds))
    print(f"c2_best, f6aff78 for {args.trials:,} trials per seed, this engine with the same "
          "simulated run-equivalents as its budget (one thread each)")
    print(f"{'seed':<6}{'budget':>10}{'f6aff78 trials':>16}{'best V_C2':>11}"
          f"{'new trials':>12}{'best V_C2':>11}")
    for seed, old, new in rows:
        print(f"{seed:<6}{old[1]:>10,.0f}{old[0]:>16,}{old[2]:>11.3f}{new[0]:>12,}{new[2]:>11.3f}")
    medians = [statistics.median(r[i][2] for r in rows) for i in (1, 2)]
    print(f"{'median':<6}{'':>10}{'':>16}{medians[0]:>11.3f}{'':>12}{medians[1]:>11.3f}")


if __name__ == "__main__":
    main()
