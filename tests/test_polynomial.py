import numpy as np
import pytest

from trajectories.polynomial import PiecewisePolynomial, hold, rest_to_rest


def test_rest_to_rest_endpoints_and_rest():
    start = np.array([0.0, 0.0, 0.5, 0.0])
    end = np.array([1.0, -2.0, 1.5, 0.3])
    traj = rest_to_rest(start, end, 2.0)
    out = traj.evaluate([0.0, 2.0])
    np.testing.assert_allclose(out.derivatives[0, 0], start, atol=1e-12)
    np.testing.assert_allclose(out.derivatives[0, 1], end, atol=1e-12)
    np.testing.assert_allclose(out.derivatives[1:4], 0.0, atol=1e-9)


def test_derivatives_match_finite_differences():
    rng = np.random.default_rng(0)
    traj = PiecewisePolynomial(np.array([0.7, 1.3]), rng.normal(size=(2, 4, 8)))
    t = np.array([0.2, 0.5, 1.1, 1.9])
    h = 1e-5
    for k in range(1, 5):
        lo = traj.evaluate(t - h).derivatives[k - 1]
        hi = traj.evaluate(t + h).derivatives[k - 1]
        np.testing.assert_allclose(traj.evaluate(t).derivatives[k], (hi - lo) / (2 * h), rtol=1e-5)


def test_plan_pieces_round_trip_and_clamping():
    traj = rest_to_rest(np.zeros(4), np.ones(4), 1.5).concatenate(hold(np.ones(3), 1.0, 0.5))
    back = PiecewisePolynomial.from_plan_pieces(traj.to_plan_pieces())
    np.testing.assert_array_equal(back.coefficients, traj.coefficients)
    after = back.evaluate([5.0])
    np.testing.assert_allclose(after.position[0], [1, 1, 1])
    assert np.all(after.derivatives[1:] == 0)


def test_bad_pieces_are_refused():
    with pytest.raises(ValueError, match="piece 0"):
        PiecewisePolynomial.from_plan_pieces([{"duration": 1.0, "x": [0] * 8}])
    with pytest.raises(ValueError):
        PiecewisePolynomial(np.array([0.0]), np.zeros((1, 4, 8)))
