"""Running a study file: every role's search, then the refinement.

:func:`run_study` is ``python -m tuner run``: it checks that the stored
studies were made by an equivalent file (:func:`check_resumable`), opens the
run log and the storage, and searches each role (C2 before C1 for target
``both``, C1 also from C2's best) in this process (:func:`tuner.search.run_role`)
or on several workers (:func:`tuner.workers.run_workers`), prints the
summary, and refines the best trials if the file asks (:mod:`tuner.refine`).

(Not ``tuner/run.py``: importing a module of that name would bind it over
the API's function ``tuner.run``.)
"""

from __future__ import annotations

import logging

import optuna

from objectives.evaluate import Evaluator
from objectives.uncertainty import write_sets_csv
from tuner import ahead
from tuner.cluster_url import cluster_problem, unreachable
from tuner.errors import InputError
from tuner.export import best_trial, summary
from tuner.runtime import StopOnInterrupt, close_log, run_settings, setup_log
from tuner.search import add_starts_after, open_role, run_role
from tuner.storage import read_definitions
from tuner.study import LoadedStudy, StudyFileError
from tuner.workers import run_workers

__all__ = ["check_cluster", "check_resumable", "existing_definitions", "run_study"]

log = logging.getLogger("tuner.run")


def existing_definitions(loaded: LoadedStudy) -> dict[str, dict | None]:
    """Stored definitions of the file's studies by role (None: not stored yet),
    read without writing anything."""
    study = loaded.study
    names = {role: study.study_name(role) for role in study.roles}
    try:
        stored = read_definitions(study.storage_url, list(names.values()))
    except Exception as exc:  # noqa: BLE001 - any database failure is the user's storage
        raise StudyFileError(f"{loaded.path}: field 'storage': cannot open "
                             f"{study.storage_url} ({type(exc).__name__}: {exc})".splitlines()[0]) from None
    return {role: stored[name] for role, name in names.items()}


def check_resumable(loaded: LoadedStudy) -> None:
    """A stored study must have been made by an equivalent study file."""
    for role, stored in existing_definitions(loaded).items():
        if stored is None:
            continue
        wanted = loaded.definition(role)
        if stored.get("plant") != wanted.get("plant"):
            # a digest of every model's numbers: name the plants, not the digests
            def plant_of(definition: dict) -> str:
                record = definition.get("plant")
                return "benchmark" if record is None else f"{record['name']!r} ({record['sha256'][:12]})"

            raise StudyFileError(
                f"{loaded.path}: field 'plant': the stored study '{loaded.study.study_name(role)}' "
                f"in {loaded.study.storage_url} was made for the plant and sets "
                f"{plant_of(stored)}, this file gives {plant_of(wanted)} (use another name or "
                "storage, or restore the plant and sets files)")
        for key in ("target", "role", "structure", "space", "objectives"):
            if stored.get(key) != wanted[key]:
                field = "space" if key == "space" else ("target" if key == "role" else key)
                raise StudyFileError(
                    f"{loaded.path}: field '{field}': the stored study "
                    f"'{loaded.study.study_name(role)}' in {loaded.study.storage_url} was made with "
                    f"{key} = {stored.get(key)!r}, this file says {wanted[key]!r} (use another "
                    "name or storage, or restore the file)")


def check_cluster(loaded: LoadedStudy, option: str | None = None) -> None:
    """The run's Dask scheduler (``option``, ``run --cluster``, else the file's
    ``cluster``) is an address and accepts a connection; checked before the
    storage is opened, so that a refused cluster leaves nothing written."""
    address = option or loaded.study.cluster
    if address is None:
        return
    where = "--cluster" if option else f"{loaded.path}: field 'cluster'"
    problem = cluster_problem(address)   # (the file's was checked as it was read, --cluster's not)
    if problem is None:
        reason = unreachable(address)
        if reason is None:
            return
        problem = (f"cannot reach the Dask scheduler at {address} ({reason}); start it with: "
                   "dask scheduler, or fix the address")
    raise InputError(f"{where}: {problem}")


def write_model_sets(loaded: LoadedStudy) -> None:
    """A plant's sets as a CSV of models beside the results (``model_sets.csv``,
    :func:`objectives.uncertainty.write_sets_csv`), so that the study can be
    reproduced with ``sets = "results/NAME/model_sets.csv"`` without drawing
    them again; nothing for the benchmark's shipped sets."""
    if loaded.models.is_benchmark:
        return
    path = loaded.study.results_dir / "model_sets.csv"
    loaded.study.results_dir.mkdir(parents=True, exist_ok=True)
    write_sets_csv({name: loaded.models.models[name] for name in ("M1", "M2")}, path)
    log.info("plant %s: its sets M1 (%d models) and M2 (%d) in %s", loaded.models.name,
             len(loaded.models.models["M1"]), len(loaded.models.models["M2"]), path)


def run_study(loaded: LoadedStudy, workers: int | None = None, cluster: str | None = None) -> int:
    """Run (or continue) every search of a study file; returns the exit code.

    ``workers`` processes (default: the file's ``workers``, 1) share each
    search, on a Dask cluster at ``cluster`` if given (:mod:`tuner.workers`).
    """
    settings = loaded.study
    check_cluster(loaded, cluster)
    check_resumable(loaded)
    workers = workers or settings.workers
    cluster = cluster or settings.cluster
    handler = setup_log(settings.results_dir)
    try:
        storage = settings.open_storage()
        evaluator = Evaluator(n_jobs=settings.n_jobs, models=loaded.models)
        write_model_sets(loaded)
        if (workers == 1 and cluster is None and settings.sampler_name == "cmaes"
                and settings.early_stopping_on
                and any(len(settings.objective_names(role)) == 1 for role in settings.roles)):
            ahead.prestart(evaluator.n_jobs)   # importing while the enqueued start is evaluated
        # The limits used, the file's or the run options'; several workers'
        # threads are their share of n_jobs (logged by tuner.workers).
        used = run_settings(settings, evaluator.n_jobs if workers == 1 and cluster is None
                            else settings.n_jobs, workers)
        shown = {key: ("default" if key == "n_jobs" else "none") if value is None else value
                 for key, value in used.items()}
        log.info("run %s: target %s, structure %s, sampler %s, storage %s; %s", settings.name,
                 settings.target, settings.structure, settings.sampler_name, settings.storage_url,
                 ", ".join(f"{key} {value}" for key, value in shown.items()))
        studies = {}
        with StopOnInterrupt() as stopper:
            # Target both: C2 first, then C1, which searches from the file's start
            # and then also evaluates C2's best (C2's constraints include Mnom's,
            # so it is a feasible C1 too). Started at C2's best, the C1 search
            # stalled there: on both_best nothing beat its V_nom 68.83 in 30,000
            # trials, where the search from the reference PID reached 67.49.
            for role in sorted(settings.roles, reverse=True):
                if workers == 1 and cluster is None:
                    studies[role] = run_role(loaded, role, storage, evaluator, stopper)
                else:
                    study, seed = open_role(loaded, role, storage, evaluator)
                    studies[role] = run_workers(loaded, role, study, seed, workers, cluster, stopper,
                                                 handler)
                if stopper.requested:
                    break
                best_c2 = best_trial(studies["C2"]) if role == "C1" and "C2" in studies else None
                if best_c2 is not None and best_c2.params:
                    add_starts_after(studies["C1"], loaded, "C1", evaluator, [
                        (f"best of {studies['C2'].study_name}, trial {best_c2.number}",
                         dict(best_c2.params))])
        _print_summary(loaded, studies)
        if settings.refine_top and not stopper.requested:
            from tuner.refine import refine_study  # (scipy and the surrogate: only to refine)

            refine_study(loaded, top=settings.refine_top)
        if stopper.requested:
            print("interrupted: every completed trial is saved; run the same command to continue")
            return stopper.exit_code
        return 0
    except KeyboardInterrupt:
        print("\ninterrupted: completed trials are saved, the current one is marked failed; "
              "run the same command to continue")
        return 130
    finally:
        ahead.release()
        close_log(handler)


def _print_summary(loaded: LoadedStudy, studies: dict[str, optuna.Study]) -> None:
    """The study file's summary (:func:`tuner.export.summary`), or where it is stored."""
    settings = loaded.study
    try:
        print("\n" + summary(settings.storage_url, settings.name, settings.target,
                             loaded.path, settings.results_dir))
    except InputError:  # a search of target both not started yet (interrupted before it)
        print(f"stored in {settings.storage_url}; run the same command to continue")

