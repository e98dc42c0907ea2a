"""Run-time plumbing of a search: signals, the run log, progress, the stop key.

What a run needs around its trials, shared by the one-process search
(:mod:`tuner.search`), the workers (:mod:`tuner.workers`) and the
orchestration (:mod:`tuner.orchestration`): :class:`StopOnInterrupt`
(Ctrl-C, SIGTERM, SIGHUP: finish the trial, then stop), :func:`setup_log` (``run.log``),
:class:`Progress` (the terminal's bar and the log's trial lines),
:data:`STOP_KEY` and :class:`StopRequested` (a stop asked of every worker
through the storage), and the ``last_run`` record (:func:`record_last_run`).
"""

from __future__ import annotations

import datetime
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from objectives import benchmark as bm
from tuner.budget import Budget
from tuner.build_notice import NOTICES
from tuner.records import FEASIBLE, N_VIOLATIONS, SIMULATED_RUNS, STOPPED, is_diverged
from tuner.study import Study

__all__ = ["LOGGERS", "STOP_KEY", "Progress", "StopOnInterrupt", "StopRequested", "close_log",
           "label_log", "record_last_run", "run_settings", "setup_log", "stopped_by"]

log = logging.getLogger("tuner.run")

#: The loggers whose records the run log holds.
LOGGERS = ("tuner", "optuna", "objectives")


class Progress:
    """Terminal progress and the run log: trials, best feasible, rate,
    simulation per trial (the bar counts the budget's run-equivalents when
    there is one, else trials), and the ETA, the least of what ``total``
    (the trials this run may add), the budget and ``timeout`` imply."""

    def __init__(self, label: str, total: int | None, names: list[str], quiet: bool = False,
                 budget: Budget | None = None, timeout: float | None = None):
        from tuner.eta import EtaBar, trials_format

        self.names = names
        self.started = time.monotonic()
        self.new = 0
        self.total = total
        self.simulated = 0.0   # run-equivalents of this run's trials
        self.budget = budget
        if budget is not None:
            self.bar = EtaBar(total=math.ceil(budget.budget), initial=self._budget_used(),
                              desc=label, disable=quiet, dynamic_ncols=True, timeout=timeout,
                              bar_format="{desc}: {n_fmt}/{total_fmt} run-equivalents |{bar}| "
                                         "{elapsed}<{left}{postfix}")
        else:
            self.bar = EtaBar(total=total, initial=0, desc=label, unit="trial", dynamic_ncols=True,
                              disable=quiet, timeout=timeout,
                              bar_format=trials_format(total, timeout))
        self.best: list[float] | None = None
        self.stopped = 0
        self.diverged = 0
        self._stats = ""   # the postfix of the last trial
        self._building: list[str] = []   # labels of the builds in progress (several threads')
        NOTICES.watch(self._build)

    def _build(self, label: str, building: bool) -> None:
        """A compiled loop's build started or ended (:mod:`tuner.build_notice`):
        ``compiling order N`` leads the postfix while it lasts."""
        if building:
            self._building.append(label)
        elif label in self._building:
            self._building.remove(label)
        self._show(refresh=True)

    def _show(self, refresh: bool = False) -> None:
        shown = [f"compiling {label}" for label in dict.fromkeys(self._building)]
        self.bar.set_postfix_str(", ".join(shown + ([self._stats] if self._stats else [])),
                                 refresh=refresh)

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if trial.state == TrialState.COMPLETE:
            feasible = trial.user_attrs.get(FEASIBLE, False)
            if feasible and (self.best is None or trial.values[0] < self.best[0]):
                self.best = list(trial.values)
            log.info("trial %d: %s = %s, feasible %s, V = %s, violations %s, params %s",
                     trial.number, "/".join(self.names),
                     ", ".join(f"{v:.4f}" for v in trial.values), feasible,
                     trial.user_attrs.get(bm.V), trial.user_attrs.get(N_VIOLATIONS), trial.params)
        elif trial.state == TrialState.PRUNED:
            if is_diverged(trial):
                self.diverged += 1
            else:
                self.stopped += 1
            log.info("trial %d: %s", trial.number, trial.user_attrs.get(STOPPED, "pruned"))
        else:
            log.info("trial %d: %s", trial.number, trial.state.name.lower())
        self.new += 1
        self.simulated += trial.user_attrs.get(SIMULATED_RUNS, 0.0)
        minutes = (time.monotonic() - self.started) / 60
        best = "none yet" if self.best is None else ", ".join(f"{v:.2f}" for v in self.best)
        stopped = (f", {self.stopped} stopped early" if self.stopped else "") + \
            (f", {self.diverged} diverged" if self.diverged else "")
        trials = f"{self.new:,} trials, " if self.budget is not None else ""
        self._stats = (f"best feasible {'/'.join(self.names)}: {best}, {trials}"
                       f"{self.new / max(minutes, 1e-9):.0f}/min, "
                       f"{self.simulated / self.new:.2f} runs/trial{stopped}")
        self._show()
        if self.budget is not None:
            if self.total:   # n_trials bounds the run too
                self.bar.limits = [(self.new, self.total)]
            self.bar.update(self._budget_used() - self.bar.n)
        else:
            self.bar.update(1)

    def _budget_used(self) -> int:
        """The budget's whole run-equivalents charged so far (the bar's count)."""
        return min(math.floor(self.budget.charged), math.ceil(self.budget.budget))

    def close(self) -> None:
        NOTICES.unwatch(self._build)
        self.bar.close()


class _RunLog(logging.FileHandler):
    """The run log; a write that fails (disk full) is one line on stderr,
    once, instead of logging's traceback per record, and the run goes on."""

    failed = False

    def handleError(self, record: logging.LogRecord) -> None:
        if not self.failed:
            self.failed = True
            error = sys.exc_info()[1]
            print(f"warning: cannot write the run log {self.baseFilename} ({error}); "
                  "the run goes on without it", file=sys.stderr)

    def close(self) -> None:
        try:   # its last flush fails on a full disk: not the error to report
            super().close()
        except OSError as error:
            self.stream = None
            self.handleError(logging.makeLogRecord({"msg": str(error)}))


def setup_log(results_dir: Path, label: str | None = None) -> logging.Handler:
    """The run log, ``results_dir/run.log`` (appended; ``label``: a worker's)."""
    results_dir.mkdir(parents=True, exist_ok=True)
    handler = _RunLog(results_dir / "run.log")
    label_log(handler, label)
    for name in LOGGERS:
        logger = logging.getLogger(name)
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    # Optuna's per-trial lines go to the log file, not over the progress bar.
    optuna.logging.disable_default_handler()
    return handler


def close_log(handler: logging.Handler) -> None:
    """Detach the run log of :func:`setup_log` from the loggers and close it."""
    for name in LOGGERS:
        logging.getLogger(name).removeHandler(handler)
    handler.close()


def label_log(handler: logging.Handler, label: str | None) -> None:
    """Mark the run log's lines from now on with ``label`` (a worker's), or not."""
    handler.setFormatter(logging.Formatter(
        "%(asctime)s %(levelname)s %(name)s" + (f" ({label})" if label else "") + ": %(message)s"))


class StopOnInterrupt:
    """First Ctrl-C, SIGTERM or SIGHUP: finish the current trial, then stop.
    A second one: stop now (the trial in flight is marked failed)."""

    SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                    if hasattr(signal, name))

    def __init__(self, quiet: bool = False):
        self.requested = False
        self.quiet = quiet   # a worker's: the process that started it speaks
        self.signal: int | None = None   # the first one received
        self._previous: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():  # not in a Dask task's thread
            for number in self.SIGNALS:
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def __exit__(self, *exc):
        for number, previous in self._previous.items():
            signal.signal(number, previous)

    @property
    def exit_code(self) -> int:
        """128 + the signal's number, as a shell reports a process it stopped."""
        return 128 + (self.signal or signal.SIGINT)

    def _handle(self, signum, frame):
        if self.requested:
            for number in self.SIGNALS:
                signal.signal(number, signal.default_int_handler if number == signal.SIGINT
                              else signal.SIG_DFL)
            raise KeyboardInterrupt
        self.requested, self.signal = True, signum
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        try:   # after SIGHUP the terminal may be gone
            if not self.quiet:
                print(f"\n{name}: stopping after the current trial ({name} again to stop now)",
                      flush=True)
        except OSError:
            pass
        log.info("%s received: stopping after the current trial", name)

    def callback(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if self.requested:
            study.stop()


#: The study system attribute a stop request is written to (its time, s since the epoch).
STOP_KEY = "tuner:stop_requested"


class StopRequested:
    """A worker's callback: stop once the process that started the workers
    asked (a study system attribute, so that it reaches a cluster too)."""

    #: Seconds between looks at the storage (a query per trial would cost
    #: every worker's trials for a stop that comes once).
    INTERVAL_S = 0.5

    def __init__(self):
        self.started = time.time()
        self.looked = 0.0
        self.requested = False

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if time.monotonic() - self.looked < self.INTERVAL_S:
            return
        self.looked = time.monotonic()
        asked = study._storage.get_study_system_attrs(study._study_id).get(STOP_KEY)
        if asked is not None and asked >= self.started:
            self.requested = True
            study.stop()


def stopped_by(interrupted: bool, reached_n_trials: bool, timeout: float | None,
               elapsed: float, reached_budget: bool = False) -> str:
    """Why a search ended, a key of :data:`tuner.export.STOPPED_BY`."""
    return ("interrupt" if interrupted
            else "budget" if reached_budget
            else "n_trials" if reached_n_trials
            else "timeout" if timeout is not None and elapsed >= timeout
            else "finished")


def run_settings(settings: Study, n_jobs: int | None, workers: int = 1) -> dict[str, Any]:
    """The limits and parallelism a run used (the study file's, or the ``run``
    options' that override them), for the run log and the ``last_run`` record.
    ``n_jobs``: the threads (or processes ahead) of each search process, None
    for the default share of the cores."""
    return {"n_trials": settings.n_trials, "timeout": settings.timeout,
            "budget": settings.budget, "n_jobs": n_jobs, "workers": workers,
            **({"c1_budget": settings.c1_budget} if settings.c1_budget is not None else {})}


def record_last_run(study: optuna.Study, why: str, trials: int, seconds: float,
                    used: dict[str, Any]) -> None:
    """How the run ended, for ``show`` (keys: see :data:`tuner.export.STOPPED_BY`),
    and ``used``, its :func:`run_settings`."""
    try:
        study.set_user_attr("last_run", {
            "stopped_by": why, "trials": trials, "seconds": round(seconds, 1),
            "ended": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "settings": used})
    except Exception as exc:  # noqa: BLE001 - never hide the run's own outcome behind this
        log.warning("could not record how the run ended: %s", exc)

