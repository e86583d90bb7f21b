"""Quaternion and 3-vector helpers for the vehicle's inner loops (Hamilton, scalar first).

Hand-written on plain Python float tuples, not numpy or scipy: the physics, attitude, rate
and mixer loops run a few thousand times per simulated second on single quaternions and
3-vectors, where numpy's per-call overhead (about 1 us per operation, 20 us for
``numpy.cross``) would cost more than the arithmetic. Measured: a physics plus inner-loop
step fell from about 160 us with numpy to under 30 us.

``q`` rotates body vectors into the reference frame (``ned_from_frd`` inside the vehicle).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)


def mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b``."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def conj(q: Quat) -> Quat:
    """Conjugate (the inverse of a unit quaternion)."""
    return (q[0], -q[1], -q[2], -q[3])


def normalized(q: Quat) -> Quat:
    """``q`` scaled to unit norm."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def canonical(q: Quat) -> Quat:
    """``q`` or ``-q``, whichever has a non-negative scalar part."""
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def rotate(q: Quat, v: Vec3) -> Vec3:
    """``v`` rotated by ``q`` (body to reference)."""
    w, x, y, z = q
    vx, vy, vz = v
    # v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty,
            vy + w * ty + z * tx - x * tz,
            vz + w * tz + x * ty - y * tx)


def rotate_inv(q: Quat, v: Vec3) -> Vec3:
    """``v`` rotated by the inverse of ``q`` (reference to body)."""
    return rotate((q[0], -q[1], -q[2], -q[3]), v)


def dcm_z(q: Quat) -> Vec3:
    """Third column of the rotation matrix of ``q`` (the body z axis in the reference)."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def cross(a: Vec3, b: Vec3) -> Vec3:
    """Cross product."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def dot(a: Vec3, b: Vec3) -> float:
    """Dot product."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def from_axis_angle(x: float, y: float, z: float) -> Quat:
    """Quaternion of the rotation vector ``(x, y, z)`` (axis times angle, rad)."""
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return normalized((1.0, 0.5 * x, 0.5 * y, 0.5 * z))
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), x * s, y * s, z * s)


def to_axis_angle(q: Quat) -> Vec3:
    """Rotation vector (axis times angle, rad, angle in [0, pi]) of a unit quaternion."""
    w, x, y, z = q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (x * k, y * k, z * k)


def between(a: Vec3, b: Vec3) -> Quat:
    """Shortest-arc unit quaternion rotating unit vector ``a`` onto unit vector ``b``."""
    d = dot(a, b)
    if d < -1.0 + 1e-9:  # opposite: half a turn about any perpendicular axis
        axis = cross(a, (1.0, 0.0, 0.0))
        if dot(axis, axis) < 1e-12:
            axis = cross(a, (0.0, 1.0, 0.0))
        n = math.sqrt(dot(axis, axis))
        return (0.0, axis[0] / n, axis[1] / n, axis[2] / n)
    c = cross(a, b)
    return normalized((1.0 + d, c[0], c[1], c[2]))


def to_rot(q: Quat) -> F64:
    """3x3 rotation matrix (numpy) of a unit quaternion."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def from_rot(R: F64) -> Quat:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    tr = r00 + r11 + r22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    return canonical(normalized(q))


def from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Quaternion from Tait-Bryan angles (z-y'-x'', as MAVLink's ATTITUDE)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def to_euler(q: Quat) -> Vec3:
    """(roll, pitch, yaw) in rad of a unit quaternion (z-y'-x'')."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def yaw_of(q: Quat) -> float:
    """Heading (rad) of a body-to-NED quaternion."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def from_yaw(yaw: float) -> Quat:
    """Level attitude with heading ``yaw`` (rad)."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def wrap_pi(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi
