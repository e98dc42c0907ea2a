"""Trials per second of one study with one worker and with N workers, side by side.

Runs a copy of ``studies/NAME.toml`` (default ``c2_pid``) for the same wall
time: one process with all cores' threads (``workers = 1``), then
``--workers N`` processes (default: the cores) with their share of the
threads, each on a fresh SQLite file; ``--repeats`` such pairs, one after
the other, so that the machine's load changes hit both alike. Early stopping
is off, so that every trial is the same work (a full evaluation of the 23
runs). Prints the trials finished per second of each (from the run's own
record, worker start-up included), their medians and the ratio of medians.

Then what bounds that ratio, evaluations per second of the reference PID
without Optuna or a storage (``--evaluation-seconds`` each): one process with
one thread, one with all cores' threads, and one single-thread process per
core at the same moment.

    python bench/workers.py [--study c2_pid] [--seconds 30] [--repeats 3] [--workers N]
                            [--evaluation-seconds 10]
"""

from __future__ import annotations

import argparse
import os
import statistics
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


_EVALUATIONS = """
import sys, time
from objectives.controller import load
from objectives.evaluate import Evaluator
controller = load(sys.argv[1])
evaluator = Evaluator(n_jobs=int(sys.argv[2]))
evaluator.evaluate_role(controller, "C2")   # compiled library loaded, pool started
start, count = time.monotonic(), 0
while time.monotonic() - start < float(sys.argv[3]):
    evaluator.evaluate_role(controller, "C2")
    count += 1
print(count / (time.monotonic() - start))
"""


def evaluations_per_second(threads: int, processes: int, seconds: float) -> list[float]:
    """Each of ``processes`` processes started together: evaluations per second."""
    command = [sys.executable, "-c", _EVALUATIONS, str(ROOT / "studies" / "reference_pid.json"),
               str(threads), str(seconds)]
    running = [subprocess.Popen(command, stdout=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
               for _ in range(processes)]
    return [float(p.communicate()[0]) for p in running]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default="c2_pid")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--evaluation-seconds", type=float, default=10.0)
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    cores = os.cpu_count() or 1
    one, many = [], []
    print(f"{args.study}, {args.seconds:g} s each, {args.repeats} pairs one after the other, "
          f"{cores} cores")
    print(f"{'pair':>4}  {'workers':>7}  {'threads each':>12}  {'trials':>7}  {'trials/s':>8}")
    for pair in range(1, args.repeats + 1):
        with tempfile.TemporaryDirectory() as folder:
            for workers, runs in ((1, one), (args.workers, many)):
                rate, trials = trials_per_second(args.study, Path(folder), args.seconds, workers)
                runs.append(rate)
                print(f"{pair:>4}  {workers:>7}  {max(1, cores // workers):>12}  {trials:>7,}  "
                      f"{rate:8.2f}", flush=True)
    print(f"median trials/s: {statistics.median(one):.2f} with 1 worker, "
          f"{statistics.median(many):.2f} with {args.workers}")
    print(f"ratio: {statistics.median(many) / statistics.median(one):.2f} x the trials per second "
          f"(pairs: {', '.join(f'{m / o:.2f}' for o, m in zip(one, many))})")
    seconds = args.evaluation_seconds
    single = evaluations_per_second(1, 1, seconds)[0]
    threaded = evaluations_per_second(cores, 1, seconds)[0]
    together = evaluations_per_second(1, cores, seconds)
    print(f"evaluations/s of the reference PID, {seconds:g} s each: 1 process x 1 thread "
          f"{single:.2f}; 1 process x {cores} threads {threaded:.2f} ({threaded / single:.2f} x); "
          f"{cores} processes x 1 thread at once {' + '.join(f'{r:.2f}' for r in together)} "
          f"({sum(together) / single:.2f} x)")
    print(f"bound on the ratio from evaluation alone: {sum(together) / threaded:.2f} x")


if __name__ == "__main__":
    main()
