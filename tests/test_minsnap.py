"""Minimum snap: banded vs dense KKT, optimality, continuity, rest, stretching, repair."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trajectories.geometry import Box
from trajectories.minsnap import (
    SNAP_GRAM,
    allocate_durations,
    colliding_pieces,
    hermite_pieces,
    insert_waypoints,
    kinematic_ratios,
    minimum_snap,
    minimum_snap_dense,
    repair_until_clear,
    stretch_until_feasible,
)
from trajectories.polynomial import PiecewisePolynomial, derivative_matrix


@st.composite
def problems(draw, max_pieces: int = 10):
    """Random waypoints (M, 4), durations (M-1,) s in [0.2, 5], stop flags (M,)."""
    n = draw(st.integers(1, max_pieces))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    waypoints = rng.uniform(-3.0, 3.0, (n + 1, 4))
    durations = np.exp(rng.uniform(np.log(0.2), np.log(5.0), n))
    stops = rng.random(n + 1) < draw(st.sampled_from([0.0, 0.3, 1.0]))
    return waypoints, durations, stops


def derivative_values(traj: PiecewisePolynomial, order: int, at_end: bool) -> np.ndarray:
    """(P, 4) order-th derivative of every piece at its start (or end), per axis."""
    d = derivative_matrix(order)
    coeffs = np.einsum("ij,paj->pai", d, traj.coefficients)
    tau = traj.durations if at_end else np.zeros(traj.n_pieces)
    return np.einsum("pai,pi->pa", coeffs, tau[:, None] ** np.arange(8))


def snap_cost(traj: PiecewisePolynomial) -> np.ndarray:
    """(4,) integral of squared 4th derivative per axis, exact (3.46)/(3.49)."""
    unit = traj.coefficients * traj.durations[:, None, None] ** np.arange(8)
    per_piece = np.einsum("pai,ij,paj->pa", unit, SNAP_GRAM, unit)
    return (per_piece * traj.durations[:, None] ** -7.0).sum(axis=0)


def scale_of(values: np.ndarray) -> float:
    return max(1.0, float(np.abs(values).max(initial=0.0)))


@given(problems())
def test_banded_agrees_with_dense_kkt(problem):
    waypoints, durations, stops = problem
    banded = minimum_snap(waypoints, durations, stops)
    dense = minimum_snap_dense(waypoints, durations, stops)
    t = np.linspace(0.0, banded.duration, 1500)
    a, b = banded.evaluate(t).derivatives, dense.evaluate(t).derivatives
    for k in range(5):  # absolute per derivative, relative to that derivative's magnitude
        assert np.abs(a[k] - b[k]).max() <= 1e-6 * scale_of(b[k])


@given(problems())
def test_interpolates_waypoints_and_rests(problem):
    waypoints, durations, stops = problem
    traj = minimum_snap(waypoints, durations, stops)
    np.testing.assert_allclose(traj.durations, durations)
    np.testing.assert_allclose(traj.end_points(), waypoints, atol=1e-9)
    np.testing.assert_allclose(derivative_values(traj, 0, True), waypoints[1:], atol=1e-9)
    rest = stops.copy()
    rest[0] = rest[-1] = True
    for order in (1, 2, 3):
        starts, ends = derivative_values(traj, order, False), derivative_values(traj, order, True)
        assert np.abs(starts[rest[:-1]]).max(initial=0.0) < 1e-8
        assert np.abs(ends[rest[1:]]).max(initial=0.0) < 1e-8


@given(problems())
def test_free_knots_continuous_through_sixth_derivative(problem):
    # only position is imposed at free knots: C^6 is the optimality condition, not a constraint
    waypoints, durations, stops = problem
    traj = minimum_snap(waypoints, durations, stops)
    free = ~stops[1:-1]
    for order in range(7):
        ends = derivative_values(traj, order, True)[:-1]
        starts = derivative_values(traj, order, False)[1:]
        jump = np.abs(ends - starts)[free]
        assert jump.max(initial=0.0) <= 1e-7 * scale_of(np.vstack([ends, starts]))


def test_seventh_derivative_jumps_at_free_knots():
    # the optimum is C^6 but not C^7: a polynomial through all points would be
    rng = np.random.default_rng(3)
    traj = minimum_snap(rng.uniform(-1, 1, (6, 4)), np.ones(5))
    jump = derivative_values(traj, 7, True)[:-1] - derivative_values(traj, 7, False)[1:]
    assert np.abs(jump).max() > 1e-3


@given(problems(max_pieces=6), st.integers(0, 2**32 - 1))
def test_admissible_perturbations_cost_more(problem, seed):
    # optimality: change interior knot derivatives (keeping every constraint) -> higher snap cost
    waypoints, durations, stops = problem
    traj = minimum_snap(waypoints, durations, stops)
    knots = np.stack([derivative_values(traj, k, False) for k in range(4)], axis=1)  # (P,4,4)
    last = np.stack([derivative_values(traj, k, True)[-1] for k in range(4)])[None]
    knots = np.concatenate([knots, last])  # (M, 4 orders, 4 axes)
    free = ~stops
    free[0] = free[-1] = False
    if not free.any():
        return
    rng = np.random.default_rng(seed)
    bumped = knots.copy()
    bumped[free, 1:] += rng.normal(0.0, 0.05, bumped[free, 1:].shape)
    other = hermite_pieces(durations, bumped[:-1], bumped[1:])
    np.testing.assert_allclose(other.end_points(), waypoints, atol=1e-9)
    assert np.all(snap_cost(other) >= snap_cost(traj) * (1 - 1e-9))
    assert snap_cost(other).sum() > snap_cost(traj).sum()


def test_linear_growth_problem_size_runs():
    rng = np.random.default_rng(0)
    traj = minimum_snap(rng.uniform(-2, 2, (2001, 4)), rng.uniform(0.3, 2.0, 2000))
    assert traj.n_pieces == 2000 and np.all(np.isfinite(traj.coefficients))


def test_three_column_waypoints_get_zero_yaw():
    traj = minimum_snap(np.array([[0.0, 0, 1], [1, 0, 1], [1, 1, 1]]), [1.0, 1.0])
    assert np.abs(traj.coefficients[:, 3]).max() == 0.0


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        minimum_snap(np.zeros((3, 4)), [1.0])
    with pytest.raises(ValueError):
        minimum_snap(np.zeros((3, 4)), [1.0, 0.0])
    with pytest.raises(ValueError):
        minimum_snap(np.zeros((3, 4)), [1.0, 1.0], stops=[True])


def test_allocate_durations_trapezoid():
    w = np.array([[0.0, 0, 0, 0], [3, 0, 0, 0], [3, 4, 0, 0], [3, 4, 0.1, 0], [3, 4, 0.1, 1]])
    t = allocate_durations(w, max_speed=1.0, max_acceleration=2.0, stops=[0, 1, 1, 0, 0])
    # cruise d / v plus half a v / a ramp per resting end: legs 0 and 1 rest at both ends
    assert t[0] == pytest.approx(3.0 + 0.5)
    assert t[1] == pytest.approx(4.0 + 0.5)
    assert t[2] == pytest.approx(np.sqrt(2 * 0.1 / 2.0))  # short leg from rest: never cruises
    assert t[3] == pytest.approx(0.25)  # yaw-only leg: minimum duration
    free = allocate_durations(w[:3], 1.0, 2.0)
    assert free[0] == pytest.approx(3.25) and free[1] == pytest.approx(4.25)


def test_kinematic_ratios_match_dense_sampling():
    rng = np.random.default_rng(1)
    traj = minimum_snap(rng.uniform(-1, 1, (5, 4)), [0.7, 1.1, 0.5, 1.4])
    ratios = kinematic_ratios(traj, 1.5, 4.0, dt=0.001)
    t = np.linspace(0, traj.duration, 40001)
    flat = traj.evaluate(t)
    r = np.maximum(
        np.linalg.norm(flat.velocity, axis=1) / 1.5, np.linalg.norm(flat.acceleration, axis=1) / 4
    )
    piece, _ = traj.locate(t)
    expected = np.array([r[piece == k].max() for k in range(traj.n_pieces)])
    np.testing.assert_allclose(ratios, expected, rtol=1e-3)


@given(problems(max_pieces=8))
def test_stretching_satisfies_ratio_function(problem):
    waypoints, durations, stops = problem
    ratio_fn = lambda traj: kinematic_ratios(traj, 0.8, 1.5, dt=0.02)  # noqa: E731
    traj = stretch_until_feasible(waypoints, durations * 0.3, stops, ratio_fn)
    assert np.all(ratio_fn(traj) <= 1.0)
    np.testing.assert_allclose(traj.end_points(), waypoints, atol=1e-9)


def test_stretching_raises_when_impossible():
    w = np.array([[0.0, 0, 0, 0], [1, 0, 0, 0]])
    with pytest.raises(ValueError, match="infeasible"):
        stretch_until_feasible(w, [1.0], None, lambda traj: np.full(traj.n_pieces, 2.0), 5)


def test_insert_waypoints_bisects_flagged_legs():
    w = np.array([[0.0, 0, 1, 0], [2, 0, 1, 1], [2, 2, 1, 0], [0, 2, 1, 0]])
    t = np.array([2.0, 3.0, 4.0])
    new_w, new_t, new_s = insert_waypoints(w, t, [False, True, False, False], [True, False, True])
    np.testing.assert_allclose(new_w, [w[0], [1, 0, 1, 0.5], w[1], w[2], [1, 2, 1, 0], w[3]])
    np.testing.assert_allclose(new_t, [1.0, 1.0, 3.0, 2.0, 2.0])
    np.testing.assert_array_equal(new_s, [False, False, True, False, False, False])
    # along a bent safe polyline: halfway by arc length between the leg's ends
    line = np.array([[0.0, 0, 1], [0, 2, 1], [2, 2, 1]])
    bent, _, _ = insert_waypoints(w[[0, 2]], [4.0], None, [0], polyline=line)
    np.testing.assert_allclose(bent[1, :3], [0, 2, 1])


def box_cutter(box: Box):
    """is_bad: pieces with any sample inside ``box``."""

    def is_bad(traj: PiecewisePolynomial) -> np.ndarray:
        t = np.linspace(0, traj.duration, 4000)
        piece, _ = traj.locate(t)
        inside = box.contains(traj.evaluate(t).position)
        return np.bincount(piece[inside], minlength=traj.n_pieces) > 0

    return is_bad


@pytest.mark.parametrize("use_polyline", [False, True])
def test_repair_removes_piece_cutting_a_box(use_polyline):
    # a square path: the curve overshoots the corner at (1, 0) into a box just outside it
    w = np.array([[0.0, 0, 1, 0], [1, 0, 1, 0], [1, 1, 1, 0], [0, 1, 1, 0]])
    box = Box([1.04, -0.5, 0.0], [1.6, 0.5, 2.0])
    ratio_fn = lambda traj: kinematic_ratios(traj, 1.0, 2.0)  # noqa: E731
    t = allocate_durations(w, 1.0, 2.0)
    is_bad = box_cutter(box)
    assert is_bad(stretch_until_feasible(w, t, None, ratio_fn)).any()
    polyline = w[:, :3] if use_polyline else None
    fixed = repair_until_clear(w, t, None, is_bad, ratio_fn, polyline=polyline)
    assert not is_bad(fixed).any()
    assert np.all(ratio_fn(fixed) <= 1.0)
    assert fixed.n_pieces > 3
    ends = fixed.end_points()
    for p in w:  # every original waypoint is still visited
        assert np.min(np.linalg.norm(ends - p, axis=1)) < 1e-9


def test_repair_gives_up():
    w = np.array([[0.0, 0, 1, 0], [1, 0, 1, 0]])
    always = lambda traj: np.ones(traj.n_pieces, dtype=bool)  # noqa: E731
    with pytest.raises(ValueError, match="rounds"):
        repair_until_clear(w, [1.0], None, always, lambda tr: np.zeros(tr.n_pieces), max_rounds=3)


def test_colliding_pieces_flags_obstacles_and_arena():
    w = np.array([[0.0, 0, 1, 0], [2, 0, 1, 0], [2, 2, 1, 0]])
    traj = minimum_snap(w, [2.0, 2.0])
    wall = Box([0.9, -0.5, 0.0], [1.1, 0.5, 2.0])  # across the first leg only
    np.testing.assert_array_equal(colliding_pieces(traj, [wall]), [True, False])
    arena = Box([-0.5, -0.5, 0.0], [2.5, 1.5, 2.0])  # the second leg ends outside it
    np.testing.assert_array_equal(colliding_pieces(traj, (), arena), [False, True])
    near = Box([0.9, 0.3, 0.0], [1.1, 0.5, 2.0])  # beside the first leg
    t = np.linspace(0.0, 2.0, 20001)
    gap = near.signed_distance(traj.evaluate(t).position).min()
    assert gap > 0.1 and not colliding_pieces(traj, [near]).any()
    np.testing.assert_array_equal(colliding_pieces(traj, [near], clearance=gap - 1e-3), [0, 0])
    np.testing.assert_array_equal(colliding_pieces(traj, [near], clearance=gap + 1e-3), [1, 0])
