"""The deployable forms of every committed design (results/designs/*/), checked.

For each design folder: its controller(s) (``controller.json``, or
``controller_c2.json`` with ``controller_c1.json``), every part's forms
written, read back and scored as ``python -m tuner export`` does
(:func:`tuner.deploy.write_forms`, into ``--out``/NAME), then one markdown
table row per part and form: V in float64 and float32, the pole shift and
the verdict. docs/deploy.md shows its output.

    python bench/deploy_forms.py [--out /tmp/deploy_forms]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from objectives.controller import load  # noqa: E402
from objectives.evaluate import Evaluator  # noqa: E402
from tuner import deploy  # noqa: E402


def design_of(folder: Path) -> deploy.Design:
    """The design of a results/designs folder, by role."""
    if (folder / "controller.json").exists():
        return {"C2": load(folder / "controller.json")}
    return {"C1": load(folder / "controller_c1.json"), "C2": load(folder / "controller_c2.json")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="/tmp/deploy_forms", help="where the forms are written")
    args = parser.parse_args()
    evaluator = Evaluator()
    print("| design | part | order | form | V float64 | V float32 | pole shift float64 "
          "| float32 | verdict |")
    print("|---|---|---|---|---|---|---|---|---|")
    for folder in sorted(p for p in (ROOT / "results" / "designs").iterdir() if p.is_dir()):
        design = design_of(folder)
        out = Path(args.out) / folder.name
        out.mkdir(parents=True, exist_ok=True)
        _, checks = deploy.write_forms(folder.name, design, out, evaluator)
        orders = {name: part.order for name, part in deploy.parts_of(design).items()}
        for c in checks:
            def shown(v, feasible):
                return ("-" if v is None else f"{v:.4f}") + ("" if feasible else " (infeasible)")
            print(f"| {folder.name} | {c.part} | {orders[c.part]} | {c.form} "
                  f"| {shown(c.V64, c.feasible64)} | {shown(c.V32, c.feasible32)} "
                  f"| {c.shift64:.1e} | {c.shift32:.1e} | {c.verdict()} |")


if __name__ == "__main__":
    main()
