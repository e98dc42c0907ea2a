"""Many processes on one study: ``--workers N``, on this machine or a Dask cluster.

Each worker is a process that runs the study's search (:func:`tuner.search.search_role`)
against the shared storage, with its share of the threads and its own seed;
the process that starts them sets the study up first (the enqueued
controllers, once), then searches as the first worker (on this machine) and
shows the study's progress from the storage until they all end. ``n_trials``
is the study's total: the storage refuses a trial beyond it
(:class:`tuner.storage.TunerStorage`), so N workers stop at exactly
``n_trials`` trials.

Workers run as tasks of an executor with ``submit``: loky's process pool
(joblib's process backend) on this machine, or a ``dask.distributed.Client``
for a cluster; nothing else differs.

Start-up: a worker process spends seconds importing (optuna, scipy, casadi,
SQLAlchemy and alembic) before its first trial. ``python -m tuner run`` starts
the processes of a run on this machine first thing (:func:`prestart`, from
the command line's ``--workers`` and the study file's ``workers``), so that
they import while this process reads the study file, opens the storage and
evaluates the enqueued controllers; :func:`run_workers` then submits to them,
and for target ``both`` the second search reuses them. :func:`release` ends
them (the command line's last step, whatever happened).
"""

from __future__ import annotations

import logging
import os
import time
from typing import TYPE_CHECKING, Any

# For the hints only: this module is imported first thing (prestart), so the
# search's modules (optuna, SQLAlchemy, casadi) are imported where they run.
if TYPE_CHECKING:
    import optuna
    from optuna.trial import FrozenTrial

    from tuner.eta import EtaBar
    from tuner.runtime import StopOnInterrupt
    from tuner.storage import TunerStorage
    from tuner.study import LoadedStudy

__all__ = ["worker_threads", "run_workers", "prestart", "release"]

log = logging.getLogger("tuner.run")


def worker_threads(n_jobs: int | None, workers: int, cores: int | None = None) -> int:
    """Threads per worker's evaluation: as the study file says, else the
    machine's cores shared out (at least one)."""
    if n_jobs is not None:
        return n_jobs
    return max(1, (cores or os.cpu_count() or 1) // workers)


def work(loaded: LoadedStudy, role: str, seed: int | None, index: int, workers: int,
         submitted: float | None = None) -> dict[str, Any]:
    """One worker: search the role's stored study until it is done (a task
    of the executor; every argument pickles, so it runs on a cluster too).
    ``submitted``: when the task was submitted (``time.time()``), for the
    run log's line on how long the worker took to start."""
    entered = time.time()
    import optuna

    from objectives.evaluate import Evaluator
    from tuner.runtime import StopOnInterrupt, close_log, setup_log
    from tuner.search import search_role, study_sampler, worker_seed

    settings = loaded.study
    handler = setup_log(settings.results_dir, label=f"worker {index + 1}/{workers}")
    try:
        storage = settings.open_storage()
        study = optuna.load_study(study_name=settings.study_name(role), storage=storage)
        study.sampler = study_sampler(study, loaded, worker_seed(seed, index))
        evaluator = Evaluator(n_jobs=worker_threads(settings.n_jobs, workers),
                              models=loaded.models)
        if submitted is not None:   # the process's start and imports, or only the queue's
            # (on a cluster, the difference of two machines' clocks as well)
            log.info("process %d: searching %.1f s after the worker was submitted (%.1f s "
                     "until the task began, %.1f s for storage, study and sampler)", os.getpid(),
                     time.time() - submitted, entered - submitted, time.time() - entered)
        started = time.monotonic()
        with StopOnInterrupt(quiet=True) as stopper:
            search_role(loaded, role, study, evaluator, stopper, quiet=True)
        return {"worker": index, "seconds": time.monotonic() - started}
    finally:
        close_log(handler)


def _warm_up() -> None:
    """A new worker process's first step (loky's initializer): import what a
    worker needs before its first trial, while the run is still setting up.
    SIGINT stays ignored between searches (see :func:`_spawn`)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        # What RDBStorage imports when it opens a storage (its schema-version check).
        import alembic.command  # noqa: F401
        import alembic.migration  # noqa: F401
        import alembic.script  # noqa: F401
        import optuna  # noqa: F401
        import sqlalchemy.dialects.sqlite  # noqa: F401

        import objectives.evaluate  # noqa: F401
        import tuner.search  # noqa: F401  (objective, runtime, study, spaces, samplers, storage)
    except Exception:   # noqa: BLE001 - the task itself reports what is missing
        pass


def _spawn(workers: int) -> Any:
    """loky's pool of ``workers`` processes, started now, with SIGINT ignored
    from their first instruction on: Ctrl-C in the terminal reaches every
    process of the run, and one still starting up would print a
    KeyboardInterrupt traceback and die. Only the process that started them
    decides on Ctrl-C; it asks the workers to stop through the storage (a
    worker's search handles SIGINT itself all the same, see :func:`work`)."""
    import signal
    import threading

    from joblib.externals.loky import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=workers, initializer=_warm_up)
    here = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if here else None
    try:   # (an ignored signal stays ignored in a child, through exec)
        pool.submit(os.getpid)   # loky spawns its processes at the first task
    finally:
        if here:
            signal.signal(signal.SIGINT, previous)
    return pool


#: Worker processes started by :func:`prestart`, not yet ended by :func:`release`.
_prestarted: dict[str, Any] = {}


def prestart(workers: int) -> None:
    """Start the ``workers - 1`` processes of a run of ``workers`` workers
    on this machine now (this process is worker 1), so that their imports
    overlap this process's set-up; :func:`run_workers` uses them."""
    if workers < 2 or _prestarted:
        return
    _prestarted.update(pool=_spawn(workers - 1), processes=workers - 1)


def release(now: bool = False) -> None:
    """End the processes :func:`prestart` started (``now``: kill them).

    Either way this waits for loky's manager thread, which frees the pool's
    queues: a process that exits before it does leaves loky's resource
    tracker to warn about leaked semaphores, a stray line after the error."""
    pool = _prestarted.pop("pool", None)
    _prestarted.clear()
    if pool is not None:
        pool.shutdown(wait=True, kill_workers=now)


class _Executor:
    """``submit`` on loky's process pool, or on a Dask cluster's client.

    On this machine, the processes :func:`prestart` started if there are as
    many: closed without ``now``, they stay for the next search of the run
    (:func:`release` ends them)."""

    def __init__(self, workers: int, cluster: str | None):
        self.cluster = cluster
        self._shared = False
        if cluster is None:
            if _prestarted.get("processes") == workers:
                self._pool, self._shared = _prestarted["pool"], True
            else:
                self._pool = _spawn(workers)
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
        if self._shared:
            if now:   # a worker may still be searching: end them, the next search starts afresh
                release(now=True)
        elif self.cluster is None:
            self._pool.shutdown(wait=not now, kill_workers=now)
        else:
            self._pool.close()


def run_workers(loaded: LoadedStudy, role: str, study: optuna.Study, seed: int | None,
                workers: int, cluster: str | None, stopper: StopOnInterrupt,
                log_handler: logging.Handler | None = None) -> optuna.Study:
    """Run ``workers`` workers on the role's ``study`` (created and enqueued
    by :func:`tuner.search.open_role`, with its sampler) and show its
    progress until they end.

    On this machine, this process is the first worker and starts the others
    (or submits to those :func:`prestart` started): it searches while they
    start up (about 2-3 s of imports each, started in parallel with this
    process's own when ``python -m tuner run`` prestarted them). On a
    cluster, all run there and this process only watches. ``log_handler``:
    the run log, whose lines of this process's trials get its worker label.
    """
    from objectives.evaluate import Evaluator
    from tuner.eta import EtaBar, trials_format
    from tuner.runtime import STOP_KEY, label_log, record_last_run, run_settings, stopped_by
    from tuner.search import search_role
    from tuner.storage import storage_backend

    settings = loaded.study
    storage = storage_backend(study._storage)
    initial, best = storage.progress(study._study_id)
    remaining = None if settings.n_trials is None else max(settings.n_trials - initial, 0)
    if remaining == 0:
        print(f"{study.study_name}: already has {initial:,} trials (n_trials = "
              f"{settings.n_trials}); raise n_trials in {loaded.path} (or run --n-trials N) "
              "to continue")
        return study
    where = cluster or "this machine"
    threads = worker_threads(settings.n_jobs, workers)
    print(f"{study.study_name}: {workers} workers on {where}, {threads} thread"
          f"{'s' if threads > 1 else ''} each")
    log.info("%s: %d workers on %s, %d threads each", study.study_name, workers, where, threads)
    here = 1 if cluster is None else 0   # this process is worker 1, or none
    executor = _Executor(workers - here, cluster) if workers > here else None
    started = time.monotonic()
    bar = EtaBar(total=remaining, desc=study.study_name, unit="trial", dynamic_ncols=True,
                 timeout=settings.timeout, bar_format=trials_format(remaining, settings.timeout))
    watch = _Watch(study, storage, bar, initial, started, stopper, STOP_KEY)
    futures: list = []
    try:
        if executor is not None:
            futures = [executor.submit(work, loaded, role, seed, i, workers, time.time())
                       for i in range(here, workers)]
        if here:
            if log_handler is not None:
                label_log(log_handler, f"worker 1/{workers}")
            try:
                search_role(loaded, role, study, Evaluator(n_jobs=threads, models=loaded.models),
                            stopper, quiet=True,
                            callbacks=[watch])
            finally:
                if log_handler is not None:
                    label_log(log_handler, None)
            if stopper.requested:
                watch.ask_to_stop()
        while not all(f.done() for f in futures):
            time.sleep(0.5)
            watch.update()
        for future in futures:
            future.result()   # a worker's error is the run's
        watch.update(force=True)
    finally:
        try:
            if not all(f.done() for f in futures):
                watch.ask_to_stop()   # this process failed: the others end too
        finally:   # even if the storage cannot take the request: no worker outlives the run
            bar.close()
            if executor is not None:
                executor.close(now=not all(f.done() for f in futures))
    elapsed = time.monotonic() - started
    finished = watch.finished
    why = stopped_by(stopper.requested, remaining is not None and finished - initial >= remaining,
                     settings.timeout, elapsed)
    record_last_run(study, why, finished - initial, elapsed,
                    run_settings(settings, threads, workers))
    return study


class _Watch:
    """The study's progress bar, from the storage (every worker's trials),
    and the stop request to the workers on Ctrl-C; also a trial callback of
    this process's own search."""

    INTERVAL_S = 0.5

    def __init__(self, study: optuna.Study, storage: TunerStorage, bar: EtaBar, initial: int,
                 started: float, stopper: StopOnInterrupt, stop_key: str):
        self.study, self.storage, self.bar, self.stopper = study, storage, bar, stopper
        self.initial, self.started, self.stop_key = initial, started, stop_key
        self.finished = initial
        self.looked = 0.0
        self.asked = False

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        self.update()

    def update(self, force: bool = False) -> None:
        if self.stopper.requested:
            self.ask_to_stop()
        if not force and time.monotonic() - self.looked < self.INTERVAL_S:
            return
        self.looked = time.monotonic()
        self.finished, best = self.storage.progress(self.study._study_id)
        self.bar.n = self.finished - self.initial
        minutes = max((time.monotonic() - self.started) / 60, 1e-9)
        self.bar.set_postfix_str(f"best feasible: {'none yet' if best is None else f'{best:.2f}'}, "
                                 f"{self.bar.n / minutes:.0f}/min", refresh=True)

    def ask_to_stop(self) -> None:
        """Every worker ends its current trial (a study attribute: it reaches a cluster)."""
        if not self.asked:
            # (Optuna 5 has no Study.set_system_attr: through the storage)
            self.storage.set_study_system_attr(self.study._study_id, self.stop_key, time.time())
            self.asked = True
