"""State estimation of the simulated Crazyflies (thesis 6.2), vectorised over the swarm.

Per drone and axis a two-state [position, velocity] Kalman filter: prediction
with the simulated accelerometer rotated to the world frame (double integrator
(6.21), process noise from ``kalman.pNAcc_xy``/``pNAcc_z``), correction with
position measurements one scalar at a time in Joseph form with enforced
symmetry and bounded covariance (Algorithm 2).  Measurements come from
``external_position`` (noise ``locSrv.extPosStdDev``) or, when none arrived in
the last `EXTPOS_TIMEOUT` s, from a built-in motion-capture source (truth plus
`MOCAP_NOISE` m white noise) at the estimator rate.

Attitude is not filtered: the logged estimate is the true attitude perturbed
by a small random rotation (`ATTITUDE_NOISE` rad per axis, redrawn at 100 Hz);
the controllers use the true attitude (<= 1 ms old) and the noisy gyro.  The
variances ``kalman.varD0..2`` are reported as that noise's variance (they
start at the firmware's initial 0.01^2 after a reset and relax to it).
"""

from __future__ import annotations

import numpy as np

EXTPOS_TIMEOUT = 0.1  # s
MOCAP_NOISE = 1e-3  # m
MOCAP_VARIANCE = MOCAP_NOISE**2
ATTITUDE_NOISE = 1e-3  # rad
ACC_NOISE = 0.05  # m/s^2 white, per sample
ACC_BIAS = 0.02  # m/s^2, per-drone constant bias (std)
GYRO_NOISE = 0.005  # rad/s white
MAX_COVARIANCE = 100.0
MIN_COVARIANCE = 1e-6
INITIAL_STD_XY = 100.0  # m (kalman_core defaults)
INITIAL_STD_Z = 1.0
INITIAL_STD_VEL = 0.01
INITIAL_STD_ATT = 0.01


class SimulatedIMU:
    """Accelerometer (specific force, body frame, with bias and noise) and gyro."""

    def __init__(self, count: int, gravity: float, rng: np.random.Generator):
        self.rng = rng
        self.count = count
        self.gravity = gravity
        self.acc_bias = rng.normal(0.0, ACC_BIAS, (count, 3))
        self.acc = np.zeros((count, 3))  # m/s^2 body
        self.acc[:, 2] = gravity
        self.gyro_rows = np.zeros((3, count))  # rad/s body, component-major

    def sample_acc(self, rotation: np.ndarray, world_acc: np.ndarray) -> np.ndarray:
        """f_B = R^T (a + g z_G) + bias + noise, m/s^2."""
        f = world_acc.copy()
        f[:, 2] += self.gravity
        self.acc = (np.einsum("nji,nj->ni", rotation, f) + self.acc_bias
                    + self.rng.normal(0.0, ACC_NOISE, (self.count, 3)))
        return self.acc

    @property
    def gyro(self) -> np.ndarray:
        """(count, 3) rad/s, the last gyro sample."""
        return self.gyro_rows.T


class PositionEstimator:
    """Per-axis [p, v] Kalman filters for `count` drones (Algorithm 2, Joseph form)."""

    def __init__(self, count: int, positions: np.ndarray, gravity: float,
                 rng: np.random.Generator):
        self.count = count
        self.gravity = gravity
        self.rng = rng
        self.position = np.array(positions, dtype=float).reshape(count, 3)
        self.velocity = np.zeros((count, 3))
        self.acceleration = np.zeros((count, 3))  # world, without gravity, m/s^2
        self.p00 = np.zeros((count, 3))
        self.p01 = np.zeros((count, 3))
        self.p11 = np.zeros((count, 3))
        self.att_var = np.zeros((count, 3))
        self.attitude_offset_quat = np.tile([1.0, 0.0, 0.0, 0.0], (count, 1))
        self._updates = 0
        self._offset_time = -1
        self.ext_position = np.zeros((count, 3))
        self.ext_time = np.full(count, -np.inf)
        self.ext_fresh = np.zeros(count, dtype=bool)
        self.reset(np.ones(count, dtype=bool), self.position)

    def reset(self, mask: np.ndarray, positions: np.ndarray) -> None:
        """kalman.resetEstimation: state to ``positions`` with the initial variances."""
        self.position[mask] = positions[mask] if positions.shape[0] == self.count else positions
        self.velocity[mask] = 0.0
        self.p00[mask] = np.array([INITIAL_STD_XY, INITIAL_STD_XY, INITIAL_STD_Z]) ** 2
        self.p01[mask] = 0.0
        self.p11[mask] = INITIAL_STD_VEL**2
        self.att_var[mask] = INITIAL_STD_ATT**2

    def external_position(self, index: int, position: np.ndarray, time: float) -> None:
        self.ext_position[index] = position
        self.ext_time[index] = time
        self.ext_fresh[index] = True

    def update(self, time: float, dt: float, true_position: np.ndarray,
               rotation: np.ndarray, acc_body: np.ndarray, proc_noise: np.ndarray,
               ext_std: np.ndarray) -> None:
        """One predict + correct cycle at the estimator rate (s, s, world m, ...)."""
        # prediction: x+ = A x + B u (6.21), P+ = A P A^T + Q
        acc = np.einsum("nij,nj->ni", rotation, acc_body)
        acc[:, 2] -= self.gravity
        self.acceleration = acc
        self.position += self.velocity * dt
        self.position += (0.5 * dt * dt) * acc
        self.velocity += acc * dt
        q = proc_noise * proc_noise  # (n, 3) acceleration noise variance
        p00, p01, p11 = self.p00, self.p01, self.p11
        p00 += (2.0 * dt) * p01
        p00 += (dt * dt) * p11
        p00 += q * (0.25 * dt**4)
        p01 += dt * p11
        p01 += q * (0.5 * dt**3)
        p11 += q * (dt * dt)
        # correction with one position measurement per axis (scalar updates)
        z = self.rng.standard_normal((self.count, 3))
        z *= MOCAP_NOISE
        z += true_position
        if self.ext_time.max() > time - EXTPOS_TIMEOUT:
            recent = (time - self.ext_time) < EXTPOS_TIMEOUT
            fresh = (recent & self.ext_fresh)[:, None]
            z = np.where(fresh, self.ext_position, z)
            r = np.where(recent, ext_std * ext_std, MOCAP_VARIANCE)[:, None]
            r = np.where(fresh | ~recent[:, None], r, np.inf)  # recent but no new sample
            self.ext_fresh[:] = False
            self._correct(z, np.broadcast_to(r, z.shape))
        else:
            self._correct(z, MOCAP_VARIANCE)
        self.att_var += 0.1 * (ATTITUDE_NOISE**2 - self.att_var)
        self._updates += 1

    def _correct(self, z: np.ndarray, r) -> None:
        """Scalar Joseph-form update with H = [1, 0] for every drone and axis (Algorithm 2)."""
        p00, p01, p11 = self.p00, self.p01, self.p11
        finite = not isinstance(r, np.ndarray) or bool(np.isfinite(r).all())
        if not finite:
            skip = ~np.isfinite(r)
            r = np.where(skip, 1.0, r)
        s = p00 + r
        k0 = p00 / s
        k1 = p01 / s
        if not finite:
            k0[skip] = 0.0
            k1[skip] = 0.0
            r = np.where(skip, 0.0, r)
        innovation = z - self.position
        self.position += k0 * innovation
        self.velocity += k1 * innovation
        a, c = 1.0 - k0, -k1
        rk0 = r * k0
        n00 = a * a * p00 + rk0 * k0
        n01 = a * (c * p00 + p01) + rk0 * k1
        n11 = c * c * p00 + 2.0 * c * p01 + p11 + r * k1 * k1
        np.maximum(np.minimum(n00, MAX_COVARIANCE, out=n00), MIN_COVARIANCE, out=self.p00)
        np.maximum(np.minimum(n11, MAX_COVARIANCE, out=n11), MIN_COVARIANCE, out=self.p11)
        np.maximum(np.minimum(n01, MAX_COVARIANCE, out=n01), -MAX_COVARIANCE, out=self.p01)

    def estimated_quaternion_offset(self) -> np.ndarray:
        """Small random error rotation of the attitude estimate (count, 4), drawn on demand."""
        if self._offset_time != self._updates:
            self._draw_attitude_offset()
            self._offset_time = self._updates
        return self.attitude_offset_quat

    def _draw_attitude_offset(self) -> None:
        v = self.rng.normal(0.0, ATTITUDE_NOISE / 2.0, (self.count, 3))
        q = np.concatenate([np.ones((self.count, 1)), v], axis=1)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        self.attitude_offset_quat = q
