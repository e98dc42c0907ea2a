"""The best feasible value a stored search had reached within smaller budgets.

A budget only stops a seeded search (tuner.budget), so the first B
run-equivalents of a longer run are the trials a run with ``budget = B`` makes:
this reads the same-budget result of a shorter search from a stored longer one
instead of running it again. Trials are taken in number order while their
charges (as the budget counts them) stay below B, plus the one that reaches
it, as a run with that budget stops.

    python bench/best_at_budget.py sqlite:////work/sq/c2_best.s1.db 25000 50000
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import optuna

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tuner.budget import charge  # noqa: E402
from tuner.records import SIMULATED_RUNS, best_of  # noqa: E402


def best_within(study: optuna.Study, budget: float) -> tuple[optuna.trial.FrozenTrial | None, int]:
    """The best feasible trial of the first ``budget`` run-equivalents, and how many trials they hold."""
    trials = sorted(study.get_trials(deepcopy=False), key=lambda t: t.number)
    used, taken = 0.0, []
    for trial in trials:
        if used >= budget:
            break
        used += charge(trial.user_attrs.get(SIMULATED_RUNS, 0.0))
        taken.append(trial)
    complete = [t for t in taken if t.state == optuna.trial.TrialState.COMPLETE]
    return best_of(complete, study.directions[0].name), len(taken)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("storage", help="an Optuna storage URL, e.g. sqlite:///search.db")
    parser.add_argument("budgets", nargs="+", type=float, help="run-equivalents")
    args = parser.parse_args(argv)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    for summary in optuna.get_all_study_summaries(args.storage):
        study = optuna.load_study(study_name=summary.study_name, storage=args.storage)
        for budget in args.budgets:
            best, count = best_within(study, budget)
            shown = "-" if best is None else f"{best.values[0]:.3f} (trial {best.number:,})"
            print(f"{summary.study_name}: within {budget:,.0f} run-equivalents "
                  f"({count:,} trials): best {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
