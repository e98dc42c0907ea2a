"""Builds of compiled loops, shown while they happen.

:func:`objectives.compiled.compile_library` announces each build (not a
cached library) on the logger ``objectives.compiled.builds``: a record with
``build`` (its label, ``order N``) and ``building`` (True as it starts,
False as it ends). :func:`show_build_notices` (the command line) prints the
starts on stderr, and the watchers (a run's :class:`tuner.runtime.Progress`)
show ``compiling order N`` while a build lasts: the first use of an order
otherwise looks like a hang (an order-40 loop builds for tens of seconds).

Logging, not an import of tuner in objectives: objectives never imports tuner.
The standard library only, so that every command can install it at no cost.
"""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import Callable

__all__ = ["LOGGER", "NOTICES", "show_build_notices"]

#: The logger of build notices (:data:`objectives.compiled.builds`).
LOGGER = "objectives.compiled.builds"


class _BuildNotices(logging.Handler):
    """Prints build starts on stderr and tells :attr:`watchers` ``(label, building)``."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.watchers: list[Callable[[str, bool], None]] = []
        self._watchers_lock = threading.Lock()   # builds run in an evaluator's threads

    def watch(self, watcher: Callable[[str, bool], None]) -> None:
        with self._watchers_lock:
            self.watchers.append(watcher)

    def unwatch(self, watcher: Callable[[str, bool], None]) -> None:
        with self._watchers_lock:
            if watcher in self.watchers:
                self.watchers.remove(watcher)

    def emit(self, record: logging.LogRecord) -> None:
        label = getattr(record, "build", None)
        if label is None:
            return
        building = bool(getattr(record, "building", False))
        if building:
            from tqdm import tqdm  # above a progress bar, not through it

            tqdm.write(record.getMessage(), file=sys.stderr)
        with self._watchers_lock:
            watchers = list(self.watchers)
        for watcher in watchers:
            watcher(label, building)


#: The one handler: :func:`show_build_notices` attaches it, a bar watches it.
NOTICES = _BuildNotices()


def show_build_notices() -> None:
    """Print each build's start on stderr from now on (idempotent)."""
    logger = logging.getLogger(LOGGER)
    if NOTICES not in logger.handlers:
        logger.addHandler(NOTICES)
    logger.setLevel(logging.INFO)
