"""Start-up: the wall time of ``python -m tuner show STUDY.toml`` and of
``python -m tuner --help``, this checkout beside another one.

Each command runs ``--repeats`` times in a fresh process, alternating this
checkout and the other (``--against DIR``: a checkout run with
``PYTHONPATH=DIR``, e.g. ``git worktree add --detach /tmp/show_before REV``),
so that both see the same load; prints the medians (and the range) and
checks that both print the same text. The bare interpreter
(``python -c pass``) is timed in the same rounds, for scale. ``show`` of an older checkout may open
the database for writing (Optuna's storage does): give it a study file whose
storage is a copy.

    python bench/startup.py STUDY.toml --against /tmp/show_before [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", help="study file (its storage: a copy, see above)")
    parser.add_argument("--against", required=True, metavar="DIR", help="the other checkout")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    trees = {"before": Path(args.against).resolve(), "now": ROOT}
    commands = {"show": ["show", args.study], "--help": ["--help"]}
    times: dict[tuple[str, str], list[float]] = {(c, t): [] for c in commands for t in trees}
    printed: dict[tuple[str, str], str] = {}
    bare: list[float] = []
    for _ in range(args.repeats):
        started = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        bare.append(time.perf_counter() - started)
        for command, arguments in commands.items():
            for tree, root in trees.items():
                env = {**os.environ, "PYTHONPATH": str(root)}
                started = time.perf_counter()
                done = subprocess.run([sys.executable, "-m", "tuner", *arguments], env=env,
                                      capture_output=True, text=True)
                times[(command, tree)].append(time.perf_counter() - started)
                if done.returncode != 0:
                    sys.exit(f"{tree}: python -m tuner {' '.join(arguments)}: {done.stderr.strip()}")
                printed.setdefault((command, tree), done.stdout)
    print(f"median of {args.repeats} (min-max), {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.2f} at the end")
    print(f"{'python -c pass':<14} {statistics.median(bare):.2f} s ({min(bare):.2f}-{max(bare):.2f})")
    for command in commands:
        row = [f"{tree} {statistics.median(ts):.2f} s ({min(ts):.2f}-{max(ts):.2f})"
               for tree in trees for ts in [times[(command, tree)]]]
        same = "same text" if printed[(command, "before")] == printed[(command, "now")] else "TEXT DIFFERS"
        print(f"{command:<14} {'   '.join(row)}   {same}")


if __name__ == "__main__":
    main()
