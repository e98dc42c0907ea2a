"""Samples evaluated ahead, in processes of their own.

A CMA-ES generation's samples are drawn before any of them is told, so the
next ones can be evaluated while this one is stored. :class:`Ahead` keeps a
window of them in flight in worker processes, each evaluated against the
incumbent as it was when it was sent; they are taken in order, and when the
incumbent changes, those sent against the old one are sent again. So a
search gets exactly the trials of its one-process loop, only sooner.

Processes, not threads: in one process the Python of the staged evaluation
(its bound after every chunk) and the trial's write share one interpreter
lock, and threads overlapped only the compiled rollout's part, about half of
a trial (docs/trial_cost.md). Each worker has a pipe of its own, so the
incumbent's profile (some 50 kB) goes to a worker once per change, and a
sample costs two small messages: a process pool's queue and its manager
thread took 0.7 ms of the parent's time per sample.
"""

from __future__ import annotations

import collections
import logging
import multiprocessing
import multiprocessing.connection
import pickle
import signal
import threading
from collections.abc import Callable
from typing import Any, Protocol

log = logging.getLogger("tuner.run")

#: Samples in flight per process: most take a few ms, but one evaluated in
#: full takes 20 times as long, and they are taken in order (measured on
#: c2_best with 2 processes: 2 per process 136-138 trials/s, 4 145-147, 8 144).
WINDOW_PER_PROCESS = 4
#: Samples sent to a worker before it answers: the next one waits in its pipe
#: while this process stores a trial, instead of the worker waiting for it.
QUEUED_PER_PROCESS = 2
#: At most this many processes: the one process that stores and tells every
#: trial (about 2.5 ms a trial) keeps up with about four workers of ~10 ms.
MAX_PROCESSES = 4


class Evaluates(Protocol):
    """What the workers hold a copy of (:class:`tuner.objective.Objective`)."""

    def evaluate(self, params: dict[str, float], against: Any, ahead: int | None = None) -> Any:
        ...


class Against(Protocol):
    """What an evaluation depends on besides the sample (:class:`tuner.objective.Against`)."""

    def same(self, other: Any) -> bool:
        ...


def _serve(connection: multiprocessing.connection.Connection) -> None:
    """A worker: ``("objective" | "against", pickle)`` replaces what it holds,
    ``("evaluate", params)`` answers ``(True, outcome)`` or ``(False, error)``;
    the parent's end closing ends it (also when the parent is killed)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle
    import tuner.objective  # noqa: F401  (before the first sample: objectives.evaluate, spaces)

    held: dict[str, Any] = {}
    while True:
        try:
            kind, payload = connection.recv()
        except (EOFError, OSError):
            return
        if kind != "evaluate":
            held[kind] = pickle.loads(payload)
            continue
        try:
            answer = (True, held["objective"].evaluate(payload, held["against"], 0))
        except Exception as exc:   # noqa: BLE001 - re-raised in the parent, as in one process
            answer = (False, exc)
        try:
            connection.send(answer)
        except OSError:   # the parent closed its end (the search ended meanwhile)
            return


class _Worker:
    """One worker process and the parent's end of its pipe."""

    def __init__(self) -> None:
        context = multiprocessing.get_context("spawn")
        self.connection, theirs = context.Pipe()
        self.process = context.Process(target=_serve, args=(theirs,), daemon=True,
                                       name="tuner-ahead")
        here = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if here else None
        try:   # ignored from the child's first instruction (SIG_IGN survives exec)
            self.process.start()
        finally:
            if here:
                signal.signal(signal.SIGINT, previous)
        theirs.close()
        self.sent: dict[str, bytes] = {}   # what it holds, as sent
        self.tasks: collections.deque[_Sample] = collections.deque()   # sent, answers due in order

    def hold(self, kind: str, data: bytes) -> None:
        if self.sent.get(kind) is not data:
            self.connection.send((kind, data))
            self.sent[kind] = data

    def close(self) -> None:
        self.connection.close()
        self.process.join(timeout=1.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()


class _Sample:
    """A sample in the window: what it is evaluated against, where, its outcome."""

    def __init__(self, params: dict[str, float], against: Against, pickled: bytes):
        self.params, self.against, self.pickled = params, against, pickled
        self.worker: _Worker | None = None   # evaluating it now
        self.stale = False                   # sent against an incumbent since replaced
        self.done = False
        self.outcome: Any = None


#: Workers :func:`prestart` started, not yet taken by an :class:`Ahead`.
_prestarted: list[_Worker] = []


def prestart(processes: int) -> None:
    """Start the workers of a coming :class:`Ahead` of ``processes`` now, so
    that their imports overlap the run's set-up (its enqueued controllers'
    evaluation); :func:`release` ends them if no search took them."""
    try:
        while len(_prestarted) < min(processes, MAX_PROCESSES) and processes > 1:
            _prestarted.append(_Worker())
    except OSError as exc:   # the search starts them again, or goes on without them
        log.warning("could not start the processes that evaluate ahead: %s", exc)


def release() -> None:
    """End the workers :func:`prestart` started and no search took."""
    while _prestarted:
        _prestarted.pop().close()


class Ahead:
    """A window of samples evaluated ahead for ``objective`` in ``processes``
    worker processes (at most :data:`MAX_PROCESSES`; :func:`prestart`'s,
    else started now).

    ``objective`` is pickled once and sent to each worker once: its
    :meth:`~Evaluates.evaluate` must depend only on its arguments.
    """

    def __init__(self, objective: Evaluates, processes: int):
        processes = min(processes, MAX_PROCESSES)
        self.objective = objective
        self.window = processes * WINDOW_PER_PROCESS
        self._workers: list[_Worker] = []
        self._broken = False
        try:
            for _ in range(processes):
                self._workers.append(_prestarted.pop() if _prestarted else _Worker())
        except OSError as exc:   # no processes here (limits, a sandbox): the same trials in this one
            log.warning("could not start the processes that evaluate ahead (%s); evaluating "
                        "in this process", exc)
            self._broken = True
        self._objective = pickle.dumps(objective)
        self._pending: collections.deque[_Sample] = collections.deque()
        self._pickled: tuple[Against | None, bytes] = (None, b"")   # pickled once per incumbent
        self.sent = 0     # evaluations sent to the workers
        self.resent = 0   # of them, again against a new incumbent

    def fill(self, sample: Callable[[], tuple[dict[str, float], Against]], limit: int) -> None:
        """Add samples (``sample()``: the next one and what it is evaluated
        against) until ``min(limit, window)`` are in the window."""
        while len(self._pending) < min(limit, self.window):
            params, against = sample()
            self._pending.append(_Sample(params, against, self._pickle(against)))
        self._dispatch()

    def take(self, against: Against) -> tuple[dict[str, float], Any]:
        """The oldest sample and its outcome against ``against`` (the
        incumbent now; evaluated here if it was sent against another)."""
        oldest = self._pending[0]
        if oldest.against.same(against) and not self._broken:
            try:
                while not oldest.done and not self._broken:
                    self._receive()
                    self._dispatch()
            except _Lost as exc:
                self._lose(exc)
        self._pending.popleft()
        if oldest.done and oldest.against.same(against):
            if not oldest.outcome[0]:
                raise oldest.outcome[1]
            return oldest.params, oldest.outcome[1]
        return oldest.params, self.objective.evaluate(oldest.params, against, 0)

    def refresh(self, against: Against) -> None:
        """Send again the samples in the window against another incumbent than ``against``."""
        for entry in self._pending:
            if not entry.against.same(against):
                if entry.done or entry.worker is not None:
                    self.resent += 1
                entry.against, entry.pickled = against, self._pickle(against)
                entry.done, entry.outcome = False, None
                entry.stale = entry.worker is not None   # its answer, when it comes, is dropped
        self._dispatch()

    def close(self) -> None:
        """End the workers; samples in flight are dropped."""
        self._pending.clear()
        for worker in self._workers:
            worker.close()
        log.info("evaluated ahead: %d samples sent, %d of them again against a new incumbent",
                 self.sent, self.resent)

    def _lose(self, why: BaseException) -> None:
        """The workers cannot go on: the rest is evaluated in this process."""
        log.warning("the processes evaluating ahead stopped (%s); evaluating in this "
                    "process from here on", why)
        self._broken = True

    def _pickle(self, against: Against) -> bytes:
        if not against.same(self._pickled[0]):
            self._pickled = (against, pickle.dumps(against))
        return self._pickled[1]

    def _dispatch(self) -> None:
        """Send the oldest samples nobody evaluates to the least busy workers."""
        if self._broken:
            return
        for entry in self._pending:
            if entry.done or entry.worker is not None:
                continue
            worker = min(self._workers, key=lambda w: len(w.tasks))
            if len(worker.tasks) >= QUEUED_PER_PROCESS:
                return
            try:
                worker.hold("objective", self._objective)
                worker.hold("against", entry.pickled)
                worker.connection.send(("evaluate", entry.params))
            except OSError as exc:
                self._lose(exc)
                return
            worker.tasks.append(entry)
            entry.worker = worker
            self.sent += 1

    def _receive(self) -> None:
        """Wait for an answer from a busy worker and file it."""
        busy = {w.connection: w for w in self._workers if w.tasks}
        if not busy:
            raise _Lost("no worker is evaluating")
        for connection in multiprocessing.connection.wait(list(busy)):
            worker = busy[connection]
            try:
                answer = connection.recv()
            except (EOFError, OSError) as exc:
                raise _Lost(f"worker {worker.process.pid} ended: {exc or type(exc).__name__}") from None
            entry = worker.tasks.popleft()
            entry.worker = None
            if entry.stale:   # sent again meanwhile: this answer is the old incumbent's
                entry.stale = False
                continue
            entry.done, entry.outcome = True, answer


class _Lost(Exception):
    """The workers cannot answer."""
