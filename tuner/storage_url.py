"""Storage URLs: which database a study's URL names, and whether a run can
store there, found without opening the database.

The standard library only, so that reading a study file (``show``, a run's
start) needs no database package. :mod:`tuner.storage` opens the storages.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from urllib.parse import unquote

__all__ = ["SQLITE_TIMEOUT_S", "resolve_sqlite_url", "sqlite_path", "storage_problem"]

#: How long an SQLite connection waits for another process's lock (seconds).
SQLITE_TIMEOUT_S = 60
#: The first 16 bytes of every SQLite database file.
SQLITE_HEADER = b"SQLite format 3\x00"


def sqlite_path(url: str) -> Path | None:
    """The file of a ``sqlite:///`` URL (None for other databases or in-memory)."""
    if not url.startswith("sqlite:///"):
        return None
    name = unquote(url[len("sqlite:///"):].split("?")[0])
    return None if name in ("", ":memory:") else Path(name)


def resolve_sqlite_url(folder: Path, url: str) -> str:
    """A ``sqlite:///relative/path`` URL made absolute against ``folder``; other URLs as they are."""
    database = sqlite_path(url)
    if database is None or database.is_absolute():
        return url
    query = url[len("sqlite:///"):].partition("?")[2]
    return f"sqlite:///{(folder / database).resolve().as_posix()}" + (f"?{query}" if query else "")


def storage_problem(url: str) -> str | None:
    """Why a run could not store its study at ``url``, found without writing; None if it can."""
    if "://" not in url:
        return f"{url!r} is not a database URL (e.g. sqlite:///results/NAME.db)"
    database = sqlite_path(url)
    if url.startswith("sqlite:") and ("?" in url or any(
            part.startswith("file:") for part in (database.parts if database else ()))):
        # SQLite's URI form (file:..?mode=memory&uri=true) would create a
        # file with that literal name, or keep nothing.
        return ("an sqlite URL takes a plain file path, without '?' options or a 'file:' URI "
                "(e.g. sqlite:///results/NAME.db)")
    if database is None:
        if url.startswith("sqlite:"):
            return ("an in-memory SQLite database keeps nothing after the run; name a file, "
                    "e.g. sqlite:///results/NAME.db")
        return None
    folder = database.parent
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK) or not _can_create(existing):
        return f"cannot write {folder} (check the path and its permissions)"
    if database.exists() and (not database.is_file() or not os.access(database, os.R_OK | os.W_OK)):
        return f"cannot write {database}"
    if database.exists() and not _sqlite_or_empty(database):
        return (f"{database} exists and is not an SQLite database (name another file, or move "
                "that one away)")
    return None


def _sqlite_or_empty(database: Path) -> bool:
    """Whether ``database`` starts as an SQLite database does, or is empty
    (optuna-dashboard started first leaves a 0-byte file: an empty database)."""
    try:
        with open(database, "rb") as file:
            head = file.read(len(SQLITE_HEADER))
    except OSError:
        return False
    return head in (b"", SQLITE_HEADER)


def _can_create(folder: Path) -> bool:
    """Whether a file can be created in ``folder``: permissions do not tell for
    /proc, /sys or a read-only mount, so try (the file is removed at once)."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False
