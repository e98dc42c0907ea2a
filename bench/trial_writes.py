"""Milliseconds to store one finished trial: Optuna's RDBStorage against TunerStorage.

CMA-ES studies store each finished trial with ``Study.add_trial`` (one
transaction). Optuna's own path queries the study's earlier parameters once
per parameter and writes each attribute on its own; ``TunerStorage`` writes
the trial's rows in one executemany per table. Both on a fresh SQLite file
in WAL mode, side by side, the two kinds of trial a ``c2_best`` search stores:
one stopped early (11 parameters, a bound, a reason) and one evaluated in full
(11 parameters, 60 attributes, constraints). Prints medians and the ratio.

    python bench/trial_writes.py [--trials 300]
"""

from __future__ import annotations

import argparse
import sqlite3
import statistics
import sys
import tempfile
import time
from pathlib import Path

import optuna

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tuner.storage import TunerStorage  # noqa: E402

DISTRIBUTIONS = {f"p{i}": optuna.distributions.FloatDistribution(0.1, 10.0, log=True)
                 for i in range(11)}
PARAMS = {name: 1.0 for name in DISTRIBUTIONS}
KINDS = {
    "stopped early": dict(state=optuna.trial.TrialState.PRUNED, intermediate_values={4: 99.0},
                          user_attrs={"stopped": "stopped after 4 of 23 runs: bound 99 > 95"}),
    "full": dict(value=95.0, user_attrs={f"m{i}": float(i) for i in range(60)},
                 system_attrs={"constraints": [0.0]}),
}


def median_ms(storage_class: type, folder: Path, trials: int) -> dict[str, float]:
    database = folder / f"{storage_class.__name__}.db"
    with sqlite3.connect(database) as connection:
        connection.execute("PRAGMA journal_mode=WAL")
    study = optuna.create_study(storage=storage_class(f"sqlite:///{database}"))
    medians = {}
    for kind, fields in KINDS.items():
        seconds = []
        for _ in range(trials):
            trial = optuna.trial.create_trial(params=PARAMS, distributions=DISTRIBUTIONS, **fields)
            started = time.perf_counter()
            study.add_trial(trial)
            seconds.append(time.perf_counter() - started)
        medians[kind] = 1e3 * statistics.median(seconds)
    return medians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=300, help="trials of each kind per storage")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    with tempfile.TemporaryDirectory() as folder:
        optuna_ms = median_ms(optuna.storages.RDBStorage, Path(folder), args.trials)
        tuner_ms = median_ms(TunerStorage, Path(folder), args.trials)
    print(f"ms per add_trial, median of {args.trials}, SQLite (WAL)")
    print(f"{'trial':>14}  {'RDBStorage':>10}  {'TunerStorage':>12}  ratio")
    for kind in KINDS:
        print(f"{kind:>14}  {optuna_ms[kind]:10.2f}  {tuner_ms[kind]:12.2f}  "
              f"{optuna_ms[kind] / tuner_ms[kind]:5.1f} x")


if __name__ == "__main__":
    main()
