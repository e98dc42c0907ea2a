"""Trials per second of one study with one worker and with N workers, side by side.

Runs a copy of ``studies/NAME.toml`` (default ``c2_pid``) for the same wall
time: one process with all cores' threads (``workers = 1``), then
``--workers N`` processes (default: the cores) with their share of the
threads, each on a fresh SQLite file; ``--repeats`` such pairs, one after
the other, so that the machine's load changes hit both alike. For each run
of several workers, how long after worker 1's first trial each other
worker's first trial started (the trials' stored start times, each trial's
worker from the run log), and after the run's start. Early stopping
is off, so that every trial is the same work (a full evaluation of the 23
runs), unless ``--early-stopping`` keeps the file's setting. Prints the trials finished per second of each (from the run's own
record, worker start-up included), their medians and the ratio of medians.

Then what bounds that ratio, evaluations per second of the reference PID
without Optuna or a storage (``--evaluation-seconds`` each): one process with
one thread, one with all cores' threads, and one single-thread process per
core at the same moment.

``--start-only``: only the runs of N workers and when each worker's first
trial started (e.g. ``--study c2_best --early-stopping --seconds 20 --start-only``).

    python bench/workers.py [--study c2_pid] [--seconds 30] [--repeats 3] [--workers N]
                            [--evaluation-seconds 10] [--early-stopping] [--start-only]
"""

from __future__ import annotations

import argparse
import datetime
import os
import re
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


def trials_per_second(name: str, folder: Path, seconds: float, workers: int,
                      early_stopping: bool = False) -> tuple[float, int, "Mix", "Start"]:
    """(trials per second, trials, their mix, the workers' start) of one timed run."""
    source = ROOT / "studies" / f"{name}.toml"
    raw = tomllib.loads(source.read_text())
    label = f"{name}-w{workers}"
    raw.update(name=label, storage=f"sqlite:///{folder / label}.db", timeout=float(seconds),
               refine_top=0, workers=workers)
    if not early_stopping:
        raw["early_stopping"] = False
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
    start = Start(folder / "results" / label / "run.log", study)
    return last["trials"] / last["seconds"], last["trials"], Mix(study, workers, last["seconds"]), start


_WORKER_TRIAL = re.compile(r"\(worker (\d+)/\d+\): trial (\d+):")
_STARTED = re.compile(r"^(\S+ \S+) INFO tuner\.run: .*: \d+ workers? on ")


class Start:
    """When each worker's first trial started: the stored trials' start
    times (``datetime_start``), each trial's worker from the run log (every
    trial has a line there, ``(worker K/N): trial NUMBER: ...``)."""

    def __init__(self, run_log: Path, study: optuna.Study):
        first: dict[int, int] = {}   # worker -> its first trial's number
        self.run_started = None      # the "N workers on ..." line
        for line in run_log.read_text().splitlines():
            if self.run_started is None and (match := _STARTED.match(line)):
                self.run_started = datetime.datetime.strptime(match[1], "%Y-%m-%d %H:%M:%S,%f")
            if match := _WORKER_TRIAL.search(line):
                worker, number = int(match[1]), int(match[2])
                first[worker] = min(first.get(worker, number), number)
        starts = {t.number: t.datetime_start for t in study.get_trials(deepcopy=False)}
        #: worker -> when its first trial started
        self.first = {w: starts[n] for w, n in sorted(first.items()) if starts.get(n)}

    def after_first(self, worker: int) -> float | None:
        """Seconds from worker 1's first trial to ``worker``'s (None: it ran none)."""
        if 1 not in self.first or worker not in self.first:
            return None
        return (self.first[worker] - self.first[1]).total_seconds()

    def after_run_start(self, worker: int) -> float | None:
        if self.run_started is None or worker not in self.first:
            return None
        return (self.first[worker] - self.run_started).total_seconds()


class Mix:
    """A run's trials by kind (full evaluations, stopped early), to compare
    rates at one mix: the mean duration of each kind and the time per trial
    outside them (sampler, storage, start-up), from the stored trials."""

    def __init__(self, study: optuna.Study, workers: int, seconds: float):
        from optuna.trial import TrialState

        trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED))
        def mean(kind):
            durations = [(t.datetime_complete - t.datetime_start).total_seconds()
                         for t in trials if t.state == kind]
            return statistics.mean(durations) if durations else 0.0
        self.stopped = sum(t.state == TrialState.PRUNED for t in trials) / max(len(trials), 1)
        self.full_s, self.stopped_s = mean(TrialState.COMPLETE), mean(TrialState.PRUNED)
        self.workers = workers
        busy = workers * seconds / max(len(trials), 1)   # process-seconds per trial
        self.other_s = busy - self.trial_s(self.stopped)

    def trial_s(self, stopped: float) -> float:
        return stopped * self.stopped_s + (1 - stopped) * self.full_s

    def rate_at(self, stopped: float) -> float:
        """Trials per second had ``stopped`` of them been stopped early."""
        return self.workers / (self.trial_s(stopped) + self.other_s)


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


def first_trials(start: Start, workers: int) -> str:
    """Each worker's first trial, after worker 1's and after the run's start."""
    parts = []
    for worker in range(1, workers + 1):
        since_start = start.after_run_start(worker)
        if since_start is None:
            parts.append(f"worker {worker}: no trial")
            continue
        since_first = start.after_first(worker)
        parts.append(f"worker {worker}: {since_start:.1f} s after the run's start"
                     + (f" ({since_first:.1f} s after worker 1's)" if worker > 1 else ""))
    return "first trial of " + "; ".join(parts)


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
    parser.add_argument("--early-stopping", action="store_true",
                        help="keep the study file's early stopping (trials then differ in work)")
    parser.add_argument("--start-only", action="store_true",
                        help="only the runs of N workers: when each worker's first trial started")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    cores = os.cpu_count() or 1
    one, many, alike, delays = [], [], [], []
    print(f"{args.study}, {args.seconds:g} s each, {args.repeats} pairs one after the other, "
          f"{cores} cores")
    print(f"{'pair':>4}  {'workers':>7}  {'threads each':>12}  {'trials':>7}  {'trials/s':>8}  "
          f"{'stopped early':>13}  {'trials/s at the 1-worker mix':>28}")
    for pair in range(1, args.repeats + 1):
        with tempfile.TemporaryDirectory() as folder:
            for workers, runs in ((1, one), (args.workers, many)):
                if args.start_only and workers == 1:
                    continue
                rate, trials, mix, start = trials_per_second(args.study, Path(folder),
                                                             args.seconds, workers,
                                                             args.early_stopping)
                runs.append(rate)
                if workers == 1 or args.start_only:
                    reference = mix.stopped
                else:
                    alike.append(mix.rate_at(reference))
                print(f"{pair:>4}  {workers:>7}  {max(1, cores // workers):>12}  {trials:>7,}  "
                      f"{rate:8.2f}  {mix.stopped:>13.0%}  {mix.rate_at(reference):>28.2f}",
                      flush=True)
                if workers > 1:
                    delays.append(start.after_first(2))
                    print(f"      {first_trials(start, workers)}", flush=True)
    if args.workers > 1:
        measured = [d for d in delays if d is not None]
        print("second worker's first trial: "
              + (f"{statistics.median(measured):.1f} s after the first's (median; pairs: "
                 f"{', '.join('-' if d is None else f'{d:.1f} s' for d in delays)})"
                 if measured else "none ran a trial"))
    if args.start_only:
        return
    print(f"median trials/s: {statistics.median(one):.2f} with 1 worker, "
          f"{statistics.median(many):.2f} with {args.workers}")
    print(f"ratio: {statistics.median(many) / statistics.median(one):.2f} x the trials per second "
          f"(pairs: {', '.join(f'{m / o:.2f}' for o, m in zip(one, many))})")
    if args.early_stopping:   # the workers stop a different share of their trials early
        print(f"at the 1-worker run's mix of trials: ratio {statistics.median(alike) / statistics.median(one):.2f} x "
              f"(pairs: {', '.join(f'{m / o:.2f}' for o, m in zip(one, alike))})")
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
