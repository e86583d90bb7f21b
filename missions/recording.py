"""Flight recordings: MCAP files in the ROS 2 encoding, readable by Foxglove and ROS 2 tools.

:class:`McapRecorder` is a :class:`missions.recording_api.Recorder`: the closed loop hands it
every camera step and estimation step, and it writes them as ROS 2 messages (CDR, through
``mcap-ros2-support``'s encoder -- the 200 Hz IMU through a hand-packed one; profile
``ros2``, schemas ``ros2msg`` with their dependencies, so ``ros2 bag`` (rosbag2's MCAP
storage), ``rosbags`` and Foxglove read every channel without a ROS installation). Every channel has a ROS 2 type; where ROS 2 has none (the full per-step
records), the channel is ``std_msgs/msg/String`` holding one JSON object -- "a documented JSON
channel" -- so the file stays pure ROS 2. Channels (default names; see :class:`RecordingTopics`):

=========================================  ===================================  =============
topic                                      type                                 when
=========================================  ===================================  =============
/camera/infra1/image_rect_raw[/compressed]  sensor_msgs/CompressedImage (png)   camera steps
/camera/infra2/image_rect_raw[/compressed]  (or sensor_msgs/Image: ``raw``)     (``image_every``)
/camera/infra1/camera_info, infra2, color  sensor_msgs/CameraInfo               with each image
/camera/color/image_raw[/compressed]       sensor_msgs/CompressedImage (RGB)    colour frames
/camera/aligned_depth_to_color/image_raw   sensor_msgs/Image 32FC1 (m)          colour frames
/sim/plane_ids, /sim/planes                Image 32SC1; String (JSON)           simulation only
/camera/imu                                sensor_msgs/Imu (body FLU frame)     every IMU sample
/tf, /tf_static                            tf2_msgs/TFMessage                   camera steps; once
/pathfinder/vio/pose                       geometry_msgs/PoseStamped            camera steps
/pathfinder/truth/pose                     geometry_msgs/PoseStamped            simulation only
/pathfinder/vehicle/pose, .../state        PoseStamped; String (JSON)           with telemetry
/pathfinder/steps                          String (JSON: index, t, VIO state)   camera steps
/pathfinder/planes/walls                   visualization_msgs/MarkerArray       estimation steps
/pathfinder/nlos/plane_estimates           visualization_msgs/MarkerArray       estimation steps
/pathfinder/nlos/estimates                 String (JSON: walls, per-plane and   estimation steps
                                           fused estimates, flags, timings)
/pathfinder/nlos/person[_velocity], _path  PointStamped, Vector3Stamped, Path   estimation steps
/pathfinder/truth/person[_velocity], _path PointStamped, Vector3Stamped, Path   with the truth
/pathfinder/events                         rcl_interfaces/Log                   flight events
=========================================  ===================================  =============

Frames: ``world`` (ENU, z up, the simulator's and the vehicle's local frame), ``body`` (VIO),
``body_truth``, ``body_vehicle`` (telemetry), ``camera_{left,right,color}_optical`` (OpenCV
optical frames, children of ``body`` on ``/tf_static``). Times: every log time and header stamp
is the *run clock* (ns since the run's start); the metadata ``pathfinder`` gives the vehicle
clock offset and the wall-clock start, and the run's configuration (rig, source, options,
mission, floor plan); ``pathfinder.summary`` (written at close) holds report.json.

Lossless by default (PNG images, float32 depth, exact IMU), so replaying a recording through
the same pipeline gives the same estimates (``missions.sources.replay``). ``image_every`` or
``image_format = "jpeg"`` make smaller files that no longer replay exactly.

Incremental and crash-safe: a writer thread encodes and writes (the loop never waits for
PNG encoding or the disk); chunks are flushed (and fsync'd) every ``flush_period_s`` of run
time into ``NAME.mcap.part``; ``close`` -- also after Ctrl-C or an error -- writes the MCAP
summary and renames the file to ``NAME.mcap``. A process killed outright leaves the
``.part`` with every flushed chunk: :class:`RecordingReader` reads it, and
:func:`recover_recording` rewrites it into a complete file; both check every chunk's CRC
(and the summary's), so a damaged file is an error naming it, never taken for a truncated
one. If the writer falls behind by more than ``queue_max`` steps, the images of further steps
are dropped (counted in the stats) and poses, IMU and estimates are still written.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import os
import queue
import struct
import threading
import time
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import pydantic
from numpy.typing import NDArray

from missions.errors import MissionsError
from missions.recording_api import RunInfo
from missions.sources.base import SourceStep, SourceTruth
from perception.camera import PinholeCamera, StereoRig
from perception.config import Options
from perception.geometry import quat_to_rot, rot_to_quat
from perception.pipeline import PipelineStep
from perception.types import PoseEstimate

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

#: ``format`` value of the ``pathfinder`` metadata record.
FORMAT = "pathfinder-recording"
VERSION = 1
WORLD, BODY, BODY_TRUTH, BODY_VEHICLE = "world", "body", "body_truth", "body_vehicle"
OPTICAL = {"left": "camera_left_optical", "right": "camera_right_optical",
           "color": "camera_color_optical"}


# ============================================================================ options
class RecordingTopics(Options):
    """Topic names of a recording (also what ``pathfinder replay`` reads). Image topics are
    base names: ``/compressed`` is appended for compressed images (as image_transport does);
    a reader accepts either."""

    stereo_left: str = "/camera/infra1/image_rect_raw"
    stereo_right: str = "/camera/infra2/image_rect_raw"
    stereo_left_info: str = "/camera/infra1/camera_info"
    stereo_right_info: str = "/camera/infra2/camera_info"
    color: str = "/camera/color/image_raw"
    color_info: str = "/camera/color/camera_info"
    depth: str = "/camera/aligned_depth_to_color/image_raw"
    imu: str = "/camera/imu"
    plane_ids: str = "/sim/plane_ids"
    planes_truth: str = "/sim/planes"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    steps: str = "/pathfinder/steps"
    vio_pose: str = "/pathfinder/vio/pose"
    true_pose: str = "/pathfinder/truth/pose"
    vehicle_pose: str = "/pathfinder/vehicle/pose"
    vehicle_state: str = "/pathfinder/vehicle/state"
    walls: str = "/pathfinder/planes/walls"
    plane_estimates: str = "/pathfinder/nlos/plane_estimates"
    estimates: str = "/pathfinder/nlos/estimates"
    person: str = "/pathfinder/nlos/person"
    person_velocity: str = "/pathfinder/nlos/person_velocity"
    person_path: str = "/pathfinder/nlos/person_path"
    true_person: str = "/pathfinder/truth/person"
    true_person_velocity: str = "/pathfinder/truth/person_velocity"
    true_person_path: str = "/pathfinder/truth/person_path"
    events: str = "/pathfinder/events"

    @pydantic.field_validator("*")
    @classmethod
    def _topic(cls, v: str) -> str:
        if not v.startswith("/") or any(c.isspace() for c in v) or v.endswith("/"):
            raise ValueError(f"a topic name starts with '/', has no spaces and no trailing "
                             f"'/', got {v!r}")
        return v


class RecordingOptions(Options):
    """What a flight recording holds and how it is written."""

    #: File name inside the output directory.
    file_name: str = "flight.mcap"
    #: Record the stereo pair of every N-th camera step (1: all; needed for an exact replay).
    image_every: int = pydantic.Field(1, ge=1)
    #: Record every N-th colour frame (with its depth and plane IDs).
    color_every: int = pydantic.Field(1, ge=1)
    #: png (lossless), jpeg (small; no exact replay) or raw (sensor_msgs/Image).
    image_format: Literal["png", "jpeg", "raw"] = "png"
    jpeg_quality: int = pydantic.Field(90, ge=10, le=100)
    #: zlib level of PNG images (1: fastest; the chunks are compressed again anyway).
    png_level: int = pydantic.Field(1, ge=0, le=9)
    stereo: bool = True
    color: bool = True
    depth: bool = True
    #: The simulator's plane-ID image and plane truth (what the oracle wall detector reads).
    sim_planes: bool = True
    imu: bool = True
    #: Chunk compression of the MCAP file.
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    chunk_size: int = pydantic.Field(4 * 1024 * 1024, ge=1024)
    #: Flush (and fsync) the open chunk at least this often (run-clock seconds).
    flush_period_s: float = pydantic.Field(1.0, gt=0.0)
    #: Poses kept in the published nav_msgs/Path trajectories (older ones drop out).
    path_max: int = pydantic.Field(5000, ge=1)
    #: Steps waiting for the writer thread beyond which images are dropped.
    queue_max: int = pydantic.Field(200, ge=1)
    topics: RecordingTopics = RecordingTopics()

    @pydantic.field_validator("file_name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not v.endswith(".mcap") or "/" in v or v.startswith("."):
            raise ValueError(f"file_name must be a plain NAME.mcap, got {v!r}")
        return v


# ============================================================================ ROS 2 types
# The message definitions (ROS 2 Humble's, comments stripped) that the recording embeds as
# ros2msg schemas. mcap-ros2-support encodes from definitions but ships none, and rosbags
# (which does) is an optional extra, so they are written out here; a test checks each one
# against rosbags' Humble type store by its RIHS01 hash.
_MSGS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "std_msgs/String": "string data",
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose",
    "geometry_msgs/PointStamped": "std_msgs/Header header\ngeometry_msgs/Point point",
    "geometry_msgs/Vector3Stamped": "std_msgs/Header header\ngeometry_msgs/Vector3 vector",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\n"
                               "geometry_msgs/Quaternion rotation",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\n"
                                      "geometry_msgs/Transform transform",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses",
    "sensor_msgs/Image": "std_msgs/Header header\nuint32 height\nuint32 width\n"
                         "string encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data",
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\n"
                                    "uint32 width\nbool do_rectify",
    "sensor_msgs/CameraInfo": "std_msgs/Header header\nuint32 height\nuint32 width\n"
                              "string distortion_model\nfloat64[] d\nfloat64[9] k\n"
                              "float64[9] r\nfloat64[12] p\nuint32 binning_x\n"
                              "uint32 binning_y\nsensor_msgs/RegionOfInterest roi",
    "sensor_msgs/Imu": "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n"
                       "float64[9] orientation_covariance\n"
                       "geometry_msgs/Vector3 angular_velocity\n"
                       "float64[9] angular_velocity_covariance\n"
                       "geometry_msgs/Vector3 linear_acceleration\n"
                       "float64[9] linear_acceleration_covariance",
    "visualization_msgs/UVCoordinate": "float32 u\nfloat32 v",
    "visualization_msgs/MeshFile": "string filename\nuint8[] data",
    "visualization_msgs/Marker": (
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n"
        "int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n"
        "int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n"
        "int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n"
        "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n"
        "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n"
        "builtin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\n"
        "std_msgs/ColorRGBA[] colors\nstring texture_resource\n"
        "sensor_msgs/CompressedImage texture\n"
        "visualization_msgs/UVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\n"
        "visualization_msgs/MeshFile mesh_file\nbool mesh_use_embedded_materials"),
    "visualization_msgs/MarkerArray": "visualization_msgs/Marker[] markers",
    "rcl_interfaces/Log": "byte DEBUG=10\nbyte INFO=20\nbyte WARN=30\nbyte ERROR=40\n"
                          "byte FATAL=50\nbuiltin_interfaces/Time stamp\nuint8 level\n"
                          "string name\nstring msg\nstring file\nstring function\nuint32 line",
}
_SEPARATOR = "=" * 80


def ros_type_name(short: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type`` (the schema name ROS 2 bags use)."""
    pkg, name = short.split("/")
    return f"{pkg}/msg/{name}"


def schema_text(short: str) -> str:
    """The ros2msg schema of ``pkg/Type``: its definition, then every type it depends on
    after ``MSG: pkg/Type`` separators, as rosbag2 writes them."""
    if short not in _MSGS:
        raise KeyError(f"no message definition for {short}")
    order: list[str] = []

    def visit(name: str) -> None:
        for line in _MSGS[name].splitlines():
            typ = line.split()[0].split("[")[0]
            if "/" in typ and typ not in order:
                order.append(typ)
                visit(typ)

    visit(short)
    parts = [_MSGS[short]] + [f"{_SEPARATOR}\nMSG: {t}\n{_MSGS[t]}" for t in order]
    return "\n".join(parts) + "\n"


#: The message types a recording writes (short names).
MESSAGE_TYPES: tuple[str, ...] = (
    "std_msgs/String", "geometry_msgs/PoseStamped", "geometry_msgs/PointStamped",
    "geometry_msgs/Vector3Stamped", "tf2_msgs/TFMessage", "nav_msgs/Path", "sensor_msgs/Image",
    "sensor_msgs/CompressedImage", "sensor_msgs/CameraInfo", "sensor_msgs/Imu",
    "visualization_msgs/MarkerArray", "rcl_interfaces/Log")


# ============================================================================ messages
def time_ns(t: float) -> int:
    """Run-clock seconds as MCAP/ROS nanoseconds (negative or unknown times clamp to 0)."""
    t = float(t)
    return round(t * 1e9) if math.isfinite(t) and t > 0 else 0


def ros_time(t: float) -> dict[str, int]:
    """builtin_interfaces/Time of a run-clock time."""
    ns = time_ns(t)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def stamp_seconds(stamp: Any) -> float:
    """Seconds of a decoded builtin_interfaces/Time (mcap_ros2 or rosbags object)."""
    return (int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)) / 1e9


def header(t: float, frame: str) -> dict[str, Any]:
    """std_msgs/Header."""
    return {"stamp": ros_time(t), "frame_id": frame}


def quaternion(R: F64) -> dict[str, float]:
    """geometry_msgs/Quaternion (x, y, z, w) of a rotation matrix."""
    w, x, y, z = rot_to_quat(np.asarray(R, float)[:3, :3])
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def xyz(v: Any) -> dict[str, float]:
    """geometry_msgs/Point or Vector3."""
    a = np.asarray(v, float).reshape(-1)
    return {"x": float(a[0]), "y": float(a[1]), "z": float(a[2]) if len(a) > 2 else 0.0}


def pose_msg(T: F64) -> dict[str, Any]:
    """geometry_msgs/Pose of a 4x4 pose."""
    T = np.asarray(T, float)
    return {"position": xyz(T[:3, 3]), "orientation": quaternion(T[:3, :3])}


def pose_stamped(t: float, frame: str, T: F64) -> dict[str, Any]:
    """geometry_msgs/PoseStamped."""
    return {"header": header(t, frame), "pose": pose_msg(T)}


def transform_stamped(t: float, parent: str, child: str, T: F64) -> dict[str, Any]:
    """geometry_msgs/TransformStamped of ``parent_from_child``."""
    T = np.asarray(T, float)
    return {"header": header(t, parent), "child_frame_id": child,
            "transform": {"translation": xyz(T[:3, 3]), "rotation": quaternion(T[:3, :3])}}


def pose_from_msg(pose: Any) -> F64:
    """4x4 pose of a decoded geometry_msgs/Pose (or Transform)."""
    p = getattr(pose, "position", None) or pose.translation
    q = getattr(pose, "orientation", None) or pose.rotation
    T = np.eye(4)
    T[:3, :3] = quat_to_rot([q.w, q.x, q.y, q.z])
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def camera_info(t: float, frame: str, cam: PinholeCamera, tx: float = 0.0) -> dict[str, Any]:
    """sensor_msgs/CameraInfo of an undistorted pinhole camera; ``tx`` = -fx * baseline for
    the right camera of a rectified pair (ROS's convention)."""
    k = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]
    p = [cam.fx, 0.0, cam.cx, float(tx), 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return {"header": header(t, frame), "height": cam.height, "width": cam.width,
            "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": k,
            "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": p, "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                    "do_rectify": False}}


def camera_from_info(info: Any) -> PinholeCamera:
    """The pinhole camera of a decoded sensor_msgs/CameraInfo (its rectified P matrix)."""
    p = [float(x) for x in info.p]
    if not any(p):
        k = [float(x) for x in info.k]
        return PinholeCamera(int(info.width), int(info.height), k[0], k[4], k[2], k[5])
    return PinholeCamera(int(info.width), int(info.height), p[0], p[5], p[2], p[6])


_ENCODINGS: dict[str, tuple[str, int]] = {  # ROS encoding -> numpy dtype, channels
    "mono8": ("u1", 1), "8UC1": ("u1", 1), "rgb8": ("u1", 3), "bgr8": ("u1", 3),
    "rgba8": ("u1", 4), "bgra8": ("u1", 4), "8UC3": ("u1", 3), "mono16": ("u2", 1),
    "16UC1": ("u2", 1), "32FC1": ("f4", 1), "32SC1": ("i4", 1), "64FC1": ("f8", 1),
}


def image_msg(t: float, frame: str, img: NDArray, encoding: str) -> dict[str, Any]:
    """sensor_msgs/Image (little-endian) of an array in the layout ``encoding`` names."""
    a = np.ascontiguousarray(img)
    dtype, ch = _ENCODINGS[encoding]
    a = a.astype(np.dtype(dtype).newbyteorder("<"), copy=False)
    h, w = a.shape[:2]
    return {"header": header(t, frame), "height": h, "width": w, "encoding": encoding,
            "is_bigendian": 0, "step": w * ch * a.itemsize, "data": a.tobytes()}


def compressed_msg(t: float, frame: str, img: NDArray, fmt: str, quality: int = 90,
                   png_level: int = 1) -> dict[str, Any]:
    """sensor_msgs/CompressedImage (``png`` or ``jpeg``) of a grey or RGB uint8 image."""
    a = np.asarray(img)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)  # image codecs store BGR
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg" else \
        [cv2.IMWRITE_PNG_COMPRESSION, png_level]
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", a, params)
    if not ok:
        raise MissionsError(f"could not encode a {a.shape} image as {fmt}")
    return {"header": header(t, frame), "format": fmt, "data": buf.tobytes()}


def _bytes(data: Any) -> bytes:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return bytes(data)
    return np.asarray(data, dtype=np.uint8).tobytes()


def decode_image(schema: str, msg: Any) -> NDArray:
    """The array of a decoded sensor_msgs/Image or CompressedImage: grey (H, W), colour RGB
    (H, W, 3), depth float32 metres or whatever the encoding holds."""
    if schema.endswith("CompressedImage"):
        buf = np.frombuffer(_bytes(msg.data), np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise MissionsError(f"cannot decode a compressed image (format {msg.format!r})")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4
                               else cv2.COLOR_BGR2RGB)
        return img
    enc = str(msg.encoding)
    if enc not in _ENCODINGS:
        raise MissionsError(f"unsupported image encoding {enc!r}")
    dtype, ch = _ENCODINGS[enc]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    h, w = int(msg.height), int(msg.width)
    row = np.frombuffer(_bytes(msg.data), np.uint8).reshape(h, int(msg.step))
    a = row[:, :w * ch * dt.itemsize].copy().view(dt).reshape((h, w, ch) if ch > 1 else (h, w))
    a = a.astype(dt.newbyteorder("="), copy=False)
    if enc in ("bgr8", "bgra8"):
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2RGB if ch == 4 else cv2.COLOR_BGR2RGB)
    elif enc == "rgba8":
        a = a[..., :3].copy()
    return a


def imu_msg(t: float, accel: Any, gyro: Any) -> dict[str, Any]:
    """sensor_msgs/Imu in the body (FLU) frame, orientation unknown (covariance[0] = -1)."""
    return {"header": header(t, BODY), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": xyz(gyro), "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": xyz(accel), "linear_acceleration_covariance": [0.0] * 9}


_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation header: plain CDR, little-endian
_IMU_FRAME = BODY.encode() + b"\x00"
_IMU_HEAD = struct.Struct(f"<iI I{len(_IMU_FRAME)}s")
_IMU_BODY = struct.Struct("<37d")
_IMU_PAD = b"\x00" * (-_IMU_HEAD.size % 8)  # float64s align to 8 after the header


def encode_imu(t: float, accel: Any, gyro: Any) -> bytes:
    """CDR bytes of :func:`imu_msg` -- written by hand because mcap-ros2-support's generic
    encoder costs about 0.5 ms per message (pure Python), and the IMU is 200 of them a
    second; a test checks the bytes against that encoder's."""
    ns = time_ns(t)
    a = np.asarray(accel, float).reshape(3)
    g = np.asarray(gyro, float).reshape(3)
    values = (0.0, 0.0, 0.0, 1.0, -1.0, *([0.0] * 8), *g, *([0.0] * 9), *a, *([0.0] * 9))
    return b"".join((_CDR_LE, _IMU_HEAD.pack(ns // 1_000_000_000, ns % 1_000_000_000,
                                             len(_IMU_FRAME), _IMU_FRAME), _IMU_PAD,
                     _IMU_BODY.pack(*values)))


#: Colours of plane IDs in markers and plots (matplotlib's tab10).
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
           (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))


def plane_colour(plane_id: int, alpha: float = 1.0) -> dict[str, float]:
    """std_msgs/ColorRGBA of a plane ID."""
    r, g, b = PALETTE[int(plane_id) % len(PALETTE)]
    return {"r": r, "g": g, "b": b, "a": alpha}


def marker(t: float, ns: str, ident: int, kind: int, points: Iterable[Any] = (),
           scale: tuple[float, float, float] = (0.05, 0.05, 0.05),
           colour: dict[str, float] | None = None, pose: F64 | None = None, text: str = "",
           action: int = 0) -> dict[str, Any]:
    """visualization_msgs/Marker in the world frame."""
    return {"header": header(t, WORLD), "ns": ns, "id": int(ident), "type": int(kind),
            "action": int(action), "pose": pose_msg(np.eye(4) if pose is None else pose),
            "scale": {"x": scale[0], "y": scale[1], "z": scale[2]},
            "color": colour or {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
            "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False,
            "points": [xyz(p) for p in points], "colors": [], "texture_resource": "",
            "texture": {"header": header(0.0, ""), "format": "", "data": b""},
            "uv_coordinates": [], "text": text, "mesh_resource": "",
            "mesh_file": {"filename": "", "data": b""}, "mesh_use_embedded_materials": False}


SPHERE, LINE_STRIP, TEXT, DELETEALL = 2, 4, 9, 3


# ============================================================================ JSON helpers
def jsonable(x: Any, depth: int = 0) -> Any:
    """Plain JSON data of numbers, arrays, dataclasses, pydantic models, enums and paths
    (NaN/inf become None)."""
    if depth > 12:
        return str(x)
    if x is None or isinstance(x, (bool, int, str)):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, np.generic):
        return jsonable(x.item(), depth)
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist(), depth)
    if isinstance(x, enum.Enum):
        return jsonable(x.value, depth)
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, pydantic.BaseModel):
        return jsonable(x.model_dump(), depth + 1)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: jsonable(getattr(x, f.name), depth + 1) for f in dataclasses.fields(x)
                if f.repr}
    if isinstance(x, Mapping):
        return {str(k): jsonable(v, depth + 1) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [jsonable(v, depth + 1) for v in x]
    return str(x)


def rig_to_dict(rig: StereoRig) -> dict[str, Any]:
    """The cameras as JSON (intrinsics, baseline, mountings on the body)."""
    return {"left": rig.left.as_dict(), "baseline_m": float(rig.baseline_m),
            "body_from_left": np.asarray(rig.body_from_left, float).tolist(),
            "color": None if rig.color is None else rig.color.as_dict(),
            "body_from_color": np.asarray(rig.body_from_color, float).tolist()}


def rig_from_dict(d: Mapping[str, Any]) -> StereoRig:
    """The inverse of :func:`rig_to_dict`."""
    def cam(c: Mapping[str, Any]) -> PinholeCamera:
        return PinholeCamera(int(c["width"]), int(c["height"]), float(c["fx"]), float(c["fy"]),
                             float(c["cx"]), float(c["cy"]))
    return StereoRig(cam(d["left"]), float(d["baseline_m"]),
                     np.array(d["body_from_left"], float),
                     None if d.get("color") is None else cam(d["color"]),
                     np.array(d["body_from_color"], float))


def pose_estimate_dict(p: PoseEstimate) -> dict[str, Any]:
    """A VIO pose as JSON (exact floats)."""
    return {"t": float(p.t), "world_from_body": np.asarray(p.world_from_body, float).tolist(),
            "velocity": np.asarray(p.velocity, float).tolist(),
            "covariance": np.asarray(p.covariance, float).tolist(),
            "healthy": bool(p.healthy), "status": str(p.status)}


def estimation_record(t: float, res: PipelineStep, truth: SourceTruth | None
                      ) -> dict[str, Any]:
    """The JSON record of one estimation step: walls, per-plane and fused estimates."""
    from perception.errors import InputError
    from perception.fusion.world import to_world

    walls = []
    if res.planes is not None:
        for tp in res.planes.planes:
            w: dict[str, Any] = {"plane_id": int(tp.plane_id), "how": tp.how,
                                 "area_px": int(tp.detection.area_px),
                                 "normal": np.asarray(tp.detection.normal, float).tolist(),
                                 "offset": float(tp.detection.offset)}
            if tp.world_from_plane is not None:
                w["world_from_plane"] = np.asarray(tp.world_from_plane, float).tolist()
            if tp.grid is not None:
                # the wall frame's origin is the grid's bottom-left corner (rectify)
                g = tp.grid
                w["extent_m"] = [0.0, (g.c1 - g.c0) * g.res, 0.0, (g.r1 - g.r0) * g.res]
                # the registration's correction of the pose (rectified pixels, col and row)
                w["shift_px"] = [float(x) for x in tp.shift_px]
            walls.append(w)
    estimates = []
    for e in res.estimates:
        d = {"plane_id": int(e.plane_id), "position": np.asarray(e.position, float).tolist(),
             "velocity": np.asarray(e.velocity, float).tolist(),
             "log_var_position": np.asarray(e.log_var_position, float).tolist(),
             "log_var_velocity": np.asarray(e.log_var_velocity, float).tolist(),
             "world_from_plane": np.asarray(e.world_from_plane, float).tolist(),
             "area_px": int(e.area_px)}
        try:
            we = to_world(e)
            d["world_position"] = we.position.tolist()
            d["world_velocity"] = we.velocity.tolist()
        except InputError:
            pass
        estimates.append(d)
    p = res.person
    person = None if p is None else {
        "t": float(p.t), "position": np.asarray(p.position, float).tolist(),
        "velocity": np.asarray(p.velocity, float).tolist(),
        "covariance": np.asarray(p.covariance, float).tolist(),
        "planes_used": [int(i) for i in p.planes_used]}
    tr = None
    if truth is not None and truth.person_position is not None:
        tr = {"position": np.asarray(truth.person_position, float).tolist(),
              "velocity": None if truth.person_velocity is None
              else np.asarray(truth.person_velocity, float).tolist()}
    return jsonable({"t": float(t), "flags": list(res.flags),
                     "patches": [int(x.plane_id) for x in res.patches], "walls": walls,
                     "estimates": estimates, "person": person, "truth": tr,
                     "timings": dict(res.timings)})


# ============================================================================ the recorder
_COMPRESSION = {"zstd": "ZSTD", "lz4": "LZ4", "none": "NONE"}


class McapRecorder:
    """Writes a flight recording (see the module docstring); a ``Recorder``."""

    def __init__(self, out_dir: str | Path, options: RecordingOptions | None = None,
                 floor_plan: Mapping[str, Any] | None = None) -> None:
        self.options = o = options or RecordingOptions()
        self.path = Path(out_dir) / o.file_name
        self.part_path = self.path.with_name(self.path.name + ".part")
        self.floor_plan = None if floor_plan is None else jsonable(floor_plan)
        self.stats: Counter[str] = Counter()
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._writer: Any = None
        self._stream: Any = None
        self._schemas: dict[str, Any] = {}
        self._raw_channels: dict[str, int] = {}
        self._seq: Counter[str] = Counter()
        self._last_flush = 0.0
        self._last_t = 0.0
        self._color_count = 0
        self._person_path: list[dict[str, Any]] = []
        self._true_path: list[dict[str, Any]] = []
        self._run: RunInfo | None = None
        self._closed = False

    # ------------------------------------------------------------------ protocol
    def start(self, run: RunInfo) -> None:
        """Open ``NAME.mcap.part``, write the run's metadata and static frames, start the
        writer thread."""
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        self._run = run
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.part_path, "wb")  # noqa: SIM115 - closed in close()
        o = self.options
        self._writer = Writer(self._stream, chunk_size=o.chunk_size,
                              compression=getattr(CompressionType, _COMPRESSION[o.compression]))
        self._writer.add_metadata("pathfinder", self._run_metadata(run))
        self._write_static(run.rig)
        self._flush()
        self._thread = threading.Thread(target=self._work, name="mcap-recorder", daemon=True)
        self._thread.start()

    def camera_step(self, step: SourceStep, pose: PoseEstimate | None, vehicle: Any) -> None:
        """Queue a camera step (images dropped if the writer is too far behind)."""
        self._check()
        images = True
        if self._queue.qsize() > self.options.queue_max:
            images = False
            self.stats["images_dropped"] += 1
        self._queue.put(("camera", step, pose, vehicle, images))

    def estimation_step(self, t: float, result: PipelineStep, truth: SourceTruth | None
                        ) -> None:
        """Queue an estimation step."""
        self._check()
        self._queue.put(("estimation", t, result, truth))

    def event(self, t: float, kind: str, message: str = "") -> None:
        """Queue a flight event."""
        self._check()
        self._queue.put(("event", t, kind, message))

    def close(self, summary: dict[str, Any]) -> None:
        """Drain the queue, write the summary and the MCAP index, rename to ``NAME.mcap``;
        adds ``recording`` (path, messages, topics) to ``summary``."""
        if self._closed or self._writer is None:
            return
        self._closed = True
        if self._thread is not None:
            self._queue.put(("stop",))
            self._thread.join()
        try:
            if self._error is None:
                info = {"path": str(self.path), "file": self.path.name,
                        "messages": int(sum(self._seq.values())),
                        "topics": dict(sorted(self._seq.items())),
                        "images_dropped": int(self.stats["images_dropped"])}
                summary["recording"] = info
                self._writer.add_metadata("pathfinder.summary",
                                          {"report": json.dumps(jsonable(summary))})
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
        finally:
            self._stream.close()
        os.replace(self.part_path, self.path)
        if self._error is not None:
            raise MissionsError(f"recording {self.path}: the writer failed: {self._error}")

    # ------------------------------------------------------------------ writer thread
    def _check(self) -> None:
        if self._error is not None:
            raise MissionsError(f"recording {self.path}: the writer failed: {self._error}")

    def _work(self) -> None:
        handlers = {"camera": self._write_camera, "estimation": self._write_estimation,
                    "event": self._write_event}
        while True:
            item = self._queue.get()
            if item[0] == "stop":
                return
            if self._error is not None:
                continue  # drain; close() reports the error
            try:
                handlers[item[0]](*item[1:])
                if self._last_t - self._last_flush >= self.options.flush_period_s:
                    self._flush()
            except Exception as err:  # reported by the next call and by close()
                log.exception("recording %s: writing failed", self.path)
                self._error = err

    def _flush(self) -> None:
        """Close the open chunk and push it to the disk, so a killed process keeps it."""
        # mcap-ros2-support's Writer has no flush of its own; its mcap Writer does.
        self._writer._writer.flush()
        os.fsync(self._stream.fileno())
        self._last_flush = self._last_t

    def _schema(self, short_type: str) -> Any:
        schema = self._schemas.get(short_type)
        if schema is None:
            schema = self._writer.register_msgdef(ros_type_name(short_type),
                                                  schema_text(short_type))
            self._schemas[short_type] = schema
        return schema

    def _write(self, topic: str, short_type: str, msg: dict[str, Any], t: float) -> None:
        ns = time_ns(t)
        self._writer.write_message(topic, self._schema(short_type), msg, log_time=ns,
                                   publish_time=ns, sequence=self._seq[topic])
        self._seq[topic] += 1
        if math.isfinite(t):
            self._last_t = max(self._last_t, float(t))

    def _write_cdr(self, topic: str, short_type: str, data: bytes, t: float) -> None:
        """An already CDR-encoded message (the fast path of the most frequent types)."""
        mcap = self._writer._writer  # mcap-ros2-support's Writer takes only dicts to encode
        cid = self._raw_channels.get(topic)
        if cid is None:
            cid = mcap.register_channel(topic=topic, message_encoding="cdr",
                                        schema_id=self._schema(short_type).id)
            self._raw_channels[topic] = cid
        ns = time_ns(t)
        mcap.add_message(channel_id=cid, log_time=ns, data=data, publish_time=ns,
                         sequence=self._seq[topic])
        self._seq[topic] += 1
        if math.isfinite(t):
            self._last_t = max(self._last_t, float(t))

    def _json(self, topic: str, data: Any, t: float) -> None:
        self._write(topic, "std_msgs/String", {"data": json.dumps(jsonable(data))}, t)

    def _run_metadata(self, run: RunInfo) -> dict[str, str]:
        return {"format": FORMAT, "version": str(VERSION), "clock": "run",
                "clock_offset_s": repr(float(run.clock_offset_s)),
                "wall_start_unix": repr(time.time()),
                "rig": json.dumps(rig_to_dict(run.rig)),
                "source": json.dumps(jsonable(run.source)),
                "planner": str(run.planner),
                "options": json.dumps(jsonable(run.options)),
                "mission": json.dumps(jsonable(run.mission)),
                "recording": json.dumps(jsonable(self.options)),
                "floor_plan": json.dumps(self.floor_plan),
                "initial_pose": json.dumps(None if getattr(run, "initial_pose", None) is None
                                           else np.asarray(run.initial_pose, float).tolist())}

    def _write_static(self, rig: StereoRig) -> None:
        tf = [transform_stamped(0.0, BODY, OPTICAL["left"], rig.body_from_left),
              transform_stamped(0.0, BODY, OPTICAL["right"], rig.body_from_right)]
        if rig.color is not None:
            tf.append(transform_stamped(0.0, BODY, OPTICAL["color"], rig.body_from_color))
        self._write(self.options.topics.tf_static, "tf2_msgs/TFMessage", {"transforms": tf},
                    0.0)

    def _image(self, topic: str, t: float, frame: str, img: NDArray) -> None:
        o = self.options
        if o.image_format == "raw":
            enc = "mono8" if img.ndim == 2 else "rgb8"
            self._write(topic, "sensor_msgs/Image", image_msg(t, frame, img, enc), t)
        else:
            self._write(topic + "/compressed", "sensor_msgs/CompressedImage",
                        compressed_msg(t, frame, img, o.image_format, o.jpeg_quality,
                                       o.png_level), t)

    def _write_camera(self, step: SourceStep, pose: PoseEstimate | None, vehicle: Any,
                      images: bool) -> None:
        o, tp = self.options, self.options.topics
        run = self._run
        assert run is not None
        p = step.packet
        t = float(p.t)
        if o.imu:
            for s in p.imu:
                self._write_cdr(tp.imu, "sensor_msgs/Imu", encode_imu(s.t, s.accel, s.gyro),
                                s.t)
        rig = run.rig
        if images and o.stereo and p.stereo is not None and step.index % o.image_every == 0:
            st = p.stereo
            self._image(tp.stereo_left, st.t, OPTICAL["left"], st.left)
            self._image(tp.stereo_right, st.t, OPTICAL["right"], st.right)
            self._write(tp.stereo_left_info, "sensor_msgs/CameraInfo",
                        camera_info(st.t, OPTICAL["left"], rig.left), st.t)
            self._write(tp.stereo_right_info, "sensor_msgs/CameraInfo",
                        camera_info(st.t, OPTICAL["right"], rig.right,
                                    -rig.left.fx * rig.baseline_m), st.t)
        c = p.color
        if images and o.color and c is not None:
            if self._color_count % o.color_every == 0:
                self._image(tp.color, c.t, OPTICAL["color"], c.image)
                if rig.color is not None:
                    self._write(tp.color_info, "sensor_msgs/CameraInfo",
                                camera_info(c.t, OPTICAL["color"], rig.color), c.t)
                if o.depth and c.depth is not None:
                    self._write(tp.depth, "sensor_msgs/Image",
                                image_msg(c.t, OPTICAL["color"], c.depth, "32FC1"), c.t)
                if o.sim_planes and c.plane_ids is not None:
                    self._write(tp.plane_ids, "sensor_msgs/Image",
                                image_msg(c.t, OPTICAL["color"], c.plane_ids, "32SC1"), c.t)
                    planes = [] if c.planes is None else [
                        {"plane_id": int(k), "normal": np.asarray(v.normal, float).tolist(),
                         "offset": float(v.offset),
                         "world_from_plane": np.asarray(v.world_from_plane, float).tolist(),
                         "size_m": [float(x) for x in v.size_m], "relay": bool(v.relay)}
                        for k, v in sorted(c.planes.items())]
                    self._json(tp.planes_truth, {"t": c.t, "planes": planes}, c.t)
            self._color_count += 1
        tf = []
        if pose is not None:
            self._write(tp.vio_pose, "geometry_msgs/PoseStamped",
                        pose_stamped(pose.t, WORLD, pose.world_from_body), pose.t)
            tf.append(transform_stamped(pose.t, WORLD, BODY, pose.world_from_body))
        tr = step.truth
        if tr is not None and tr.world_from_body is not None:
            self._write(tp.true_pose, "geometry_msgs/PoseStamped",
                        pose_stamped(t, WORLD, tr.world_from_body), t)
            tf.append(transform_stamped(t, WORLD, BODY_TRUTH, tr.world_from_body))
        if tr is not None and tr.person_position is not None:
            self._write(tp.true_person, "geometry_msgs/PointStamped",
                        {"header": header(t, WORLD), "point": xyz(tr.person_position)}, t)
            if tr.person_velocity is not None:
                self._write(tp.true_person_velocity, "geometry_msgs/Vector3Stamped",
                            {"header": header(t, WORLD), "vector": xyz(tr.person_velocity)},
                            t)
        if vehicle is not None:
            tv = float(vehicle.t) - float(run.clock_offset_s)
            if not math.isfinite(tv):
                tv = t
            self._write(tp.vehicle_pose, "geometry_msgs/PoseStamped",
                        pose_stamped(tv, WORLD, vehicle.world_from_body), tv)
            tf.append(transform_stamped(tv, WORLD, BODY_VEHICLE, vehicle.world_from_body))
            b = vehicle.battery
            self._json(tp.vehicle_state, {
                "t": tv, "vehicle_t": float(vehicle.t), "mode": vehicle.mode,
                "armed": vehicle.armed, "in_air": vehicle.in_air,
                "position": vehicle.position, "velocity": vehicle.velocity,
                "yaw": vehicle.yaw,
                "battery": None if b is None else {"voltage_v": b.voltage_v,
                                                   "remaining": b.remaining}}, tv)
        if tf:
            self._write(tp.tf, "tf2_msgs/TFMessage", {"transforms": tf}, t)
        self._json(tp.steps, {"index": int(step.index), "t": t, "skipped": int(step.skipped),
                              "imu": len(p.imu), "stereo": p.stereo is not None,
                              "color": p.color is not None,
                              "pose": None if pose is None else pose_estimate_dict(pose)}, t)

    def _write_estimation(self, t: float, res: PipelineStep, truth: SourceTruth | None
                          ) -> None:
        tp = self.options.topics
        rec = estimation_record(t, res, truth)
        used = set(rec["person"]["planes_used"]) if rec["person"] else set()
        markers = [marker(t, "walls", 0, SPHERE, action=DELETEALL)]
        for w in rec["walls"]:
            if "world_from_plane" not in w or "extent_m" not in w:
                continue
            u0, u1, v0, v1 = w["extent_m"]
            T = np.array(w["world_from_plane"])
            corners = [T[:3, :3] @ np.array([u, v, 0.0]) + T[:3, 3]
                       for u, v in ((u0, v0), (u1, v0), (u1, v1), (u0, v1), (u0, v0))]
            pid = w["plane_id"]
            markers.append(marker(t, "walls", pid, LINE_STRIP, corners,
                                  (0.06 if pid in used else 0.02, 0.0, 0.0),
                                  plane_colour(pid, 1.0 if pid in used else 0.4)))
        self._write(tp.walls, "visualization_msgs/MarkerArray", {"markers": markers}, t)
        markers = [marker(t, "plane_estimates", 0, SPHERE, action=DELETEALL)]
        for e in rec["estimates"]:
            if "world_position" in e:
                pt = np.array([*e["world_position"], 0.05])
                markers.append(marker(t, "plane_estimates", e["plane_id"], SPHERE,
                                      scale=(0.15, 0.15, 0.15),
                                      colour=plane_colour(e["plane_id"], 0.8),
                                      pose=np.block([[np.eye(3), pt[:, None]],
                                                     [np.zeros((1, 3)), np.ones((1, 1))]])))
        self._write(tp.plane_estimates, "visualization_msgs/MarkerArray",
                    {"markers": markers}, t)
        self._json(tp.estimates, rec, t)
        p = rec["person"]
        if p is not None:
            self._write(tp.person, "geometry_msgs/PointStamped",
                        {"header": header(t, WORLD), "point": xyz(p["position"])}, t)
            self._write(tp.person_velocity, "geometry_msgs/Vector3Stamped",
                        {"header": header(t, WORLD), "vector": xyz(p["velocity"])}, t)
            self._person_path.append(pose_stamped(t, WORLD, _point_pose(p["position"])))
            del self._person_path[:-self.options.path_max]
            self._write(tp.person_path, "nav_msgs/Path",
                        {"header": header(t, WORLD), "poses": self._person_path}, t)
        tr = rec["truth"]
        if tr is not None:
            self._true_path.append(pose_stamped(t, WORLD, _point_pose(tr["position"])))
            del self._true_path[:-self.options.path_max]
            self._write(tp.true_person_path, "nav_msgs/Path",
                        {"header": header(t, WORLD), "poses": self._true_path}, t)

    def _write_event(self, t: float, kind: str, message: str) -> None:
        if not math.isfinite(t):
            t = self._last_t
        level = {"error": 40, "interrupted": 30}.get(kind, 20)
        self._write(self.options.topics.events, "rcl_interfaces/Log",
                    {"stamp": ros_time(t), "level": level, "name": "pathfinder",
                     "msg": f"{kind}: {message}" if message else kind, "file": "",
                     "function": kind, "line": 0}, t)


def _point_pose(xy: Any) -> F64:
    T = np.eye(4)
    T[:2, 3] = np.asarray(xy, float)[:2]
    return T


# ============================================================================ reading
@dataclass(frozen=True)
class RecordedMessage:
    """One decoded message: topic, schema (``pkg/msg/Type``), log time (s) and the message
    (attribute access by ROS field names)."""

    topic: str
    schema: str
    t: float
    log_time_ns: int
    message: Any

    def json(self) -> Any:
        """The JSON object of a std_msgs/String channel."""
        return json.loads(self.message.data)


#: The 8 bytes every MCAP file starts (and a complete one ends) with.
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: A Footer record: opcode, length, summary start, summary offset start, summary CRC.
_FOOTER = struct.Struct("<BQQQI")


class _EndWatch:
    """A binary file's reads, noting whether one came back short: an error after that is the
    file ending inside a record (a truncation), any other one a corruption."""

    def __init__(self, f: Any) -> None:
        self._f = f
        self.hit_end = False

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n is not None and 0 <= n != len(data):
            self.hit_end = True
        return data


def _corrupt(path: Path, err: BaseException) -> MissionsError:
    return MissionsError(f"{path}: corrupt recording, not a truncated one ({err})")


def _check_magic(path: Path) -> None:
    """MissionsError unless ``path`` starts as an MCAP file does."""
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise MissionsError(f"{path}: not an MCAP recording (it does not start with the MCAP "
                            f"magic bytes; {path.stat().st_size} bytes)")


class RecordingReader:
    """An MCAP file opened for reading: a finished recording, or the ``.part`` of a killed
    run (then read linearly up to its last complete record).

    Every chunk's CRC is checked (at open unless ``verify=False``, and again as messages are
    read): a corrupted file is a MissionsError naming it, while a file that merely ends inside
    a record (a killed run's ``.part``) reads up to there."""

    def __init__(self, path: str | Path, verify: bool = True) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise MissionsError(f"{self.path}: no such recording")
        _check_magic(self.path)
        summary = self._read_summary()
        self.complete = summary is not None
        self._summary = summary
        self.metadata: dict[str, dict[str, str]] = {}
        self._counts: dict[str, tuple[str, int]] | None = None
        if self.complete:
            from mcap.reader import make_reader

            try:
                with open(self.path, "rb") as f:
                    for m in make_reader(f).iter_metadata():
                        self.metadata[m.name] = dict(m.metadata)
            except Exception as err:  # noqa: BLE001 - mcap raises several unrelated types
                raise _corrupt(self.path, err) from None
            if verify:
                self.verify()
        else:
            self._scan_partial()  # a full pass, checking every chunk

    def _read_summary(self) -> Any:
        """The summary section of a complete file (footer and magic at the end), None for a
        truncated one or one without a summary; a damaged summary is an error."""
        from mcap.opcode import Opcode
        from mcap.reader import make_reader

        size = self.path.stat().st_size
        if size < 2 * len(MCAP_MAGIC) + _FOOTER.size:
            return None
        with open(self.path, "rb") as f:
            f.seek(size - len(MCAP_MAGIC))
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return None  # no footer: a truncated file
            try:
                f.seek(size - len(MCAP_MAGIC) - _FOOTER.size)
                op, _, start, _, crc = _FOOTER.unpack(f.read(_FOOTER.size))
                if op != Opcode.FOOTER or start > size:
                    raise ValueError("no footer record before the closing magic bytes")
                if start and crc:
                    # the summary CRC covers the summary and the footer up to the CRC itself
                    f.seek(start)
                    got = zlib.crc32(f.read(size - len(MCAP_MAGIC) - 4 - start))
                    if got != crc:
                        raise ValueError(f"crc validation failed in the summary, expected: "
                                         f"{crc}, calculated: {got}")
                f.seek(0)
                return make_reader(f).get_summary()
            except Exception as err:  # noqa: BLE001 - mcap raises several unrelated types
                raise _corrupt(self.path, err) from None

    def verify(self) -> None:
        """Check every chunk's CRC by one pass through the file (MissionsError if one fails;
        a truncated file was checked when opened)."""
        from mcap.stream_reader import StreamReader

        if not self.complete:
            return
        with open(self.path, "rb") as f:
            try:
                for _ in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                    pass
            except Exception as err:  # noqa: BLE001 - mcap raises several unrelated types
                raise _corrupt(self.path, err) from None

    # ------------------------------------------------------------------ metadata
    @property
    def run(self) -> dict[str, Any]:
        """The ``pathfinder`` metadata, JSON fields parsed ({} if the file is not ours)."""
        m = self.metadata.get("pathfinder")
        if not m or m.get("format") != FORMAT:
            return {}
        out: dict[str, Any] = {}
        for k, v in m.items():
            if k in ("rig", "source", "options", "mission", "recording", "floor_plan",
                     "initial_pose"):
                out[k] = json.loads(v) if v else None
            elif k in ("clock_offset_s", "wall_start_unix"):
                out[k] = float(v)
            else:
                out[k] = v
        return out

    @property
    def rig(self) -> StereoRig | None:
        """The recorded cameras (None if the file is not ours)."""
        r = self.run.get("rig")
        return None if r is None else rig_from_dict(r)

    @property
    def summary(self) -> dict[str, Any] | None:
        """report.json as written at close (None for a truncated file or a foreign one)."""
        m = self.metadata.get("pathfinder.summary")
        return None if not m else json.loads(m["report"])

    def topics(self) -> dict[str, tuple[str, int]]:
        """Topic -> (schema name, message count)."""
        if self._counts is not None:
            return self._counts
        s = self._summary
        assert s is not None
        counts = s.statistics.channel_message_counts if s.statistics else {}
        out = {}
        for cid, ch in s.channels.items():
            schema = s.schemas.get(ch.schema_id)
            out[ch.topic] = (schema.name if schema else "", int(counts.get(cid, 0)))
        self._counts = out
        return out

    # ------------------------------------------------------------------ messages
    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
        """Decoded messages (of ``topics``, or all) in log-time order (file order for a
        truncated file, which our recorder writes in time order)."""
        from mcap.reader import NonSeekingReader, make_reader
        from mcap.stream_reader import CRCValidationError
        from mcap_ros2.decoder import DecoderFactory

        topics = None if topics is None else list(topics)
        with open(self.path, "rb") as f:
            watch = _EndWatch(f)
            if self.complete:
                it = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()]) \
                    .iter_decoded_messages(topics=topics, log_time_order=True)
            else:
                it = NonSeekingReader(watch, validate_crcs=True,
                                      decoder_factories=[DecoderFactory()]) \
                    .iter_decoded_messages(topics=topics, log_time_order=False)
            try:
                for schema, channel, message, decoded in it:
                    yield RecordedMessage(channel.topic, schema.name if schema else "",
                                          message.log_time / 1e9, message.log_time, decoded)
            except Exception as err:  # noqa: BLE001
                if isinstance(err, CRCValidationError):
                    raise _corrupt(self.path, err) from None
                if self.complete or not watch.hit_end:
                    # a message that does not decode (a foreign encoding, a broken record)
                    raise MissionsError(f"{self.path}: unreadable recording: {err}") from None
                # a truncated file ends inside a record: what came before stands

    def _scan_partial(self) -> None:
        """Metadata and counts of a truncated file, by one linear pass."""
        from mcap.records import Channel, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, int]] = {}
        counts: Counter[int] = Counter()
        with open(self.path, "rb") as f:
            watch = _EndWatch(f)
            try:
                for rec in StreamReader(watch, skip_magic=False, validate_crcs=True).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Channel):
                        channels[rec.id] = (rec.topic, rec.schema_id)
                    elif isinstance(rec, Message):
                        counts[rec.channel_id] += 1
                    elif isinstance(rec, Metadata):
                        self.metadata[rec.name] = dict(rec.metadata)
            except Exception as err:  # noqa: BLE001 - the truncation point, or a corruption
                if not watch.hit_end:
                    raise _corrupt(self.path, err) from None
                log.debug("%s: truncated after the last complete record (%s)", self.path, err)
        self._counts = {topic: (schemas.get(sid, ""), counts[cid])
                        for cid, (topic, sid) in channels.items()}


def recover_recording(part: str | Path, out: str | Path | None = None) -> Path:
    """Rewrite the ``.part`` of a killed run (or any truncated MCAP) into a complete file with
    every record that made it to the disk; returns the new path (default: without ``.part``)."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    part = Path(part)
    if not part.is_file():
        raise MissionsError(f"{part}: no such file")
    dst = Path(out) if out is not None else (
        part.with_name(part.name[:-5]) if part.name.endswith(".part") else
        part.with_name(part.stem + ".recovered.mcap"))
    tmp = dst.with_name(f".{dst.name}.tmp")
    _check_magic(part)
    n = 0
    try:
        with open(part, "rb") as f, open(tmp, "wb") as g:
            watch = _EndWatch(f)
            w = Writer(g)
            w.start(profile="ros2", library="pathfinder recover_recording")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            try:
                for rec in StreamReader(watch, skip_magic=False, validate_crcs=True).records:
                    if isinstance(rec, Schema):
                        schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, Channel):
                        channel_ids[rec.id] = w.register_channel(
                            rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                            rec.metadata)
                    elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                        w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data,
                                      rec.publish_time, rec.sequence)
                        n += 1
                    elif isinstance(rec, Metadata):
                        w.add_metadata(rec.name, rec.metadata)
            except Exception as err:  # noqa: BLE001 - the truncation: keep what came before
                if not watch.hit_end:  # a corruption: nothing to keep
                    raise _corrupt(part, err) from None
                log.debug("%s: truncated after %d messages (%s)", part, n, err)
            w.finish()
            g.flush()
            os.fsync(g.fileno())
        if n == 0:
            raise MissionsError(f"{part}: no complete message to recover")
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return dst
