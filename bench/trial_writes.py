"""Milliseconds to store one finished trial: Optuna's RDBStorage, the
TunerStorage of commit f6aff78 and today's TunerStorage.

CMA-ES studies store each finished trial with ``Study.add_trial`` (one
transaction). Optuna's own path queries the study's earlier parameters once
per parameter and writes each attribute with an ORM object; f6aff78's
``TunerStorage`` wrote the rows with one ORM executemany per table, after
Optuna's deepcopy of the trial; today's writes them with plain SQL statements
(one executemany per table) and copies only what is mutable. Each storage on
a fresh SQLite file in WAL mode with ``synchronous=NORMAL`` (as
``tuner.storage.open_storage`` opens a run's database), side by side, the two
kinds of trial a ``c2_best`` search stores: one stopped early (15 parameters,
a bound, a reason and its ranking) and one evaluated in full (15 parameters,
60 attributes, its constraints). Prints medians and the ratios to Optuna's.

    python bench/trial_writes.py [--trials 300]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
import types
from collections.abc import Callable
from pathlib import Path

import optuna
import sqlalchemy

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tuner import storage as tuner_storage  # noqa: E402

BEFORE = "f6aff78"
DISTRIBUTIONS = {f"p{i}": optuna.distributions.FloatDistribution(0.1, 10.0, log=True)
                 for i in range(15)}
KINDS = {
    "stopped early": dict(state=optuna.trial.TrialState.PRUNED, intermediate_values={4: 99.0},
                          user_attrs={"stopped": "stopped after 4 of 23 runs: bound 99 > 95",
                                      "ranked_as": 99.5, "simulated_runs": 3.2}),
    "full": dict(value=95.0, user_attrs={f"m{i}": i / 7 for i in range(60)},
                 system_attrs={"constraints": [0.0]}),
}


def legacy_module(path: str, commit: str = BEFORE) -> types.ModuleType | None:
    """The module at ``path`` as of ``commit`` (None without git or the commit)."""
    try:
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:{path}"],
                              capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    module = types.ModuleType(f"{commit}_{Path(path).stem}")
    exec(compile(text, f"{commit}:{path}", "exec"), module.__dict__)
    return module


def plain_rdb(url: str) -> optuna.storages.RDBStorage:
    """Optuna's RDBStorage with the pragma ``open_storage`` sets on SQLite."""
    storage = optuna.storages.RDBStorage(url)
    sqlalchemy.event.listen(storage.engine, "connect",
                            lambda connection, _: connection.execute("PRAGMA synchronous=NORMAL"))
    storage.engine.dispose()
    return storage


def storages() -> dict[str, Callable[[str], optuna.storages.BaseStorage]]:
    """Name -> opener of a SQLite URL, for each storage compared."""
    result: dict[str, Callable[[str], optuna.storages.BaseStorage]] = {"RDBStorage": plain_rdb}
    before = legacy_module("tuner/storage.py")
    if before is not None:
        result[f"Tuner {BEFORE}"] = before.open_storage
    result["TunerStorage"] = tuner_storage.open_storage
    return result


def trial(kind: str) -> optuna.trial.FrozenTrial:
    params = {name: 0.37 * (i + 1) for i, name in enumerate(DISTRIBUTIONS)}
    return optuna.trial.create_trial(params=params, distributions=DISTRIBUTIONS, **KINDS[kind])


def write_times(opener: Callable[[str], optuna.storages.BaseStorage], database: Path,
                trials: int) -> dict[str, list[float]]:
    """Seconds of each ``add_trial``, per kind, the kinds interleaved."""
    study = optuna.create_study(storage=opener(f"sqlite:///{database}"))
    seconds: dict[str, list[float]] = {kind: [] for kind in KINDS}
    for _ in range(trials):
        for kind in KINDS:
            made = trial(kind)
            started = time.perf_counter()
            study.add_trial(made)
            seconds[kind].append(time.perf_counter() - started)
    tuner_storage.storage_backend(study._storage).engine.dispose()
    return seconds


def median_ms(trials: int) -> dict[str, dict[str, float]]:
    """Storage name -> kind -> median ms per add_trial; the storages alternate
    in rounds, so a change of the machine's load reaches each alike."""
    openers = storages()
    seconds = {name: {kind: [] for kind in KINDS} for name in openers}
    rounds = 3
    with tempfile.TemporaryDirectory() as folder:
        for r in range(rounds):
            for name, opener in openers.items():
                database = Path(folder) / f"{name.replace(' ', '_')}_{r}.db"
                for kind, values in write_times(opener, database, trials // rounds).items():
                    seconds[name][kind] += values
    return {name: {kind: 1e3 * statistics.median(v) for kind, v in kinds.items()}
            for name, kinds in seconds.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=300, help="trials of each kind per storage")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    ms = median_ms(args.trials)
    names = list(ms)
    print(f"ms per add_trial, median of {args.trials}, SQLite (WAL, synchronous=NORMAL), "
          f"15 parameters")
    print(f"{'trial':>14}  " + "  ".join(f"{name:>16}" for name in names))
    for kind in KINDS:
        reference = ms["RDBStorage"][kind]
        print(f"{kind:>14}  " + "  ".join(
            f"{ms[name][kind]:7.2f}" + (f" ({reference / ms[name][kind]:4.1f} x)"
                                        if name != "RDBStorage" else " " * 9)
            for name in names))


if __name__ == "__main__":
    main()
