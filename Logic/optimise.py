"""CMA-ES (pycma) with the whole population scored in one vectorised call."""

from __future__ import annotations

import cma
import numpy as np


def cma_minimise(objective, dimension: int, stds, population: int, max_generations: int, seed: int = 0,
                 tolfun: float = 1e-5, tolx: float = 1e-3) -> tuple[np.ndarray, float, float]:
    """Minimise ``objective`` from the origin; it maps candidates (K, dimension) to values (K,).

    ``stds``: the initial step per coordinate (CMA_stds, with sigma0 = 1). Returns the best candidate
    seen, its value, and the value at the start. Each call draws from its own generator seeded by
    ``seed`` (the stream pycma's own seeding would give), so that searches may run concurrently."""
    start = float(objective(np.zeros((1, dimension)))[0])
    strategy = cma.CMAEvolutionStrategy(np.zeros(dimension), 1.0, {
        "popsize": population, "CMA_stds": list(stds), "maxiter": max_generations,
        "randn": np.random.RandomState(seed + 1).randn,
        "verbose": -9, "tolfun": tolfun, "tolx": tolx})
    best_x, best_f = np.zeros(dimension), start
    while not strategy.stop():
        candidates = np.array(strategy.ask())
        values = np.asarray(objective(candidates), dtype=float)
        strategy.tell(list(candidates), values.tolist())
        if values.min() < best_f:
            best_f, best_x = float(values.min()), candidates[np.argmin(values)].copy()
    return best_x, best_f, start
