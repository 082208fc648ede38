"""Tours through jobs: optimal, priority classes kept, obstacles avoided, split over drones."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trajectories.detour import blocked
from trajectories.geometry import Box
from trajectories.ordering import Job, OrderingError, Tour, assign_jobs, order_jobs, shortest_path

ARENA = Box([-2.0, -2.0, 0.0], [2.0, 2.0, 2.0])
PILLARS = (
    Box([-0.6, -1.2, 0.0], [-0.3, 0.9, 2.0]).inflate(0.1),
    Box([0.5, -0.8, 0.0], [0.9, 1.5, 1.1]).inflate(0.1),
)


def free_jobs(rng: np.random.Generator, n: int, obstacles, classes: int = 1) -> list[Job]:
    jobs = []
    while len(jobs) < n:
        p = rng.uniform([-1.9, -1.9, 0.2], [1.9, 1.9, 1.8])
        if all(box.signed_distance(p)[0] > 0.01 for box in obstacles):
            jobs.append(Job(p, priority=int(rng.integers(1, classes + 1)), dwell=0.5))
    return jobs


def check_tour(tour: Tour, start, jobs, obstacles, ret: bool) -> None:
    """Chained legs, classes in order, every job once, no leg through an obstacle."""
    assert sorted(tour.order) == list(range(len(jobs))) or len(tour.order) < len(jobs)
    assert len(set(tour.order)) == len(tour.order)
    prio = [jobs[k].priority for k in tour.order]
    assert prio == sorted(prio)
    ends = [jobs[k].position for k in tour.order] + ([np.asarray(start)] if ret else [])
    assert len(tour.legs) == len(ends)
    here = np.asarray(start, dtype=float)
    for leg, end in zip(tour.legs, ends, strict=True):
        w = leg.waypoints
        assert np.allclose(w[0], here) and np.allclose(w[-1], end)
        assert not blocked(w[:-1], w[1:], obstacles).any()
        assert ARENA.contains(w, tol=1e-12).all()
        here = end
    assert tour.length == pytest.approx(sum(leg.length for leg in tour.legs))


@pytest.mark.parametrize("ret", [False, True])
@pytest.mark.parametrize("classes", [1, 2])
def test_tour_is_optimal_among_all_orders_with_detours(ret: bool, classes: int) -> None:
    rng = np.random.default_rng(11 + classes + 3 * ret)
    start = np.array([-1.8, -1.8, 0.5])
    jobs = free_jobs(rng, 6, PILLARS, classes)
    tour = order_jobs(start, jobs, PILLARS, ARENA, return_to_start=ret)
    check_tour(tour, start, jobs, PILLARS, ret)
    points = [start] + [j.position for j in jobs]
    leg = {
        (a, b): shortest_path(points[a], points[b], PILLARS, ARENA).length
        for a in range(7)
        for b in range(7)
        if a != b
    }
    best = np.inf
    for perm in itertools.permutations(range(6)):
        if [jobs[k].priority for k in perm] != sorted(jobs[k].priority for k in perm):
            continue
        seq = [0, *(k + 1 for k in perm)] + ([0] if ret else [])
        best = min(best, sum(leg[a, b] for a, b in zip(seq[:-1], seq[1:], strict=False)))
    assert tour.length == pytest.approx(best, abs=1e-6)
    assert any(len(leg.waypoints) > 2 for leg in tour.legs)  # the pillars forced detours


@settings(max_examples=20)
@given(
    seed=st.integers(0, 2**16),
    n=st.integers(1, 16),
    classes=st.integers(1, 3),
    ret=st.booleans(),
)
def test_random_tours_keep_classes_and_avoid_obstacles(seed, n, classes, ret) -> None:
    rng = np.random.default_rng(seed)
    start = np.array([-1.8, -1.8, 0.3])
    jobs = free_jobs(rng, n, PILLARS, classes)
    tour = order_jobs(start, jobs, PILLARS, ARENA, return_to_start=ret, seed=seed)
    assert sorted(tour.order) == list(range(n))
    check_tour(tour, start, jobs, PILLARS, ret)


def test_assign_covers_every_job_once_and_beats_the_nearest_start_split() -> None:
    rng = np.random.default_rng(5)
    starts = np.array([[-1.8, -1.8, 0.5], [1.8, 1.8, 0.5], [1.8, -1.8, 0.5]])
    jobs = free_jobs(rng, 24, PILLARS, classes=2)
    tours = assign_jobs(starts, jobs, PILLARS, ARENA, speed=0.8)
    assert sorted(k for t in tours for k in t.order) == list(range(len(jobs)))
    for start, tour in zip(starts, tours, strict=True):
        assert np.allclose(tour.start, start)
        check_tour(tour, start, [jobs[k] for k in range(len(jobs))], PILLARS, ret=False)
    ours = max(t.flight_time(jobs, 0.8) for t in tours)
    # naive: every job to the start nearest along the legs, then the best tour of each
    near = np.array(
        [[shortest_path(s, j.position, PILLARS, ARENA).length for j in jobs] for s in starts]
    ).argmin(axis=0)
    naive = 0.0
    for d, start in enumerate(starts):
        mine = [jobs[k] for k in np.flatnonzero(near == d)]
        naive = max(naive, order_jobs(start, mine, PILLARS, ARENA).flight_time(mine, 0.8))
    assert ours <= naive + 1e-6
    single = order_jobs(starts[0], jobs, PILLARS, ARENA)
    assert ours < single.flight_time(jobs, 0.8)  # sharing really shortens the mission


def test_assign_with_one_drone_is_order_jobs() -> None:
    rng = np.random.default_rng(8)
    jobs = free_jobs(rng, 9, PILLARS, classes=2)
    start = np.array([0.0, -1.8, 0.5])
    (tour,) = assign_jobs(start[None], jobs, PILLARS, ARENA, return_to_start=True)
    alone = order_jobs(start, jobs, PILLARS, ARENA, return_to_start=True)
    assert tour.length == pytest.approx(alone.length, abs=1e-6)
    check_tour(tour, start, jobs, PILLARS, ret=True)


def test_more_drones_than_jobs_leaves_empty_tours() -> None:
    jobs = [Job([1.0, 1.0, 1.0])]
    tours = assign_jobs(np.array([[0.0, 0.0, 0.5], [1.0, 1.2, 1.0]]), jobs, (), ARENA)
    assert [t.order for t in tours] == [(), (0,)]
    assert tours[0].legs == () and tours[0].length == 0.0


def test_impossible_inputs_raise_clear_errors() -> None:
    start = np.array([-1.8, -1.8, 0.5])
    inside = Job([-0.45, 0.0, 1.0])
    with pytest.raises(OrderingError, match="job 1 .* inside obstacle 0"):
        order_jobs(start, [Job([1.5, 1.5, 1.0]), inside], PILLARS, ARENA)
    with pytest.raises(OrderingError, match="job 0 .* outside the arena"):
        order_jobs(start, [Job([2.5, 0.0, 1.0])], PILLARS, ARENA)
    with pytest.raises(OrderingError, match="start 0 .* inside obstacle 1"):
        order_jobs([0.7, 0.0, 1.0], [Job([1.5, 1.5, 1.0])], PILLARS, ARENA)
    wall = Box([-0.1, -2.5, -0.5], [0.1, 2.5, 2.5])
    with pytest.raises(OrderingError, match="no path from start 0 to job 1"):
        order_jobs(start, [Job([-1.0, 1.0, 1.0]), Job([1.0, 1.0, 1.0])], [wall], ARENA)
    with pytest.raises(OrderingError, match="dwell"):
        Job([0.0, 0.0, 1.0], dwell=-1.0)


def test_drones_sealed_apart_each_get_the_jobs_they_can_reach() -> None:
    wall = Box([-0.1, -2.5, -0.5], [0.1, 2.5, 2.5])
    starts = np.array([[-1.5, 0.0, 0.5], [1.5, 0.0, 0.5]])
    jobs = [Job([x, y, 1.0]) for x in (-1.0, 1.0, -0.5, 0.5) for y in (-1.0, 1.0)]
    tours = assign_jobs(starts, jobs, [wall], ARENA)
    for tour, side in zip(tours, (-1, 1), strict=True):
        assert all(np.sign(jobs[k].position[0]) == side for k in tour.order)
    assert sorted(k for t in tours for k in t.order) == list(range(len(jobs)))
