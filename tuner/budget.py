"""A study's budget in simulation work, counted in run-equivalents.

A run-equivalent is one closed-loop run of the benchmark sequence (27 s,
54,000 samples): a trial that simulated 2.4 run-equivalents simulated 65 s of
closed loop in all, over whatever runs and chunks its evaluation took. Every
trial stores its own figure as the numeric user attribute
:data:`SIMULATED_RUNS`. A study file's ``budget`` bounds a search by the sum
of its trials' charges (:func:`charge`), so the same file gives the same
trials on a slow and a fast machine; a trial stopped by the linear checks
alone simulates nothing and is charged :data:`MIN_CHARGE`, so a search among
unstable designs still ends.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

# The constants need no database package (show reads SQLite without one);
# spent() and Budget, which work on Optuna studies, import it where they do.
from tuner.records import SIMULATED_RUNS

if TYPE_CHECKING:
    import optuna
    from optuna.trial import FrozenTrial

#: What a trial costs the budget at least, in run-equivalents.
MIN_CHARGE = 0.1


def charge(simulated_runs: float) -> float:
    """What a trial that simulated ``simulated_runs`` costs the budget."""
    return max(simulated_runs, MIN_CHARGE)


def spent(study: optuna.Study) -> tuple[int, float, float]:
    """``(trials, simulated, charged)`` over the study's trials that store
    :data:`SIMULATED_RUNS`, summed in the database (no trial is loaded)."""
    import sqlalchemy
    import sqlalchemy.orm
    from optuna.storages._rdb import models

    from tuner.storage import storage_backend

    backend = storage_backend(study._storage)
    trials, attrs = models.TrialModel, models.TrialUserAttributeModel
    value = sqlalchemy.cast(attrs.value_json, sqlalchemy.Float)
    with sqlalchemy.orm.Session(backend.engine) as session:
        count, simulated, charged = (
            session.query(sqlalchemy.func.count(), sqlalchemy.func.sum(value),
                          sqlalchemy.func.sum(sqlalchemy.case((value < MIN_CHARGE, MIN_CHARGE),
                                                              else_=value)))
            .select_from(attrs).join(trials, trials.trial_id == attrs.trial_id)
            .filter(trials.study_id == study._study_id, attrs.key == SIMULATED_RUNS).one())
    return int(count), float(simulated or 0.0), float(charged or 0.0)


class Budget:
    """An Optuna trial callback that stops the search once its trials'
    charges reach ``budget`` run-equivalents (the stored trials' included).

    ``shared``: other processes search the same study, so the stored total
    is read again every :attr:`INTERVAL_S` seconds.
    """

    INTERVAL_S = 0.5

    def __init__(self, study: optuna.Study, budget: float, shared: bool = False):
        self.budget = budget
        self.shared = shared
        _, _, self.charged = spent(study)
        self._looked = time.monotonic()
        self.reached = self.charged >= budget

    @property
    def remaining(self) -> float:
        return max(self.budget - self.charged, 0.0)

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if trial.state.name in ("COMPLETE", "PRUNED") \
                and SIMULATED_RUNS in trial.user_attrs:
            self.charged += charge(trial.user_attrs[SIMULATED_RUNS])
        if self.shared and time.monotonic() - self._looked >= self.INTERVAL_S:
            self._looked = time.monotonic()
            _, _, self.charged = spent(study)
        if self.charged >= self.budget:
            self.reached = True
            study.stop()


__all__ = ["Budget", "MIN_CHARGE", "SIMULATED_RUNS", "charge", "spent"]
