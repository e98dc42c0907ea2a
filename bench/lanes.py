"""Full evaluations with the runs in lanes against one run at a time, side by side.

``Evaluator()`` advances a full evaluation's runs four side by side
(:class:`objectives.lanes.LaneRollout`); ``Evaluator(lanes=1)`` one at a time, as
before. Both are timed back to back in pairs in the same process (order swapped
every pair), for each design and thread count, after checking that they give the
same evaluation. Printed: the median seconds per evaluation of each, evaluations
per second, and the median of the pairs' ratios (one at a time / lanes; above 1:
the lanes are faster).

    python bench/lanes.py [--pairs 9] [--jobs 1 2]
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from lockstep import paired  # bench/: alternating pairs, the order swapped every pair

from objectives.controller import load
from objectives.evaluate import Evaluator
from objectives.lanes import LANES

ROOT = Path(__file__).resolve().parent.parent
DESIGNS = ("studies/reference_pid.json", "results/designs/c2_best/controller.json",
           "results/designs/acc_cascade/controller.json")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=9)
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--designs", nargs="+", default=list(DESIGNS))
    args = parser.parse_args()
    print(f"{args.pairs} pairs per row, medians; lanes = {LANES} runs per call, "
          "one at a time = Evaluator(lanes=1)")
    print(f"{'design':<44}{'threads':>8}{'one at a time s':>17}{'lanes s':>9}{'evals/s':>9}"
          f"{'x':>7}   pairs")
    for design in args.designs:
        controller = load(ROOT / design)
        for n_jobs in args.jobs:
            lanes, one = Evaluator(n_jobs=n_jobs), Evaluator(n_jobs=n_jobs, lanes=1)
            same = lanes.evaluate(controller).to_dict() == one.evaluate(controller).to_dict()
            if not same:
                raise SystemExit(f"{design}: the evaluations differ (lanes against one at a time)")
            t_one, t_lanes = paired(lambda: one.evaluate(controller),
                                    lambda: lanes.evaluate(controller), args.pairs)
            ratios = [a / b for a, b in zip(t_one, t_lanes)]
            print(f"{design:<44}{n_jobs:>8}{statistics.median(t_one):>17.4f}"
                  f"{statistics.median(t_lanes):>9.4f}{1 / statistics.median(t_lanes):>9.1f}"
                  f"{statistics.median(ratios):>7.2f}   {min(ratios):.2f}-{max(ratios):.2f}")
            lanes.executor.close()
            one.executor.close()
    print("every row: the same evaluation, bit for bit, both ways")


if __name__ == "__main__":
    main()
