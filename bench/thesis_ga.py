"""Baseline for bench_ordering: the thesis's genetic algorithm (Algorithm 1, thesis 3.2).

Our own re-implementation from the text, vectorised over the population with numpy:

* path vectors s: permutations of the jobs 1..N after a fixed start 0 (open path, as in the
  bench; the thesis's closed tour is the same with the start repeated at the end);
* population p_max = 2N + 60 (rounded up to a multiple of 4), random initial members;
* each generation the population is shuffled into groups G of four; the fittest member s^ of
  each group survives with three permutations of it, drawn with one pair a, b per group:
  A reverses s[a..b], B swaps s[a] and s[b], C moves s[a] to index b;
* stop by (3.35): 1 - J(s^_i) / J(s^_{floor(eps_h i)}) < eps_d, eps_h = 0.9, eps_d = 0.1.

Rule (3.35) compares generation i with generation floor(0.9 i); at small i that is the
previous generation, where one generation's gain is always below 10 %, so read literally it
stops at i = 1.  We therefore apply it only from ``min_generations`` on (the thesis gives no
number) and cap the run at ``max_generations``; both are reported by the bench.
"""

from __future__ import annotations

import numpy as np


def tour_costs(cost: np.ndarray, population: np.ndarray) -> np.ndarray:
    """(P,) open-path cost (3.33) of each path vector, from start node 0."""
    first = cost[0, population[:, 0]]
    return first + cost[population[:, :-1], population[:, 1:]].sum(axis=1)


def _laws(best: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """A (reverse a..b), B (swap a, b), C (move a to b) of each group's best, (G, N) each."""
    g, n = best.shape
    a, b = rng.integers(0, n, g)[:, None], rng.integers(0, n, g)[:, None]
    idx = np.arange(n)[None, :]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    rev = np.where((idx >= lo) & (idx <= hi), lo + hi - idx, idx)
    swap = np.where(idx == a, b, np.where(idx == b, a, idx))
    # C: element a removed and re-inserted at index b, the ones between shift by one
    forward = (a < b) & (idx >= a) & (idx < b)
    backward = (a > b) & (idx > b) & (idx <= a)
    move = np.where(idx == b, a, np.where(forward, idx + 1, np.where(backward, idx - 1, idx)))
    take = np.take_along_axis
    return take(best, rev, 1), take(best, swap, 1), take(best, move, 1)


def thesis_ga(
    cost: np.ndarray,
    seed: int = 0,
    eps_h: float = 0.9,
    eps_d: float = 0.1,
    min_generations: int = 100,
    max_generations: int = 2000,
) -> tuple[list[int], int]:
    """Algorithm 1 on cost (M, M) with node 0 the start: (job order 0..M-2, generations)."""
    n = cost.shape[0] - 1
    rng = np.random.default_rng(seed)
    p_max = 4 * -(-(2 * n + 60) // 4)
    population = np.argsort(rng.random((p_max, n)), axis=1) + 1
    history = []
    for i in range(max_generations + 1):
        j = tour_costs(cost, population)
        history.append(j.min())
        if i >= min_generations and 1 - history[i] / history[int(eps_h * i)] < eps_d:
            break
        groups = rng.permutation(p_max).reshape(-1, 4)
        winner = groups[np.arange(groups.shape[0]), j[groups].argmin(axis=1)]
        best = population[winner]
        population = np.concatenate((best, *_laws(best, rng)))
    j = tour_costs(cost, population)
    return [int(v) - 1 for v in population[j.argmin()]], i
