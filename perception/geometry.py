"""Rigid-body geometry: SO(3)/SE(3) helpers, quaternions and frame names.

Conventions (see ARCHITECTURE.md): poses are 4x4 ``a_from_b`` matrices mapping points in
frame ``b`` to frame ``a``. Quaternions are Hamilton, scalar first ``[w, x, y, z]`` (as in
MAVLink's ATTITUDE_QUATERNION). The world frame is right-handed with z up; the body (IMU)
frame is FLU (x forward, y left, z up); cameras use the OpenCV optical frame
(x right, y down, z forward).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]

#: Rotation taking OpenCV optical-frame vectors to the FLU body frame of a forward camera.
BODY_FROM_OPTICAL_ROT: F64 = np.array(
    [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
)

#: Standard gravity (m/s^2); the world's gravity vector is ``[0, 0, -GRAVITY]``.
GRAVITY = 9.80665


def skew(v: ArrayLike) -> F64:
    """Cross-product matrix ``[v]x`` so that ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def skew_batch(v: ArrayLike) -> F64:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3)."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def so3_exp(phi: ArrayLike) -> F64:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (rad), by Rodrigues'
    formula (closed form: scipy's ``Rotation`` costs ~30 us a call in per-sample loops)."""
    phi = np.asarray(phi, dtype=float)
    theta2 = np.einsum("...i,...i->...", phi, phi)
    theta = np.sqrt(theta2)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    # Taylor series below 1e-6 rad keeps full precision where sin(x)/x cancels badly.
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = skew_batch(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: ArrayLike) -> F64:
    """Rotation vector (3,) (rad) of one rotation matrix ``R`` (closed form; scipy near pi,
    where the antisymmetric part vanishes)."""
    R = np.asarray(R, dtype=float)
    c = min(max((R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0, -1.0), 1.0)
    theta = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w
    if math.pi - theta < 1e-4:
        return Rotation.from_matrix(R).as_rotvec()
    return theta / (2.0 * math.sin(theta)) * w


def quat_to_rot(q_wxyz: ArrayLike) -> F64:
    """Rotation matrix of a scalar-first quaternion (normalised first)."""
    w, x, y, z = (float(c) for c in np.asarray(q_wxyz, dtype=float).reshape(4))
    n = w * w + x * x + y * y + z * z
    if not n > 0.0:
        raise ValueError(f"quaternion {[w, x, y, z]} has no direction")
    s = 2.0 / n
    # the closed form, in scalars: scipy's Rotation costs ~20 us per call here, and the
    # telemetry (30-50 Hz) and the recorder convert on every sample
    return np.array([
        [1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
        [s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)],
        [s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)]])


def rot_to_quat(R: ArrayLike) -> F64:
    """Scalar-first unit quaternion (w >= 0) of a rotation matrix.

    Shepperd's method (the largest of the four squared components decides which formula is
    well conditioned), in scalars: scipy's ``Rotation.from_matrix`` costs ~95 us per call
    here, and the telemetry and the recorder convert every pose sample."""
    m = np.asarray(R, dtype=float).reshape(3, 3).tolist()
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    tr = m00 + m11 + m22
    if tr >= max(m00, m11, m22):
        r = (1.0 + tr) ** 0.5
        q = [0.5 * r, (m21 - m12) / (2 * r), (m02 - m20) / (2 * r), (m10 - m01) / (2 * r)]
    elif m00 >= m11 and m00 >= m22:
        r = max(1.0 + m00 - m11 - m22, 1e-300) ** 0.5
        q = [(m21 - m12) / (2 * r), 0.5 * r, (m01 + m10) / (2 * r), (m02 + m20) / (2 * r)]
    elif m11 >= m22:
        r = max(1.0 - m00 + m11 - m22, 1e-300) ** 0.5
        q = [(m02 - m20) / (2 * r), (m01 + m10) / (2 * r), 0.5 * r, (m12 + m21) / (2 * r)]
    else:
        r = max(1.0 - m00 - m11 + m22, 1e-300) ** 0.5
        q = [(m10 - m01) / (2 * r), (m02 + m20) / (2 * r), (m12 + m21) / (2 * r), 0.5 * r]
    out = np.array(q)
    out /= np.linalg.norm(out)
    return out if out[0] >= 0 else -out


def se3(R: ArrayLike | None = None, t: ArrayLike | None = None) -> F64:
    """A 4x4 homogeneous transform from a rotation and a translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=float)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float)
    return T


def se3_inv(T: ArrayLike) -> F64:
    """Inverse of a rigid transform, without a general matrix inverse."""
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    return se3(R.T, -R.T @ t)


def transform_points(T: ArrayLike, points: ArrayLike) -> F64:
    """Apply the 4x4 transform ``T`` to points of shape (..., 3)."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(points, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def yaw_pitch_roll_to_rot(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> F64:
    """World-from-body rotation of an FLU body with intrinsic z-y-x (yaw, pitch, roll) angles.

    Positive pitch lifts the nose (rotation about body y, which points left, is nose-down
    for positive angles, so pitch is negated here to keep "positive = nose up").
    """
    return Rotation.from_euler("ZYX", [yaw, -pitch, roll]).as_matrix()


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> F64:
    """World-from-camera pose (OpenCV optical frame) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return se3(np.column_stack([x, y, z]), eye)
