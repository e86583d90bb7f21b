"""Pinhole camera models in the OpenCV convention (x right, y down, z forward, pixels
centred at integer coordinates, ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from perception.geometry import BODY_FROM_OPTICAL_ROT, se3


@dataclass(frozen=True)
class PinholeCamera:
    """An undistorted pinhole camera."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float | None = None
                 ) -> PinholeCamera:
        """A centred camera with the given horizontal (and optionally vertical) field of view."""
        fx = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        fy = fx if vfov_deg is None else (height / 2) / math.tan(math.radians(vfov_deg) / 2)
        return cls(width, height, fx, fy, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> NDArray[np.float64]:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view in degrees."""
        return math.degrees(2 * math.atan((self.width / 2) / self.fx))

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view in degrees."""
        return math.degrees(2 * math.atan((self.height / 2) / self.fy))

    def scaled(self, width: int, height: int) -> PinholeCamera:
        """The same camera at another resolution (same field of view)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(width, height, self.fx * sx, self.fy * sy,
                             (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def project(self, points_cam: ArrayLike) -> NDArray[np.float64]:
        """Pixel coordinates (..., 2) of camera-frame points (..., 3); z must be > 0."""
        p = np.asarray(points_cam, dtype=float)
        z = p[..., 2]
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], -1)

    def rays(self) -> NDArray[np.float64]:
        """Unnormalised camera-frame ray directions (height, width, 3) with z = 1."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy,
                         np.ones_like(u, dtype=float)], -1)

    def as_dict(self) -> dict[str, float]:
        """Intrinsics as a plain dict (for JSON ground truth)."""
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy}


def forward_camera_extrinsics(offset_body: ArrayLike = (0.0, 0.0, 0.0)) -> NDArray[np.float64]:
    """``body_from_camera`` of a forward-looking camera mounted at ``offset_body`` (FLU, m)."""
    return se3(BODY_FROM_OPTICAL_ROT, offset_body)


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo pair: identical intrinsics, right camera ``baseline_m`` to the right
    of the left one, plus the colour camera, all rigidly mounted on the body (IMU) frame."""

    left: PinholeCamera
    baseline_m: float
    body_from_left: NDArray[np.float64] = field(default_factory=forward_camera_extrinsics)
    color: PinholeCamera | None = None
    body_from_color: NDArray[np.float64] = field(default_factory=forward_camera_extrinsics)

    @property
    def right(self) -> PinholeCamera:
        """The right camera (same intrinsics as the left)."""
        return self.left

    @property
    def left_from_right(self) -> NDArray[np.float64]:
        """Pose of the right camera in the left camera's optical frame."""
        return se3(None, [self.baseline_m, 0.0, 0.0])

    @property
    def body_from_right(self) -> NDArray[np.float64]:
        """``body_from_camera`` of the right camera."""
        return self.body_from_left @ self.left_from_right
