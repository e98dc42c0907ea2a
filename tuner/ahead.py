"""Samples evaluated ahead, in processes of their own.

A CMA-ES generation's samples are drawn before any of them is told, so the
next ones can be evaluated while this one is stored. :class:`Ahead` keeps a
window of them in flight in worker processes, each evaluated against the
incumbent as it was when it was sent; they are taken in order, and when the
incumbent changes, those sent against the old one are sent again. So a
search gets exactly the trials of its one-process loop, only sooner.

Processes, not threads: in one process the Python of the staged evaluation
(its bound after every chunk) and the trial's write share one interpreter
lock, and threads overlapped only the compiled rollout's part, which is
about half of a trial (docs/trial_cost.md).
"""

from __future__ import annotations

import collections
import logging
import pickle
import signal
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, Protocol

log = logging.getLogger("tuner.run")

#: Samples in flight per process: most take a few ms, but one evaluated in
#: full takes 20 times as long, and they are taken in order.
WINDOW_PER_PROCESS = 4


class Evaluates(Protocol):
    """What the workers hold a copy of (:class:`tuner.search.Objective`)."""

    def evaluate(self, params: dict[str, float], against: Any, lanes: int | None = None) -> Any:
        ...


class Against(Protocol):
    """What an evaluation depends on besides the sample (:class:`tuner.search.Against`)."""

    def same(self, other: Any) -> bool:
        ...


#: A worker process's copy of the objective (set by :func:`_receive`).
_objective: Evaluates | None = None
#: A worker's last incumbent: its pickle, and what it unpickled to.
_against: tuple[bytes, Any] = (b"", None)


def _receive(objective: Evaluates) -> None:
    """A worker's first step: keep the objective; Ctrl-C is the parent's to handle."""
    global _objective
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _objective = objective


def _evaluate(params: dict[str, float], against: bytes) -> Any:
    global _against
    if against != _against[0]:   # the incumbent's profile is some 50 kB: unpickled once
        _against = (against, pickle.loads(against))
    return _objective.evaluate(params, _against[1], 0)


class Ahead:
    """A window of samples evaluated ahead for ``objective`` in ``processes``
    worker processes (started now).

    ``objective`` is copied into each worker once: its
    :meth:`~Evaluates.evaluate` must depend only on its arguments.
    """

    def __init__(self, objective: Evaluates, processes: int):
        from joblib.externals.loky import ProcessPoolExecutor

        self.objective = objective
        self.window = processes * WINDOW_PER_PROCESS
        self._pending: collections.deque[list] = collections.deque()  # [params, against, future]
        self._pool = ProcessPoolExecutor(max_workers=processes, initializer=_receive,
                                         initargs=(objective,))
        here = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if here else None
        try:   # ignored from their first instruction (SIG_IGN survives exec)
            self._pool.submit(int)   # loky starts its processes at the first task
        finally:
            if here:
                signal.signal(signal.SIGINT, previous)
        self._broken = False
        self._pickled: tuple[Against | None, bytes] = (None, b"")   # pickled once, sent often
        self.sent = 0     # evaluations sent to the workers
        self.resent = 0   # of them, again against a new incumbent

    def __len__(self) -> int:
        return len(self._pending)

    def fill(self, sample: Callable[[], tuple[dict[str, float], Against]], limit: int) -> None:
        """Send samples (``sample()``: the next one and what it is evaluated
        against) until ``min(limit, window)`` are in flight."""
        while len(self._pending) < min(limit, self.window):
            params, against = sample()
            self._pending.append([params, against, self._submit(params, against)])

    def take(self, against: Against) -> tuple[dict[str, float], Any]:
        """The oldest sample and its outcome against ``against`` (the
        incumbent now; evaluated here if it was sent against another)."""
        params, sent, future = self._pending.popleft()
        if future is not None and sent.same(against):
            try:
                return params, future.result()
            except Exception as exc:   # noqa: BLE001 - a lost worker; an evaluation's own error re-raises below
                if not _is_broken(exc):
                    raise
                log.warning("the processes evaluating ahead stopped (%s); evaluating in this "
                            "process from here on", exc)
                self._broken = True
        return params, self.objective.evaluate(params, against, 0)

    def refresh(self, against: Against) -> None:
        """Send again the samples in flight against another incumbent than ``against``."""
        for entry in self._pending:
            if not entry[1].same(against):
                if entry[2] is not None:
                    entry[2].cancel()
                entry[1], entry[2] = against, self._submit(entry[0], against)
                self.resent += 1

    def close(self) -> None:
        """End the workers; samples in flight are dropped."""
        self._pending.clear()
        self._pool.shutdown(wait=False, kill_workers=True)
        log.info("evaluated ahead: %d samples sent, %d of them again against a new incumbent",
                 self.sent, self.resent)

    def _submit(self, params: dict[str, float], against: Against) -> Future | None:
        if self._broken:
            return None
        self.sent += 1
        try:
            if not against.same(self._pickled[0]):
                self._pickled = (against, pickle.dumps(against))
            return self._pool.submit(_evaluate, params, self._pickled[1])
        except Exception as exc:   # noqa: BLE001
            if not _is_broken(exc):
                raise
            self._broken = True
            return None


def _is_broken(exc: BaseException) -> bool:
    from concurrent.futures.process import BrokenProcessPool

    from joblib.externals.loky.process_executor import BrokenProcessPool as LokyBroken

    return isinstance(exc, (BrokenProcessPool, LokyBroken, RuntimeError)) and (
        isinstance(exc, (BrokenProcessPool, LokyBroken)) or "shutdown" in str(exc))
