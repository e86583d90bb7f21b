"""Input checks of the plane front-end: a malformed packet is an InputError naming the field."""

from __future__ import annotations

import numbers

import numpy as np

from perception.camera import PinholeCamera
from perception.errors import InputError
from perception.types import ColorFrame, PoseEstimate, StereoFrame


def check_time(field: str, t: object) -> None:
    """Raise InputError unless ``t`` is a finite real number of seconds."""
    if isinstance(t, bool) or not isinstance(t, numbers.Real) or not np.isfinite(float(t)):
        raise InputError(f"{field}: must be a finite time in seconds, got {t!r}")


def check_color(frame: ColorFrame, cam: PinholeCamera) -> None:
    """Raise InputError unless ``frame`` is an RGB uint8 image of ``cam``'s size."""
    if not isinstance(frame, ColorFrame):
        raise InputError(f"color: expected a ColorFrame, got {type(frame).__name__}")
    img = np.asarray(frame.image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"color.image: expected (rows, cols, 3) uint8 RGB, got "
                         f"{img.shape} {img.dtype}")
    if img.shape[:2] != (cam.height, cam.width):
        raise InputError(f"color.image: size {img.shape[1]}x{img.shape[0]} does not match the "
                         f"colour camera's {cam.width}x{cam.height}")
    check_time("color.t", frame.t)
    if frame.depth is not None:
        d = np.asarray(frame.depth)
        if d.shape != (cam.height, cam.width):
            raise InputError(f"color.depth: shape {d.shape} does not match the colour image "
                             f"{(cam.height, cam.width)}")
        if not np.issubdtype(d.dtype, np.floating):
            raise InputError(f"color.depth: expected float metres, got {d.dtype}")
        with np.errstate(invalid="ignore"):
            if np.any(d < 0):
                raise InputError("color.depth: negative depths (metres expected, NaN or 0 for "
                                 "'no measurement')")


def check_stereo(stereo: StereoFrame, cam: PinholeCamera) -> None:
    """Raise InputError unless ``stereo`` is a grey uint8 pair of ``cam``'s size."""
    if not isinstance(stereo, StereoFrame):
        raise InputError(f"stereo: expected a StereoFrame, got {type(stereo).__name__}")
    check_time("stereo.t", stereo.t)
    for side in ("left", "right"):
        img = np.asarray(getattr(stereo, side))
        if img.dtype != np.uint8 or img.ndim != 2:
            raise InputError(f"stereo.{side}: expected a (rows, cols) uint8 grey image, got "
                             f"{img.shape} {img.dtype}")
        if img.shape != (cam.height, cam.width):
            raise InputError(f"stereo.{side}: size {img.shape[1]}x{img.shape[0]} does not match "
                             f"the stereo camera's {cam.width}x{cam.height}")


def check_pose(pose: PoseEstimate) -> None:
    """Raise InputError unless ``pose`` is a PoseEstimate at a finite time whose
    ``world_from_body`` is a finite rigid transform."""
    if not isinstance(pose, PoseEstimate):
        raise InputError(f"pose: expected a PoseEstimate (or None), got {type(pose).__name__}")
    check_time("pose.t", pose.t)
    try:
        T = np.asarray(pose.world_from_body, dtype=float)
    except (TypeError, ValueError):
        raise InputError("pose.world_from_body: expected a finite 4x4 matrix") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError("pose.world_from_body: expected a finite 4x4 matrix")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(f"pose.world_from_body: last row must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InputError("pose.world_from_body: rotation block is not a rotation matrix")


def check_detections(detections: object, cam: PinholeCamera) -> None:
    """Raise InputError unless a detector's output is a list of DetectedPlane with colour-image
    masks and finite, unit, horizontal world normals (a plug-in detector's contract)."""
    from perception.planes.base import DetectedPlane

    if not isinstance(detections, list):
        raise InputError(f"detector: detect() must return a list, got {type(detections).__name__}")
    for i, d in enumerate(detections):
        if not isinstance(d, DetectedPlane):
            raise InputError(f"detector: item {i} is a {type(d).__name__}, not a DetectedPlane")
        m = np.asarray(d.mask)
        if m.dtype != np.bool_ or m.shape != (cam.height, cam.width):
            raise InputError(f"detector: item {i}'s mask must be a bool image of the colour "
                             f"camera's size {(cam.height, cam.width)}, got {m.shape} {m.dtype}")
        n = np.asarray(d.normal, dtype=float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or not np.isfinite(d.offset) \
                or abs(np.linalg.norm(n) - 1.0) > 1e-6 or abs(n[2]) > 1e-6:
            raise InputError(f"detector: item {i}'s plane must have a finite unit horizontal "
                             f"normal and a finite offset, got normal {n} offset {d.offset}")
