"""Plain CMA-ES over the benchmark PID: the baseline a tuning study must beat.

This is the script a new user would write with the ``cmaes`` package alone,
without Optuna, study files, constraints or early stopping: CMA-ES over the
natural logs of the benchmark PID's ``Kp, Ki, Kd, Tf``, started at the
reference PID (``studies/reference_pid.json``) with step 0.15 (in log units,
about 15 %), seed 1 and the package's default population size, each
candidate scored as C2 over all 21 models. It exists as the fixed baseline
of the issue "search that beats a plain CMA-ES script":
``bench/search_progress.py`` runs it beside every shipped study for the
same wall time and number of cores, and a shipped study is only worth its
machinery if it ends below this script's best feasible V_C2.

Parameters
----------
--seconds S : float
    Stop starting new evaluations after S seconds of wall time (default
    180 when ``--evaluations`` is not given either).
--evaluations N : int
    Stop after N evaluations; with ``--seconds``, whichever comes first.
--budget R : float
    Stop once the evaluations simulated R run-equivalents (27 s of closed
    loop each, the tuner's ``budget`` unit); with the others, whichever
    comes first. ``bench/search_quality.py`` gives it a study's budget.
--seed S : int
    CMA-ES's seed (default 1).
--jobs J : int
    Threads per evaluation (``Evaluator(n_jobs=J)``; default: all cores).
--out FILE.csv : path
    One line per evaluation, written as it finishes: ``elapsed_s`` (wall
    time from the start of the first evaluation to the end of this one),
    ``evaluation`` (1, 2, ...), ``V_C2``, ``V`` (C1 = C2; both empty if a
    run diverged) and ``feasible`` (1 or 0).

Notes
-----
The score CMA-ES minimizes is ``V_C2`` for a feasible design, ``V_C2 + 50 +
10 * (number of violations)`` for an infeasible one and
:data:`tuner.records.DIVERGED_VALUE` (1e4) if a run diverged (``V_C2`` is
None): the penalty the tuner gives its own CMA-ES.
Unlike the tuner's studies, the script does not evaluate the reference PID
itself (only CMA-ES's samples around it), has no search-space bounds and
stops every evaluation only when it is complete. It also stops early if
CMA-ES reports convergence (``CMA.should_stop``).

Examples
--------
::

    python bench/cmaes_baseline.py --seconds 180 --jobs 1 --out /tmp/baseline.csv
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np
from cmaes import CMA

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run as a script from anywhere

from objectives.controller import ControllerError, from_dict, load  # noqa: E402
from objectives.evaluate import Evaluator  # noqa: E402
from tuner.records import DIVERGED_VALUE  # noqa: E402

PARAMETERS = ("Kp", "Ki", "Kd", "Tf")
REFERENCE = ROOT / "studies" / "reference_pid.json"
SIGMA = 0.15
SEED = 1
DIVERGED_SCORE = DIVERGED_VALUE  # what the tuner's own CMA-ES is told for a diverged design
PENALTY_BASE = 50.0
PENALTY_PER_VIOLATION = 10.0
COLUMNS = ("elapsed_s", "evaluation", "V_C2", "V", "feasible")


def score(evaluator: Evaluator, x: np.ndarray) -> tuple[float, float | None, float | None, bool, float]:
    """CMA-ES's score of one point (logs of Kp, Ki, Kd, Tf), and V_C2, V,
    feasibility and the run-equivalents simulated."""
    spec = {"type": "pid", **{k: float(math.exp(v)) for k, v in zip(PARAMETERS, x)}}
    try:
        controller = from_dict(spec)
    except ControllerError:  # exp overflowed: not a controller
        return DIVERGED_SCORE, None, None, False, 0.0
    evaluation = evaluator.evaluate_role(controller, "C2")
    simulated = evaluation.simulated_runs
    v_c2 = evaluation.V_C2
    if v_c2 is None or not math.isfinite(v_c2):
        return DIVERGED_SCORE, None, evaluation.V, False, simulated
    if evaluation.feasible:
        return v_c2, v_c2, evaluation.V, True, simulated
    penalty = PENALTY_BASE + PENALTY_PER_VIOLATION * len(evaluation.violations)
    return v_c2 + penalty, v_c2, evaluation.V, False, simulated


def _cell(value: float | None) -> str:
    return "" if value is None else repr(float(value))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, help="wall-time budget (default 180)")
    parser.add_argument("--evaluations", type=int, help="evaluation budget")
    parser.add_argument("--budget", type=float, help="budget in simulated run-equivalents")
    parser.add_argument("--seed", type=int, default=SEED, help=f"CMA-ES's seed (default {SEED})")
    parser.add_argument("--jobs", type=int, default=None, help="threads per evaluation")
    parser.add_argument("--out", type=Path, required=True, help="CSV file, one line per evaluation")
    args = parser.parse_args(argv)
    if args.seconds is None and args.evaluations is None and args.budget is None:
        args.seconds = 180.0
    if any(value is not None and value <= 0 for value in (args.seconds, args.evaluations, args.budget)):
        parser.error("--seconds, --evaluations and --budget must be positive")
    if args.jobs is not None and args.jobs < 1:
        parser.error("--jobs must be at least 1")

    reference = load(REFERENCE).spec
    mean = np.log([reference[k] for k in PARAMETERS])
    optimizer = CMA(mean=mean, sigma=SIGMA, seed=args.seed)
    evaluator = Evaluator(n_jobs=args.jobs)
    print(f"plain CMA-ES over log(Kp, Ki, Kd, Tf) from {REFERENCE.name}: sigma {SIGMA}, "
          f"seed {args.seed}, population {optimizer.population_size}, {evaluator.n_jobs} thread(s), "
          f"budget {args.seconds if args.seconds is not None else '-'} s / "
          f"{args.evaluations if args.evaluations is not None else '-'} evaluations / "
          f"{args.budget if args.budget is not None else '-'} run-equivalents", flush=True)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    best: tuple[float, float | None, np.ndarray] | None = None  # V_C2, V, x of the best feasible
    n = 0
    simulated = 0.0
    start = time.monotonic()

    def budget_left() -> bool:
        if args.evaluations is not None and n >= args.evaluations:
            return False
        if args.budget is not None and simulated >= args.budget:
            return False
        return args.seconds is None or time.monotonic() - start < args.seconds

    with args.out.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(COLUMNS)
        handle.flush()
        while budget_left() and not optimizer.should_stop():
            solutions = []
            for _ in range(optimizer.population_size):
                if not budget_left():
                    break
                x = optimizer.ask()
                value, v_c2, v, feasible, runs = score(evaluator, x)
                n += 1
                simulated += runs
                writer.writerow((f"{time.monotonic() - start:.3f}", n, _cell(v_c2), _cell(v),
                                 int(feasible)))
                handle.flush()
                solutions.append((x, value))
                if feasible and (best is None or v_c2 < best[0]):
                    best = (v_c2, v, x)
            if len(solutions) < optimizer.population_size:
                break  # out of budget within a generation: CMA-ES takes whole generations only
            optimizer.tell(solutions)
            elapsed = time.monotonic() - start
            print(f"generation {optimizer.generation}: {n} evaluations, {elapsed:.0f} s, best "
                  f"feasible V_C2 {'none yet' if best is None else f'{best[0]:.4f}'}", flush=True)

    elapsed = time.monotonic() - start
    stopped = "CMA-ES converged" if optimizer.should_stop() else "budget used"
    if best is None:
        print(f"{stopped}: {n} evaluations ({simulated:.0f} run-equivalents) in {elapsed:.1f} s, "
              "nothing feasible")
    else:
        params = ", ".join(f"{k} = {math.exp(v):.6g}" for k, v in zip(PARAMETERS, best[2]))
        v_text = "-" if best[1] is None else f"{best[1]:.4f}"
        print(f"{stopped}: {n} evaluations ({simulated:.0f} run-equivalents) in {elapsed:.1f} s; "
              f"best feasible V_C2 = "
              f"{best[0]:.4f} (V = {v_text} with C1 = C2) at {params}")
    print(f"(evaluations in {args.out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
