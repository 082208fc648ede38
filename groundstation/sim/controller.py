"""On-board controllers of the simulated Crazyflies, vectorised over the swarm.

`GeometricController` is the SE(3) tracking controller of thesis 5.3
((5.13)-(5.21)) with the gains and structure of the firmware's Mellinger
controller (``ctrlMel.*``); `CascadedPID` is the firmware's default cascade
(``posCtlPid``/``velCtlPid`` -> ``pid_attitude`` -> ``pid_rate``) in a compact
form.  Both run their position part at the planner rate (100 Hz) and their
attitude part at 500 Hz, and hand (thrust N, torque N m) to `Mixer`, which applies
the saturations of thesis 5.1 ((5.2), (5.3)) and inverts the × mixer (2.11).

Unit conversion of the firmware gains
-------------------------------------
The firmware controller outputs a collective thrust in PWM units
(``massThrust`` PWM per newton) and roll/pitch/yaw commands that the legacy
power distribution adds to the motors as ``±roll/2, ±pitch/2, ±yaw``.  With the
simulated motors' map of ``PWM_PER_NEWTON`` = 132000 PWM per newton of
collective thrust (the firmware default, so per motor f = pwm / (4 * 132000)):

- roll/pitch: tau = 4 * (l / sqrt 2) * (cmd / 2) / (4 * 132000) N m, i.e.
  ``ROLL_PITCH_TORQUE_PER_UNIT`` = (l / sqrt 2) / (2 * 132000) ~ 1.23e-7 N m;
- yaw: tau = 4 * (b / k) * cmd / (4 * 132000), ``YAW_TORQUE_PER_UNIT`` =
  (b / k) / 132000 N m;
- the firmware's attitude error is vee(R_d^T R - R^T R_d), twice the thesis's
  e_R of (5.16); it is used as the firmware defines it, so kR_xy = 70000 means
  tau = 70000 * 1.23e-7 * 2 theta N m for a small angle theta.

Position gains are already SI (N/m, N s/m) in the firmware.  A changed
``ctrlMel.massThrust`` scales the thrust actually produced
(massThrust / PWM_PER_NEWTON), as a mis-set value would on the real vehicle.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_params.model import CRAZYFLIE_2, VehicleModel
from groundstation.sim.dynamics import ROTATION_QQ

_min, _max, _any = np.minimum.reduce, np.maximum.reduce, np.logical_or.reduce
PWM_PER_NEWTON = 132000.0
PWM_MAX = 65535.0
DEG = math.pi / 180.0


def torque_units(model: VehicleModel = CRAZYFLIE_2) -> np.ndarray:
    """N m per firmware roll, pitch, yaw command unit (see module docstring)."""
    arm = model.arm_length / math.sqrt(2.0)
    rp = arm / (2.0 * PWM_PER_NEWTON)
    yaw = (model.drag_torque_coefficient / model.thrust_coefficient) / PWM_PER_NEWTON
    return np.array([rp, rp, yaw])


class Mixer:
    """Thrust/torque -> rotor speed commands with the saturations of thesis 5.1.

    (5.2): T in [T_min, T_max], T_max = (1 - eps) 4 k Omega_max^2; (5.3): when
    the body z axis points down, T_max shrinks smoothly to T^- (here the hover
    thrust) as sin^(2n) of the tilt, n = 1.  Rotor saturation keeps the torques:
    rotors above Omega_max^2 lower all four (less thrust), then each is clipped
    to [Omega_min^2, Omega_max^2] (S_Omega).
    """

    def __init__(self, model: VehicleModel = CRAZYFLIE_2, epsilon: float = 0.05):
        inverse = model.inverse_mixer()  # Omega^2 = inverse @ [T, tau]
        self._inverse_thrust = inverse[:, :1].copy()  # (4, 1)
        self._inverse_torque = inverse[:, 1:].copy()  # (4, 3)
        self.t_plus = (1.0 - epsilon) * model.max_thrust
        self.t_minus = model.hover_thrust
        self.omega_sq_max = model.rotor_speed_max**2
        self.omega_sq_min = model.rotor_speed_min**2

    def __call__(self, thrust: np.ndarray, torque: np.ndarray, z_up: np.ndarray) -> np.ndarray:
        """Rotor speeds (4, n) rad/s for thrust (n,) N, torque (3, n) N m, z_B . z_G (n,)."""
        if _min(z_up) < 0.0:
            sin_sq = 1.0 - z_up * z_up
            t_max = np.where(z_up >= 0.0, self.t_plus,
                             self.t_minus + (self.t_plus - self.t_minus) * sin_sq)
        else:
            t_max = self.t_plus
        thrust = np.maximum(np.minimum(thrust, t_max), 0.0)
        omega_sq = np.dot(self._inverse_torque, torque)  # (2.11)
        omega_sq += self._inverse_thrust * thrust
        if _max(omega_sq, axis=None) > self.omega_sq_max:  # keep the torques, give up thrust
            excess = omega_sq.max(axis=0) - self.omega_sq_max
            omega_sq -= np.maximum(excess, 0.0)
            np.minimum(omega_sq, self.omega_sq_max, out=omega_sq)
        np.maximum(omega_sq, self.omega_sq_min, out=omega_sq)
        return np.sqrt(omega_sq, out=omega_sq)


class GeometricController:
    """SE(3) geometric tracking (5.14)-(5.21), firmware Mellinger gains and integrals.

    Position part (`update_position`, 100 Hz): force F = m (a_r + g z_G) +
    kp e + kd e' + ki int e (5.13)-(5.14), desired axes z_d = F/|F|, x_d, y_d
    from the yaw reference, and the feed-forward body rates of the flat
    outputs (thesis 3.2; Mellinger and Kumar 2011):
    h = m (j - (z_d . j) z_d) / |F|, omega_r = (-h . y_d, h . x_d, yaw' z_G . z_d).
    Attitude part (`update_attitude_rows`, 500 Hz): T = F . z_B (5.14), e_R and
    e_omega = R^T R_d omega_r - omega ((5.16), (5.19)), torque (5.20) plus the
    firmware's attitude integral and rate-derivative terms, all evaluated as
    per-drone linear maps of the attitude's q q^T features.  No feed-forward
    torque tau_r of (5.21) (the firmware has none either).
    """

    def __init__(self, count: int, params: dict[str, np.ndarray],
                 model: VehicleModel = CRAZYFLIE_2):
        self.count = count
        self.params = params
        self.model = model
        self.units = torque_units(model)
        self.i_error_rows = np.zeros((3, count))
        self.i_error_m_rows = np.zeros((3, count))
        self._prev_rows = np.zeros((2, count))
        self._fresh = np.ones(count, dtype=bool)
        self._w = np.zeros((8, 10, count))
        self._w[7] = _R_COLUMNS[2, 2][:, None]  # z_B . z_G = R_22
        self.force_rows = np.zeros((3, count))
        self.force_rows[2] = model.hover_thrust
        self._vecs = np.zeros((3, 5, count))
        for a in range(3):
            self._vecs[a, a] = 1.0  # R_d = I
        self.omega_ref_rows = np.zeros((3, count))
        self.thrust_n = np.zeros(count)
        self.torque_rows = np.zeros((3, count))
        self.load_gains()
        self._attitude_map()

    def load_gains(self) -> None:
        """(Re)read the ``ctrlMel.*`` parameter arrays into per-drone gain arrays."""
        p = self.params

        def xyz(a: str, b: str) -> np.ndarray:
            return np.stack([p[f"ctrlMel.{a}"], p[f"ctrlMel.{a}"], p[f"ctrlMel.{b}"]], axis=1)

        self.kp = xyz("kp_xy", "kp_z")
        self.kd = xyz("kd_xy", "kd_z")
        self.ki = xyz("ki_xy", "ki_z")
        self.i_range = xyz("i_range_xy", "i_range_z")
        self.kR = xyz("kR_xy", "kR_z") * self.units
        self.kw = xyz("kw_xy", "kw_z") * self.units
        self.ki_m = xyz("ki_m_xy", "ki_m_z") * self.units
        self.i_range_m = xyz("i_range_m_xy", "i_range_m_z")
        self.kd_omega = p["ctrlMel.kd_omega_rp"][:, None] * self.units[:2]
        self.mass = p["ctrlMel.mass"][:, None].copy()
        self.thrust_gain = p["ctrlMel.massThrust"] / PWM_PER_NEWTON
        # component-major copies
        self._kp, self._kd, self._ki = self.kp.T.copy(), self.kd.T.copy(), self.ki.T.copy()
        self._i_range = self.i_range.T.copy()
        self._mass = self.mass[:, 0].copy()
        self._kR, self._kw, self._ki_m = self.kR.T.copy(), self.kw.T.copy(), self.ki_m.T.copy()
        self._i_range_m = self.i_range_m.T.copy()
        self._kd_omega = self.kd_omega.T.copy()

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Clear integrators (all drones or where mask)."""
        sel = slice(None) if mask is None else mask
        self.i_error_rows[:, sel] = 0.0
        self.i_error_m_rows[:, sel] = 0.0
        self._fresh[sel] = True

    def update_position(self, setpoint: np.ndarray, position: np.ndarray,
                        velocity: np.ndarray, dt: float) -> None:
        """setpoint (n, 4, 4): [pos, vel, acc, jerk] x [x, y, z, yaw]; estimate (n, 3) m, m/s.

        Works component-major ((3, n) rows) so every numpy call runs over the swarm.
        """
        sp = np.ascontiguousarray(setpoint.transpose(1, 2, 0))  # (4 derivs, 4 axes, n)
        e = sp[0, :3] - position.T  # (5.13)
        ev = sp[1, :3] - velocity.T
        i = self.i_error_rows
        i += e * dt
        np.minimum(i, self._i_range, out=i)
        np.maximum(i, -self._i_range, out=i)
        force = self._kp * e  # (5.14) with the firmware's integral term
        force += self._kd * ev
        force += self._ki * i
        force += self._mass * sp[2, :3]
        force[2] += self._mass * self.model.gravity
        self.force_rows = force
        fx, fy, fz = force
        norm = np.sqrt(fx * fx + fy * fy + fz * fz)
        inv = 1.0 / np.maximum(norm, 1e-9)
        vecs = self._vecs  # (3 components, 5 vectors, n): x_d, y_d, z_d, R_d omega_r, F
        zx, zy, zz = np.multiply(force, inv, out=vecs[:, 2])
        yaw = sp[0, 3]
        c, s = np.cos(yaw), np.sin(yaw)
        # y_d = normalize(z_d x [cos yaw, sin yaw, 0]), x_d = y_d x z_d
        yx, yy, yz = -zz * s, zz * c, zx * s - zy * c
        inv_y = 1.0 / np.maximum(np.sqrt(yx * yx + yy * yy + yz * yz), 1e-9)
        yx = np.multiply(yx, inv_y, out=vecs[0, 1])
        yy = np.multiply(yy, inv_y, out=vecs[1, 1])
        yz = np.multiply(yz, inv_y, out=vecs[2, 1])
        xx = np.subtract(yy * zz, yz * zy, out=vecs[0, 0])
        xy = np.subtract(yz * zx, yx * zz, out=vecs[1, 0])
        xz = np.subtract(yx * zy, yy * zx, out=vecs[2, 0])
        # feed-forward rates: h = m (j - (z.j) z) / |F|; as z_d is orthogonal to x_d, y_d,
        # h . y_d = m (j . y_d) / |F| and h . x_d = m (j . x_d) / |F|
        jx, jy, jz = sp[3, :3]
        scale = self._mass * inv
        om = self.omega_ref_rows
        om[0] = -(jx * yx + jy * yy + jz * yz) * scale
        om[1] = (jx * xx + jy * xy + jz * xz) * scale
        om[2] = sp[1, 3] * zz
        self._attitude_map()

    def _attitude_map(self) -> None:
        """Per-drone linear maps from the q q^T features to the 500 Hz quantities.

        With R_d and F fixed between position updates, e_R, R^T R_d omega_r,
        T = F . z_B (5.14)-(5.19) and z_B . z_G are all linear in R, hence in
        the ten q q^T features: W (8, 10, n) holds those maps.
        """
        vecs, om = self._vecs, self.omega_ref_rows
        np.multiply(vecs[:, 0], om[0], out=vecs[:, 3])  # u = R_d omega_r, world frame
        vecs[:, 3] += vecs[:, 1] * om[1]
        vecs[:, 3] += vecs[:, 2] * om[2]
        vecs[:, 4] = self.force_rows
        # p[j, f, v, n] = sum_k C[j, k, f] vecs[k, v, n] = vecs_v . (column j of R_f)
        p = np.dot(_R_COLUMNS_2D, vecs.reshape(3, -1)).reshape(3, 10, 5, self.count)
        w = self._w
        np.subtract(p[1, :, 2], p[2, :, 1], out=w[0])  # vee(R_d^T R - R^T R_d)
        np.subtract(p[2, :, 0], p[0, :, 2], out=w[1])
        np.subtract(p[0, :, 1], p[1, :, 0], out=w[2])
        w[3:6] = p[:, :, 3]  # R^T (R_d omega_r)
        w[6] = p[2, :, 4]  # F . R e_z

    @property
    def i_error(self) -> np.ndarray:
        """Position integral (n, 3) m s (ctrlMel.i_err_x..z)."""
        return self.i_error_rows.T

    @property
    def force(self) -> np.ndarray:
        """Desired force F of (5.14), (n, 3) N."""
        return self.force_rows.T

    @property
    def omega_ref(self) -> np.ndarray:
        """Feed-forward body rates (n, 3) rad/s."""
        return self.omega_ref_rows.T

    @property
    def desired_rotation(self) -> np.ndarray:
        """R_d (n, 3, 3): columns x_d, y_d, z_d."""
        return self._vecs[:, 0:3].transpose(2, 0, 1)

    def update_attitude_rows(self, qq: np.ndarray, gyro: np.ndarray, dt: float
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """500 Hz part from q q^T features (10, n) and body rates (3, n) rad/s.

        Returns thrust (n,) N, torque (3, n) N m and z_B . z_G (n,).
        """
        y = np.einsum("rfn,fn->rn", self._w, qq)
        e_r = y[0:3]  # the firmware's e_R: vee(R_d^T R - R^T R_d), -2 x (5.16)
        e_w = y[3:6]
        e_w -= gyro  # (5.19): R^T R_d omega_r - omega
        i_m = self.i_error_m_rows
        i_m -= e_r * dt
        np.minimum(i_m, self._i_range_m, out=i_m)
        np.maximum(i_m, -self._i_range_m, out=i_m)
        torque = self._kw * e_w  # (5.20) + integral + rate derivative
        torque -= self._kR * e_r
        torque += self._ki_m * i_m
        if _any(self._fresh):
            self._prev_rows[:, self._fresh] = e_w[:2, self._fresh]
            self._fresh[:] = False
        d_err = e_w[:2] - self._prev_rows
        d_err *= self._kd_omega
        d_err *= 1.0 / dt
        torque[:2] += d_err
        self._prev_rows = e_w[:2].copy()
        thrust_n = y[6]
        if _min(thrust_n) <= 0.0:
            off = thrust_n <= 0.0
            torque[:, off] = 0.0
            self.reset(off)
        self.thrust_n = thrust_n
        self.torque_rows = torque
        return thrust_n * self.thrust_gain, torque, y[7]

    @property
    def torque(self) -> np.ndarray:
        return self.torque_rows.T

    @property
    def i_error_m(self) -> np.ndarray:
        return self.i_error_m_rows.T

    @property
    def cmd_thrust(self) -> np.ndarray:
        """ctrlMel.cmd_thrust: collective thrust command, PWM units."""
        return self.thrust_n * self.params["ctrlMel.massThrust"]

    @property
    def cmd_torque(self) -> np.ndarray:
        """Roll, pitch, yaw commands in firmware units (right-handed signs)."""
        return self.torque / self.units


def _rotation_columns() -> np.ndarray:
    """C (3, 3, 10): R[k, j] = sum_f C[j, k, f] qq_f over the ten q q^T features."""
    return ROTATION_QQ.reshape(3, 3, 10).transpose(1, 0, 2).copy()


_R_COLUMNS = _rotation_columns()
_R_COLUMNS_2D = _R_COLUMNS.transpose(0, 2, 1).reshape(30, 3).copy()  # rows (j, f), columns k


class CascadedPID:
    """Firmware-style cascaded PID (``stabilizer.controller`` = 1), compact form.

    100 Hz: position P (``posCtlPid.*Kp``) -> velocity setpoint (+ feed-forward,
    limited to 1.1 ``*VelMax``) -> velocity PI (``velCtlPid``) giving roll/pitch
    angles in degrees (limited to ``rLimit``/``pLimit``) in the yaw frame and a
    thrust of ``thrustBase`` + 1000 * (vz PI) PWM.  500 Hz: attitude PI
    (``pid_attitude``, deg -> deg/s) and rate PID (``pid_rate``, deg/s -> the
    firmware's roll/pitch/yaw command units, converted by `torque_units`).
    Angles are right-handed (the firmware's inverted pitch is an output detail).
    """

    def __init__(self, count: int, params: dict[str, np.ndarray],
                 model: VehicleModel = CRAZYFLIE_2):
        self.count = count
        self.params = params
        self.model = model
        self.units = torque_units(model)
        self.i_vel = np.zeros((count, 3))
        self.i_pos = np.zeros((count, 3))
        self.i_att = np.zeros((count, 3))
        self.i_rate = np.zeros((count, 3))
        self.prev_rate_error = np.full((count, 3), np.nan)
        self.angle_ref = np.zeros((count, 3))  # rad, roll/pitch/yaw
        self.thrust_pwm = np.zeros(count)
        self.cmd_thrust = np.zeros(count)
        self.cmd_torque = np.zeros((count, 3))
        self.load_gains()

    def load_gains(self) -> None:
        p = self.params

        def axes(group: str, fmt: str, names=("x", "y", "z")) -> np.ndarray:
            return np.stack([p[f"{group}.{fmt.format(a)}"] for a in names], axis=1)

        self.kp_pos = axes("posCtlPid", "{}Kp")
        self.ki_pos = axes("posCtlPid", "{}Ki")
        self.vel_max = 1.1 * axes("posCtlPid", "{}VelMax")
        self.kp_vel = axes("velCtlPid", "v{}Kp")
        self.ki_vel = axes("velCtlPid", "v{}Ki")
        rpy = ("roll", "pitch", "yaw")
        self.kp_att = axes("pid_attitude", "{}_kp", rpy)
        self.ki_att = axes("pid_attitude", "{}_ki", rpy)
        self.kp_rate = axes("pid_rate", "{}_kp", rpy)
        self.ki_rate = axes("pid_rate", "{}_ki", rpy)
        self.kd_rate = axes("pid_rate", "{}_kd", rpy)
        self.tilt_limit = np.stack([p["posCtlPid.rLimit"], p["posCtlPid.pLimit"]], axis=1) * DEG
        self.thrust_base = p["posCtlPid.thrustBase"].copy()
        self.thrust_min = p["posCtlPid.thrustMin"].copy()

    def reset(self, mask: np.ndarray | None = None) -> None:
        sel = slice(None) if mask is None else mask
        for a in (self.i_vel, self.i_pos, self.i_att, self.i_rate):
            a[sel] = 0.0
        self.prev_rate_error[sel] = np.nan

    def update_position(self, setpoint: np.ndarray, position: np.ndarray,
                        velocity: np.ndarray, dt: float) -> None:
        e = setpoint[:, 0, :3] - position
        self.i_pos += e * dt
        v_ref = setpoint[:, 1, :3] + self.kp_pos * e + self.ki_pos * self.i_pos
        np.clip(v_ref, -self.vel_max, self.vel_max, out=v_ref)
        ev = v_ref - velocity
        self.i_vel += ev * dt
        np.clip(self.i_vel, -5.0, 5.0, out=self.i_vel)
        u = self.kp_vel * ev + self.ki_vel * self.i_vel  # deg (xy), thrust/1000 (z)
        yaw = setpoint[:, 0, 3]
        c, s = np.cos(yaw), np.sin(yaw)
        ref = self.angle_ref
        ref[:, 1] = np.clip((c * u[:, 0] + s * u[:, 1]) * DEG, -self.tilt_limit[:, 1],
                            self.tilt_limit[:, 1])  # pitch forward -> +x_body
        ref[:, 0] = np.clip((s * u[:, 0] - c * u[:, 1]) * DEG, -self.tilt_limit[:, 0],
                            self.tilt_limit[:, 0])  # roll right -> -y_body
        ref[:, 2] = yaw
        self.thrust_pwm = np.clip(self.thrust_base + 1000.0 * u[:, 2], self.thrust_min, PWM_MAX)

    def update_attitude_rows(self, qq: np.ndarray, gyro: np.ndarray, dt: float
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Same interface as `GeometricController.update_attitude_rows`."""
        rotation = np.dot(ROTATION_QQ, qq).T.reshape(-1, 3, 3)
        thrust, torque = self.update_attitude(rotation, gyro.T, dt)
        return thrust, torque.T, rotation[:, 2, 2]

    def update_attitude(self, rotation: np.ndarray, gyro: np.ndarray, dt: float
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Thrust (n,) N and torque (n, 3) N m from R_BG (n, 3, 3) and body rates (n, 3)."""
        r = rotation
        angles = np.stack([np.arctan2(r[:, 2, 1], r[:, 2, 2]),
                           -np.arcsin(np.clip(r[:, 2, 0], -1.0, 1.0)),
                           np.arctan2(r[:, 1, 0], r[:, 0, 0])], axis=1)
        err = self.angle_ref - angles
        err[:, 2] = (err[:, 2] + math.pi) % (2 * math.pi) - math.pi
        err /= DEG
        self.i_att += err * dt
        np.clip(self.i_att, -20.0, 20.0, out=self.i_att)
        rate_ref = self.kp_att * err + self.ki_att * self.i_att  # deg/s
        rate_err = rate_ref - gyro / DEG
        self.i_rate += rate_err * dt
        np.clip(self.i_rate, -33.3, 33.3, out=self.i_rate)
        d_err = (rate_err - self.prev_rate_error) / dt
        d_err[np.isnan(d_err)] = 0.0
        self.prev_rate_error = rate_err
        cmd = self.kp_rate * rate_err + self.ki_rate * self.i_rate + self.kd_rate * d_err
        np.clip(cmd, -32000.0, 32000.0, out=cmd)
        self.cmd_thrust = self.thrust_pwm
        self.cmd_torque = cmd
        thrust_n = self.thrust_pwm / PWM_PER_NEWTON
        return thrust_n, cmd * self.units
