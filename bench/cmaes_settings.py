"""One CMA-ES run per seed and setting, from the reference PID: where each run ends.

The evidence behind ``sigma0``, ``population`` and ``restart`` of
``studies/c2_best.toml``. Each run is the study's first CMA-ES run (the
tuner's :class:`~tuner.samplers.WarmStartCmaEs` with IPOP restarts at the
best, the study's objective with early stopping, no storage), started at the
enqueued reference PID, on one thread, for ``--trials`` trials. It prints
the best feasible objective each run reached, and at which trial: runs that
end in different basins argue for restarts from the start, runs whose IPOP
restarts at the best never improve argue against those.

    python bench/cmaes_settings.py [--study studies/c2_best.toml] [--trials 6000]
        [--seeds 1 2 3] [--settings 0.04:12 0.04:48 0.06:48]

``--settings`` are ``sigma0:population`` pairs. Runs go one after another;
start two at once with other ``--seeds`` to use two cores.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import optuna
from optuna.trial import TrialState

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from objectives.evaluate import Evaluator  # noqa: E402
from tuner.objective import Objective  # noqa: E402
from tuner.records import FEASIBLE  # noqa: E402
from tuner.samplers import WarmStartCmaEs  # noqa: E402
from tuner.search import add_finished  # noqa: E402
from tuner.study import load_study_file  # noqa: E402


def one_run(loaded, evaluator: Evaluator, sigma0: float, population: int, seed: int,
            trials: int) -> dict:
    """A CMA-ES run from the study's first enqueued controller; where it ended."""
    role = loaded.study.roles[-1]
    distributions = loaded.structure.distributions(loaded.space)
    x0 = loaded.structure.params_of(loaded.enqueued[0][1], loaded.space)
    objective = Objective(loaded, role, evaluator)
    sampler = WarmStartCmaEs(distributions, x0, sigma0, seed, population)
    study = optuna.create_study()   # in memory: the run's trials, told as the tuner tells them
    started = time.monotonic()
    best, best_trial, restarts_then = math.inf, 0, 0
    for number in range(trials + 1):
        params = x0 if number == 0 else sampler.ask()
        trial = add_finished(study, objective.finished_trial(params), sampler, number)
        if (trial.state == TrialState.COMPLETE and trial.user_attrs.get(FEASIBLE)
                and trial.values[0] < best):
            best, best_trial, restarts_then = trial.values[0], number, sampler.restarts
    return {"best": best, "at_trial": best_trial, "restarts": sampler.restarts,
            "restarts_before_best": restarts_then, "seconds": time.monotonic() - started}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default=str(ROOT / "studies" / "c2_best.toml"))
    parser.add_argument("--trials", type=int, default=6000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--settings", nargs="+", default=["0.04:12", "0.04:48", "0.06:48"],
                        help="sigma0:population pairs")
    args = parser.parse_args(argv)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    loaded = load_study_file(args.study)
    if not loaded.enqueued:
        parser.error(f"{args.study} enqueues no controller to start from")
    evaluator = Evaluator(n_jobs=1)
    print(f"{loaded.study.name} ({loaded.structure.name}), {args.trials} trials a run, one thread")
    print(f"{'sigma0':>7} {'population':>10} {'seed':>5} {'best':>9} {'at trial':>9} "
          f"{'restarts':>9} {'before best':>12} {'s':>6}")
    for setting in args.settings:
        sigma0, population = float(setting.split(":")[0]), int(setting.split(":")[1])
        bests = []
        for seed in args.seeds:
            run = one_run(loaded, evaluator, sigma0, population, seed, args.trials)
            bests.append(run["best"])
            print(f"{sigma0:7.3f} {population:10d} {seed:5d} {run['best']:9.3f} "
                  f"{run['at_trial']:9d} {run['restarts']:9d} {run['restarts_before_best']:12d} "
                  f"{run['seconds']:6.0f}", flush=True)
        print(f"{sigma0:7.3f} {population:10d} {'median':>5} {statistics.median(bests):9.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
