"""SE(3)/SO(3) helpers for the vision service: exponential and logarithm maps, inverses, 4x4 homogeneous transforms.

Twist convention: xi = (rho, phi), rho the translational part [m], phi the rotation vector [rad]; `exp_se3(xi)` is the
4x4 transform, and pose updates multiply on the left, as PTAM does for its camera-from-world pose
(`T_cam_world <- exp_se3(xi) @ T_cam_world`, so xi is expressed in the camera frame).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_I3 = np.eye(3)
_I3.flags.writeable = False
_I4 = np.eye(4)
_I4.flags.writeable = False


def hat(w: npt.ArrayLike) -> FloatArray:
    """3-vector -> skew-symmetric matrix with hat(w) @ v == cross(w, v)."""
    x, y, z = np.asarray(w, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def exp_so3(phi: npt.ArrayLike) -> FloatArray:
    """Rotation vector [rad] -> 3x3 rotation matrix (Rodrigues, series near 0)."""
    w = np.asarray(phi, dtype=np.float64).reshape(3)
    th2 = float(w @ w)
    K = hat(w)
    if th2 < 1e-12:
        return np.eye(3) + K + 0.5 * K @ K
    th = math.sqrt(th2)
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / th2) * K @ K


def log_so3(R: npt.ArrayLike) -> FloatArray:
    """3x3 rotation matrix -> rotation vector [rad] (robust near 0 and pi)."""
    M = np.asarray(R, dtype=np.float64).reshape(3, 3)
    c = max(-1.0, min(1.0, (np.trace(M) - 1.0) * 0.5))
    th = math.acos(c)
    v = np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    if th < 1e-6:
        return 0.5 * v
    if math.pi - th < 1e-4:
        # Near pi: the axis from the symmetric part.
        B = 0.5 * (M + np.eye(3))
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
        if axis @ v < 0:
            axis = -axis
        return axis * th
    return (th / (2.0 * math.sin(th))) * v


def _left_jacobian(phi: FloatArray) -> FloatArray:
    th2 = float(phi @ phi)
    K = hat(phi)
    if th2 < 1e-12:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    th = math.sqrt(th2)
    return np.eye(3) + ((1.0 - math.cos(th)) / th2) * K + ((th - math.sin(th)) / (th2 * th)) * K @ K


def exp_se3(xi: npt.ArrayLike) -> FloatArray:
    """Twist (rho [m], phi [rad]) -> 4x4 transform: `exp_so3(phi)` and `_left_jacobian(phi) @ rho` with the
    same arithmetic, sharing hat(phi) and the trigonometry (the pose solver calls this once per iteration)."""
    v = np.asarray(xi, dtype=np.float64).reshape(6)
    rho, phi = v[:3], v[3:]
    th2 = float(phi @ phi)
    K = hat(phi)
    T = _I4.copy()
    if th2 < 1e-12:
        T[:3, :3] = _I3 + K + 0.5 * K @ K
        V = _I3 + 0.5 * K + K @ K / 6.0
    else:
        th = math.sqrt(th2)
        sin_th, cos_th = math.sin(th), math.cos(th)
        T[:3, :3] = _I3 + (sin_th / th) * K + ((1.0 - cos_th) / th2) * K @ K
        V = _I3 + ((1.0 - cos_th) / th2) * K + ((th - sin_th) / (th2 * th)) * K @ K
    T[:3, 3] = V @ rho
    return T


def log_se3(T: npt.ArrayLike) -> FloatArray:
    """4x4 transform -> twist (rho [m], phi [rad]); the inverse of `exp_se3`."""
    M = np.asarray(T, dtype=np.float64).reshape(4, 4)
    phi = log_so3(M[:3, :3])
    rho = np.linalg.solve(_left_jacobian(phi), M[:3, 3])
    return np.concatenate([rho, phi])


def inverse(T: npt.ArrayLike) -> FloatArray:
    """Inverse of a 4x4 rigid transform."""
    M = np.asarray(T, dtype=np.float64).reshape(4, 4)
    out = np.eye(4)
    R = M[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ M[:3, 3]
    return out


def transform(T: npt.ArrayLike, p: npt.ArrayLike) -> FloatArray:
    """Apply a 4x4 transform to (N, 3) points."""
    M = np.asarray(T, dtype=np.float64).reshape(4, 4)
    pts = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    out: FloatArray = pts @ M[:3, :3].T + M[:3, 3]
    return out


def make_pose(R: npt.ArrayLike, t: npt.ArrayLike) -> FloatArray:
    """4x4 transform from a rotation matrix and a translation."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T
