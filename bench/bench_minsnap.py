"""Minimum snap: banded knot solve vs the dense KKT baseline, 3 axes, growing piece counts.

Run: .venv/bin/python bench/bench_minsnap.py [--dense-limit SECONDS]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from trajectories.minsnap import minimum_snap, minimum_snap_dense

SIZES = (10, 100, 1_000, 10_000)


def problem(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n pieces: waypoints in a 4 m cube (x, y, z; yaw 0), durations 0.5-2 s, 10 % stops."""
    rng = np.random.default_rng(seed)
    w = np.zeros((n + 1, 4))
    w[:, :3] = rng.uniform(-2.0, 2.0, (n + 1, 3))
    return w, rng.uniform(0.5, 2.0, n), rng.random(n + 1) < 0.1


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def disagreement(a, b) -> tuple[float, float]:
    """(max |Δ position| m, max over derivative orders of |Δ| / max|value|)."""
    t = np.linspace(0.0, a.duration, min(200_000, 50 * a.n_pieces))
    da, db = a.evaluate(t).derivatives[:, :, :3], b.evaluate(t).derivatives[:, :, :3]
    rel = max(np.abs(da[k] - db[k]).max() / max(1.0, np.abs(db[k]).max()) for k in range(5))
    return float(np.abs(da[0] - db[0]).max()), float(rel)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--dense-memory-gb",
        type=float,
        default=8.0,
        help="skip dense KKT matrices larger than this",
    )
    args = parser.parse_args()
    header = (
        f"{'pieces':>7} {'banded ms':>10} {'us/piece':>9} {'dense s':>9} "
        f"{'KKT size':>9} {'ratio':>9} {'max|dp| m':>10} {'max rel':>9}  note"
    )
    print(header)
    print("-" * len(header))
    for n in SIZES:
        w, t, stops = problem(n)
        minimum_snap(w, t, stops)  # warm-up
        banded = median_time(lambda: minimum_snap(w, t, stops), 21 if n <= 1000 else 7)  # noqa: B023
        kkt = 8 * n + 5 * n + 3 + 3 * int(stops[1:-1].sum())
        memory_gb = kkt**2 * 8 / 1e9
        row = f"{n:>7} {banded * 1e3:>10.3f} {banded / n * 1e6:>9.2f} "
        if memory_gb > args.dense_memory_gb:
            why = f"dense skipped: the {kkt}x{kkt} KKT matrix alone needs {memory_gb:.0f} GB"
            print(row + f"{'skipped':>9} {kkt:>9} {'-':>9} {'-':>10} {'-':>9}  {why}")
            continue
        start = time.perf_counter()
        dense_traj = minimum_snap_dense(w, t, stops)
        dense = time.perf_counter() - start
        dp, rel = disagreement(minimum_snap(w, t, stops), dense_traj)
        print(row + f"{dense:>9.3f} {kkt:>9} {dense / banded:>9.0f} {dp:>10.1e} {rel:>9.1e}")
    print(
        "\nbanded: knot unknowns (v, a, j), 3x3-block tridiagonal, one solveh_banded, "
        "4 right-hand sides (x, y, z, yaw)\ndense: KKT of (3.47)-(3.52), scipy.linalg.solve; "
        "median of repeated banded runs, one dense run"
    )


if __name__ == "__main__":
    main()
