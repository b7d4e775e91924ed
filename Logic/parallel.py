"""Independent jobs run at once on the process's cores: numba's compiled loops and scipy's filters run
without the GIL, so threads share out the work of one process (no copies of its arrays)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from functools import cache

import numba


def concurrently(jobs: list) -> list:
    """The results of calling each of ``jobs`` (callables without arguments), in their order, run at
    once on as many threads as the process has cores for numba (``NUMBA_NUM_THREADS``). They must be
    independent, writing nothing another reads: a registration search with its own seed and generator
    (:func:`optimise.cma_minimise`), one view's preparation, tissue cast or overlay, one axis of an
    image's gradient. One job's compiled kernels fill the cores while another's Python runs
    (registration benchmark notes, session 19: 11.05 -> 9.97 s a registration, the same results)."""
    count = min(len(jobs), numba.config.NUMBA_NUM_THREADS)
    if count <= 1:
        return [job() for job in jobs]
    return [future.result() for future in [_threads(count).submit(job) for job in jobs]]


@cache
def _threads(count: int) -> ThreadPoolExecutor:
    """One pool per size for the process's life: a registration calls :func:`concurrently` hundreds of times."""
    return ThreadPoolExecutor(count, thread_name_prefix="fracture-reduction")
