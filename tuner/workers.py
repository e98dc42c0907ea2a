"""Many processes on one study: ``--workers N``, on this machine or a Dask cluster.

Each worker is a process that runs the study's search (:func:`tuner.search.run_role`)
against the shared storage, with its share of the threads and its own seed;
the process that starts them sets the study up first (the enqueued
controllers, once), then shows the study's progress from the storage until
they end. ``n_trials`` is the study's total: the storage refuses a trial
beyond it (:class:`tuner.search.TunerStorage`), so N workers stop at exactly
``n_trials`` trials.

Workers run as tasks of an executor with ``submit``: loky's process pool
(joblib's process backend) on this machine, or a ``dask.distributed.Client``
for a cluster; nothing else differs.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import numpy as np

__all__ = ["worker_seed", "worker_threads", "run_workers"]

log = logging.getLogger("tuner.run")


def worker_seed(seed: int | None, worker: int) -> int | None:
    """Worker ``worker``'s sampler seed: ``seed`` itself for worker 0,
    distinct ones derived from it for the others. None stays None (every
    process draws its own)."""
    if seed is None or worker == 0:
        return seed
    return int(np.random.SeedSequence([seed, worker]).generate_state(1)[0])


def worker_threads(n_jobs: int | None, workers: int, cores: int | None = None) -> int:
    """Threads per worker's evaluation: as the study file says, else the
    machine's cores shared out (at least one)."""
    if n_jobs is not None:
        return n_jobs
    return max(1, (cores or os.cpu_count() or 1) // workers)


def work(loaded: Any, role: str, seed: int | None, index: int, workers: int) -> dict[str, Any]:
    """One worker: search the role's stored study until it is done (a task
    of the executor; every argument pickles, so it runs on a cluster too)."""
    import optuna

    from objectives.evaluate import Evaluator
    from tuner.search import (_setup_log, _StopOnInterrupt, open_storage, search_role,
                              study_sampler)

    settings = loaded.study
    handler = _setup_log(settings.results_dir, label=f"worker {index + 1}/{workers}")
    try:
        storage = open_storage(settings)
        study = optuna.load_study(study_name=settings.study_name(role), storage=storage)
        study.sampler = study_sampler(study, loaded, worker_seed(seed, index))
        evaluator = Evaluator(n_jobs=worker_threads(settings.n_jobs, workers))
        started = time.monotonic()
        with _StopOnInterrupt(quiet=True) as stopper:
            search_role(loaded, role, study, evaluator, stopper, quiet=True)
        return {"worker": index, "seconds": time.monotonic() - started}
    finally:
        for name in ("tuner", "optuna", "objectives"):
            logging.getLogger(name).removeHandler(handler)
        handler.close()


class _Executor:
    """``submit`` on loky's process pool, or on a Dask cluster's client."""

    def __init__(self, workers: int, cluster: str | None):
        self.cluster = cluster
        if cluster is None:
            from joblib.externals.loky import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(max_workers=workers)
        else:
            from tuner.errors import InputError

            try:
                from distributed import Client
            except ImportError:
                raise InputError(f"--cluster {cluster} needs the package distributed "
                                 "(python -m pip install '.[cluster]')") from None
            try:
                self._pool = Client(cluster, timeout="20s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"cannot reach the Dask scheduler at {cluster} "
                                 f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
                                 "; start it with: dask scheduler") from None

    def submit(self, function, *args):
        if self.cluster is None:
            return self._pool.submit(function, *args)
        return self._pool.submit(function, *args, pure=False)

    def close(self, now: bool = False) -> None:
        if self.cluster is None:
            self._pool.shutdown(wait=not now, kill_workers=now)
        else:
            self._pool.close()


def run_workers(loaded: Any, role: str, study: Any, seed: int | None, workers: int,
                cluster: str | None, stopper: Any) -> Any:
    """Run ``workers`` workers on the role's ``study`` (created and enqueued
    by :func:`tuner.search.open_role`) and show its progress until they end."""
    from tqdm import tqdm

    from tuner.search import STOP_KEY, _record_last_run, storage_backend, stopped_by

    settings = loaded.study
    storage = storage_backend(study._storage)
    initial, best = storage.progress(study._study_id)
    remaining = None if settings.n_trials is None else max(settings.n_trials - initial, 0)
    if remaining == 0:
        print(f"{study.study_name}: already has {initial:,} trials (n_trials = "
              f"{settings.n_trials}); raise n_trials in {loaded.path} to continue")
        return study
    where = cluster or "this machine"
    threads = worker_threads(settings.n_jobs, workers)
    print(f"{study.study_name}: {workers} workers on {where}, {threads} thread"
          f"{'s' if threads > 1 else ''} each")
    log.info("%s: %d workers on %s", study.study_name, workers, where)
    executor = _Executor(workers, cluster)
    started = time.monotonic()
    bar = tqdm(total=remaining, desc=study.study_name, unit="trial", dynamic_ncols=True,
               bar_format="{desc}: {n_fmt}/{total_fmt} trials |{bar}| {elapsed}<{remaining}{postfix}"
               if remaining else "{desc}: {n_fmt} trials, {elapsed}{postfix}")
    asked = False
    futures: list = []
    try:
        futures = [executor.submit(work, loaded, role, seed, i, workers) for i in range(workers)]
        while not all(f.done() for f in futures):
            time.sleep(0.5)
            finished, best = storage.progress(study._study_id)
            bar.n = finished - initial
            minutes = max((time.monotonic() - started) / 60, 1e-9)
            bar.set_postfix_str(f"best feasible: {'none yet' if best is None else f'{best:.2f}'}, "
                                f"{bar.n / minutes:.0f}/min", refresh=True)
            if stopper.requested and not asked:   # every worker ends its current trial
                study.set_system_attr(STOP_KEY, time.time())
                asked = True
        for future in futures:
            future.result()   # a worker's error is the run's
        finished, _ = storage.progress(study._study_id)
        bar.n = finished - initial
        bar.refresh()
    finally:
        bar.close()
        executor.close(now=not all(f.done() for f in futures))
    elapsed = time.monotonic() - started
    why = stopped_by(stopper.requested, remaining is not None and finished - initial >= remaining,
                     settings.timeout, elapsed)
    _record_last_run(study, why, finished - initial, elapsed)
    return study
