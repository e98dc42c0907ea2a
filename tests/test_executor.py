"""One scheduler for the runs: threads by default, processes or a Dask cluster by setting."""

import pytest

from objectives.evaluate import Evaluator
from objectives.executor import StridedExecutor


def _square(x):
    return x * x


@pytest.mark.parametrize("n_jobs", [1, 2, 3, 8])
@pytest.mark.parametrize("count", [0, 1, 5, 23])
def test_strided_map_keeps_the_task_order(n_jobs, count):
    runs = StridedExecutor(n_jobs)
    assert runs.map(_square, list(range(count))) == [x * x for x in range(count)]
    runs.close()


def test_the_thread_pool_is_kept_between_maps():
    import threading

    runs = StridedExecutor(2)
    names = set()
    for _ in range(5):
        names |= set(runs.map(lambda _: threading.current_thread().name, range(8)))
    assert 1 <= len(names) <= 2 and all(n.startswith("runs") for n in names), names
    runs.close()


def _same(a, b):
    assert (a.V_nom, a.V1, a.V2, a.V, a.feasible) == (b.V_nom, b.V1, b.V2, b.V, b.feasible)
    assert a.measures == b.measures and a.violations == b.violations
    assert [r.spec for r in a.runs] == [r.spec for r in b.runs]


def test_processes_and_a_dask_cluster_give_the_threads_numbers(reference_controller):
    from distributed import Client, LocalCluster
    from joblib.externals.loky import ProcessPoolExecutor

    threads = Evaluator(n_jobs=2).evaluate(reference_controller)
    with ProcessPoolExecutor(max_workers=2) as processes:
        _same(Evaluator(n_jobs=2, executor=processes).evaluate(reference_controller), threads)
        # the staged evaluation matches results to runs by identity
        staged = Evaluator(n_jobs=2, executor=processes).evaluate_role_until(
            reference_controller, "C2", "V_C2", stop_above=1e9)
        _same(staged, Evaluator(n_jobs=1).evaluate_role(reference_controller, "C2"))
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        _same(Evaluator(n_jobs=2, executor=client.get_executor()).evaluate(reference_controller),
              threads)


def test_maps_from_two_threads_at_once_share_the_pool():
    import concurrent.futures

    runs = StridedExecutor(2)
    with concurrent.futures.ThreadPoolExecutor(2) as callers:
        outcomes = list(callers.map(lambda k: runs.map(lambda x: x + k, list(range(7))),
                                    range(6)))
    assert outcomes == [[x + k for x in range(7)] for k in range(6)]
    runs.close()


def test_a_pickled_executor_makes_its_own_pool():
    import pickle

    runs = StridedExecutor(2)
    assert runs.map(_square, [1, 2, 3]) == [1, 4, 9]
    copy = pickle.loads(pickle.dumps(runs))
    assert copy.n_jobs == 2 and copy.map(_square, [4, 5]) == [16, 25]
    runs.close()
    copy.close()
