"""`SimSwarm`: the on-board behaviour and physics of `count` simulated Crazyflies.

Every drone runs, at firmware-like rates and vectorised over the swarm:

- 1 kHz: quaternion rigid-body dynamics with rotor lag and the floor
  (`dynamics.RigidBodies`, thesis 2.2-2.4);
- 500 Hz: the attitude part of the selected controller (``stabilizer.controller``:
  0 auto / 2 Mellinger -> `controller.GeometricController`, 1 -> `controller.CascadedPID`)
  and the saturating mixer (thesis 5.1);
- 100 Hz: the high-level planner (`planner.SwarmPlanner`), the estimator
  (`estimator.PositionEstimator`), the position part of the controller,
  and the supervisor (arming, emergency stop, crash and tumble detection);
- 10 Hz: the battery (`battery.Batteries`).

`step(duration)` advances in fixed 1 ms steps (a remainder carries over), so
Python work per step is a fixed handful of numpy calls whatever the swarm size.
The controllers see the true attitude at the start of the last physics step
(<= 1 ms old) and a gyro with white noise; position and velocity come from
the estimator.  Crashes: floor contact faster than `CRASH_SPEED` or upside
down for `TUMBLE_TIME` (if ``supervisor.tmblChckEn``) stop and lock a drone.
By default motors stay off until `arm` (``require_arming``).
Parameters and log variables are read and written by their firmware names
(`groundstation.sim.variables`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from firmware_params.model import CRAZYFLIE_2, VehicleModel
from groundstation.sim import planner as pl
from groundstation.sim.battery import Batteries
from groundstation.sim.controller import (
    PWM_MAX,
    CascadedPID,
    GeometricController,
    Mixer,
)
from groundstation.sim.dynamics import RigidBodies, euler_from_quat, quat_multiply
from groundstation.sim.estimator import GYRO_NOISE, PositionEstimator, SimulatedIMU
from groundstation.sim.variables import (
    LOG_BY_NAME,
    PARAM_BY_NAME,
    PARAMS,
    SUPERVISOR_INFO_BITS,
)
from trajectories.polynomial import PiecewisePolynomial

DT = 0.001  # s, physics step
CONTROL_DIVIDER = 2  # 500 Hz attitude control
SLOW_DIVIDER = 10  # 100 Hz planner, estimator, position control, supervisor
BATTERY_DIVIDER = 100  # 10 Hz battery model
CRASH_SPEED = 1.5  # m/s, vertical speed at floor contact counted as a crash
TUMBLE_TIME = 0.5  # s upside down before the supervisor locks the drone
GRID_SPACING = 0.5  # m, default initial layout

_INT_RANGES = {
    "uint8_t": (0, 2**8), "int8_t": (-(2**7), 2**8), "uint16_t": (0, 2**16),
    "int16_t": (-(2**15), 2**16), "uint32_t": (0, 2**32), "int32_t": (-(2**31), 2**32),
}


def default_positions(count: int, spacing: float = GRID_SPACING) -> np.ndarray:
    """Square grid on the floor, ``spacing`` m apart, (count, 3)."""
    side = max(1, math.ceil(math.sqrt(count)))
    idx = np.arange(count)
    return np.stack([(idx % side) * spacing, (idx // side) * spacing, np.zeros(count)], axis=1)


def _cast(spec, value: float) -> float:
    """Store a value the way the firmware's C variable would hold it."""
    if spec.is_float:
        return float(np.float32(value))
    lo, span = _INT_RANGES[spec.ctype]
    return float((int(value) - lo) % span + lo)


class SimSwarm:
    """`count` simulated Crazyflies sharing one physics clock (see module docstring).

    ``require_arming``: motors stay off until `arm` (recent firmware with
    CONFIG_MOTORS_REQUIRE_ARMING); False auto-arms (supervisor.info bit 2).
    """

    def __init__(self, count: int, initial_positions: np.ndarray | None = None,
                 model: VehicleModel = CRAZYFLIE_2, seed: int = 0,
                 require_arming: bool = True):
        if count < 1:
            raise ValueError("count must be >= 1")
        self.count = count
        self.model = model
        self.time = 0.0
        self.require_arming = require_arming
        positions = (default_positions(count) if initial_positions is None
                     else np.asarray(initial_positions, dtype=float).reshape(count, 3))
        self.rng = np.random.default_rng(seed)
        self.params: dict[str, np.ndarray] = {v.name: np.full(count, v.default) for v in PARAMS}
        self.params["cpu.id0"][:] = np.arange(count)
        self.bodies = RigidBodies(count, positions, model, DT)
        self.imu = SimulatedIMU(count, model.gravity, self.rng)
        self.estimator = PositionEstimator(count, positions, model.gravity, self.rng)
        self.planner = pl.SwarmPlanner(count, positions)
        self.mellinger = GeometricController(count, self.params, model)
        self.pid = CascadedPID(count, self.params, model)
        self.mixer = Mixer(model)
        self.battery = Batteries(count)
        self.armed = np.full(count, not require_arming)
        self.locked = np.zeros(count, dtype=bool)
        self.crashed = np.zeros(count, dtype=bool)
        self.tumbled = np.zeros(count, dtype=bool)
        self.tumble_time = np.zeros(count)
        self.motors_enabled = np.zeros(count, dtype=bool)
        self.rssi = np.full(count, 35.0)
        self.external_quaternion = np.tile([1.0, 0.0, 0.0, 0.0], (count, 1))
        self.setpoint_stop_time = np.full(count, -np.inf)
        self._tick = 0
        self._carry = 0.0
        self._thrust = np.zeros(count)
        self._gyro_noise = np.zeros((0, count, 3))
        self._gyro_k = 0
        self._update_controller_selection()
        self._load_process_noise()
        self._cache: dict[str, np.ndarray] = {}
        self._cache_tick = -1
        self._logs = self._log_table()

    # ------------------------------------------------------------------ truth
    @property
    def truth_position(self) -> np.ndarray:
        return self.bodies.state[:, 0:3]

    @property
    def truth_velocity(self) -> np.ndarray:
        return self.bodies.state[:, 3:6]

    @property
    def truth_quaternion(self) -> np.ndarray:
        return self.bodies.state[:, 6:10]

    @property
    def truth_body_rates(self) -> np.ndarray:
        return self.bodies.body_rates

    @property
    def rotor_speeds(self) -> np.ndarray:
        return self.bodies.rotor_speed

    @property
    def hl_state(self) -> list[str]:
        """Planner state per drone: idle / takeoff / flying / trajectory / landing."""
        return [pl.STATE_NAMES[s] for s in self.planner.state]

    @property
    def hl_state_code(self) -> np.ndarray:
        return self.planner.state

    # ------------------------------------------------------------------ stepping
    def step(self, duration: float) -> None:
        """Advance all drones by ``duration`` s in 1 ms physics steps."""
        if duration < 0:
            raise ValueError("duration must be >= 0")
        total = duration + self._carry
        n = int(math.floor(total / DT + 1e-9))
        self._carry = total - n * DT
        bodies_step, slow, attitude = self.bodies.step, self._slow_update, self._attitude_update
        tick = self._tick
        for _ in range(n):
            if tick % SLOW_DIVIDER == 0:
                slow()
            if tick % CONTROL_DIVIDER == 0:
                attitude()
            impact = bodies_step()
            tick += 1
            self._tick = tick
            self.time = tick * DT
            if impact is not self.bodies._no_impact:
                self._check_impact(impact)

    def _slow_update(self) -> None:
        t, dt = self.time, DT * SLOW_DIVIDER
        p = self.params
        rot = self.bodies.rotation()
        acc_body = self.imu.sample_acc(rot, self.bodies.acceleration)
        est = self.estimator
        est.update(t, dt, self.bodies.position, rot, acc_body, self._proc_noise,
                   p["locSrv.extPosStdDev"])
        setpoint = self.planner.evaluate(t)
        for ctrl, _mask in self._controllers:
            ctrl.update_position(setpoint, est.position, est.velocity, dt)
        if self._tick % BATTERY_DIVIDER == 0:
            self.battery.update(self._thrust / self.model.hover_thrust, DT * BATTERY_DIVIDER,
                                p["pm.lowVoltage"])
        self._supervise(rot, dt)

    def _attitude_update(self) -> None:
        k = self._gyro_k
        if k >= self._gyro_noise.shape[0]:
            self._gyro_noise = self.rng.normal(0.0, GYRO_NOISE, (100, 3, self.count))
            k = 0
        self._gyro_k = k + 1
        gyro = np.add(self.bodies.ext[10:13], self._gyro_noise[k], out=self.imu.gyro_rows)
        qq = self.bodies.qq_features
        dt = DT * CONTROL_DIVIDER
        controllers = self._controllers
        if len(controllers) == 1:
            thrust, torque, z_up = controllers[0][0].update_attitude_rows(qq, gyro, dt)
        else:
            (c0, m0), (c1, _) = controllers
            t0, q0, z_up = c0.update_attitude_rows(qq, gyro, dt)
            t1, q1, _ = c1.update_attitude_rows(qq, gyro, dt)
            thrust = np.where(m0, t0, t1)
            torque = np.where(m0, q0, q1)
        omega = self.mixer(thrust, torque, z_up)
        enabled = self.motors_enabled
        omega *= enabled
        self._thrust = thrust * enabled
        self.bodies.command_rows(omega)

    def _supervise(self, rot: np.ndarray, dt: float) -> None:
        upside_down = rot[:, 2, 2] < 0.0
        self.tumble_time = np.where(upside_down, self.tumble_time + dt, 0.0)
        self.tumbled = upside_down
        check = self.params["supervisor.tmblChckEn"] != 0
        newly = check & (self.tumble_time > TUMBLE_TIME) & ~self.crashed
        if newly.any():
            self._crash(newly)
        self._refresh_enabled()

    def _refresh_enabled(self) -> None:
        self.motors_enabled = (self.armed & ~self.locked & ~self.crashed
                               & (self.planner.state != pl.IDLE))

    def _check_impact(self, impact: np.ndarray) -> None:
        hard = (impact < -CRASH_SPEED) & ~self.crashed
        if hard.any():
            self._crash(hard)

    def _crash(self, mask: np.ndarray) -> None:
        self.crashed |= mask
        self.locked |= mask
        for i in np.flatnonzero(mask):
            self.planner.stop(int(i), self.planner.current(int(i), self.time)[0])
        self._cut_motors(mask)

    def _cut_motors(self, mask: np.ndarray) -> None:
        self._refresh_enabled()
        self.bodies.ext[17:21, mask] = 0.0

    # ------------------------------------------------------------------ params
    def _spec(self, name: str):
        spec = PARAM_BY_NAME.get(name)
        if spec is None:
            raise ValueError(f"unknown parameter {name!r}")
        return spec

    def param(self, index: int, name: str) -> float:
        self._spec(name)
        return float(self.params[name][index])

    def set_param(self, index: int, name: str, value: float) -> None:
        """Write a parameter of drone ``index``; ValueError if unknown or read-only."""
        spec = self._spec(name)
        if spec.readonly:
            raise ValueError(f"parameter {name!r} is read-only")
        value = _cast(spec, value)
        self.params[name][index] = value
        group = spec.group
        if group == "ctrlMel":
            self.mellinger.load_gains()
        elif group in ("posCtlPid", "velCtlPid", "pid_attitude", "pid_rate"):
            self.pid.load_gains()
        elif group == "kalman":
            self._load_process_noise()
            if name == "kalman.resetEstimation" and value != 0:
                self.reset_estimation(index)
                self.params[name][index] = 0.0
        elif name == "stabilizer.controller":
            self.mellinger.reset(self._index_mask(index))
            self.pid.reset(self._index_mask(index))
            self._update_controller_selection()
        elif name == "stabilizer.stop" and value != 0:
            self.emergency_stop(index)

    def _load_process_noise(self) -> None:
        p = self.params
        self._proc_noise = np.stack([p["kalman.pNAcc_xy"], p["kalman.pNAcc_xy"],
                                     p["kalman.pNAcc_z"]], axis=1)

    def _index_mask(self, index: int) -> np.ndarray:
        mask = np.zeros(self.count, dtype=bool)
        mask[index] = True
        return mask

    def _update_controller_selection(self) -> None:
        uses_pid = self.params["stabilizer.controller"] == 1
        if uses_pid.all():
            self._controllers = [(self.pid, uses_pid)]
        elif not uses_pid.any():
            self._controllers = [(self.mellinger, ~uses_pid)]
        else:
            self._controllers = [(self.mellinger, ~uses_pid), (self.pid, uses_pid)]

    def reset_estimation(self, index: int) -> None:
        """kalman.resetEstimation: restart drone ``index``'s filter at kalman.initialX/Y/Z."""
        p = self.params
        start = np.array([[p[f"kalman.initial{a}"][index] for a in "XYZ"]])
        self.estimator.reset(self._index_mask(index), start)

    # ------------------------------------------------------------------ logs
    def get(self, name: str) -> np.ndarray:
        """(count,) current values of a log variable or parameter, firmware units."""
        fn = self._logs.get(name)
        if fn is not None:
            return np.array(fn(), dtype=float)  # a copy: callers cannot alter the state
        if name in self.params:
            return self.params[name].copy()
        raise ValueError(f"unknown log variable or parameter {name!r}")

    def estimated_quaternion(self) -> np.ndarray:
        """(count, 4) w, x, y, z: truth composed with the estimator's attitude error."""
        return self._per_step("quat", lambda: quat_multiply(
            self.truth_quaternion, self.estimator.estimated_quaternion_offset()))

    def _per_step(self, key: str, compute: Callable[[], np.ndarray]) -> np.ndarray:
        """Compute a derived log quantity once per physics step (many log variables share it)."""
        if self._cache_tick != self._tick:
            self._cache.clear()
            self._cache_tick = self._tick
        value = self._cache.get(key)
        if value is None:
            value = self._cache[key] = compute()
        return value

    def supervisor_info(self) -> np.ndarray:
        bits = SUPERVISOR_INFO_BITS
        st = self.planner.state
        flying = self.motors_enabled & (self.truth_position[:, 2] > 0.0)
        fields = {
            "can_be_armed": ~self.armed & ~self.locked,
            "is_armed": self.armed,
            "auto_arm": np.full(self.count, not self.require_arming),
            "can_fly": self.armed & ~self.locked & ~self.crashed,
            "is_flying": flying,
            "is_tumbled": self.tumbled,
            "is_locked": self.locked,
            "is_crashed": self.crashed,
            "hl_control_active": st != pl.IDLE,
            "hl_trajectory_finished": self.planner.finished,
        }
        info = np.zeros(self.count, dtype=np.int64)
        for key, value in fields.items():
            info |= value.astype(np.int64) << bits[key]
        return info

    def _log_table(self) -> dict[str, Callable[[], np.ndarray]]:
        est, g = self.estimator, self.model.gravity
        sp = self.planner.setpoint
        t: dict[str, Callable[[], np.ndarray]] = {}

        def euler_deg():
            def compute():
                e = np.degrees(euler_from_quat(self.estimated_quaternion()))
                e[:, 1] *= -1.0  # firmware's legacy inverted pitch
                return e

            return self._per_step("euler", compute)

        for k, a in enumerate("xyz"):
            t[f"stateEstimate.{a}"] = lambda k=k: est.position[:, k]
            t[f"stateEstimate.v{a}"] = lambda k=k: est.velocity[:, k]
            t[f"stateEstimate.a{a}"] = lambda k=k: est.acceleration[:, k] / g
            t[f"ctrltarget.{a}"] = lambda k=k: sp[:, 0, k]
            t[f"ctrltarget.v{a}"] = lambda k=k: sp[:, 1, k]
            t[f"ctrltarget.a{a}"] = lambda k=k: sp[:, 2, k]
            t[f"acc.{a}"] = lambda k=k: self.imu.acc[:, k] / g
            t[f"gyro.{a}"] = lambda k=k: np.degrees(self.imu.gyro[:, k])
            t[f"kalman.state{a.upper()}"] = lambda k=k: est.position[:, k]
            t[f"kalman.stateP{a.upper()}"] = lambda k=k: self._per_step(
                "body_velocity",
                lambda: np.einsum("nji,nj->ni", self.bodies.rotation(), est.velocity))[:, k]
            t[f"kalman.var{a.upper()}"] = lambda k=k: est.p00[:, k]
            t[f"kalman.varP{a.upper()}"] = lambda k=k: est.p11[:, k]
            t[f"kalman.varD{k}"] = lambda k=k: est.att_var[:, k]
            t[f"ctrlMel.i_err_{a}"] = lambda k=k: self.mellinger.i_error[:, k]
        for k, a in enumerate(("roll", "pitch", "yaw")):
            t[f"stateEstimate.{a}"] = lambda k=k: euler_deg()[:, k]
            t[f"stabilizer.{a}"] = lambda k=k: euler_deg()[:, k]
        for k, a in enumerate("xyzw"):
            t[f"stateEstimate.q{a}"] = lambda k=(k + 1) % 4: self.estimated_quaternion()[:, k]
        t["ctrltarget.roll"] = lambda: np.zeros(self.count)
        t["ctrltarget.pitch"] = lambda: np.zeros(self.count)
        t["ctrltarget.yaw"] = lambda: np.degrees(sp[:, 1, 3])  # firmware logs the yaw rate
        t["ctrltarget.thrust"] = lambda: np.zeros(self.count)
        t["stabilizer.thrust"] = self._active_thrust_cmd
        t["ctrlMel.cmd_thrust"] = lambda: self.mellinger.cmd_thrust
        for k, a in enumerate(("roll", "pitch", "yaw")):
            sign = -1.0 if a != "roll" else 1.0  # firmware pitch/yaw command signs
            t[f"ctrlMel.cmd_{a}"] = lambda k=k, s=sign: s * self.mellinger.cmd_torque[:, k]
        for k in range(4):
            t[f"motor.m{k + 1}"] = lambda k=k: self._per_step("pwm", self._motor_pwm)[:, k]
        t["pm.vbat"] = lambda: self.battery.voltage
        t["pm.vbatMV"] = lambda: np.floor(self.battery.voltage * 1000.0)
        t["pm.state"] = lambda: self.battery.state
        t["pm.batteryLevel"] = lambda: self.battery.level
        t["supervisor.info"] = self.supervisor_info
        t["supervisor.accNorm"] = lambda: np.linalg.norm(self.imu.acc, axis=1) / g
        t["sys.canfly"] = lambda: self.armed & ~self.locked & ~self.crashed
        t["sys.isFlying"] = lambda: self.motors_enabled & (self.truth_position[:, 2] > 0.0)
        t["sys.isTumbled"] = lambda: self.tumbled
        t["radio.rssi"] = lambda: self.rssi
        t["radio.isConnected"] = lambda: np.ones(self.count)
        missing = set(LOG_BY_NAME) - set(t)
        if missing:  # pragma: no cover - table and implementation must agree
            raise RuntimeError(f"log variables without implementation: {sorted(missing)}")
        return t

    def _active_thrust_cmd(self) -> np.ndarray:
        """Collective thrust command, PWM units (stabilizer.thrust)."""
        uses_pid = self.params["stabilizer.controller"] == 1
        thrust = np.where(uses_pid, self.pid.cmd_thrust, self.mellinger.cmd_thrust)
        return thrust * self.motors_enabled

    def _motor_pwm(self) -> np.ndarray:
        ratio = (self.bodies.rotor_speed / self.model.rotor_speed_max) ** 2
        return np.floor(np.clip(ratio, 0.0, 1.0) * PWM_MAX)

    # ------------------------------------------------------------------ commands
    def _applies(self, index: int, group_mask: int) -> bool:
        own = int(self.params["hlCommander.groupmask"][index])
        return group_mask == 0 or (int(group_mask) & own) != 0

    def _start_point(self, index: int) -> np.ndarray:
        """(3, 4) [pos, vel, acc] x [x, y, z, yaw] to plan from."""
        if self.planner.state[index] == pl.IDLE:
            out = np.zeros((3, 4))
            out[0, :3] = self.estimator.position[index]
            out[0, 3] = self._estimated_yaw(index)
            return out
        return self.planner.current(index, self.time)[:3].copy()

    def _estimated_yaw(self, index: int) -> float:
        q = self.estimated_quaternion()[index]
        return float(euler_from_quat(q)[2])

    def hl_takeoff(self, index: int, height: float, duration: float, yaw: float | None = None,
                   group_mask: int = 0) -> bool:
        """Take off to absolute ``height`` (m) in ``duration`` s (<= 0: at hlCommander.vtoff)."""
        if not self._applies(index, group_mask) or self.planner.state[index] != pl.IDLE:
            return False
        start = self._start_point(index)
        if duration <= 0:
            duration = abs(height - start[0, 2]) / max(self.param(index, "hlCommander.vtoff"),
                                                       1e-3)
        goal = np.array([*start[0, :2], height, start[0, 3] if yaw is None else yaw])
        self.mellinger.reset(self._index_mask(index))
        self.pid.reset(self._index_mask(index))
        self.planner.plan_to(index, self.time, start, goal, duration, pl.TAKEOFF)
        self._refresh_enabled()
        return True

    def hl_land(self, index: int, height: float, duration: float, yaw: float | None = None,
                group_mask: int = 0) -> bool:
        """Descend to ``height`` (m) in ``duration`` s, then motors off."""
        state = self.planner.state[index]
        if not self._applies(index, group_mask) or state in (pl.IDLE, pl.LANDING):
            return False
        start = self._start_point(index)
        if duration <= 0:
            duration = abs(start[0, 2] - height) / max(self.param(index, "hlCommander.vland"),
                                                       1e-3)
        goal = np.array([*start[0, :2], height, start[0, 3] if yaw is None else yaw])
        self.planner.plan_to(index, self.time, start, goal, duration, pl.LANDING)
        return True

    def hl_stop(self, index: int, group_mask: int = 0) -> bool:
        """Stop: planner idle, motors off."""
        if not self._applies(index, group_mask):
            return False
        self.planner.stop(index, self._start_point(index)[0])
        self._cut_motors(self._index_mask(index))
        return True

    def hl_go_to(self, index: int, position, yaw: float, duration: float, relative: bool = False,
                 group_mask: int = 0) -> bool:
        """Smooth piece to ``position`` (m) and ``yaw`` (rad) in ``duration`` s."""
        if not self._applies(index, group_mask) or self.planner.state[index] == pl.IDLE:
            return False
        start = self._start_point(index)
        goal = np.array([*np.asarray(position, dtype=float).reshape(3), float(yaw)])
        if relative:
            goal += start[0]
        self.planner.plan_to(index, self.time, start, goal, duration, pl.FLYING)
        return True

    def hl_start_trajectory(self, index: int, trajectory: PiecewisePolynomial,
                            time_scale: float = 1.0, relative_position: bool = False,
                            relative_yaw: bool = False, reversed: bool = False,
                            group_mask: int = 0) -> bool:
        """Fly ``trajectory``; options as the firmware's start_trajectory.

        relative_position shifts it to start at the current setpoint;
        relative_yaw (with relative_position) also turns it about its start so
        its initial yaw is the current yaw.  time_scale > 1 is slower.
        """
        if not self._applies(index, group_mask) or time_scale <= 0:
            return False
        traj = pl.reverse_trajectory(trajectory) if reversed else trajectory
        if time_scale != 1.0:
            traj = pl.scale_time(traj, time_scale)
        if relative_position:
            here = self._start_point(index)[0]
            first = traj.end_points()[0]
            dyaw = pl.wrap_angle(here[3] - first[3]) if relative_yaw else 0.0
            traj = pl.transform(traj, here[:3] - first[:3], dyaw, first[:3])
        self.planner.start(index, traj, self.time, pl.TRAJECTORY)
        self._refresh_enabled()
        return True

    def set_position_setpoint(self, index: int, position, yaw: float = 0.0) -> None:
        """Low-level position setpoint (cflib send_position_setpoint): hold there."""
        point = np.array([*np.asarray(position, dtype=float).reshape(3), yaw])
        self.planner.hold(index, point, pl.FLYING)
        self._refresh_enabled()

    def stop_motors(self, index: int) -> None:
        """Low-level stop setpoint: motors off, planner idle (no group mask)."""
        self.planner.stop(index, self._start_point(index)[0])
        self._cut_motors(self._index_mask(index))

    def external_position(self, index: int, position, quaternion=None) -> None:
        """Position (m) from an external system; the quaternion is recorded, not fused."""
        self.estimator.external_position(index, np.asarray(position, dtype=float), self.time)
        if quaternion is not None:
            self.external_quaternion[index] = quaternion

    def arm(self, index: int, armed: bool) -> None:
        """Arm (motors may spin) or disarm (motors off); a locked drone cannot be armed."""
        if armed and self.locked[index]:
            return
        self.armed[index] = bool(armed)
        if not armed:
            self._cut_motors(self._index_mask(index))
        else:
            self._refresh_enabled()

    def emergency_stop(self, index: int) -> None:
        """Motors off and locked until `reboot`."""
        self.locked[index] = True
        self.planner.stop(index, self._start_point(index)[0])
        self._cut_motors(self._index_mask(index))

    def notify_setpoint_stop(self, index: int) -> None:
        """Low-level setpoints end; the high-level commander keeps (or takes) control."""
        self.setpoint_stop_time[index] = self.time

    def reboot(self, index: int) -> None:
        """Restart drone ``index``'s firmware: supervisor, planner, estimator, parameters."""
        for spec in PARAMS:
            self.params[spec.name][index] = spec.default
        self.params["cpu.id0"][index] = index
        self.mellinger.load_gains()
        self.pid.load_gains()
        self._update_controller_selection()
        self._load_process_noise()
        self.locked[index] = self.crashed[index] = False
        self.armed[index] = not self.require_arming
        self.planner.stop(index, np.array([*self.truth_position[index], 0.0]))
        self.estimator.reset(self._index_mask(index), self.truth_position.copy())
        self._cut_motors(self._index_mask(index))
