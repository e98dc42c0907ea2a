"""Figures of the differentiable surrogate (objectives.surrogate), for docs/measurements/refine.md.

1. Time (medians, interleaved in one process) and memory of one surrogate
   value_and_gradient for role C2 (21 models and the 2 robustness runs, 54,000
   samples each) against one plain
   true evaluation, ``Evaluator().evaluate_role(controller, "C2")``, and the
   surrogate value alone. Memory: the peak of Python/numpy allocations during
   one call (tracemalloc) and the peak RSS (VmHWM) of a fresh process that
   makes the call twice, beside that of a process that only sets up.
2. Rank agreement: Spearman's rho between the surrogate's V_C2 and the true
   V_C2 over random feasible PID candidates, Kp, Ki, Kd, Tf log-uniform within
   a factor ``--spreads`` of the reference PID (2: the search range; 1.1: the
   neighbourhood a refinement moves in).

    python bench/surrogate_figures.py [--repeats 7] [--candidates 30] [--spreads 2 1.1] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import scipy.stats  # noqa: E402

from objectives import surrogate as S  # noqa: E402
from objectives.controller import from_dict  # noqa: E402
from objectives.evaluate import Evaluator  # noqa: E402

REFERENCE = {"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}
KINDS = ("true", "value", "gradient", "gradient_recompute")


def calls(n_jobs: int | None):
    """The measured calls, by kind, each on the reference PID."""
    controller = from_dict(REFERENCE)
    evaluator = Evaluator(n_jobs=n_jobs)
    surrogate = S.Surrogate("C2", n_jobs=n_jobs)
    recompute = S.Surrogate("C2", n_jobs=n_jobs, store_states=False)
    return {"true": lambda: evaluator.evaluate_role(controller, "C2"),
            "value": lambda: surrogate.value(controller),
            "gradient": lambda: surrogate.value_and_gradient(controller),
            "gradient_recompute": lambda: recompute.value_and_gradient(controller)}


def child(kind: str, n_jobs: int | None) -> None:
    """One fresh process: set up, (``setup``: stop), make the call twice, report memory."""
    S.engine(2)                                   # compile or load the library
    function = calls(n_jobs).get(kind)
    if function is not None:
        function()
        tracemalloc.start()
        function()
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    else:
        peak = 0
    print(json.dumps({"kind": kind, "tracemalloc_peak_mb": peak / 1e6, "max_rss_mb": max_rss_mb()}))


def max_rss_mb() -> float:
    """This process's peak resident set size [MB]: VmHWM (getrusage's maxrss
    would also count the parent's size at fork)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timings(repeats: int, n_jobs: int | None) -> dict[str, float]:
    functions = calls(n_jobs)
    for f in functions.values():                  # warm up: compile, caches
        f()
    samples: dict[str, list[float]] = {k: [] for k in KINDS}
    for _ in range(repeats):
        for kind in KINDS:                        # interleaved, so drift hits all alike
            started = time.perf_counter()
            functions[kind]()
            samples[kind].append(time.perf_counter() - started)
    return {k: statistics.median(v) for k, v in samples.items()}


def memory(n_jobs: int | None) -> dict[str, dict]:
    out = {}
    for kind in ("setup",) + KINDS:
        command = [sys.executable, __file__, "--child", kind]
        if n_jobs:
            command += ["--jobs", str(n_jobs)]
        done = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT)
        out[kind] = json.loads(done.stdout.strip().splitlines()[-1])
    return out


def ranking(n_candidates: int, spread: float, seed: int, n_jobs: int | None,
            factors: list[float], max_tries: int) -> None:
    rng = np.random.default_rng(seed)
    evaluator = Evaluator(n_jobs=n_jobs)
    surrogates = {f: S.Surrogate("C2", settings=S.SurrogateSettings().scaled(f), n_jobs=n_jobs)
                  for f in factors}
    true, soft, soft_objective, tried = [], {f: [] for f in factors}, {f: [] for f in factors}, 0
    while len(true) < n_candidates and tried < max_tries:
        tried += 1
        spec = {"type": "pid", **{k: REFERENCE[k] * float(np.exp(rng.uniform(-1, 1) * np.log(spread)))
                                  for k in ("Kp", "Ki", "Kd", "Tf")}}
        controller = from_dict(spec)
        evaluation = evaluator.evaluate_role(controller, "C2")
        if not evaluation.feasible:
            continue
        true.append(evaluation.V_C2)
        for f, surrogate in surrogates.items():
            result = surrogate.evaluate(controller)
            soft[f].append(result.value)
            soft_objective[f].append(result.objective)
    print(f"\nrank agreement over {len(true)} feasible random PID candidates ({tried} drawn; "
          f"Kp, Ki, Kd, Tf log-uniform within x{spread:g} of the reference, seed {seed}); "
          f"true V_C2 from {min(true):.3f} to {max(true):.3f}")
    print(f"{'smoothing':>12} {'spearman rho':>13} {'rho (no penalty)':>17} "
          f"{'max |surr - true| / true':>25}")
    for f in factors:
        rho = scipy.stats.spearmanr(soft[f], true).statistic
        rho_objective = scipy.stats.spearmanr(soft_objective[f], true).statistic
        gap = max(abs(s - t) / t for s, t in zip(soft_objective[f], true))
        print(f"{'x' + format(f, 'g'):>12} {rho:13.4f} {rho_objective:17.4f} {gap:25.2e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--candidates", type=int, default=30)
    parser.add_argument("--max-tries", type=int, default=600)
    parser.add_argument("--spreads", type=float, nargs="+", default=[2.0, 1.1])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=None)
    parser.add_argument("--factors", type=float, nargs="+", default=[1.0, 0.1],
                        help="smoothing scales (SurrogateSettings().scaled) for the ranking")
    parser.add_argument("--child", choices=("setup",) + KINDS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.jobs)
        return

    jobs = args.jobs or os.cpu_count()
    compiled = S.engine(2).compiled
    print(f"surrogate of V_C2 (role C2: 23 runs x 54000 samples), reference PID; {jobs} threads; "
          f"{os.cpu_count()} cores; compiled: {'yes' if compiled else 'no (CasADi VM)'}")
    medians = timings(args.repeats, args.jobs)
    mem = memory(args.jobs)
    labels = {"true": "true evaluation (evaluate_role C2)", "value": "surrogate value",
              "gradient": "surrogate value_and_gradient",
              "gradient_recompute": "  same, store_states=False"}
    print(f"{'call':36} {'s/call':>8} {'x true':>7} {'tracemalloc MB':>15} {'max RSS MB':>11}")
    print(f"{'(process set-up only)':36} {'':>8} {'':>7} {'':>15} {mem['setup']['max_rss_mb']:11.0f}")
    for kind in KINDS:
        print(f"{labels[kind]:36} {medians[kind]:8.3f} {medians[kind] / medians['true']:7.1f} "
              f"{mem[kind]['tracemalloc_peak_mb']:15.1f} {mem[kind]['max_rss_mb']:11.0f}")
    print(f"(medians of {args.repeats}, interleaved; memory: a fresh process per row)")
    for spread in args.spreads:
        ranking(args.candidates, spread, args.seed, args.jobs, args.factors, args.max_tries)


if __name__ == "__main__":
    main()
