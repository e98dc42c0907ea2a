"""Speed benchmark: full evaluations per second, side by side in one run.

Rows: the evaluator on all cores and on one core (its runs four side by side in
lanes, then one at a time), the RK4 method, CasADi's VM without a
compiler and the naive per-sample ``solve_ivp`` loop (both extrapolated from
a short slice, as a full evaluation would take minutes). Medians of repeated
timings; ratios are against the naive loop.
"""

from __future__ import annotations

import os
import statistics
import time

from objectives import benchmark as bm
from objectives.adaptive import simulate_adaptive
from objectives.controller import Controller, from_dict
from objectives.evaluate import Evaluator, run_specs
from objectives.lanes import LANES
from objectives.loop import benchmark_inputs, loop_parameters, rollout
from objectives.models import NOMINAL


def _median_seconds(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def naive_loop_seconds(controller: Controller, n_samples: int) -> float:
    """Seconds for ``n_samples`` of the closed loop, each sample one ``solve_ivp``."""
    start = time.perf_counter()
    simulate_adaptive(NOMINAL.parameter_vector, controller, benchmark_inputs(n_samples))
    return time.perf_counter() - start


def run_benchmark(repeats: int = 7, naive_samples: int = 200) -> dict[str, float]:
    """Print and return full evaluations per second for each method."""
    controller = from_dict(dict(bm.REFERENCE_PID))   # package data: works from any install
    runs = len(run_specs(same_controller=True))
    samples_per_evaluation = runs * bm.N_SAMPLES
    compiled = rollout(controller.order).compiled
    print(f"one full evaluation = {runs} runs x {bm.N_SAMPLES} samples; "
          f"{os.cpu_count()} cores; compiled rollout: {'yes' if compiled else 'no (VM fallback)'}")

    rates: dict[str, float] = {}
    cores = os.cpu_count()
    settings = ((f"exact ZOH, {cores} threads (default)", cores, "exact", LANES),
                ("exact ZOH, 1 thread", 1, "exact", LANES),
                (f"exact ZOH, one run at a time, {cores} thr.", cores, "exact", 1),
                ("exact ZOH, one run at a time, 1 thread", 1, "exact", 1),
                (f"RK4 2 substeps, {cores} threads", cores, "rk4", 1),
                ("RK4 2 substeps, 1 thread", 1, "rk4", 1))
    for label, n_jobs, method, lanes in settings:
        evaluator = Evaluator(n_jobs=n_jobs, method=method, lanes=lanes)
        evaluator.evaluate(controller)  # warm-up: compile or load, caches
        rates[label] = 1.0 / _median_seconds(lambda: evaluator.evaluate(controller), repeats)

    vm = rollout(controller.order, compiled=False)  # exact ZOH in CasADi's VM
    params = loop_parameters(NOMINAL.parameter_vector, controller)
    slice_samples = 2000
    inputs = benchmark_inputs(slice_samples)
    vm.run(params, inputs)
    vm_seconds = _median_seconds(lambda: vm.run(params, inputs), max(1, repeats // 2))
    rates["CasADi VM, 1 thread (extrapolated)"] = slice_samples / (vm_seconds * samples_per_evaluation)

    naive_seconds = naive_loop_seconds(controller, naive_samples)
    naive_rate = naive_samples / (naive_seconds * samples_per_evaluation)
    rates["naive solve_ivp loop (extrapolated)"] = naive_rate

    print(f"{'method':<40}{'evals/s':>10}{'s/eval':>10}{'x naive':>12}")
    for label, rate in rates.items():
        print(f"{label:<40}{rate:>10.3g}{1 / rate:>10.3g}{rate / naive_rate:>12.0f}")
    print(f"(medians of {repeats} evaluations; naive loop timed over {naive_samples} samples, "
          f"VM over {slice_samples})")
    return rates
