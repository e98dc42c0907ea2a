"""Milliseconds to store a trial stopped early with and without its bound:
the one row in ``trial_intermediate_values`` (step: the samples simulated;
value: the lower bound) that the optuna-dashboard's intermediate-value plot
reads. ``TunerStorage`` on fresh SQLite files (WAL, ``synchronous=NORMAL``),
the two kinds interleaved, the trials of ``bench/trial_writes.py``.

    python bench/bound_writes.py [--trials 300]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import optuna

sys.path.insert(0, str(Path(__file__).resolve().parent))

import trial_writes  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=300, help="trials of each kind per file")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    stopped = trial_writes.KINDS["stopped early"]
    trial_writes.KINDS = {"with its bound": stopped,
                          "without": {**stopped, "intermediate_values": {}}}
    seconds: dict[str, list[float]] = {kind: [] for kind in trial_writes.KINDS}
    rounds = 3
    with tempfile.TemporaryDirectory() as folder:
        for r in range(rounds):
            written = trial_writes.write_times(trial_writes.tuner_storage.open_storage,
                                               Path(folder) / f"{r}.db", args.trials)
            for kind, values in written.items():
                seconds[kind] += values
    print(f"ms per add_trial of a trial stopped early, TunerStorage, SQLite, "
          f"median of {rounds * args.trials}")
    for kind, values in seconds.items():
        print(f"{kind:>16}  {1e3 * statistics.median(values):6.3f}")


if __name__ == "__main__":
    main()
