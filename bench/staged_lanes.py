"""A search with its staged evaluations' runs in groups of lanes, against one at a time.

By default (``TUNER_LANES`` unset, or 4) advancing a staged evaluation's current
run to a checkpoint advances the next runs of its group of 4 with it, in one
call (the schedule, its stops and every stored number unchanged);
``TUNER_LANES=1`` advances one run at a time. Runs a copy of a study file
(``--trials`` trials, ``n_jobs = --jobs``) both ways, alternating, each in a
fresh process; prints the seconds of each, whether the trials are the same,
the median seconds and the median of the pairs' ratios.

    python bench/staged_lanes.py studies/c2_best.toml --trials 6000 --pairs 3 --jobs 1
"""

from __future__ import annotations

import argparse
import os
import re
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def trials(path: Path) -> list[tuple]:
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
        return db.execute("select t.number, t.state, v.value from trials t left join trial_values v"
                          " on v.trial_id = t.trial_id order by t.number").fetchall()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", type=Path)
    parser.add_argument("--trials", type=int, default=6000)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--jobs", type=int, default=1, help="the study's n_jobs")
    args = parser.parse_args()
    text = args.study.read_text()
    folder = Path(tempfile.mkdtemp(prefix="staged_lanes_"))
    seconds: dict[str, list[float]] = {"on": [], "off": []}
    stored: dict[str, list[tuple]] = {}
    lanes = {"on": "4", "off": "1"}
    for i in range(args.pairs):
        for mode in (("on", "off") if i % 2 == 0 else ("off", "on")):
            db = folder / f"{mode}{i}.db"
            study = text
            study = re.sub(r"(?m)^storage = .*$", f'storage = "sqlite:///{db}"', study)
            study = re.sub(r"(?m)^results = .*$", f'results = "{folder / (mode + str(i))}"', study)
            study = re.sub(r"(?m)^(budget|timeout|n_trials|n_jobs) = .*$", "", study)
            study = re.sub(r"(?m)^enqueue = \[\"(.*)\"\]",
                           lambda m: f'enqueue = ["{(args.study.parent / m[1]).resolve()}"]', study)
            study = re.sub(r"(?m)^\[space\]", f"n_trials = {args.trials}\nn_jobs = {args.jobs}\n\n[space]",
                           study, count=1)
            file = folder / f"{mode}{i}.toml"
            file.write_text(study)
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "tuner", "run", str(file)], check=True,
                           capture_output=True, env={**os.environ, "TUNER_LANES": lanes[mode]})
            seconds[mode].append(time.perf_counter() - start)
            same = stored.setdefault("first", trials(db)) == trials(db)
            print(f"lanes {mode:<4}{seconds[mode][-1]:8.1f} s  {args.trials} trials, "
                  f"{'the same trials' if same else 'OTHER TRIALS'}", flush=True)
    on, off = statistics.median(seconds["on"]), statistics.median(seconds["off"])
    ratios = [b / a for a, b in zip(seconds["on"], seconds["off"])]
    print(f"median: lanes {on:.1f} s, one at a time {off:.1f} s; pairs' ratios (one at a time / "
          f"lanes) {', '.join(f'{r:.3f}' for r in ratios)}, median {statistics.median(ratios):.3f}")


if __name__ == "__main__":
    main()
