"""joblib's threads or a ThreadPoolExecutor for the parallel map, side by side in one run.

Both pools are kept for their lifetime and driven through the same
:class:`objectives.executor.StridedExecutor` (one submission per share):

* ``joblib``: ``joblib.Parallel(n_jobs, prefer="threads")`` entered once as a
  context manager (its pool reused across calls), behind the executor's
  ``map``;
* ``threads``: ``concurrent.futures.ThreadPoolExecutor(n_jobs)``.

Measured per call of ``map`` with ``n_jobs`` tasks (one round, one task per
thread): a no-op (pure dispatch), and the compiled rollout (ctypes, releases
the GIL) over 4,300 and 43,000 samples (about 0.2 ms and 2 ms on a quiet core;
the serial time measured is printed);
then a full evaluation of the reference PID (``Evaluator(n_jobs).evaluate``, one
map of its 23 runs) and the search's staged evaluation of it as C2
(``evaluate_role_until``, not stopped: one map per round of chunks).
Each case alternates the two pools in pairs (the order swapped every pair) and
prints the medians, the overhead over the ideal (one task's serial time) and
the ratio joblib / threads (above 1: joblib slower).

    python bench/executors.py [--n-jobs 2] [--pairs 15] [--calls 200] [--evaluations 10]
                              [--samples 4300 43000]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import math
import statistics
import time
from pathlib import Path

import joblib
import numpy as np

from objectives.controller import load
from objectives.evaluate import Evaluator
from objectives.executor import StridedExecutor
from objectives.loop import benchmark_inputs, loop_parameters, rollout
from objectives.models import model_sets

ROOT = Path(__file__).resolve().parent.parent


class JoblibThreads:
    """``joblib.Parallel`` with threads, entered once: its pool is kept across calls.

    An executor for :class:`StridedExecutor` (only ``map`` is used).
    """

    def __init__(self, n_jobs: int):
        self._parallel = joblib.Parallel(n_jobs=n_jobs, prefer="threads")
        self._parallel.__enter__()

    def map(self, function, *iterables):
        call = joblib.delayed(function)
        return self._parallel(call(*args) for args in zip(*iterables))

    def shutdown(self, wait: bool = True):
        self._parallel.__exit__(None, None, None)


def pools(n_jobs: int) -> dict[str, concurrent.futures.Executor | JoblibThreads]:
    return {"joblib": JoblibThreads(n_jobs),
            "threads": concurrent.futures.ThreadPoolExecutor(n_jobs)}


def alternate(cases: dict[str, callable], pairs: int) -> dict[str, list[float]]:
    """Seconds of each case, ``pairs`` times, alternating (order swapped every pair)."""
    names = list(cases)
    times = {name: [] for name in names}
    for i in range(pairs):
        for name in (names if i % 2 == 0 else names[::-1]):
            start = time.perf_counter()
            cases[name]()
            times[name].append(time.perf_counter() - start)
    return times


def rollout_task(controller, samples: int):
    """A task running the compiled rollout of the nominal model over ``samples`` samples."""
    model = model_sets()["nom"][0]
    params = loop_parameters(model.parameter_vector, controller)
    inputs = np.ascontiguousarray(benchmark_inputs()[:samples])
    engine = rollout(controller.order)
    engine.run(params, inputs)   # compile, discretize
    return lambda _: engine.run(params, inputs)


def _timed(function, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        function(None)
        out.append(time.perf_counter() - start)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-jobs", type=int, default=2)
    parser.add_argument("--pairs", type=int, default=15)
    parser.add_argument("--calls", type=int, default=200, help="map calls per timed block")
    parser.add_argument("--evaluations", type=int, default=10, help="evaluations per timed block")
    parser.add_argument("--samples", type=int, nargs="+", default=[4300, 43000],
                        help="samples of the rollout tasks (about 0.2 and 2 ms on a quiet core)")
    args = parser.parse_args()
    n = args.n_jobs
    controller = load(ROOT / "studies" / "reference_pid.json")
    executors = {name: StridedExecutor(n, pool) for name, pool in pools(n).items()}
    print(f"n_jobs {n}; {args.pairs} alternating pairs; joblib {joblib.__version__}")
    print(f"{'case':<34}{'joblib':>11}{'threads':>11}{'ratio':>8}   overhead joblib / threads")

    cases = [("no-op", lambda _: None, 0.0)]
    for samples in args.samples:
        task = rollout_task(controller, samples)
        serial = statistics.median(_timed(task, 50))
        cases.append((f"rollout {samples} samples", task, serial))
    for label, task, serial in cases:
        for e in executors.values():
            e.map(task, [None] * n)   # warm up the pool's threads
        blocks = alternate({name: (lambda e=e: [e.map(task, [None] * n)
                                                for _ in range(args.calls)])
                            for name, e in executors.items()}, args.pairs)
        per_call = {name: statistics.median(t) / args.calls for name, t in blocks.items()}
        ratio = per_call["joblib"] / per_call["threads"]
        head = f"{label} ({serial * 1e3:.2f} ms)" if serial else label
        print(f"{head + ', per map':<34}{per_call['joblib'] * 1e3:>9.3f}ms"
              f"{per_call['threads'] * 1e3:>9.3f}ms{ratio:>8.2f}   "
              f"+{(per_call['joblib'] - serial) * 1e3:.3f} / +{(per_call['threads'] - serial) * 1e3:.3f} ms")

    evaluators = {"joblib": Evaluator(n_jobs=n, executor=JoblibThreads(n)),
                  "threads": Evaluator(n_jobs=n,
                                       executor=concurrent.futures.ThreadPoolExecutor(n))}
    for e in evaluators.values():
        e.evaluate(controller)
    blocks = alternate({name: (lambda e=e: [e.evaluate(controller)
                                            for _ in range(args.evaluations)])
                        for name, e in evaluators.items()}, args.pairs)
    per_eval = {name: statistics.median(t) / args.evaluations for name, t in blocks.items()}
    pair_ratios = [a / b for a, b in zip(blocks["joblib"], blocks["threads"])]
    print(f"{'full evaluation (reference PID)':<34}{per_eval['joblib'] * 1e3:>9.1f}ms"
          f"{per_eval['threads'] * 1e3:>9.1f}ms{per_eval['joblib'] / per_eval['threads']:>8.2f}"
          f"   pair ratios {min(pair_ratios):.2f}-{max(pair_ratios):.2f}")
    print(f"evaluations/s: joblib {1 / per_eval['joblib']:.2f}, threads {1 / per_eval['threads']:.2f}")

    # The search's staged evaluation: its runs advance in rounds of chunks, one map per round.
    calls = []
    counting = evaluators["threads"].executor
    plain_map = counting.map
    counting.map = lambda f, tasks: calls.append(len(tasks)) or plain_map(f, tasks)
    staged = {name: (lambda e=e: e.evaluate_role_until(controller, "C2", "V_C2",
                                                       stop_above=math.inf))
              for name, e in evaluators.items()}
    staged["threads"]()
    counting.map = plain_map
    pairs = max(3, args.pairs // 3)
    blocks = alternate(staged, pairs)
    per_trial = {name: statistics.median(t) for name, t in blocks.items()}
    print(f"{'staged C2 evaluation, not stopped':<34}{per_trial['joblib'] * 1e3:>9.1f}ms"
          f"{per_trial['threads'] * 1e3:>9.1f}ms{per_trial['joblib'] / per_trial['threads']:>8.2f}"
          f"   {len(calls)} maps of {min(calls)}-{max(calls)} tasks, {pairs} pairs")
    for e in [*executors.values(), *(e.executor for e in evaluators.values())]:
        e._executor.shutdown()


if __name__ == "__main__":
    main()
