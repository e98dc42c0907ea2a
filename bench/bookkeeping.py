"""Milliseconds of a trial's bookkeeping on c2_best, before (commit f6aff78) and now.

A trial of ``studies/c2_best.toml`` (structure pid+notch+notch+lead+lowpass,
its [space]) pays, besides its simulations and the sampler:

(a) the controller from the parameters (``Structure.controller``);
(b) the linear checks: before any simulation, the closed loops of the runs
    that only carry constraints (for V_C2: Mnom and its two robustness runs)
    at each of the three gear slopes, 9 eigenvalue problems; for a trial
    evaluated in full, all 23 runs x 3 slopes, 69;
(c) the storage write (``Study.add_trial`` on SQLite in WAL mode with
    ``synchronous=NORMAL``, as a run opens it): a stopped trial (15
    parameters, 3 attributes, one intermediate value) or a completed one
    (15 parameters, 60 attributes, its value and constraints).

"Before" is the code of f6aff78 where it can be loaded beside today's: the
checks as one ``spectral_radius`` call per run and slope (as f6aff78's
evaluator called it), the write by f6aff78's TunerStorage (``git show``;
skipped without git). f6aff78's controller needs its whole package, so its
figure is the one measured by this bench's first version (commit 1be17c7,
which carried a copy of that code): 1.309 ms (docs/trial_cost.md). "Now":
``Structure.controller``, ``constraints.spectral_radii_many`` (one call for
the 9, one for the 69) and today's TunerStorage. Before and now alternate
trial by trial on the same random parameters, so the machine's load reaches
both alike; medians, and the sums per stopped and per fully evaluated trial
against the 3 ms target.

    python bench/bookkeeping.py [--trials 400]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import optuna

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from trial_writes import BEFORE, legacy_module  # noqa: E402

from objectives import benchmark as bm  # noqa: E402
from objectives import constraints  # noqa: E402
from objectives.evaluate import OBJECTIVE_SETS, role_specs  # noqa: E402
from tuner import storage as tuner_storage  # noqa: E402
from tuner.spaces import get_structure  # noqa: E402

TARGET_MS = 3.0


def c2_best():
    study = tomllib.loads((ROOT / "studies" / "c2_best.toml").read_text())
    return study["structure"], study["space"]


def random_params(distributions, n: int, seed: int) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    return [{name: (math.exp(rng.uniform(math.log(d.low), math.log(d.high))) if d.log
                    else float(rng.uniform(d.low, d.high)))
             for name, d in distributions.items()} for _ in range(n)]


def run_cases():
    """(parameters, gain, delay) of the 3 constraint-only runs and of all 23 runs of C2."""
    specs = role_specs("C2")
    enters = [s for s in specs if s.scored and s.model.set_name in OBJECTIVE_SETS[bm.V_C2]]
    cases = [(s.model.parameters, s.gain, s.delay_samples) for s in specs]
    first = [(s.model.parameters, s.gain, s.delay_samples) for s in specs if s not in enters]
    return first, cases


def old_radii(cases, controller):
    return [{slope: constraints.spectral_radius(p, controller, slope, g, d)
             for slope in constraints.GEAR_SLOPES} for p, g, d in cases]


def closed_loop_stacks(cases, controller) -> list[np.ndarray]:
    """The closed loops of ``cases`` at every slope, one stack per matrix size."""
    by_size: dict[int, list[np.ndarray]] = {}
    for p, g, d in cases:
        for slope in constraints.GEAR_SLOPES:
            M = constraints.closed_loop_matrix(p, controller, slope, g, d)
            by_size.setdefault(len(M), []).append(M)
    return [np.array(stack) for stack in by_size.values()]


def stopped_trial(params, distributions):
    return optuna.trial.create_trial(
        params=params, distributions=distributions, state=optuna.trial.TrialState.PRUNED,
        intermediate_values={4: 99.0},
        user_attrs={"stopped": "stopped after 4 of 23 runs: bound 99 > 95", "ranked_as": 99.5,
                    "simulated_runs": 2.4})


def completed_trial(params, distributions):
    return optuna.trial.create_trial(
        params=params, distributions=distributions, value=95.0,
        user_attrs={f"m{i}": i / 7 for i in range(60)}, system_attrs={"constraints": [0.0]})


def timed(action) -> float:
    started = time.perf_counter()
    action()
    return 1e3 * (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=400, help="trials (random parameters) timed")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    name, space_settings = c2_best()
    structure = get_structure(name)
    space = structure.validate_space(space_settings)
    distributions = structure.distributions(space)
    samples = random_params(distributions, args.trials, seed=1)
    first, cases = run_cases()
    old_storage = legacy_module("tuner/storage.py")

    ms: dict[str, dict[str, list[float]]] = {when: {} for when in ("before", "now")}

    def record(when: str, what: str, value: float) -> None:
        ms[when].setdefault(what, []).append(value)

    with tempfile.TemporaryDirectory() as folder:
        studies = {"now": optuna.create_study(storage=tuner_storage.open_storage(
            f"sqlite:///{folder}/now.db"))}
        if old_storage is not None:
            studies["before"] = optuna.create_study(storage=old_storage.open_storage(
                f"sqlite:///{folder}/before.db"))
        for params in samples:
            controller = structure.controller(params, space)
            record("now", "controller", timed(lambda: structure.controller(params, space)))
            record("before", "checks 9", timed(lambda: old_radii(first, controller)))
            record("now", "checks 9", timed(lambda: constraints.spectral_radii_many(first, controller)))
            record("before", "checks 69", timed(lambda: old_radii(cases, controller)))
            record("now", "checks 69", timed(lambda: constraints.spectral_radii_many(cases, controller)))
            # The floor: LAPACK's eigenvalues of the same matrices, already built.
            for key, chosen in (("eig 9", first), ("eig 69", cases)):
                stacks = closed_loop_stacks(chosen, controller)
                record("now", key, timed(lambda: [np.linalg.eigvals(m) for m in stacks]))
            for when, study in studies.items():
                stopped, completed = (stopped_trial(params, distributions),
                                      completed_trial(params, distributions))
                record(when, "write stopped", timed(lambda: study.add_trial(stopped)))
                record(when, "write completed", timed(lambda: study.add_trial(completed)))
        for study in studies.values():
            tuner_storage.storage_backend(study._storage).engine.dispose()

    median = {when: {what: statistics.median(v) for what, v in rows.items()}
              for when, rows in ms.items()}
    rows = [("(a) controller from parameters", "controller"),
            ("(b) linear checks, 9 before simulation", "checks 9"),
            ("    of which LAPACK (np.linalg.eigvals)", "eig 9"),
            ("(b) linear checks, all 69 (full trial)", "checks 69"),
            ("    of which LAPACK (np.linalg.eigvals)", "eig 69"),
            ("(c) write, stopped trial", "write stopped"),
            ("(c) write, completed trial", "write completed")]
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"c2_best ({name}, {len(distributions)} parameters): median ms per trial of "
          f"{args.trials} random samples, before ({BEFORE}) and now alternating; load {load}")
    print(f"{'':42}{'before':>9}{'now':>9}{'ratio':>8}")
    for label, key in rows:
        before = median["before"].get(key, math.nan)
        now = median["now"][key]
        if key.startswith("eig"):
            print(f"{label:42}{'':9}{now:9.3f}")
            continue
        print(f"{label:42}{before:9.3f}{now:9.3f}{before / now:7.1f}x")
    for label, keys in (("stopped trial: (a) + 9 checks + write", ("controller", "checks 9",
                                                                   "write stopped")),
                        ("full trial: (a) + 69 checks + write", ("controller", "checks 69",
                                                                 "write completed"))):
        before = sum(median["before"].get(k, math.nan) for k in keys)
        now = sum(median["now"][k] for k in keys)
        verdict = "within" if now <= TARGET_MS else "above"
        print(f"{label:42}{before:9.3f}{now:9.3f}{before / now:7.1f}x   "
              f"{verdict} the {TARGET_MS:g} ms target")
    print("A stopped trial's simulated runs add 3 eigenvalue problems each (their "
          "spectral_radii): ~" + f"{median['now']['checks 9'] / 3:.2f} ms per run now.")


if __name__ == "__main__":
    main()
