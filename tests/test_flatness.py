"""Flatness map (thesis 3.1) against closed forms, finite differences and a simulation of (2.39)."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from firmware_params.model import CRAZYFLIE_2
from trajectories.flatness import flat_to_state
from trajectories.polynomial import FlatOutputs, PiecewisePolynomial, rest_to_rest
from trajectories.rotations import (
    euler_zyx_from_rotation,
    quaternion_from_rotation,
    quaternion_multiply,
    rotation_from_euler_zyx,
    rotation_from_quaternion,
)

M, G = CRAZYFLIE_2.mass, CRAZYFLIE_2.gravity
INERTIA = CRAZYFLIE_2.inertia_matrix


def circle(radius: float, rate: float, t: np.ndarray, yaw_rate: float = 0.0) -> FlatOutputs:
    """Analytic flat outputs of a horizontal circle at 1 m, angular rate ``rate`` rad/s."""
    d = np.zeros((5, t.size, 4))
    for k in range(5):
        phase = rate * t + k * np.pi / 2  # d^k/dt^k cos = rate^k cos(. + k pi/2)
        d[k, :, 0] = radius * rate**k * np.cos(phase)
        d[k, :, 1] = radius * rate**k * np.sin(phase)
    d[0, :, 2] = 1.0
    d[0, :, 3] = yaw_rate * t
    d[1, :, 3] = yaw_rate
    return FlatOutputs(t=t, derivatives=d)


def smooth_piece(seed: int, duration: float = 2.0, scale: float = 0.3) -> PiecewisePolynomial:
    """A random smooth single piece with moderate derivatives, hovering near 1 m."""
    rng = np.random.default_rng(seed)
    coeffs = rng.normal(size=(1, 4, 8)) * scale / duration ** np.arange(8) / (1 + np.arange(8))
    coeffs[0, 2, 0] += 1.0
    return PiecewisePolynomial(np.array([duration]), coeffs)


def vee(W: np.ndarray) -> np.ndarray:
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def test_hover_thrust_is_weight_and_rates_zero():
    traj = rest_to_rest(np.array([0.3, -0.2, 1.0, 0.7]), np.array([0.3, -0.2, 1.0, 0.7]), 2.0)
    s = flat_to_state(traj.evaluate(np.linspace(0.0, 2.0, 11)))
    np.testing.assert_allclose(s.thrust, M * G)
    np.testing.assert_allclose(s.rotor_thrusts, M * G / 4, rtol=1e-12)
    np.testing.assert_allclose(s.body_rates, 0.0, atol=1e-15)
    np.testing.assert_allclose(s.torques, 0.0, atol=1e-15)
    np.testing.assert_allclose(s.tilt, 0.0, atol=1e-12)
    expected_q = [np.cos(0.35), 0.0, 0.0, np.sin(0.35)]  # yaw 0.7 rad about z
    np.testing.assert_allclose(s.attitude, np.tile(expected_q, (11, 1)), atol=1e-12)
    assert not s.singular.any()


def test_circle_constant_yaw_closed_form():
    r, w = 0.8, 2.5
    t = np.linspace(0.0, 3.0, 200)
    s = flat_to_state(circle(r, w, t))
    centripetal = r * w**2
    np.testing.assert_allclose(s.thrust, M * np.hypot(centripetal, G), rtol=1e-12)
    np.testing.assert_allclose(s.tilt, np.arctan2(centripetal, G), rtol=1e-12)
    # ZYX angles with psi = 0: sin(phi) = c sin(wt), tan(theta) = -(r w^2 / g) cos(wt)
    c = centripetal / np.hypot(centripetal, G)
    phi = np.arcsin(c * np.sin(w * t))
    k = centripetal / G
    phi_dot = c * w * np.cos(w * t) / np.cos(phi)
    theta_dot = k * w * np.sin(w * t) / (1 + (k * np.cos(w * t)) ** 2)
    # body rates from Euler rates with psi' = 0: (phi', cos(phi) theta', -sin(phi) theta')
    expected = np.column_stack([phi_dot, np.cos(phi) * theta_dot, -np.sin(phi) * theta_dot])
    np.testing.assert_allclose(s.body_rates, expected, atol=1e-12)
    np.testing.assert_allclose(
        s.euler_rates[:, :2], np.column_stack([phi_dot, theta_dot]), atol=1e-12
    )
    angles = euler_zyx_from_rotation(s.rotation)
    np.testing.assert_allclose(angles[:, 0], phi, atol=1e-12)
    np.testing.assert_allclose(angles[:, 2], 0.0, atol=1e-12)


def test_circle_facing_outward_spins_at_constant_body_rate():
    r, w = 0.5, 3.0
    t = np.linspace(0.0, 2.0, 50)
    s = flat_to_state(circle(r, w, t, yaw_rate=w))  # x_B always points radially outward
    theta = -np.arctan2(r * w**2, G)  # pitched back towards the centre
    expected = w * np.array([-np.sin(theta), 0.0, np.cos(theta)])  # R0^T (w z_G)
    np.testing.assert_allclose(s.body_rates, np.tile(expected, (t.size, 1)), atol=1e-12)
    np.testing.assert_allclose(s.angular_acceleration, 0.0, atol=1e-10)
    gyro = np.cross(expected, INERTIA @ expected)
    np.testing.assert_allclose(s.torques, np.tile(gyro, (t.size, 1)), atol=1e-15)


def test_rates_and_accelerations_match_finite_differences():
    traj = smooth_piece(3, scale=2.0)
    t, h = np.linspace(0.1, 1.9, 40), 1e-5
    s, hi, lo = (flat_to_state(traj.evaluate(t + d)) for d in (0.0, h, -h))
    r_dot = (hi.rotation - lo.rotation) / (2 * h)
    omega_fd = vee(np.einsum("nji,njk->nik", s.rotation, r_dot))  # R^T R' = [omega]x
    assert np.abs(s.body_rates).max() > 0.5  # the test exercises real rotation
    np.testing.assert_allclose(s.body_rates, omega_fd, atol=1e-7)
    alpha_fd = (hi.body_rates - lo.body_rates) / (2 * h)
    np.testing.assert_allclose(s.angular_acceleration, alpha_fd, atol=1e-6)
    np.testing.assert_allclose(s.thrust_rate, (hi.thrust - lo.thrust) / (2 * h), atol=1e-8)
    euler_fd = (euler_zyx_from_rotation(hi.rotation) - euler_zyx_from_rotation(lo.rotation)) / (
        2 * h
    )
    np.testing.assert_allclose(s.euler_rates, euler_fd, atol=1e-6)


def _derivative(x, q, thrust, torque):
    """(2.39) without drag: state x = (p, v, q, omega), inputs T (N) and tau (N m)."""
    v, omega = x[3:6], x[10:13]
    q = q / np.linalg.norm(q)
    acc = rotation_from_quaternion(q)[:, 2] * thrust / M - np.array([0.0, 0.0, G])
    q_dot = 0.5 * quaternion_multiply(q, np.concatenate([[0.0], omega]))
    alpha = np.linalg.solve(INERTIA, torque - np.cross(omega, INERTIA @ omega))
    return np.concatenate([v, acc, q_dot, alpha])


def test_open_loop_simulation_reproduces_flat_trajectory():
    traj = smooth_piece(7, scale=2.0)
    t0, horizon, h = 0.4, 1.0, 1e-3
    n = int(round(horizon / h))
    times = t0 + 0.5 * h * np.arange(2 * n + 1)  # RK4 needs inputs at half steps
    ref = flat_to_state(traj.evaluate(times))
    assert np.linalg.norm(ref.body_rates, axis=1).max() > 0.5
    x = np.concatenate([ref.position[0], ref.velocity[0], ref.attitude[0], ref.body_rates[0]])
    for i in range(n):
        u = [(ref.thrust[j], ref.torques[j]) for j in (2 * i, 2 * i + 1, 2 * i + 2)]
        k1 = _derivative(x, x[6:10], *u[0])
        k2 = _derivative(x + 0.5 * h * k1, (x + 0.5 * h * k1)[6:10], *u[1])
        k3 = _derivative(x + 0.5 * h * k2, (x + 0.5 * h * k2)[6:10], *u[1])
        k4 = _derivative(x + h * k3, (x + h * k3)[6:10], *u[2])
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(x[:3], ref.position[-1], atol=1e-6)
    np.testing.assert_allclose(x[10:13], ref.body_rates[-1], atol=1e-5)
    q = x[6:10] / np.linalg.norm(x[6:10])
    assert abs(np.dot(q, ref.attitude[-1])) > 1 - 1e-10
    assert np.linalg.norm(ref.position[-1] - ref.position[0]) > 0.05  # it actually moved


def test_quaternion_round_trip_covers_all_branches():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(500, 4))
    half_turns = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, 1, 0]], dtype=float)
    q = np.vstack([q, half_turns])  # w = 0: the x, y, z branches of Shepperd's method
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    back = quaternion_from_rotation(rotation_from_quaternion(q))
    np.testing.assert_allclose(np.abs(np.einsum("ni,ni->n", back, q)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-12)
    assert np.all(back[:, 0] >= 0)
    angles = rng.uniform(-1.4, 1.4, size=(50, 3))
    np.testing.assert_allclose(
        euler_zyx_from_rotation(rotation_from_euler_zyx(angles)), angles, atol=1e-12
    )


def test_singular_cases_fall_back_without_nan():
    d = np.zeros((5, 3, 4))
    d[2, 0, 2] = -G  # free fall
    d[2, 1] = [0.0, 3.0, -G, 0.0]  # a~ along y_C with yaw 0: z_B parallel to y_C
    d[2, 2] = [0.0, -3.0, -G, 0.0]
    d[3, :, 0] = 0.5  # some jerk so the rate equations are exercised
    s = flat_to_state(FlatOutputs(t=np.zeros(3), derivatives=d))
    for name in (
        "thrust",
        "rotation",
        "attitude",
        "body_rates",
        "angular_acceleration",
        "torques",
        "rotor_thrusts",
        "tilt",
    ):
        assert np.all(np.isfinite(getattr(s, name))), name
    assert s.singular.all()
    np.testing.assert_allclose(s.tilt, [0.0, np.pi / 2, np.pi / 2])
    np.testing.assert_allclose(s.rotation[1:, :, 2], [[0, 1, 0], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", s.rotation, s.rotation), np.tile(np.eye(3), (3, 1, 1)), atol=1e-12
    )


@given(
    seed=st.integers(0, 2**32 - 1),
    duration=st.floats(0.5, 5.0),
    scale=st.floats(0.05, 3.0),
)
def test_properties_on_random_smooth_trajectories(seed, duration, scale):
    traj = smooth_piece(seed, duration, scale)
    s = flat_to_state(traj.evaluate(np.linspace(0.0, duration, 64)))
    R = s.rotation
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", R, R), np.tile(np.eye(3), (64, 1, 1)), atol=1e-10
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(s.attitude, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(rotation_from_quaternion(s.attitude), R, atol=1e-10)
    a_tilde = s.acceleration + [0.0, 0.0, G]
    np.testing.assert_allclose(s.thrust[:, None] * R[:, :, 2], M * a_tilde, atol=1e-12)  # (3.11)
    np.testing.assert_allclose(s.rotor_thrusts.sum(axis=1), s.thrust, rtol=1e-9)
    upright = s.acceleration[:, 2] > -G
    assert np.all(s.thrust[upright] > 0)
    assert np.all(s.tilt[upright] < np.pi / 2)
    yaw_err = np.angle(np.exp(1j * (euler_zyx_from_rotation(R)[:, 2] - traj.evaluate(s.t).yaw)))
    assert np.all(np.abs(yaw_err[upright & ~s.singular]) < 1e-9)  # psi is the ZYX yaw (3.10)
    assert np.all(np.isfinite(s.torques))


def test_long_inputs_processed_in_blocks_match_sample_by_sample():
    traj = smooth_piece(11, duration=3.0, scale=2.0)
    t = np.linspace(0.0, 3.0, 20_001)  # more than one internal block
    whole = flat_to_state(traj.evaluate(t))
    pick = np.array([0, 8191, 8192, 8193, 16_400, 20_000])
    part = flat_to_state(traj.evaluate(t[pick]))
    assert whole.rotation.shape == (20_001, 3, 3)
    for name in ("thrust", "rotation", "body_rates", "torques", "rotor_thrusts", "singular"):
        np.testing.assert_allclose(getattr(whole, name)[pick], getattr(part, name), atol=1e-12)
