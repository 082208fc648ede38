"""Rotations and Hamilton quaternions (w, x, y, z), vectorised over leading axes (thesis 2.2).

Conventions: ``R`` maps body to world coordinates (the thesis's R_BG in (2.36));
``q`` is the matching Hamilton unit quaternion, x_G = q ⊗ [0, x_B] ⊗ q* (2.36).
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[v]_x of (2.32) for v (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def quaternion_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊗ q (2.29) of (..., 4) arrays."""
    pw, px, py, pz = np.moveaxis(np.asarray(p, dtype=float), -1, 0)
    qw, qx, qy, qz = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Body→world rotation (..., 3, 3) of quaternions (..., 4) w, x, y, z (normalised first)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4) w, x, y, z of rotations R (..., 3, 3), with w >= 0.

    Shepperd's method: per sample, the branch built on the largest of
    (trace, R_xx, R_yy, R_zz) is used, so no division by a small number; the
    antipodal ambiguity (2.4) is resolved by returning w >= 0.
    """
    R = np.asarray(R, dtype=float)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = r00 + r11 + r22
    r21, r12, r02 = R[..., 2, 1], R[..., 1, 2], R[..., 0, 2]
    r20, r10, r01 = R[..., 2, 0], R[..., 1, 0], R[..., 0, 1]
    d21, d02, d10 = r21 - r12, r02 - r20, r10 - r01
    s21, s02, s10 = r21 + r12, r02 + r20, r10 + r01
    candidates = np.stack(
        [
            np.stack([1 + trace, d21, d02, d10], axis=-1),
            np.stack([d21, 1 + r00 - r11 - r22, s10, s02], axis=-1),
            np.stack([d02, s10, 1 - r00 + r11 - r22, s21], axis=-1),
            np.stack([d10, s02, s21, 1 - r00 - r11 + r22], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 branches, 4)
    branch = np.argmax(np.stack([trace, r00, r11, r22], axis=-1), axis=-1)
    q = np.take_along_axis(candidates, branch[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def euler_zyx_from_rotation(R: np.ndarray) -> np.ndarray:
    """ZYX Tait-Bryan angles (..., 3) roll, pitch, yaw (rad) with R = Rz Ry Rx (3.10)."""
    R = np.asarray(R, dtype=float)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def rotation_from_euler_zyx(angles: np.ndarray) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi) (..., 3, 3) of angles (..., 3) roll, pitch, yaw (rad)."""
    a = np.asarray(angles, dtype=float)
    cr, sr = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cy, sy = np.cos(a[..., 2]), np.sin(a[..., 2])
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)
