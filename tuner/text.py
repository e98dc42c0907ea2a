"""Text helpers shared by the commands' output (search progress, ``show``).

Kept apart from :mod:`tuner.export` so that a module that only formats a
count need not import the export machinery.
"""

from __future__ import annotations

__all__ = ["plural"]


def plural(n: int, word: str, words: str | None = None) -> str:
    """A count and its noun: ``1 trial``, ``2 trials``, ``1,500 trials``.

    Parameters
    ----------
    n : int
        The count.
    word : str
        The singular noun.
    words : str, optional
        The plural noun, when it is not ``word + "s"``.
    """
    return f"{n:,} {word if n == 1 else (words or word + 's')}"
