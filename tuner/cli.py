"""Command line: ``python -m tuner COMMAND``.

Input errors print one line naming the file and the problem and exit with
code 2; infeasible or diverging designs are results, printed like any other.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import textwrap
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from tuner.build_notice import show_build_notices
from tuner.errors import InputError, storage_failure

if TYPE_CHECKING:
    from objectives.evaluate import Evaluation

# Start-up: this module imports only the standard library, tuner.errors and tuner.build_notice, so
# that --help and a bad argument answer at once; each command imports what it
# needs (numpy, scipy, casadi, optuna, pandas, matplotlib) in its function.

EXIT_INPUT_ERROR = 2
#: How the commands are started, as their help and messages name it.
PROG = "python -m tuner"



def _number(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_table(result: Evaluation) -> str:
    """A Table-I-style table: the 15 measures per set with the model that gave
    each worst value, the V's (dimensionless weighted sums) and feasibility."""
    from objectives import benchmark as bm

    header = (f"{'measure':<8}{'unit':<6}{'Mnom':>9}{'M1 worst':>10}  {'at':<7}"
              f"{'M2 worst':>9}  {'at':<7}")
    lines = [header, "-" * len(header)]
    for name in bm.MEASURE_NAMES:
        row = f"{name:<8}{bm.MEASURE_UNITS[name]:<6}"
        nominal = result.measures["nom"]
        row += f"{_number(None if nominal is None else nominal[name]):>9}"
        for set_name, width in (("M1", 10), ("M2", 9)):
            table = result.measures[set_name]
            row += (f"{_number(None if table is None else table[name]):>{width}}  "
                    f"{result.worst_model(set_name, name) or '-':<7}")
        lines.append(row.rstrip())
    lines.append("-" * len(header))
    for label, value, what in ((bm.V_NOM, result.V_nom, "Mnom"),
                               (bm.V1, result.V1, "worst over M1"),
                               (bm.V2, result.V2, "worst over M2"),
                               (bm.V, result.V, f"{bm.BETA_NOM} V_nom + V1 + {bm.BETA_2} V2"),
                               (bm.V_C2, result.V_C2, f"V1 + {bm.BETA_2} V2, C2's share")):
        lines.append(f"{label:<8}{_number(value, 3):>10}   ({what})")
    if result.feasible:
        lines.append("feasible: yes")
    else:
        lines.append(f"feasible: no ({len(result.violations)} violation"
                     f"{'s' if len(result.violations) != 1 else ''})")
        lines += [f"  - {v}" for v in result.violations]
    return "\n".join(lines)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def _whole_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def _positive_int(text: str) -> int:
    value = _whole_number(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _port(text: str) -> int:
    """A TCP port, 0 (any free one) to 65535."""
    value = _whole_number(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port from 0 to 65535, got {value}")
    return value


def _plant_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--plant", metavar="PLANT.toml", default="benchmark",
                        help="the plant to score on: a plant file (docs/plants.md) or the "
                             "built-in 'benchmark' (default)")
    parser.add_argument("--sets", metavar="SETS",
                        help="its uncertainty sets: a CSV of models or a TOML recipe (default: "
                             "the benchmark's, or its recipe drawn around --plant)")


def _models(args: argparse.Namespace, plant_option: str = "--plant: "):   # -> ModelSets
    """The plant and sets of ``--plant`` and ``--sets``; one-line errors."""
    from objectives.plant_file import PlantFileError
    from objectives.plant_models import load_model_sets
    from objectives.uncertainty import SetsFileError

    try:
        return load_model_sets(args.plant, args.sets)
    except PlantFileError as exc:
        raise InputError(f"{plant_option}{exc}") from None
    except SetsFileError as exc:
        raise InputError(f"--sets: {exc}") from None


def cmd_evaluate(args: argparse.Namespace) -> int:
    import json

    from objectives.controller import ControllerFileError, load
    from objectives.evaluate import Evaluator

    try:
        c2 = load(args.controller)
        c1 = load(args.c1) if args.c1 else None
    except ControllerFileError as exc:
        raise InputError(str(exc)) from None
    from objectives.controller import provenance_of
    from tuner.provenance import describe, mismatch

    for path, controller in ((args.controller, c2), (args.c1, c1)):
        record = None if controller is None else provenance_of(controller)
        if record is not None:   # stdout holds only the JSON object with --json
            print(f"{path}: {describe(record)}", file=sys.stderr if args.json else sys.stdout)
            problem = mismatch(controller)
            if problem:
                print(f"warning: {path}: {problem}", file=sys.stderr)
    evaluator = Evaluator(n_jobs=args.jobs, models=_models(args))
    for _ in range(args.repeat):
        result = evaluator.evaluate(c2, c1)
    if args.json:
        print(json.dumps(result.to_dict(), allow_nan=False))
    else:
        print(format_table(result))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from tuner.bench import run_benchmark

    run_benchmark(repeats=args.repeats, naive_samples=args.naive_samples)
    return 0


def _local_workers(args: argparse.Namespace) -> int:
    """How many workers ``run`` will have on this machine, from ``--workers``
    and ``--cluster`` or the study file's ``workers`` and ``cluster``, read
    without validating (1 whenever in doubt: the file is validated later)."""
    import tomllib

    if args.cluster:
        return 1
    try:
        raw = tomllib.loads(Path(args.study).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return 1
    workers = args.workers or raw.get("workers", 1)
    if raw.get("cluster") or not isinstance(workers, int) or isinstance(workers, bool):
        return 1
    return workers if 1 < workers <= 256 else 1


def cmd_run(args: argparse.Namespace) -> int:
    # The other workers' processes start first thing: they import (seconds)
    # while this one reads the study file, opens the storage and evaluates
    # the enqueued controllers, so all of them start searching together.
    workers = _local_workers(args)
    if workers > 1:
        from tuner import workers as local

        local.prestart(workers)
    finished = False
    try:
        from tuner.orchestration import run_study
        from tuner.study import load_study_file

        loaded = load_study_file(args.study)
        # Like the file's keys: n_trials and budget are the study's totals (a
        # larger value continues it), timeout and n_jobs are per search.
        overrides = {key: value for key, value in (
            ("n_trials", args.n_trials), ("timeout", args.timeout), ("n_jobs", args.jobs),
            ("budget", args.budget)) if value is not None}
        if overrides:
            loaded.study = loaded.study.model_copy(update=overrides)
        code = run_study(loaded, workers=args.workers, cluster=args.cluster)
        finished = True
        return code
    finally:
        if workers > 1:
            local.release(now=not finished)


def cmd_refine(args: argparse.Namespace) -> int:
    from tuner.refine import refine_study
    from tuner.study import load_study_file

    return refine_study(load_study_file(args.study), top=args.top, max_iterations=args.iterations)


def cmd_export(args: argparse.Namespace) -> int:
    from tuner.export import export
    from tuner.study import load_study_file

    loaded = load_study_file(args.study)
    study = loaded.study
    out_dir = Path(args.out) if args.out else study.results_dir
    c_form = args.c_form if args.format == "c" else None
    try:
        written = export(study.storage_url, study.name, study.target, out_dir, c_form,
                         loaded.models)
    except InputError as exc:
        raise InputError(f"{args.study}: {exc}") from None
    for path in written:
        print(path)
    from tuner.deploy import verdicts_in

    for line in verdicts_in(out_dir):
        print(line, file=sys.stderr if line.startswith("WARNING") else sys.stdout)
    return 0


def cmd_hinf(args: argparse.Namespace) -> int:
    import dataclasses

    from objectives.controller import PROVENANCE, save
    from objectives.evaluate import Evaluator
    from objectives.hinf import HinfDesign
    from tuner.provenance import provenance
    from tuner.spaces import SpaceError
    from tuner.study import load_study_file
    from tuner.warm_starts import hinf_start, require_cascaded

    loaded = load_study_file(args.study)
    try:
        require_cascaded(loaded.structure)
    except SpaceError as exc:
        raise InputError(f"{args.study}: {exc.message}") from None
    design = HinfDesign(method=args.method, shaping_gain=args.shaping_gain,
                        gamma_factor=args.gamma_factor, bandwidth_hz=args.bandwidth_hz,
                        control_weight=args.control_weight)
    try:
        fit, _ = hinf_start(loaded.structure, loaded.space, design, args.order,
                            loaded.models.nominal.parameters)   # the study's own plant
    except ValueError as exc:
        raise InputError(f"{args.study}: {exc}") from None
    name = f"{loaded.study.structure} fitted to the H-infinity design"
    spec = {**fit.controller.spec, "name": name,
            "description": f"{name} ({design}, reduced to order {args.order or loaded.structure.order} "
                           f"by balanced truncation; fit RMS {fit.rms:.3g}): python -m tuner hinf "
                           f"{args.study}",
            PROVENANCE: provenance(loaded.structure.name, fit.params, loaded.space).to_dict()}
    controller = dataclasses.replace(fit.controller, spec=spec)
    out = Path(args.out) if args.out else loaded.study.results_dir / "hinf.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    save(controller, out)
    result = Evaluator(n_jobs=args.jobs, models=loaded.models).evaluate(controller)
    print(out)
    print(f"fit RMS {fit.rms:.3f} (log magnitude and phase [rad] over 0.1-950 Hz)")
    print(f"V_C2 {_number(result.V_C2)}, feasible: {'yes' if result.feasible else 'no'}"
          + ("" if result.feasible else f" ({len(result.violations)} violations, first: "
             f"{result.violations[0]})"))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from tuner.export import summary
    from tuner.study import load_study_file

    study = load_study_file(args.study).study
    try:
        print(summary(study.storage_url, study.name, study.target, args.study, study.results_dir))
    except InputError as exc:
        raise InputError(f"{args.study}: {exc}") from None
    return 0


def cmd_dashboard(args: argparse.Namespace) -> int:
    from tuner.dashboard import serve
    from tuner.study import load_study_file

    serve(load_study_file(args.study), host=args.host, port=args.port)
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from objectives.evaluate import Evaluator
    from tuner.compare import compare_files

    report = compare_files(args.controllers, args.out, Evaluator(models=_models(args)))
    for line in report.summary:
        print(line)
    for path in report.files:
        print(path)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from tuner.report import report_controller_files, report_study_file

    if Path(args.input).suffix.lower() == ".toml":
        if args.c1:
            raise InputError(f"{args.input}: --c1 is for controller files; a study report shows "
                             "the study's own best controllers")
        if args.plant != "benchmark" or args.sets:
            raise InputError(f"{args.input}: --plant and --sets are for controller files; a "
                             "study report uses the study file's own plant and sets")
        report = report_study_file(args.input, args.out)
    else:
        from objectives.evaluate import Evaluator

        report = report_controller_files(args.input, args.c1, args.out,
                                         Evaluator(models=_models(args)))
    for path in report.files:
        print(path)
    for note in report.notes:
        print(f"note: {note}", file=sys.stderr)
    return 0


def cmd_plant(args: argparse.Namespace) -> int:
    from tuner.plant_report import check_plant, write_plant_report

    models = _models(args, plant_option="")   # the plant file is the argument
    if args.sets:
        note = f"sets: {args.sets}"
    elif models.is_benchmark:
        note = "sets: the benchmark's M1 and M2 (BENCHMARK.md §7)"
    else:
        note = ("sets: M1 and M2 drawn around this plant by the benchmark's recipe "
                "(BENCHMARK.md §7), as a study without 'sets' draws them")
    sets = {name: models.models[name] for name in ("M1", "M2")}
    out_dir = Path(args.out) if args.out else Path("results") / f"plant_{models.name}"
    report = write_plant_report(check_plant(models.name, models.nominal, sets, [note]), out_dir)
    print(report.text)
    for path in report.files:
        print(path)
    return 0


class _Parser(argparse.ArgumentParser):
    """A command's parser whose description may be written only when its help
    is shown (``describe``): ``run``'s lists the structures and samplers,
    which would otherwise import optuna, cmaes and scipy for every command.

    Its help ends with the epilog of :func:`_examples`, kept line by line
    (RawDescriptionHelpFormatter); the description is filled to the
    terminal's width here, as argparse's default formatter fills it. A usage
    error is one line and exit code 2."""

    def __init__(self, *args, describe: Callable[[], str] | None = None, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)
        self._describe = describe

    def format_help(self) -> str:
        if self._describe is not None:
            self.description, self._describe = self._describe(), None
        if self.description:
            self.description = textwrap.fill(" ".join(self.description.split()),
                                             shutil.get_terminal_size().columns - 2)
        return super().format_help()

    def error(self, message: str) -> NoReturn:
        # argparse prints the whole usage (several lines for run) before the message.
        self.exit(EXIT_INPUT_ERROR, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def _examples(*commands: str) -> str:
    """A help epilog: the example command lines, each to copy as it is."""
    return (f"example{'s' if len(commands) > 1 else ''}:\n"
            + "\n".join(f"  {PROG} {command}" for command in commands))


def _run_description() -> str:
    from tuner.sampler_kinds import sampler_help
    from tuner.spaces import structure_help

    return ("Run the Optuna search of a study file. Running it again continues the "
            "stored study; Ctrl-C stops after the current trial. "
            f"Structures: {structure_help()}. Samplers: {sampler_help()}.")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Tune and evaluate controllers for the flexible-manipulator benchmark.",
        epilog=_examples("run studies/quick.toml", "show studies/quick.toml",
                         "evaluate studies/reference_pid.json"))
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                     parser_class=_Parser)

    evaluate = commands.add_parser(
        "evaluate", help="score a controller on the benchmark (cost V and feasibility)",
        description="Score a design: C2 over Mnom, M1, M2 and the robustness runs; "
                    "C1 (default: the same controller) over Mnom.",
        epilog=_examples("evaluate studies/reference_pid.json",
                         "evaluate results/designs/both_best/controller_c2.json "
                         "--c1 results/designs/both_best/controller_c1.json"))
    evaluate.add_argument("controller", metavar="C2.json", help="controller file for C2")
    evaluate.add_argument("--c1", metavar="C1.json", help="controller file for C1 (default: C2)")
    evaluate.add_argument("--json", action="store_true", help="print one JSON object")
    evaluate.add_argument("--repeat", type=_positive_int, default=1, metavar="N",
                          help="evaluate N times in this process, print once (for timing)")
    evaluate.add_argument("--jobs", type=_positive_int, default=None, metavar="N",
                          help="parallel runs (default: all cores)")
    _plant_options(evaluate)
    evaluate.set_defaults(handler=cmd_evaluate)

    run = commands.add_parser("run", help="run (or continue) a tuning study",
                              describe=_run_description,
                              epilog=_examples("run studies/quick.toml --n-trials 200",
                                               "run studies/quick.toml --timeout 60 --jobs 1"))
    run.add_argument("study", metavar="STUDY.toml", help="study file, e.g. studies/quick.toml")
    run.add_argument("--workers", type=_positive_int, metavar="N",
                     help="processes on the study, each with its share of the cores "
                          "(default: the file's workers, 1)")
    run.add_argument("--n-trials", type=_positive_int, metavar="N",
                     help="the study's total trials, the stored ones included: a larger value "
                          "continues it (default: the file's n_trials)")
    run.add_argument("--timeout", type=_positive_float, metavar="SECONDS",
                     help="wall-time limit of each search of this run (default: the file's "
                          "timeout)")
    run.add_argument("--jobs", type=_positive_int, metavar="N",
                     help="cores per search: threads per evaluation, or processes evaluating "
                          "CMA-ES samples ahead (default: the file's n_jobs, all cores)")
    run.add_argument("--budget", type=_positive_float, metavar="RUNS",
                     help="simulated run-equivalents (27 s of closed loop each) per search, "
                          "counting the stored trials' (default: the file's budget)")
    run.add_argument("--cluster", metavar="tcp://HOST:8786",
                     help="run the workers on this Dask scheduler's cluster (default: the "
                          "file's cluster; none: this machine)")
    run.set_defaults(handler=cmd_run)

    refine = commands.add_parser(
        "refine", help="polish the best trials by gradients of a smooth surrogate",
        description="L-BFGS-B on the smooth surrogate of the study's objective from its best "
                    "feasible trials; a result is kept, as a new trial, only if it is feasible "
                    "and better under the true evaluator.",
        epilog=_examples("refine studies/quick.toml --top 3"))
    refine.add_argument("study", metavar="STUDY.toml")
    refine.add_argument("--top", type=_positive_int, default=3, metavar="K",
                        help="how many of the best feasible trials (default 3)")
    refine.add_argument("--iterations", type=_positive_int, default=30, metavar="N",
                        help="L-BFGS-B iterations per trial at most (default 30)")
    refine.set_defaults(handler=cmd_refine)

    export = commands.add_parser(
        "export", help="write the best controller, Pareto and trial tables of a study",
        description="Write best_controller.json, pareto.csv, trials.csv and coefficients.txt "
                    "to results/<name>/ (or --out); for target both best_controller_c1.json "
                    "(C1, for Mnom) and best_controller_c2.json (C2, for M1 and M2), and "
                    "the tables per role. Each controller file's description says which "
                    "study, trial and V's it came from. Also every controller part's "
                    "deployable forms (second-order sections, state space, transfer "
                    "function) in forms.json, each checked by the evaluator in float64 and "
                    "rounded to float32 (deploy.md, checks.csv; a failing form is named on "
                    "stderr with the form to use), controller.py (python-control) and "
                    "controller.m (MATLAB).",
        epilog=_examples("export studies/quick.toml",
                         "export studies/c2_best.toml --format c --c-form ss"))
    export.add_argument("study", metavar="STUDY.toml")
    export.add_argument("--out", metavar="DIR", help="output folder (default results/<name>)")
    export.add_argument("--format", choices=("c",), default=None,
                        help="also write C code: NAME_ROLE.h and NAME_ROLE.c (double and float "
                             "step and reset functions; saturation left to the caller)")
    export.add_argument("--c-form", choices=("sos", "ss"), default="sos",
                        help="the C code's form: second-order sections (default) or state space")
    export.set_defaults(handler=cmd_export)

    hinf = commands.add_parser(
        "hinf", help="a warm start: the study's cascaded structure fitted to an H-infinity design",
        description="Design an H-infinity controller on the linearized nominal plant "
                    "(objectives/hinf.py), reduce it to the structure's order by balanced "
                    "truncation, fit the study's pid+<section>+.. structure to its frequency "
                    "response inside the study's space, write that controller file and print its "
                    "V_C2. List the file in the study's enqueue to start the search there "
                    "(docs/hinf.md).",
        epilog=_examples("hinf studies/c2_best.toml", "hinf studies/c2_best.toml --shaping-gain 0.8"))
    hinf.add_argument("study", metavar="STUDY.toml")
    hinf.add_argument("--out", metavar="FILE",
                      help="controller file to write (default results/<name>/hinf.json)")
    hinf.add_argument("--method", choices=("loop_shaping", "mixed_sensitivity"),
                      default="loop_shaping",
                      help="Glover-McFarlane loop shaping of the reference PID (default) or "
                           "mixed sensitivity S/KS/SG")
    hinf.add_argument("--shaping-gain", type=_positive_float, default=1.2, metavar="G",
                      help="loop shaping: the weight is G times the reference PID (default 1.2)")
    hinf.add_argument("--gamma-factor", type=_positive_float, default=1.2, metavar="F",
                      help="loop shaping: gamma over gamma_min, > 1 (default 1.2)")
    hinf.add_argument("--bandwidth-hz", type=_positive_float, default=3.0, metavar="HZ",
                      help="mixed sensitivity: the sensitivity weight's bandwidth (default 3)")
    hinf.add_argument("--control-weight", type=_positive_float, default=0.01, metavar="W",
                      help="mixed sensitivity: the control weight, per Nm/rad (default 0.01)")
    hinf.add_argument("--order", type=_positive_int, default=None, metavar="N",
                      help="balanced truncation's order (default: the structure's)")
    hinf.add_argument("--jobs", type=_positive_int, default=None, metavar="N",
                      help="parallel runs of the evaluation (default: all cores)")
    hinf.set_defaults(handler=cmd_hinf)

    show = commands.add_parser("show", help="summarize a study: trials, feasible share, best",
                               epilog=_examples("show studies/quick.toml"))
    show.add_argument("study", metavar="STUDY.toml")
    show.set_defaults(handler=cmd_show)

    dashboard = commands.add_parser(
        "dashboard", help="watch a study in optuna-dashboard (best trial: the feasible best)",
        description="Serve optuna-dashboard on the study file's storage. Its Best Trial is "
                    "the best feasible trial (plain optuna-dashboard ignores constraints "
                    "there); infeasible trials are gray in its plots.",
        epilog=_examples("dashboard studies/quick.toml --port 8080"))
    dashboard.add_argument("study", metavar="STUDY.toml")
    dashboard.add_argument("--host", default="127.0.0.1",
                           help="address to listen on (default 127.0.0.1, this machine only)")
    dashboard.add_argument("--port", type=_port, default=8080,
                           help="port (default 8080; 0: any free port)")
    dashboard.set_defaults(handler=cmd_dashboard)

    report = commands.add_parser(
        "report", help="figures, tables and an HTML page for a controller or a study",
        description="Write paper-style PNG figures (time responses, controller Bode plot, loop "
                    "gain with margins, plant responses; for a study also the optimization "
                    "history, Pareto set and parameter importances), tables.md and index.html. "
                    "A study file (.toml) is reported through its best feasible controller(s).",
        epilog=_examples("report studies/reference_pid.json", "report studies/quick.toml"))
    report.add_argument("input", metavar="C2.json|STUDY.toml",
                        help="controller file (C2, and C1 unless --c1) or study file")
    report.add_argument("--c1", metavar="C1.json", help="controller file for C1 (default: C2)")
    report.add_argument("--out", metavar="DIR",
                        help="output folder (default results/<name>/report, <name> the study "
                             "name or the controller file's stem)")
    _plant_options(report)
    report.set_defaults(handler=cmd_report)

    compare = commands.add_parser(
        "compare", help="several designs side by side: overlaid figures, Tables I and II",
        description="Evaluate each controller file (C1 = C2) and write one page, in the "
                    "report's format: Table II and Table I of every design side by side, "
                    "loop margins, and overlaid time responses (Mnom, each design's worst "
                    "M1 and M2 model), controller Bode plots and loop gains.",
        epilog=_examples("compare studies/reference_pid.json "
                         "results/designs/c2_best/controller.json"))
    compare.add_argument("controllers", nargs="+", metavar="CONTROLLER.json",
                         help="two or more controller files")
    compare.add_argument("--out", metavar="DIR", help="output folder (default results/compare)")
    _plant_options(compare)
    compare.set_defaults(handler=cmd_compare)

    plant = commands.add_parser(
        "plant", help="check a plant file: resonances, antiresonances and Bode plots",
        description="Linearize the plant at each gear slope (low, mid, high) and list its "
                    "resonances (eigenvalues) and antiresonances (zeros of motor torque to "
                    "motor angle): natural and damped frequency and damping ratio of the "
                    "nominal model, and their range over the model sets. Writes plant.md and "
                    "plant.png (Bode magnitude of motor torque to motor angle and to tool "
                    "position at the low and high slope, the sets' models in grey), to compare "
                    "with a measured frequency response before tuning.",
        epilog=_examples("plant benchmark", "plant my_axis.toml --sets my_sets.toml --out "
                         "results/my_axis_check"))
    plant.add_argument("plant", metavar="PLANT.toml",
                       help="plant file, or the word benchmark for the built-in plant")
    plant.add_argument("--sets", metavar="SETS",
                       help="model sets file for the spread (default: the benchmark's M1 and "
                            "M2 for its own plant, the benchmark's recipe drawn around another)")
    plant.add_argument("--out", metavar="DIR",
                       help="output folder (default results/plant_<name>)")
    plant.set_defaults(handler=cmd_plant)

    bench = commands.add_parser(
        "bench", help="measure full evaluations per second",
        description="Full evaluations per second on all cores and on one core, beside "
                    "the naive per-sample solve_ivp loop (extrapolated from a short slice).",
        epilog=_examples("bench --repeats 11"))
    bench.add_argument("--repeats", type=_positive_int, default=7, metavar="N",
                       help="timed evaluations per setting; medians are printed (default 7)")
    bench.add_argument("--naive-samples", type=_positive_int, default=200, metavar="N",
                       help="samples of the naive loop to time (default 200)")
    bench.set_defaults(handler=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run a command; returns its exit code. A reader of stdout that goes
    away (``show STUDY | head -1``) ends it quietly, with exit code 0."""
    try:
        try:
            return _command(argv)
        finally:   # output still buffered meets the closed pipe here
            sys.stdout.flush()
    except BrokenPipeError:
        # As Python's documentation of SIGPIPE recommends: stdout to devnull,
        # so that the flush at exit does not fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def one_line(message: str) -> str:
    """``message`` with its control characters escaped (a path given with a
    carriage return or newline in it), so that an error stays one line."""
    return "".join(c if c.isprintable() or c == " " else repr(c)[1:-1] for c in message)


def _quiet_storage_failures(hook: threading.ExceptHookArgs) -> None:
    """A storage failure in a background thread (Optuna's trial heartbeat,
    when the disk is full) is one warning line: the main thread meets the
    same failure at its next write and reports it as the error."""
    message = storage_failure(hook.exc_value) if hook.exc_value is not None else None
    if message is None:
        threading.__excepthook__(hook)
    else:
        print(f"warning: a background write failed: {message.split(' (')[0]}", file=sys.stderr)


def _command(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name, value in vars(args).items():   # no path or name may hold one (open() refuses)
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, str) and "\0" in item:
                print(f"{parser.prog} {args.command}: error: {name}: '{one_line(item)}' holds a NUL "
                      "byte, which no file name can hold", file=sys.stderr)
                return EXIT_INPUT_ERROR
    lanes = os.environ.get("TUNER_LANES", "").strip()
    if lanes not in ("", "1", "4"):   # read by objectives.evaluate.Evaluator
        print(f"{parser.prog} {args.command}: error: TUNER_LANES={lanes!r}: use 4 (runs side by "
              "side, the default) or 1 (one run at a time)", file=sys.stderr)
        return EXIT_INPUT_ERROR
    threading.excepthook = _quiet_storage_failures
    show_build_notices()   # the first use of a controller order compiles its loop: say so
    try:
        return args.handler(args)
    except InputError as exc:
        print(f"{parser.prog} {args.command}: error: {one_line(str(exc))}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except BrokenPipeError:   # stdout's reader went away: see main
        raise
    except OSError as exc:  # a path the user gave cannot be written or read
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{parser.prog} {args.command}: error: {one_line(f'{where}{exc.strerror or exc}')}",
              file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        message = storage_failure(exc)
        if message is None:
            raise
        print(f"{parser.prog} {args.command}: error: {one_line(message)}", file=sys.stderr)
        return EXIT_INPUT_ERROR
