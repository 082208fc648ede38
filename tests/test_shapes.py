"""Shapes: Hermite fit, Bézier conversion, sinusoid (3.44), smoothed steps (3.36)-(3.41), curves."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import signal

from trajectories.minsnap import minimum_snap
from trajectories.polynomial import PiecewisePolynomial
from trajectories.shapes import (
    Sinusoid,
    SmoothedStep,
    bezier_pieces,
    circle,
    circle_curve,
    figure_eight,
    figure_eight_curve,
    fit_pieces,
    max_fit_error,
    simo_filter,
)


def de_casteljau(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(N, 4) cubic Bézier by the recursion (3.42)-(3.43), points (4, 4)."""
    level = np.broadcast_to(points, (s.size, 4, 4)).copy()
    for _ in range(3):
        level = (1 - s)[:, None, None] * level[:, :-1] + s[:, None, None] * level[:, 1:]
    return level[:, 0]


def numeric_derivative(traj, order: int, t: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """Central difference of derivative order-1, (N, 4)."""
    d = lambda x: traj.evaluate(x).derivatives[order - 1]  # noqa: E731
    return (d(t + h) - d(t - h)) / (2 * h)


@given(st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_bezier_matches_de_casteljau(n, seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-2, 2, (n, 4, 4))
    durations = rng.uniform(0.2, 3.0, n)
    traj = bezier_pieces(points, durations)
    s = np.linspace(0, 1, 41)
    for k in range(n):
        t = traj.start_times[k] + s * durations[k]
        t[-1] = np.nextafter(t[-1], -np.inf) if k < n - 1 else t[-1]
        np.testing.assert_allclose(
            traj.evaluate(t).derivatives[0], de_casteljau(points[k], s), atol=1e-9
        )
    # end tangents: B'(0) = 3 (b1 - b0) / T, and zero snap everywhere
    np.testing.assert_allclose(
        traj.coefficients[:, :, 1] * durations[:, None],
        3 * (points[:, 1] - points[:, 0]),
        atol=1e-9,
    )
    assert np.abs(traj.evaluate(np.linspace(0, traj.duration, 50)).derivatives[4]).max() == 0


@given(st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_hermite_fit_exact_for_seventh_order_input(n, seed):
    # any sub-interval of one 7th-order polynomial is reproduced exactly by the 8 end conditions
    rng = np.random.default_rng(seed)
    source = PiecewisePolynomial([3.0], rng.normal(0, 1, (1, 4, 8)))
    knots = np.linspace(0.0, 3.0, n + 1)
    knots[1:-1] += rng.uniform(-0.3, 0.3, n - 1) * 3.0 / n
    fitted = fit_pieces(source, knots)
    assert fitted.n_pieces == knots.size - 1
    t = np.linspace(0, 3.0, 777)[:-1]  # (after the end only position holds)
    a, b = source.evaluate(t).derivatives, fitted.evaluate(t).derivatives
    for k in range(5):
        assert np.abs(a[k] - b[k]).max() <= 1e-7 * np.abs(a[k]).max()
    assert max_fit_error(source, fitted, 3000) <= 1e-9 * np.abs(a[0]).max()


def test_hermite_fit_of_smooth_spline_on_finer_knots_is_exact():
    # a C^6 min-snap spline refit on knots that include its own: each subinterval is exact
    rng = np.random.default_rng(2)
    source = minimum_snap(rng.uniform(-1, 1, (4, 4)), [1.0, 1.5, 0.8])
    knots = np.unique(np.concatenate([[0, 1.0, 2.5, 3.3], np.linspace(0, 3.3, 9)]))
    fitted = fit_pieces(source, knots)
    assert max_fit_error(source, fitted, 5000) < 1e-9
    assert max_fit_error(source, fitted, 5000, order=3) < 1e-6


def test_sinusoid_derivatives_match_analytic_and_numeric():
    s = Sinusoid(
        amplitude=[0.5, 0.3, 0.2, 0.4],
        amplitude_rate=[0.1, -0.05, 0.0, 0.02],
        offset=[0, 0, 1, 0],
        t0=[0.0, 0.2, 0.0, 1.0],
        omega=[2.0, 3.0, 1.0, 0.5],
        phase=[0.0, 1.0, -0.5, 0.3],
        duration=4.0,
    )
    t = np.linspace(0.1, 3.9, 57)
    flat = s.evaluate(t)
    u = s.omega * (s.t0 + t[:, None]) + s.phase
    env = s.amplitude + s.amplitude_rate * t[:, None]
    np.testing.assert_allclose(flat.derivatives[0], env * np.sin(u) + s.offset)
    velocity = s.amplitude_rate * np.sin(u) + env * s.omega * np.cos(u)
    np.testing.assert_allclose(flat.derivatives[1], velocity)
    for order in range(2, 5):
        num = numeric_derivative(s, order, t)
        np.testing.assert_allclose(flat.derivatives[order], num, rtol=1e-5, atol=1e-5)
    pieces = s.to_pieces(16)
    assert pieces.n_pieces == 16
    assert max_fit_error(s, pieces) < 1e-5


def test_simo_filter_is_tustin_of_the_continuous_filter():
    n, a, h = 5, 7.5, 0.02
    nums, den = simo_filter(n, a, h)
    w = np.array([0.3, 1.0, 5.0, 20.0, 60.0])  # rad/s, below Nyquist (157 rad/s)
    z = np.exp(1j * w * h)
    s = 2 / h * (z - 1) / (z + 1)
    for m in range(5):  # H_m(z) = F_m(s) exactly under the bilinear map, (3.39)
        hz = np.polyval(nums[m][::-1], 1 / z) / np.polyval(den[::-1], 1 / z)
        np.testing.assert_allclose(hz, a**n * s**m / (s + a) ** n, rtol=1e-5)
    assert np.all(np.abs(np.roots(den)) < 1)  # stable poles


def test_smoothed_step_converges_and_tracks_continuous_filter():
    step = SmoothedStep([0.0, 0.0, 0.5, 0.0], [0.5], [[1.0, -1.0, 1.5, 0.5]])
    k = step.sample_times
    d = step.samples
    np.testing.assert_allclose(d[0, -1], [1.0, -1.0, 1.5, 0.5], atol=1e-5)  # reaches the step
    for m in range(1, 5):  # and comes to rest
        assert np.abs(d[m, -1]).max() < 1e-4 * np.abs(d[m]).max()
    np.testing.assert_allclose(d[0, k < 0.5], [[0, 0, 0.5, 0]] * int((k < 0.5).sum()))
    # continuous response of F(s) (3.37)-(3.38) to the same unit step; Tustin's trapezoidal
    # input lags half a sample, so compare with t shifted by h/2 -- close, not exact
    half = step.h / 2
    fine = np.arange(0.0, 4.0, half)
    after = k >= 0.5 - 1e-12
    index = np.rint((k[after] - 0.5) / half).astype(int) + 1
    for m, tolerance in enumerate((1e-3, 4e-3, 1e-2, 3e-2)):  # relative to the channel's peak
        _, y = signal.step(signal.lti([7.5**5] + [0] * m, np.poly([-7.5] * 5)), T=fine)
        expected = np.zeros(k.size)
        expected[after] = y[index]
        assert np.abs(d[m, :, 0] - expected).max() < tolerance * np.abs(y).max()
    # filter outputs are mutually consistent: integrating velocity gives position
    integral = np.concatenate([[0], np.cumsum(0.5 * (d[1, 1:, 0] + d[1, :-1, 0]) * step.h)])
    np.testing.assert_allclose(integral, d[0, :, 0], atol=1e-9)


def test_smoothed_step_acceleration_bound_in_unit_cube():
    # (3.41): a reference change across the unit cube keeps |a| below 10 m/s^2
    step = SmoothedStep([0, 0, 0, 0], [0.0], [[1.0, 1.0, 1.0, 0.0]])
    assert np.linalg.norm(step.samples[2, :, :3], axis=1).max() < 10.0
    pieces = step.to_pieces(0.1)
    assert max_fit_error(step, pieces) < 2e-3
    np.testing.assert_allclose(pieces.end_points()[-1], [1, 1, 1, 0], atol=1e-5)


@pytest.mark.parametrize("laps", [1, 2])
def test_figure_eight_rest_to_rest_and_close_fit(laps):
    center = np.array([0.5, -0.2, 1.0])
    curve = figure_eight_curve(center, 1.0, 0.5, period=4.0, laps=laps)
    pieces = figure_eight(center, 1.0, 0.5, period=4.0, laps=laps, pieces_per_lap=8)
    assert pieces.duration == pytest.approx(4.0 * laps + 2.0)
    ends = pieces.evaluate([0.0, pieces.duration]).derivatives
    np.testing.assert_allclose(ends[0, :, :3], [center, center], atol=1e-9)
    assert np.abs(ends[1:4]).max() < 1e-9  # at rest: velocity, acceleration, jerk
    assert max_fit_error(curve, pieces) < 1e-4
    t = np.linspace(0, curve.duration, 4001)
    p = curve.evaluate(t).position
    assert p[:, 0].max() == pytest.approx(center[0] + 1.0, abs=1e-3)
    assert p[:, 1].max() == pytest.approx(center[1] + 0.5, abs=1e-3)
    for order in range(1, 5):  # chain rule derivatives vs numeric differentiation
        np.testing.assert_allclose(
            curve.evaluate(t[5:-5:37]).derivatives[order],
            numeric_derivative(curve, order, t[5:-5:37], 1e-5),
            rtol=1e-4,
            atol=1e-4,
        )


def test_circle_radius_and_speed():
    curve = circle_curve([0, 0, 1], 0.8, period=5.0, laps=2)
    pieces = circle([0, 0, 1], 0.8, period=5.0, laps=2)
    t = np.linspace(0, curve.duration, 3001)
    p = pieces.evaluate(t).position
    np.testing.assert_allclose(np.linalg.norm(p[:, :2], axis=1), 0.8, atol=1e-4)
    cruise = (t > curve.ramp) & (t < curve.duration - curve.ramp)
    speed = np.linalg.norm(curve.evaluate(t[cruise]).velocity, axis=1)
    np.testing.assert_allclose(speed, 0.8 * 2 * np.pi / 5.0, rtol=1e-12)
    np.testing.assert_allclose(pieces.evaluate(0.0).position[0], [0.8, 0, 1], atol=1e-12)
