"""Best feasible cost versus wall time: the default sampler beside random search.

Runs ``studies/c2_pid.toml`` twice at the same time, once with its sampler
(TPE) and once with random search, one core each, for the same wall time,
then prints the best feasible V_C2 (and V) reached after each checkpoint.

    python bench/search_progress.py [--minutes 15] [--checkpoints 2 5 15]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import optuna

ROOT = Path(__file__).resolve().parent.parent


def study_file(folder: Path, sampler: str, minutes: float) -> Path:
    base = tomllib.loads((ROOT / "studies" / "c2_pid.toml").read_text())
    name = f"progress_{sampler}"
    space = "\n".join(f"{k} = {v}" for k, v in base["space"].items())
    text = (f'name = "{name}"\nstorage = "sqlite:///{folder}/{name}.db"\ntarget = "c2"\n'
            f'structure = "pid"\nsampler = "{sampler}"\nseed = 1\nn_jobs = 1\n'
            f'n_trials = 100000\ntimeout = {minutes * 60}\n'
            f'enqueue = ["{ROOT}/studies/reference_pid.json"]\n[space]\n{space}\n')
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def best_after(storage: str, name: str, minutes: float) -> tuple[float | None, float | None, int]:
    study = optuna.load_study(study_name=name, storage=storage)
    trials = [t for t in study.get_trials(deepcopy=False) if t.datetime_complete]
    start = min(t.datetime_start for t in study.get_trials(deepcopy=False) if t.datetime_start)
    within = [t for t in trials if (t.datetime_complete - start).total_seconds() <= minutes * 60]
    feasible = [t for t in within if t.user_attrs.get("feasible")]
    best = min(feasible, key=lambda t: t.user_attrs["V_C2"], default=None)
    if best is None:
        return None, None, len(within)
    return best.user_attrs["V_C2"], best.user_attrs["V"], len(within)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=15.0)
    parser.add_argument("--checkpoints", type=float, nargs="+", default=[2, 5, 15])
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="search_progress_", dir=ROOT / "results"))
    runs = {}
    for sampler in ("tpe", "random"):
        path = study_file(folder, sampler, args.minutes)
        runs[sampler] = subprocess.Popen([sys.executable, "-m", "tuner", "run", str(path)],
                                         cwd=ROOT, stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL)
    for process in runs.values():
        process.wait()
    print(f"c2_pid, one core each, side by side, {args.minutes:g} min; best feasible "
          "V_C2 = V1 + 0.3 V2 (V with C1 = C2) and trials completed by then")
    print(f"{'minutes':>8}" + "".join(f"{s + ' V_C2':>14}{s + ' V':>12}{'trials':>8}" for s in runs))
    for minutes in args.checkpoints:
        row = f"{minutes:>8g}"
        for sampler in runs:
            name = f"progress_{sampler}"
            v_c2, v, n = best_after(f"sqlite:///{folder}/{name}.db", name, minutes)
            row += f"{v_c2 or float('nan'):>14.3f}{v or float('nan'):>12.3f}{n:>8d}"
        print(row)
    print(f"(studies in {folder})")


if __name__ == "__main__":
    main()
