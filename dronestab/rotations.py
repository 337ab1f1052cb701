"""Rotations in the project's conventions, shared by the simulator, the filter and the tools.

World z up; body x forward, y left, z up; R_world_body = Rz(yaw)·Ry(pitch)·Rx(roll) maps body vectors to the
world (roll > 0 right side down, pitch > 0 nose down, yaw > 0 counter-clockwise). Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


def wrap_angle(a: float) -> float:
    """`a` wrapped to [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def rot_z(a: float) -> Array:
    """Rotation by `a` [rad] about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_world_body(roll: float, pitch: float, yaw: float) -> Array:
    """R_world_body = Rz(yaw)·Ry(pitch)·Rx(roll) (maps body vectors to world)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=np.float64,
    )


def quaternion_world_body(roll: float, pitch: float, yaw: float) -> Array:
    """Unit quaternion (w, x, y, z) of R_world_body = Rz(yaw)·Ry(pitch)·Rx(roll), w >= 0."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = np.array(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        dtype=np.float64,
    )
    return q if q[0] >= 0.0 else -q


def quaternion_from_matrix(R: Array) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0, R[1, 0] - R[0, 1])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)
