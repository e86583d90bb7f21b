"""Typed packets (sensor data in) and estimates (results out) of the perception pipeline.

Every packet carries ``t``: seconds (float64) since the run's start, on the run's one clock.
Images are numpy arrays in the OpenCV layout (rows, columns[, channels]); colour is RGB.
World frame: right-handed, z up, metres. Poses are ``world_from_body`` 4x4 matrices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


# ----------------------------------------------------------------------------- sensor packets
@dataclass(frozen=True)
class ImuSample:
    """One IMU reading in the body (FLU) frame.

    ``accel`` is the specific force (m/s^2; +9.81 on z when level and still), ``gyro`` the
    angular rate (rad/s).
    """

    t: float
    accel: F64
    gyro: F64


@dataclass(frozen=True)
class StereoFrame:
    """A rectified, time-synchronised grey-scale stereo pair (uint8, same size)."""

    t: float
    left: NDArray[np.uint8]
    right: NDArray[np.uint8]


@dataclass(frozen=True)
class PlaneTruth:
    """The simulator's ground truth for one planar surface seen in a frame.

    The plane is ``{x : n . x = d}`` in the world frame, ``n`` pointing into the room (toward
    the camera side); ``world_from_plane`` is the wall frame (origin at the wall's bottom
    corner, u along the wall, v up, n out of the wall).
    """

    plane_id: int
    normal: F64
    offset: float
    world_from_plane: F64
    size_m: tuple[float, float]
    relay: bool


@dataclass(frozen=True)
class ColorFrame:
    """An RGB frame, optionally with depth and (simulation only) ground-truth planes.

    ``plane_ids`` is an int32 image of ground-truth plane IDs (-1: no plane); ``planes``
    describes each ID. Both are ``None`` for real cameras; the oracle plane detector uses them.
    """

    t: float
    image: NDArray[np.uint8]
    depth: F32 | None = None
    plane_ids: NDArray[np.int32] | None = None
    planes: dict[int, PlaneTruth] | None = None


@dataclass(frozen=True)
class SensorPacket:
    """Everything that arrived for one camera step: frames and the IMU samples since the last
    packet (time-ordered, ending at or before ``t``)."""

    t: float
    stereo: StereoFrame | None = None
    color: ColorFrame | None = None
    imu: tuple[ImuSample, ...] = ()


# ----------------------------------------------------------------------------- estimates
@dataclass(frozen=True)
class PoseEstimate:
    """The camera rig's state from VIO.

    ``covariance`` is 6x6 over (rotation error in the world frame [rad], position [m]);
    ``healthy`` is False when the filter flagged divergence or is (re-)initialising.
    """

    t: float
    world_from_body: F64
    velocity: F64
    covariance: F64
    healthy: bool = True
    status: str = "ok"


@dataclass(frozen=True)
class PlanePatch:
    """One tracked relay wall at one step, rectified into its own fronto-parallel wall frame.

    ``image`` and ``diff`` are float32 (rows, cols, 3) linear intensities in [0, 1] (diff is
    this step minus the previous one, on the same wall pixels); ``valid`` marks pixels seen in
    both. Row 0 is the top of the wall (v = size_m[1]), column 0 is u = 0. ``relative`` (same
    shape, optional) is ``image / background - 1`` against the wall's running background
    (perception/planes/background.py), 0 where there is none yet.
    """

    plane_id: int
    t: float
    image: F32
    diff: F32
    valid: NDArray[np.bool_]
    world_from_plane: F64
    size_m: tuple[float, float]
    size_px: tuple[int, int]
    relative: F32 | None = None


@dataclass(frozen=True)
class PlaneEstimate:
    """The NLOS network's estimate from one plane, in that plane's frame.

    ``position`` is the person's (u, n) floor position in the wall frame (m), ``velocity`` its
    rate (m/s); ``log_var_*`` are predicted log-variances (m^2, m^2/s^2) per component.
    """

    plane_id: int
    t: float
    position: F64
    velocity: F64
    log_var_position: F64
    log_var_velocity: F64
    world_from_plane: F64
    area_px: int = 0


@dataclass(frozen=True)
class PersonEstimate:
    """The fused estimate of the hidden person on the floor plane (world x, y).

    ``covariance`` is 4x4 over (x, y, vx, vy).
    """

    t: float
    position: F64
    velocity: F64
    covariance: F64
    planes_used: tuple[int, ...] = field(default_factory=tuple)
