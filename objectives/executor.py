"""Where a design's runs execute: the one scheduler of the evaluator and the surrogate.

A :class:`StridedExecutor` maps a function over a list of tasks (the runs of
an evaluation) in ``n_jobs`` strided shares, one submission per share:
dispatching runs one by one costs more than a run takes. The shares go to a
``concurrent.futures.Executor``: by default a pool of this process's threads,
kept for the executor's lifetime (the compiled rollout releases the GIL, so
threads overlap where it runs); any other executor with ``map`` is a setting,
not a code path, e.g. loky's processes (``joblib.externals.loky``) or a Dask
cluster (``distributed.Client(...).get_executor()``), for functions and tasks
that pickle.

Not ``joblib.Parallel(n_jobs, prefer="threads")``, though the design names it:
kept alive as a context manager it reuses its threads, but each call still
costs about 10 ms against this pool's 0.1-0.4 ms (its result loop polls with
``time.sleep(0.01)`` while the next task runs), more than a round of chunks
takes: the staged evaluation, one map per round, is 10 times slower with it,
a full evaluation (one map) 1.0-1.2 times (``bench/executors.py``, figures in
``docs/speed.md``).
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["StridedExecutor"]


def _apply(function: Callable[[Any], Any], share: Sequence[Any]) -> list[Any]:
    return [function(task) for task in share]


class StridedExecutor:
    """Strided shares of tasks over a ``concurrent.futures`` executor.

    Parameters
    ----------
    n_jobs : int, optional
        Shares (and threads of the default pool); default: all cores.
    executor : concurrent.futures.Executor, optional
        Where the shares run; default: a pool of ``n_jobs`` threads, created
        on first use and shut down with :meth:`close` (or at exit).
    """

    def __init__(self, n_jobs: int | None = None,
                 executor: concurrent.futures.Executor | None = None):
        self.n_jobs = n_jobs or os.cpu_count() or 1
        self._executor = executor
        self._own: concurrent.futures.ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def map(self, function: Callable[[Any], Any], tasks: Sequence[Any]) -> list[Any]:
        """``[function(t) for t in tasks]``, the shares in parallel; results in task order."""
        jobs = min(self.n_jobs, len(tasks))
        if jobs <= 1 and self._executor is None:
            return [function(task) for task in tasks]
        shares = [list(tasks[i::jobs]) for i in range(jobs)]
        done = list(self._pool().map(_apply, [function] * jobs, shares))
        result: list[Any] = [None] * len(tasks)
        for first, values in enumerate(done):
            result[first::jobs] = values
        return result

    @property
    def threads(self) -> bool:
        """Whether the pool is threads of this process (tasks may share state)."""
        return self._executor is None or isinstance(self._executor,
                                                    concurrent.futures.ThreadPoolExecutor)

    def submit(self, function: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        """``function(*args)`` on the pool, now (for work done ahead of need)."""
        return self._pool().submit(function, *args)

    def close(self) -> None:
        """Shut down the default thread pool (a given executor is the caller's)."""
        with self._lock:
            if self._own is not None:
                self._own.shutdown()
                self._own = None

    def _pool(self) -> concurrent.futures.Executor:
        if self._executor is not None:
            return self._executor
        with self._lock:
            if self._own is None:
                self._own = concurrent.futures.ThreadPoolExecutor(
                    self.n_jobs, thread_name_prefix="runs")
            return self._own

    def __getstate__(self) -> dict[str, Any]:
        # A copy in another process makes its own pool (threads do not pickle).
        return {"n_jobs": self.n_jobs, "_executor": self._executor}

    def __setstate__(self, state: dict[str, Any]) -> None:
        type(self).__init__(self, state["n_jobs"], state["_executor"])
