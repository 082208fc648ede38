"""Throughput of the vectorised flatness map vs a per-sample Python loop (same equations).

Run: .venv/bin/python bench/bench_flatness.py
The baseline evaluates (3.7)-(3.30) one sample at a time with 3-vectors, the
way a straightforward port of the thesis would; both must agree.
"""

from __future__ import annotations

import time

import numpy as np

from firmware_params.model import CRAZYFLIE_2
from trajectories.feasibility import check_trajectory
from trajectories.flatness import flat_to_state
from trajectories.limits import Limits
from trajectories.polynomial import PiecewisePolynomial


def random_trajectory(pieces: int, seed: int = 0) -> PiecewisePolynomial:
    rng = np.random.default_rng(seed)
    coeffs = rng.normal(size=(pieces, 4, 8)) * 0.5 / (1 + np.arange(8))
    coeffs[:, 2, 0] += 1.0
    return PiecewisePolynomial(np.ones(pieces), coeffs)


def loop_state(flat, model=CRAZYFLIE_2) -> np.ndarray:
    """Per-sample baseline; returns (N, 3) body rates and (N, 3) torques stacked."""
    m, g, inertia = model.mass, model.gravity, model.inertia_matrix
    z_g = np.array([0.0, 0.0, 1.0])
    out = np.empty((flat.t.size, 6))
    for n in range(flat.t.size):
        acc, jerk, snap = flat.acceleration[n], flat.jerk[n], flat.snap[n]
        psi, dpsi, ddpsi = flat.yaw[n], flat.yaw_rate[n], flat.yaw_acceleration[n]
        a = acc + g * z_g
        thrust = m * np.linalg.norm(a)
        z_b = a / np.linalg.norm(a)
        y_c = np.array([-np.sin(psi), np.cos(psi), 0.0])
        x_b = np.cross(y_c, z_b)
        x_b /= np.linalg.norm(x_b)
        y_b = np.cross(z_b, x_b)
        R = np.column_stack([x_b, y_b, z_b])
        t_dot = m * z_b @ jerk
        h = (m * jerk - t_dot * z_b) / thrust
        A = np.linalg.inv(np.column_stack([x_b, y_c, z_g])) @ R
        wx, wy = -y_b @ h, x_b @ h
        wz = (dpsi - A[2, 0] * wx - A[2, 1] * wy) / A[2, 2]
        w = np.array([wx, wy, wz])
        w_g = R @ w
        eta_dot = A @ w
        v = m * snap - np.cross(w_g, np.cross(w_g, thrust * z_b))
        ha = (v - (z_b @ v) * z_b - 2 * np.cross(w_g, t_dot * z_b)) / thrust
        ax, ay = -y_b @ ha, x_b @ ha
        c = eta_dot[0] * np.cross(w_g, x_b) + eta_dot[1] * dpsi * np.cross(z_g, y_c)
        b3 = -(np.linalg.inv(np.column_stack([x_b, y_c, z_g])) @ c)[2]
        az = (ddpsi - b3 - A[2, 0] * ax - A[2, 1] * ay) / A[2, 2]
        alpha = np.array([ax, ay, az])
        out[n, :3] = w
        out[n, 3:] = inertia @ alpha + np.cross(w, inertia @ w)
    return out


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    traj = random_trajectory(60)
    print(f"{'samples':>8} {'vectorised /s':>15} {'loop /s':>12} {'speed-up':>9} {'max diff':>9}")
    for n in (100, 1_000, 10_000, 100_000):
        flat = traj.evaluate(np.linspace(0.0, traj.duration, n))
        vec = best_of(lambda f=flat: flat_to_state(f), 5)
        m = min(n, 5_000)  # the loop is timed on at most 5,000 samples, then scaled
        sub = traj.evaluate(np.linspace(0.0, traj.duration, m))
        loop = best_of(lambda f=sub: loop_state(f), 1) * n / m
        state = flat_to_state(sub)
        diff = np.abs(np.column_stack([state.body_rates, state.torques]) - loop_state(sub)).max()
        print(f"{n:>8} {n / vec:>15,.0f} {n / loop:>12,.0f} {loop / vec:>8.0f}x {diff:>9.1e}")
    long = random_trajectory(30)  # a 30 s plan at the default 10 ms spacing
    elapsed = best_of(lambda: check_trajectory(long, Limits()), 5)
    print(f"check_trajectory, 30 pieces x 1 s at dt=0.01: {elapsed * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
