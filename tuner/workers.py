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
    """Worker ``worker``'s sampler seed: the study's own for worker 0 (one
    worker repeats a one-process run), distinct ones derived from it for
    the others. None stays None (every process draws its own)."""
    if seed is None or worker == 0:
        return seed
    return int(np.random.SeedSequence([seed, worker]).generate_state(1)[0])


def worker_threads(n_jobs: int | None, workers: int, cores: int | None = None) -> int:
    """Threads per worker's evaluation: as the study file says, else the
    machine's cores shared out (at least one)."""
    if n_jobs is not None:
        return n_jobs
    return max(1, (cores or os.cpu_count() or 1) // workers)
