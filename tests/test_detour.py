"""Shortest legs around boxes: analytic geometry, obstacle avoidance, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trajectories.detour import NUDGE, blocked, shortest_path
from trajectories.geometry import Box
from trajectories.tsp import OrderingError

ARENA = Box([-2.0, -2.0, 0.0], [2.0, 2.0, 2.0])


def test_straight_line_when_nothing_is_in_the_way() -> None:
    a, b = np.array([-1.0, -1.0, 0.5]), np.array([1.5, 0.5, 1.5])
    leg = shortest_path(a, b, [Box([0.5, 1.0, 0.0], [1.0, 1.5, 2.0])], ARENA)
    assert leg.waypoints.shape == (2, 3)
    assert leg.length == pytest.approx(np.linalg.norm(b - a), rel=1e-12)


def test_full_height_wall_is_passed_round_its_end() -> None:
    # floor-to-ceiling wall x in [-0.1, 0.1], y in [-1, 1.2]: shortest way round y = -1
    wall = Box([-0.1, -1.0, 0.0], [0.1, 1.2, 2.0])
    a, b = np.array([-1.0, 0.0, 1.0]), np.array([1.0, 0.0, 1.0])
    leg = shortest_path(a, b, [wall], ARENA)
    expected = 2 * np.hypot(0.9, 1.0) + 0.2
    assert leg.length == pytest.approx(expected, abs=10 * NUDGE)
    assert np.allclose(leg.waypoints[1:-1, 1], -1.0, atol=10 * NUDGE)
    assert np.allclose(leg.waypoints[1:-1, 2], 1.0, atol=1e-6)  # no needless climb


def test_low_wall_is_crossed_over_its_top_edge() -> None:
    # wall across the arena, 1 m high, 1 m of room above: unfold the two faces into a plane
    wall = Box([-0.1, -2.0, 0.0], [0.1, 2.0, 1.0])
    a, b = np.array([-1.0, 0.0, 0.5]), np.array([1.0, 0.3, 0.2])
    leg = shortest_path(a, b, [wall], ARENA)
    ra, rb = np.hypot(0.9, 0.5), np.hypot(0.9, 0.8)  # distances to the two top edges
    expected = np.hypot(ra + 0.2 + rb, 0.3)
    assert leg.length == pytest.approx(expected, abs=10 * NUDGE)
    assert leg.waypoints[1:-1, 2] == pytest.approx(1.0, abs=10 * NUDGE)


def test_wall_standing_on_the_floor_blocks_the_floor() -> None:
    # box bottom on the floor: a leg must not slide along the floor plane underneath
    wall = Box([-0.1, -2.0, 0.0], [0.1, 2.0, 1.0])
    leg = shortest_path([-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [wall], ARENA)
    assert leg.waypoints[:, 2].max() == pytest.approx(1.0, abs=10 * NUDGE)
    assert leg.length == pytest.approx(2 * np.hypot(0.9, 1.0) + 0.2, abs=10 * NUDGE)


def test_no_way_round_raises() -> None:
    wall = Box([-0.1, -2.5, -0.5], [0.1, 2.5, 2.5])  # seals the arena in two
    with pytest.raises(OrderingError, match="no path"):
        shortest_path([-1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [wall], ARENA)


def test_end_points_inside_an_obstacle_or_outside_the_arena_raise() -> None:
    box = Box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(OrderingError, match="inside obstacle 0"):
        shortest_path([0.5, 0.5, 0.5], [-1.0, -1.0, 1.0], [box], ARENA)
    with pytest.raises(OrderingError, match="outside the arena"):
        shortest_path([-1.0, -1.0, 1.0], [3.0, 0.0, 1.0], [box], ARENA)


box_strategy = st.tuples(
    st.floats(-1.8, 1.4), st.floats(-1.8, 1.4), st.floats(0.0, 1.5),
    st.floats(0.1, 0.8), st.floats(0.1, 0.8), st.floats(0.2, 2.5),
)  # fmt: skip


@settings(max_examples=40)
@given(
    boxes=st.lists(box_strategy, min_size=1, max_size=4),
    ends=st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6),
)
def test_legs_avoid_every_obstacle_and_stay_in_the_arena(boxes, ends) -> None:
    obstacles = [Box([x, y, z], [x + dx, y + dy, z + dz]) for x, y, z, dx, dy, dz in boxes]
    a = ARENA.min + np.array(ends[:3]) * (ARENA.max - ARENA.min)
    b = ARENA.min + np.array(ends[3:]) * (ARENA.max - ARENA.min)
    if any(box.signed_distance(np.stack((a, b))).min() <= 0 for box in obstacles):
        with pytest.raises(OrderingError):
            shortest_path(a, b, obstacles, ARENA)
        return
    try:
        leg = shortest_path(a, b, obstacles, ARENA)
    except OrderingError as err:
        assert "no path" in str(err)
        return
    w = leg.waypoints
    assert np.array_equal(w[0], a) and np.array_equal(w[-1], b)
    assert not blocked(w[:-1], w[1:], obstacles).any()
    assert ARENA.contains(w, tol=1e-12).all()
    assert leg.length == pytest.approx(np.linalg.norm(np.diff(w, axis=0), axis=1).sum())
    assert leg.length >= np.linalg.norm(b - a) - 1e-12
