"""The errors the command line turns into a one-line message and exit 2."""

from __future__ import annotations


class InputError(Exception):
    """Bad user input (a file, a field, a value); the message is the line shown."""


class DatabaseFileGone(Exception):
    """The SQLite file of a running study was removed or replaced (its path)."""


def storage_failure(exc: BaseException) -> str | None:
    """One line for a database that failed under a run (disk full, file
    removed, server gone), or None if ``exc`` is not such a failure.

    Each trial is stored in its own transaction, so what failed is only the
    write in flight: the trials stored before it are kept.
    """
    import optuna
    import sqlalchemy.exc

    # Optuna may raise something else while handling the database's error
    # (its "Should not reach" assertion when a trial's final write fails):
    # what failed is the first storage error in the chain.
    failure: BaseException | None = exc
    seen = set()
    while failure is not None and not isinstance(
            failure, (optuna.exceptions.StorageInternalError, sqlalchemy.exc.SQLAlchemyError)):
        seen.add(id(failure))
        failure = failure.__cause__ or failure.__context__
        if failure is not None and id(failure) in seen:
            failure = None
    if failure is None:
        return None
    cause = failure
    while cause.__cause__ is not None:
        cause = cause.__cause__
    reason = str(getattr(cause, "orig", None) or cause).strip().splitlines()
    if isinstance(cause, DatabaseFileGone) or (reason and reason[0].startswith("no such table")):
        # What was stored went with the file (or SQLite opened a new, empty one there).
        where = f" {cause}" if isinstance(cause, DatabaseFileGone) else ""
        return (f"the study's storage failed: its database file{where} was removed or replaced "
                "during the run (restore it, or run the same command to start the study anew)")
    return (f"the study's storage failed: {reason[0] if reason else type(cause).__name__} "
            "(the trials stored before are kept; fix the cause and run the same command to continue)")
