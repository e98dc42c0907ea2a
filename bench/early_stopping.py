"""Trials per second with and without early stopping, one study, side by side.

Runs a copy of ``studies/NAME.toml`` (default ``c2_best``) twice, one after the
other with the whole machine each: ``early_stopping = true`` and ``false``,
the same seed and wall time, then prints the trials finished per second, how
many completed and stopped early, and the best feasible objective reached.

    python bench/early_stopping.py [--study c2_best] [--seconds 60]
"""

from __future__ import annotations

import argparse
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


def run(name: str, folder: Path, seconds: float, early_stopping: bool) -> tuple[float, int, int, float | None]:
    source = ROOT / "studies" / f"{name}.toml"
    raw = tomllib.loads(source.read_text())
    label = f"{name}-{'stop' if early_stopping else 'full'}"
    raw.update(storage=f"sqlite:///{folder / label}.db", timeout=float(seconds), refine_top=0,
               early_stopping=early_stopping)
    raw.pop("n_trials", None)
    raw.pop("results", None)   # its results/ next to the copy, in the folder
    raw["enqueue"] = [str((source.parent / e).resolve()) for e in raw.get("enqueue", [])]
    path = folder / f"{label}.toml"
    path.write_text(dump_toml(raw))
    subprocess.run([sys.executable, "-m", "tuner", "run", str(path)], cwd=folder, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    study = optuna.load_study(study_name=raw["name"], storage=raw["storage"])
    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED))
    start = min(t.datetime_start for t in trials)
    end = max(t.datetime_complete for t in trials)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    feasible = [t.values[0] for t in complete if t.user_attrs.get("feasible")]
    rate = len(trials) / max((end - start).total_seconds(), 1e-9)
    return rate, len(complete), len(trials) - len(complete), min(feasible, default=None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default="c2_best")
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    folder = Path(tempfile.mkdtemp(prefix="early_stopping_", dir=ROOT / "results"))
    rows = {flag: run(args.study, folder, args.seconds, flag) for flag in (False, True)}
    print(f"{args.study}, {args.seconds:g} s each, one after the other")
    print(f"{'early stopping':>15}{'trials/s':>10}{'complete':>10}{'stopped':>9}{'best':>10}")
    for flag, (rate, complete, stopped, best) in rows.items():
        shown = "-" if best is None else f"{best:.3f}"
        print(f"{'on' if flag else 'off':>15}{rate:>10.2f}{complete:>10d}{stopped:>9d}{shown:>10}")
    print(f"ratio on/off: {rows[True][0] / rows[False][0]:.2f} x the trials per second "
          f"(studies in {folder})")


if __name__ == "__main__":
    main()
