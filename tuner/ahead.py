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
from concurrent.futures import BrokenExecutor, Future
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


#: A worker's last objective and incumbent: their pickles, and what they unpickled to.
_received: dict[str, tuple[bytes, Any]] = {"objective": (b"", None), "against": (b"", None)}


def _warm_up() -> None:
    """A worker's first step: import what evaluating takes while the search
    sets up. Ctrl-C is the parent's to handle."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import tuner.search   # noqa: F401  (objectives.evaluate, the study, spaces)


def _unpickled(kind: str, data: bytes) -> Any:
    """``pickle.loads(data)``, once per new ``data`` (the same bytes come with every sample)."""
    if data != _received[kind][0]:
        _received[kind] = (data, pickle.loads(data))
    return _received[kind][1]


def _evaluate(params: dict[str, float], objective: bytes, against: bytes) -> Any:
    return _unpickled("objective", objective).evaluate(params, _unpickled("against", against), 0)


def _start(processes: int) -> Any:
    """loky's pool of ``processes`` workers, started now, with SIGINT ignored
    from their first instruction (a SIG_IGN survives exec)."""
    from joblib.externals.loky import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=processes, initializer=_warm_up)
    here = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if here else None
    try:
        pool.submit(int)   # loky starts its processes at the first task
    finally:
        if here:
            signal.signal(signal.SIGINT, previous)
    return pool


#: Pools :func:`prestart` started, by size, not yet taken by an :class:`Ahead`.
_prestarted: dict[int, Any] = {}


def prestart(processes: int) -> None:
    """Start the workers of a coming :class:`Ahead` of ``processes`` now, so
    that their imports overlap the run's set-up (its enqueued controllers'
    evaluation); :func:`release` ends them if no search took them."""
    if processes > 1 and processes not in _prestarted:
        _prestarted[processes] = _start(processes)


def release() -> None:
    """End the pools :func:`prestart` started and no search took."""
    while _prestarted:
        _prestarted.popitem()[1].shutdown(wait=False, kill_workers=True)


class Ahead:
    """A window of samples evaluated ahead for ``objective`` in ``processes``
    worker processes (:func:`prestart`'s, else started now).

    ``objective`` is pickled once and sent with every sample (each worker
    unpickles it once): its :meth:`~Evaluates.evaluate` must depend only on
    its arguments.
    """

    def __init__(self, objective: Evaluates, processes: int):
        self.objective = objective
        self.window = processes * WINDOW_PER_PROCESS
        self._pending: collections.deque[list] = collections.deque()  # [params, against, future]
        self._pool = _prestarted.pop(processes, None) or _start(processes)
        self._objective = pickle.dumps(objective)
        self._pickled: tuple[Against | None, bytes] = (None, b"")   # pickled once, sent often
        self._broken = False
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
            return self._pool.submit(_evaluate, params, self._objective, self._pickled[1])
        except Exception as exc:   # noqa: BLE001
            if not _is_broken(exc):
                raise
            self._broken = True
            return None


def _is_broken(exc: BaseException) -> bool:
    """Whether ``exc`` says the workers are gone (killed, or the pool shut down)."""
    return isinstance(exc, BrokenExecutor) or (isinstance(exc, RuntimeError)
                                               and "shutdown" in str(exc))
