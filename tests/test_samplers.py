"""The sampler registry and the warm-started CMA-ES, on cheap functions."""

import math

import numpy as np
import optuna
import pytest

from tuner.samplers import SAMPLERS, WarmStartCmaEs, make_sampler, sampler_help

optuna.logging.set_verbosity(optuna.logging.WARNING)

DISTRIBUTIONS = {"a": optuna.distributions.FloatDistribution(0.1, 100.0, log=True),
                 "b": optuna.distributions.FloatDistribution(-1.0, 1.0)}


def bowl(trial):
    a = trial.suggest_float("a", 0.1, 100.0, log=True)
    b = trial.suggest_float("b", -1.0, 1.0)
    return (math.log(a) - math.log(3.0)) ** 2 + (b - 0.2) ** 2


def test_registry_names_the_samplers():
    assert set(SAMPLERS) == {"cmaes", "tpe", "gp", "nsga2", "random"}
    assert all(name in sampler_help() for name in SAMPLERS)
    for name in SAMPLERS:
        assert isinstance(make_sampler(name, DISTRIBUTIONS, seed=1), optuna.samplers.BaseSampler)


def test_cmaes_starts_at_x0_and_converges():
    sampler = WarmStartCmaEs(DISTRIBUTIONS, {"a": 2.0, "b": 0.0}, sigma0=0.05, seed=1)
    study = optuna.create_study(sampler=sampler)
    study.optimize(bowl, n_trials=1)
    first = study.trials[0].params
    # The first sample lies near x0: a step of 0.05 of the (log) ranges.
    assert abs(math.log(first["a"] / 2.0)) < 0.05 * math.log(1000) * 4 and abs(first["b"]) < 0.4
    study.optimize(bowl, n_trials=300)
    assert study.best_value < 1e-4
    assert study.best_params["a"] == pytest.approx(3.0, rel=0.02)


def test_cmaes_counts_pruned_trials_by_their_bound_and_restarts_when_stalled():
    sampler = WarmStartCmaEs(DISTRIBUTIONS, {"a": 2.0, "b": 0.0}, sigma0=0.05, seed=2, patience=3)
    study = optuna.create_study(sampler=sampler)

    def flat_after_first(trial):
        trial.suggest_float("a", 0.1, 100.0, log=True)
        trial.suggest_float("b", -1.0, 1.0)
        if trial.number > 0:  # nothing ever beats the first: CMA-ES stalls
            trial.report(5.0, step=1)
            raise optuna.TrialPruned()
        return 1.0

    study.optimize(flat_after_first, n_trials=60)
    assert sampler.restarts >= 1
    assert len(study.get_trials(states=(optuna.trial.TrialState.PRUNED,))) == 59


def test_cmaes_without_x0_starts_in_the_middle():
    sampler = WarmStartCmaEs(DISTRIBUTIONS, None, sigma0=0.01, seed=3)
    study = optuna.create_study(sampler=sampler)
    study.optimize(bowl, n_trials=1)
    assert study.trials[0].params["a"] == pytest.approx(math.sqrt(0.1 * 100.0), rel=0.2)


@pytest.mark.parametrize("told", [True, False])
def test_cmaes_restarts_at_the_incumbent_it_was_told(told):
    # Created at x0 for a study whose best stored trial lies elsewhere (a resumed
    # run): its restarts go to that trial, not to its own worse samples.
    best = {"a": 50.0, "b": 0.9}
    sampler = WarmStartCmaEs(DISTRIBUTIONS, {"a": 2.0, "b": 0.0}, sigma0=0.05, seed=4, patience=2)
    if told:
        sampler.incumbent(best, 0.5)
    while sampler.restarts == 0:
        sampler.tell(sampler.ask(), 1.0, True)   # worse than 0.5, never better than the first
    distance = max(abs(sampler._cma.mean - sampler._to_unit(best)))
    assert (distance < 1e-12) if told else (distance > 0.3)


def test_cmaes_takes_its_first_population_and_grows_it_at_each_restart():
    sampler = WarmStartCmaEs(DISTRIBUTIONS, {"a": 2.0, "b": 0.0}, sigma0=0.05, seed=5,
                             population=20, patience=2)
    assert sampler._cma.population_size == 20
    told = 0
    while sampler.restarts == 0:
        sampler.tell(sampler.ask(), 1.0, True)   # never better than the first: it stalls
        told += 1
    assert told % 20 == 0   # whole generations of the population given
    assert sampler._cma.population_size == 40


def test_cmaes_restart_from_the_start_is_a_new_run_that_stops_above_its_own_best():
    start = {"a": 2.0, "b": 0.0}
    sampler = WarmStartCmaEs(DISTRIBUTIONS, start, sigma0=0.05, seed=6, restart="start",
                             patience=2)
    assert sampler.threshold is None          # nothing told yet: the study's incumbent
    sampler.tell(start, 3.0, True)            # the enqueued start
    sampler.tell({"a": 50.0, "b": 0.9}, 0.5, True)   # a better design found in this run
    assert sampler.threshold == 0.5
    first_population = sampler._cma.population_size
    while sampler.restarts == 0:
        sampler.tell(sampler.ask(), 1.0 + 1e-3 * sampler._rng.random(), True)
    # A new run from the start: its mean is x0 again and it stops above the start's
    # value, not above the best of all, which the sampler still knows.
    assert max(abs(sampler._cma.mean - sampler._to_unit(start))) < 1e-12
    assert sampler.threshold == 3.0
    assert sampler._best[0] == 0.5
    assert sampler._cma.population_size == first_population   # no IPOP growth


def test_an_unknown_restart_is_refused():
    with pytest.raises(ValueError, match="unknown restart 'nowhere'"):
        WarmStartCmaEs(DISTRIBUTIONS, None, sigma0=0.05, restart="nowhere")


def test_cmaes_basins_alternates_exploring_runs_and_local_runs_at_the_best_distinct_ends():
    """restart="basins": after an exploring run, local runs (cmaes' default
    population, a smaller step) start at a finished run's best point and stop
    above its value, until they have had as many trials as the exploring runs;
    two ends within sigma0 of each other are one basin."""
    start = {"a": 2.0, "b": 0.0}
    sampler = WarmStartCmaEs(DISTRIBUTIONS, start, sigma0=0.05, seed=3, restart="basins",
                             population=20, patience=2)
    sampler.tell(start, 3.0, True)
    kinds = []
    for _ in range(3000):
        params = sampler.ask()
        x = sampler._to_unit(params)
        value = float(((x - 0.7) ** 2).sum()) + 0.3 * math.cos(40 * x[0])   # many basins
        before = sampler.restarts
        sampler.tell(params, value, True)
        if sampler.restarts != before:
            kinds.append(sampler._local)
            if sampler._local:   # a local run: at a known run end, stopped above its value
                ends = [v for v, y in sampler.basins() if np.array_equal(y, sampler._run_best_x)]
                assert ends and sampler.threshold == ends[0]
                assert sampler._cma.population_size < 20
                assert np.linalg.norm(sampler._cma.mean - sampler._run_best_x) < 1e-12
            else:
                assert max(abs(sampler._cma.mean - sampler._to_unit(start))) < 1e-12
                assert sampler._cma.population_size == 20
    assert True in kinds and False in kinds[1:]
    local, exploring = sampler._trials[True], sampler._trials[False]
    assert 0.5 < local / exploring < 2.0
    basins = sampler.basins()
    assert basins == sorted(basins, key=lambda end: end[0])
    assert all(np.linalg.norm(x - y) > 0.05 for i, (_, x) in enumerate(basins)
               for _, y in basins[i + 1:])
    assert sampler._best[0] <= basins[0][0]
