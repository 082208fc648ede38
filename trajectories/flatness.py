"""Differential flatness of the quad-rotor (thesis 3.1): flat outputs -> states and inputs.

From sigma = (x, y, z, psi) and derivatives up to snap, every state and input
of the Newton-Euler model (2.39) follows without integration: thrust (3.8),
attitude (3.7)-(3.10), body rates (3.13)-(3.20), angular accelerations
(3.21)-(3.29), torques (3.30), and per-rotor thrusts through the × mixer (2.9).

Everything is vectorised over samples.  Vectors written ``*_G`` are world
(global) coordinates; body rates and accelerations are returned in the body
frame.

Singular cases (documented fallbacks, never NaN):

* **Free fall** (||a~|| = ||p'' + g z_G|| -> 0): the thrust direction is
  undefined.  Where ||a~|| < ``FREE_FALL_ACCELERATION`` the body z axis falls
  back to the world z axis (level attitude) and divisions by T use
  T_min = m * FREE_FALL_ACCELERATION, so rates stay finite (large).  ``thrust``
  itself is the true m ||a~|| (near zero) and ``FlatState.singular`` marks the
  samples.
* **y_C parallel to z_B** (body z horizontal along the yaw frame's y axis, roll
  +-90°): x_B of (3.9) is undefined; it falls back to the yaw frame's x_C
  projected on the plane orthogonal to z_B (which is then exactly x_C), and the
  yaw-rate equation (3.18) loses omega_z, which falls back to 0 (likewise
  alpha_z in (3.29)).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from firmware_params.model import CRAZYFLIE_2, VehicleModel
from trajectories.polynomial import FlatOutputs
from trajectories.rotations import quaternion_from_rotation

FREE_FALL_ACCELERATION = 1e-3  # m/s^2, below this ||a~|| counts as free fall
_SINGULAR = 1e-9  # |y_C x z_B| or |a33| below this counts as the (3.9) singularity
_BLOCK = 8192  # samples per vectorised block: keeps temporaries in cache (4x faster at 1e5)


@dataclass(frozen=True)
class FlatState:
    """States and inputs at N samples, recovered from flat outputs.

    ``rotation[i]`` maps body to world (columns x_B, y_B, z_B); ``attitude`` the
    same as Hamilton quaternions w, x, y, z with w >= 0.
    """

    t: np.ndarray  # (N,) s
    position: np.ndarray  # (N, 3) m
    velocity: np.ndarray  # (N, 3) m/s
    acceleration: np.ndarray  # (N, 3) m/s^2 (kinematic, gravity excluded)
    thrust: np.ndarray  # (N,) N, collective, along z_B (3.8)
    thrust_rate: np.ndarray  # (N,) N/s (3.13)
    rotation: np.ndarray  # (N, 3, 3) body -> world (3.10)
    attitude: np.ndarray  # (N, 4) quaternion w, x, y, z
    euler_rates: np.ndarray  # (N, 3) ZYX rates roll, pitch, yaw, rad/s (3.19), (3.20)
    body_rates: np.ndarray  # (N, 3) rad/s, body frame (3.15)-(3.18)
    angular_acceleration: np.ndarray  # (N, 3) rad/s^2, body frame (3.25)-(3.29)
    torques: np.ndarray  # (N, 3) N m, body frame (3.30)
    rotor_thrusts: np.ndarray  # (N, 4) N, k Omega_i^2 for motors M1..M4 (2.9)
    tilt: np.ndarray  # (N,) rad, angle between z_B and z_G
    singular: np.ndarray  # (N,) bool, a fallback of the module docstring was used

    @property
    def tilt_deg(self) -> np.ndarray:
        return np.degrees(self.tilt)

    @property
    def wrench(self) -> np.ndarray:
        """(N, 4) [T, tau_x, tau_y, tau_z], the mixer's input."""
        return np.column_stack([self.thrust, self.torques])


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ni,ni->n", a, b)


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.linalg.norm(v, axis=-1)
    return v / np.maximum(norm, 1e-300)[:, None], norm


def _body_axes(a_tilde: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, ...]:
    """z_B (3.7), x_B, y_B (3.9), the yaw frame's x_C, y_C, and the fallback mask."""
    z_b, a_norm = _unit(a_tilde)
    free_fall = a_norm < FREE_FALL_ACCELERATION
    z_b[free_fall] = (0.0, 0.0, 1.0)
    zeros = np.zeros_like(yaw)
    x_c = np.column_stack([np.cos(yaw), np.sin(yaw), zeros])
    y_c = np.column_stack([-np.sin(yaw), np.cos(yaw), zeros])  # y_G rotated psi about z_G
    cross = np.cross(y_c, z_b)
    x_b, cross_norm = _unit(cross)
    parallel = cross_norm < _SINGULAR
    if np.any(parallel):  # fall back on x_C projected orthogonal to z_B
        proj = x_c - _dot(x_c, z_b)[:, None] * z_b
        x_b[parallel] = _unit(proj[parallel])[0]
    y_b = np.cross(z_b, x_b)
    return x_b, y_b, z_b, x_c, y_c, free_fall | parallel


def _yaw_rows(x_b: np.ndarray, y_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows r1, r2, r3 of M^-1 with M = [x_B y_C z_G]; A = M^-1 R so a_ij = r_i . (R e_j)."""
    z_g = np.broadcast_to([0.0, 0.0, 1.0], x_b.shape)
    det = _dot(x_b, np.cross(y_c, z_g))  # = cos(theta) > 0 away from gimbal lock
    det = np.where(np.abs(det) < _SINGULAR, _SINGULAR, det)[:, None]
    return np.cross(y_c, z_g) / det, np.cross(z_g, x_b) / det, np.cross(x_b, y_c) / det


def _third_component(
    rhs: np.ndarray,
    r3: np.ndarray,
    x_b: np.ndarray,
    y_b: np.ndarray,
    z_b: np.ndarray,
    wx: np.ndarray,
    wy: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Solve rhs = a31 wx + a32 wy + a33 wz for wz, (3.18)/(3.29); 0 where a33 ~ 0."""
    a31, a32, a33 = _dot(r3, x_b), _dot(r3, y_b), _dot(r3, z_b)
    bad = np.abs(a33) < _SINGULAR
    wz = (rhs - a31 * wx - a32 * wy) / np.where(bad, 1.0, a33)
    return np.where(bad, 0.0, wz), bad


def flat_to_state(flat: FlatOutputs, model: VehicleModel = CRAZYFLIE_2) -> FlatState:
    """States, inputs and rotor thrusts from flat outputs (thesis 3.1, (3.6)-(3.30)).

    Vectorised over samples, in blocks of ``_BLOCK`` samples for long inputs.
    """
    n = np.asarray(flat.t).size
    if n <= _BLOCK:
        return _flat_to_state_block(flat, model)
    blocks = [
        _flat_to_state_block(
            FlatOutputs(flat.t[i : i + _BLOCK], flat.derivatives[:, i : i + _BLOCK]), model
        )
        for i in range(0, n, _BLOCK)
    ]
    return FlatState(
        **{f.name: np.concatenate([getattr(b, f.name) for b in blocks]) for f in fields(FlatState)}
    )


def _flat_to_state_block(flat: FlatOutputs, model: VehicleModel) -> FlatState:
    m, g = model.mass, model.gravity
    acc, jerk, snap = flat.acceleration, flat.jerk, flat.snap
    yaw, yaw_rate, yaw_acc = flat.yaw, flat.yaw_rate, flat.yaw_acceleration
    a_tilde = acc + np.array([0.0, 0.0, g])
    x_b, y_b, z_b, _x_c, y_c, singular = _body_axes(a_tilde, yaw)
    thrust = m * np.linalg.norm(a_tilde, axis=-1)  # (3.8)
    t_div = np.maximum(thrust, m * FREE_FALL_ACCELERATION)[:, None]
    rotation = np.stack([x_b, y_b, z_b], axis=-1)

    # body rates (3.13)-(3.18)
    thrust_rate = m * _dot(z_b, jerk)  # (3.13)
    h_w = (m * jerk - thrust_rate[:, None] * z_b) / t_div  # omega x z_B (3.14)
    wx, wy = -_dot(y_b, h_w), _dot(x_b, h_w)  # (3.15), (3.16)
    r1, r2, r3 = _yaw_rows(x_b, y_c)
    wz, bad_w = _third_component(yaw_rate, r3, x_b, y_b, z_b, wx, wy)  # (3.18)
    body_rates = np.column_stack([wx, wy, wz])
    omega_g = np.einsum("nij,nj->ni", rotation, body_rates)
    euler_rates = np.column_stack([_dot(r1, omega_g), _dot(r2, omega_g), yaw_rate])

    # angular accelerations (3.21)-(3.29)
    v = m * snap - np.cross(omega_g, np.cross(omega_g, thrust[:, None] * z_b))  # (3.22)
    thrust_acc = _dot(z_b, v)
    h_a = (
        v - thrust_acc[:, None] * z_b - 2.0 * np.cross(omega_g, thrust_rate[:, None] * z_b)
    ) / t_div  # (3.24)
    ax, ay = -_dot(y_b, h_a), _dot(x_b, h_a)  # (3.25), (3.26)
    # d/dt of omega_G = phi' x_B + theta' y_C + psi' z_G, third row (3.27), (3.28)
    z_g = np.broadcast_to([0.0, 0.0, 1.0], x_b.shape)
    c = euler_rates[:, :1] * np.cross(omega_g, x_b) + (euler_rates[:, 1] * yaw_rate)[
        :, None
    ] * np.cross(z_g, y_c)
    az, bad_a = _third_component(yaw_acc + _dot(r3, c), r3, x_b, y_b, z_b, ax, ay)  # (3.29)
    angular_acceleration = np.column_stack([ax, ay, az])

    inertia = model.inertia_matrix
    torques = angular_acceleration @ inertia.T + np.cross(body_rates, body_rates @ inertia.T)
    rotor = model.rotor_thrusts(np.column_stack([thrust, torques]))
    tilt = np.arccos(np.clip(z_b[:, 2], -1.0, 1.0))
    return FlatState(
        t=np.asarray(flat.t, dtype=float),
        position=flat.position,
        velocity=flat.velocity,
        acceleration=acc,
        thrust=thrust,
        thrust_rate=thrust_rate,
        rotation=rotation,
        attitude=quaternion_from_rotation(rotation),
        euler_rates=euler_rates,
        body_rates=body_rates,
        angular_acceleration=angular_acceleration,
        torques=torques,
        rotor_thrusts=rotor,
        tilt=tilt,
        singular=singular | bad_w | bad_a,
    )
