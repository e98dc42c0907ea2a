"""Print results/README.md's Table II and Table I (M1) from the committed designs.

    python bench/results_tables.py

Reads ``results/designs/*/evaluate.json`` (the ``evaluate --json`` output each
design was committed with) and ``meta.json`` (how it was found), in the order
of :data:`ORDER`; prints two Markdown tables.
"""

from __future__ import annotations

import json
from pathlib import Path

from objectives import benchmark as bm

DESIGNS = Path(__file__).resolve().parent.parent / "results" / "designs"
ORDER = ("reference_pid", "c2_pid", "c2_best", "both_best", "acc_best", "acc_cascade")


def main() -> None:
    rows = []
    for name in ORDER:
        folder = DESIGNS / name
        rows.append((name, json.loads((folder / "evaluate.json").read_text()),
                     json.loads((folder / "meta.json").read_text())))
    print("| design | V_nom | V1 | V2 | V | feasible | structure | order | trials | wall | reproduce |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, result, meta in rows:
        print(f"| [{meta['label']}](designs/{name}/) | {result['V_nom']:.3f} | {result['V1']:.3f} | "
              f"{result['V2']:.3f} | **{result['V']:.3f}** | {'yes' if result['feasible'] else 'no'} | "
              f"{meta['structure']} | {meta['order']} | {meta['trials']} | {meta['wall']} | "
              f"`{meta['command']}` |")
    print()
    print("| measure | unit | " + " | ".join(meta["label"] for _, _, meta in rows) + " |")
    print("|---|---|" + "---|" * len(rows))
    for measure in bm.MEASURE_NAMES:
        values = " | ".join(f"{result['measures']['M1'][measure]:.3f}" for _, result, _ in rows)
        print(f"| {measure} | {bm.MEASURE_UNITS[measure]} | {values} |")
    values = " | ".join(f"{result['V1']:.2f}" for _, result, _ in rows)
    print(f"| V1 | | {values} |")


if __name__ == "__main__":
    main()
