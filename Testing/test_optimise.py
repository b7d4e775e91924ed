"""CMA-ES wrapper: a search's result depends on its seed only, also when searches run concurrently."""

import threading
import time

import numpy as np

from fracture_reduction.logic.optimise import cma_minimise


def _sphere(x):
    time.sleep(0.001)  # let the other thread's search take its turn between generations
    return np.sum((x - [1.0, -2.0, 0.5]) ** 2, axis=1)


def test_a_search_finds_the_minimum_and_reports_its_start():
    best, value, start = cma_minimise(_sphere, 3, [1.0] * 3, 10, 80, seed=3, tolfun=1e-12, tolx=1e-9)
    np.testing.assert_allclose(best, [1.0, -2.0, 0.5], atol=1e-3)
    assert value < 1e-6 and start == 5.25


def test_concurrent_searches_equal_the_same_searches_run_alone():
    alone = [cma_minimise(_sphere, 3, [1.0] * 3, 8, 15, seed) for seed in (0, 1)]
    together = [None, None]

    def search(slot, seed):
        together[slot] = cma_minimise(_sphere, 3, [1.0] * 3, 8, 15, seed)
    threads = [threading.Thread(target=search, args=(slot, seed)) for slot, seed in enumerate((0, 1))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for (x_alone, f_alone, _), (x_together, f_together, _) in zip(alone, together):
        np.testing.assert_array_equal(x_alone, x_together)
        assert f_alone == f_together
    assert not np.array_equal(alone[0][0], alone[1][0])  # the seeds make different searches
