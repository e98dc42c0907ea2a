"""Trials per second of one study with one worker and with N workers, side by side.

Runs a copy of ``studies/NAME.toml`` (default ``c2_pid``) for the same wall
time, one after the other with the whole machine each: one process with all
cores' threads (``workers = 1``), then ``--workers N`` processes (default:
the cores) with their share of the threads, each on a fresh SQLite file.
Early stopping is off, so that every trial is the same work (a full
evaluation of the 23 runs). Prints the trials finished per second of each
(from the run's own record, worker start-up included) and the ratio.

    python bench/workers.py [--study c2_pid] [--seconds 60] [--workers N]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import optuna

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

from search_progress import dump_toml  # noqa: E402


def trials_per_second(name: str, folder: Path, seconds: float, workers: int) -> tuple[float, int]:
    source = ROOT / "studies" / f"{name}.toml"
    raw = tomllib.loads(source.read_text())
    label = f"{name}-w{workers}"
    raw.update(name=label, storage=f"sqlite:///{folder / label}.db", timeout=float(seconds),
               refine_top=0, workers=workers, early_stopping=False)
    for key in ("n_trials", "results", "n_jobs"):   # threads: the cores, shared out
        raw.pop(key, None)
    raw["enqueue"] = [str((source.parent / e).resolve()) for e in raw.get("enqueue", [])]
    path = folder / f"{label}.toml"
    path.write_text(dump_toml(raw))
    subprocess.run([sys.executable, "-m", "tuner", "run", str(path)], cwd=folder, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})
    study = optuna.load_study(study_name=label, storage=f"sqlite:///{folder / label}.db")
    last = study.user_attrs["last_run"]
    return last["trials"] / last["seconds"], last["trials"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default="c2_pid")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as folder:
        one = trials_per_second(args.study, Path(folder), args.seconds, 1)
        many = trials_per_second(args.study, Path(folder), args.seconds, args.workers)
    print(f"{args.study}, {args.seconds:g} s each, one after the other, {cores} cores")
    print(f"{'workers':>8}  {'threads each':>12}  {'trials':>7}  {'trials/s':>8}")
    print(f"{1:>8}  {cores:>12}  {one[1]:>7,}  {one[0]:8.2f}")
    print(f"{args.workers:>8}  {max(1, cores // args.workers):>12}  {many[1]:>7,}  {many[0]:8.2f}")
    print(f"ratio: {many[0] / one[0]:.2f} x the trials per second")


if __name__ == "__main__":
    main()
