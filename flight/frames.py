"""Frame conventions at the flight stack's edge: MAVLink NED/FRD and geodetic <-> world.

- World frame (the rest of PathFinder): ENU-like, x east, y north, z up, origin at home.
- MAVLink local frame: NED (x north, y east, z down), origin at home, as LOCAL_POSITION_NED.
- Body frames: PathFinder uses FLU (x forward, y left, z up); MAVLink/PX4 use FRD.
- Attitude quaternions are Hamilton, scalar first ``[w, x, y, z]``; MAVLink's
  ``ATTITUDE_QUATERNION.q`` rotates FRD body vectors into NED (``ned_from_frd``).
- Yaw: MAVLink/PX4 heading is clockwise from north; the world yaw is counter-clockwise from
  east, so ``yaw_world = pi/2 - yaw_ned``.
- Geodetic <-> local NED uses PX4's map projection (azimuthal equidistant on a sphere of
  radius 6371 km, ``lib/geo`` in PX4), so positions agree with the autopilot's own.

Every conversion here has a test, including the round trips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]

#: Mean Earth radius used by PX4's map projection (m).
EARTH_RADIUS_M = 6371000.0

#: Permutation taking ENU vectors to NED (its own inverse).
NED_FROM_ENU: F64 = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Taking FLU body vectors to FRD (its own inverse).
FRD_FROM_FLU: F64 = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v: ArrayLike) -> F64:
    """World (ENU) vectors (..., 3) to NED."""
    return np.asarray(v, dtype=float) @ NED_FROM_ENU.T


def ned_to_enu(v: ArrayLike) -> F64:
    """NED vectors (..., 3) to world (ENU)."""
    return np.asarray(v, dtype=float) @ NED_FROM_ENU.T


def flu_to_frd(v: ArrayLike) -> F64:
    """FLU body vectors (..., 3) to FRD (also for angular rates and specific forces)."""
    return np.asarray(v, dtype=float) @ FRD_FROM_FLU.T


def frd_to_flu(v: ArrayLike) -> F64:
    """FRD body vectors (..., 3) to FLU."""
    return np.asarray(v, dtype=float) @ FRD_FROM_FLU.T


def quat_to_rot(q_wxyz: ArrayLike) -> F64:
    """Rotation matrix of a unit scalar-first quaternion, in closed form (~3 us; scipy's
    ``Rotation`` ~30 us, on every telemetry sample). ``flight`` imports nothing of
    ``perception``, whose ``geometry.quat_to_rot`` is the same formula (and normalises)."""
    w, x, y, z = (float(c) for c in np.asarray(q_wxyz, dtype=float).reshape(4))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rot_to_quat(R: ArrayLike) -> F64:
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def rot_world_flu_to_ned_frd(world_from_flu: ArrayLike) -> F64:
    """Attitude matrix: world-from-FLU (ENU) to NED-from-FRD."""
    return NED_FROM_ENU @ np.asarray(world_from_flu, dtype=float) @ FRD_FROM_FLU


def rot_ned_frd_to_world_flu(ned_from_frd: ArrayLike) -> F64:
    """Attitude matrix: NED-from-FRD to world-from-FLU (ENU)."""
    return NED_FROM_ENU @ np.asarray(ned_from_frd, dtype=float) @ FRD_FROM_FLU


def _qmul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product of scalar-first quaternions (in scalars: ~2 us, where a matrix round
    trip through scipy's Rotation costs ~115 us, on every telemetry sample)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


#: The frame changes as quaternions: world-from-FLU = q_ENU_NED x q_NED_FRD x q_FRD_FLU.
_Q_ENU_FROM_NED = tuple(_rot_to_quat(NED_FROM_ENU.T))
_Q_FRD_FROM_FLU = tuple(_rot_to_quat(FRD_FROM_FLU))
_Q_NED_FROM_ENU = tuple(_rot_to_quat(NED_FROM_ENU))
_Q_FLU_FROM_FRD = tuple(_rot_to_quat(FRD_FROM_FLU.T))


def _canonical(q: tuple[float, ...]) -> F64:
    out = np.array(q, dtype=float)
    out /= np.linalg.norm(out)
    return out if out[0] >= 0 else -out


def quat_world_flu_to_ned_frd(q_world_flu: ArrayLike) -> F64:
    """Quaternion ``[w,x,y,z]``: world-from-FLU to MAVLink's NED-from-FRD (w >= 0)."""
    q = tuple(float(c) for c in np.asarray(q_world_flu, dtype=float).reshape(4))
    return _canonical(_qmul(_qmul(_Q_NED_FROM_ENU, q), _Q_FLU_FROM_FRD))


def quat_ned_frd_to_world_flu(q_ned_frd: ArrayLike) -> F64:
    """Quaternion ``[w,x,y,z]``: MAVLink's NED-from-FRD to world-from-FLU (w >= 0)."""
    q = tuple(float(c) for c in np.asarray(q_ned_frd, dtype=float).reshape(4))
    return _canonical(_qmul(_qmul(_Q_ENU_FROM_NED, q), _Q_FRD_FROM_FLU))


def yaw_ned_to_world(yaw_ned: float) -> float:
    """Heading clockwise from north (rad) to yaw counter-clockwise from east, in (-pi, pi]."""
    return _wrap(math.pi / 2 - yaw_ned)


def yaw_world_to_ned(yaw_world: float) -> float:
    """Yaw counter-clockwise from east (rad) to heading clockwise from north, in (-pi, pi]."""
    return _wrap(math.pi / 2 - yaw_world)


def _wrap(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi


@dataclass(frozen=True)
class GeodeticHome:
    """The home position: origin of the local NED and world frames.

    ``alt_m`` is the altitude above mean sea level (AMSL), as MAVLink's HOME_POSITION.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat_deg <= 90.0) or not (-180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"home out of range: lat={self.lat_deg}, lon={self.lon_deg}")
        if not all(math.isfinite(x) for x in (self.lat_deg, self.lon_deg, self.alt_m)):
            raise ValueError("home must be finite")

    def ned_from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float) -> F64:
        """Local NED (m) of a geodetic point (PX4's azimuthal equidistant projection)."""
        lat0, lon0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        cos_c = (math.sin(lat0) * math.sin(lat)
                 + math.cos(lat0) * math.cos(lat) * math.cos(lon - lon0))
        cos_c = max(-1.0, min(1.0, cos_c))
        c = math.acos(cos_c)
        k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
        north = k * (math.cos(lat0) * math.sin(lat)
                     - math.sin(lat0) * math.cos(lat) * math.cos(lon - lon0)) * EARTH_RADIUS_M
        east = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
        return np.array([north, east, -(alt_m - self.alt_m)])

    def geodetic_from_ned(self, ned: ArrayLike) -> tuple[float, float, float]:
        """Geodetic (lat deg, lon deg, alt m AMSL) of a local NED point."""
        north, east, down = (float(x) for x in np.asarray(ned, dtype=float))
        x, y = north / EARTH_RADIUS_M, east / EARTH_RADIUS_M
        c = math.hypot(x, y)
        lat0, lon0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        if c < 1e-12:
            lat, lon = lat0, lon0
        else:
            sin_c, cos_c = math.sin(c), math.cos(c)
            lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
            lon = lon0 + math.atan2(y * sin_c,
                                    c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
        lon_deg = (math.degrees(lon) + 180.0) % 360.0 - 180.0
        return math.degrees(lat), lon_deg, self.alt_m - down

    def world_from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float) -> F64:
        """World (ENU, m) of a geodetic point."""
        return ned_to_enu(self.ned_from_geodetic(lat_deg, lon_deg, alt_m))

    def geodetic_from_world(self, world: ArrayLike) -> tuple[float, float, float]:
        """Geodetic (lat deg, lon deg, alt m AMSL) of a world (ENU) point."""
        return self.geodetic_from_ned(enu_to_ned(world))


# ------------------------------------------------------------- added for external vision input
def velocity_world_to_frd(world_from_flu: ArrayLike, v_world: ArrayLike) -> F64:
    """World (ENU) velocity to the body FRD frame of a vehicle with attitude world-from-FLU."""
    R_ned_frd = rot_world_flu_to_ned_frd(world_from_flu)
    return R_ned_frd.T @ enu_to_ned(v_world)


def covariance_world_to_frd(world_from_flu: ArrayLike, cov_world: ArrayLike) -> F64:
    """3x3 covariance of a world (ENU) vector to the body FRD frame (``R^T C R``)."""
    R = rot_world_flu_to_ned_frd(world_from_flu).T @ NED_FROM_ENU
    return R @ np.asarray(cov_world, dtype=float) @ R.T


def pose_covariance_world_flu_to_ned_frd(cov: ArrayLike) -> F64:
    """6x6 pose covariance (world ENU position, FLU body rotation angles) to (NED, FRD).

    The rotation block is a small-angle body-frame error; MAVLink's ODOMETRY reads it as
    roll/pitch/yaw variances, which agree to first order for a near-level multirotor.
    """
    J = np.zeros((6, 6))
    J[:3, :3], J[3:, 3:] = NED_FROM_ENU, FRD_FROM_FLU
    return J @ np.asarray(cov, dtype=float) @ J.T
