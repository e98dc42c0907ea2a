"""The progress bar's ETA: the least of what a search's limits imply.

A search ends at whichever of ``n_trials``, ``budget`` and ``timeout`` comes
first, so its bar's time left is the smallest of the three estimates, not
tqdm's own, which only knows the bar's count (``21/99999 trials |
00:03<9:35:00`` for a study that stops after 180 s).
"""

from __future__ import annotations

from typing import Any

from tqdm import tqdm


def remaining_seconds(elapsed: float, timeout: float | None,
                      *limits: tuple[float, float]) -> float | None:
    """Seconds left in a search: the least of what its limits imply.

    Parameters
    ----------
    elapsed
        Seconds since the search started.
    timeout
        Its wall-time limit in seconds, or None.
    *limits
        Work-based limits as ``(done, allowed)``, both counted from this
        search's start: trials finished of the trials it may run, or
        run-equivalents charged of the budget left when it started. Each
        implies ``elapsed * (allowed - done) / done`` at this search's mean
        rate; one with nothing done yet implies nothing.

    Returns
    -------
    float or None
        The smallest estimate, at least 0; None when none is known yet (no
        timeout and nothing done).
    """
    estimates = [] if timeout is None else [timeout - elapsed]
    estimates += [elapsed * (allowed - done) / done for done, allowed in limits if done > 0]
    return max(min(estimates), 0.0) if estimates else None


def trials_format(total: int | None, timeout: float | None) -> str:
    """The ``bar_format`` of an :class:`EtaBar` counting trials: with a
    ``total``, ``n/total trials |bar| elapsed<left``; without, the count and
    the elapsed time (and the time left, with a ``timeout``)."""
    if total:
        return "{desc}: {n_fmt}/{total_fmt} trials |{bar}| {elapsed}<{left}{postfix}"
    return "{desc}: {n_fmt} trials, {elapsed}" + ("<{left}" if timeout else "") + "{postfix}"


class EtaBar(tqdm):
    """A tqdm bar with the field ``{left}``: :func:`remaining_seconds` of the
    bar's own count (from ``initial`` to ``total``), ``timeout`` and the
    pairs in :attr:`limits`, which its owner keeps up to date (a tqdm custom
    field, made in ``format_dict`` as tqdm's documentation shows)."""

    def __init__(self, *args: Any, timeout: float | None = None, **kwargs: Any):
        self.timeout = timeout
        #: More ``(done, allowed)`` limits than the bar's own count.
        self.limits: list[tuple[float, float]] = []
        super().__init__(*args, **kwargs)

    @property
    def format_dict(self) -> dict[str, Any]:
        values = super().format_dict
        start = getattr(self, "initial", 0)   # a bar made disabled has none
        own = [] if not self.total else [(self.n - start, self.total - start)]
        left = remaining_seconds(values["elapsed"] or 0.0, self.timeout, *own, *self.limits)
        values["left"] = "?" if left is None else self.format_interval(left)
        return values


__all__ = ["EtaBar", "remaining_seconds", "trials_format"]
