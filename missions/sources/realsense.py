"""``RealSenseSource``: an Intel RealSense D435i-like camera (``pyrealsense2``, the
``[realsense]`` extra, imported only when a source is made) with its rectified infrared
stereo pair, colour, depth aligned to colour and IMU.

- Streams: infrared 1 and 2 (y8, the stereo pair: rectified by the device, one set of
  intrinsics, the baseline from their extrinsics), colour (rgb8), depth (z16, aligned to the
  colour camera by ``rs.align``, scaled to metres by the depth sensor's scale) and the
  motion streams (accel, gyro).
- The IR projector is off by default (``emitter = False``): its dot pattern would move across
  the relay walls and swamp the fraction-of-a-percent NLOS signal; depth then comes from the
  walls' own texture.
- The body (IMU) frame: the D435i reports accel and gyro in its IMU frame, whose axes are the
  camera's optical axes (x right, y down, z forward); the body frame is that frame turned
  to FLU (x forward, y left, z up), so ``body_from_camera = body_from_imu @ imu_from_camera``
  with the device's own extrinsics, and the IMU samples are rotated the same way.
- One IMU sample per gyro sample, with the accelerometer (a slower stream) linearly
  interpolated to its time -- realsense-ros's ``unite_imu_method: linear_interpolation``.
- Clock: the device's frame timestamps (ms, global time domain); the run clock's zero is the
  first frame. With a vehicle, ``clock_offset_s`` is the vehicle's time at that first frame
  (good to the frame's delivery latency, some milliseconds), so VIO sent back as external
  vision carries vehicle time.
- A thread (the librealsense callback) fills a ring of the last ``ring`` framesets; the loop
  skips frames when behind, as with any live camera.

Without pyrealsense2 a clear ``MissionsError`` says how to install it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import pydantic
from numpy.typing import NDArray

from missions.errors import MissionsError
from missions.sources.base import SourceInfo, SourceStep
from perception.camera import PinholeCamera, StereoRig
from perception.config import Options
from perception.geometry import BODY_FROM_OPTICAL_ROT, se3
from perception.types import ColorFrame, ImuSample, SensorPacket, StereoFrame

F64 = NDArray[np.float64]

#: body (FLU) from the RealSense IMU frame (optical axes: x right, y down, z forward).
BODY_FROM_IMU = se3(BODY_FROM_OPTICAL_ROT)


class RealSenseOptions(Options):
    """A RealSense camera (``--camera realsense``)."""

    #: Serial number of the device (None: the first one found).
    serial: str | None = None
    stereo_size: tuple[int, int] = (640, 480)
    color_size: tuple[int, int] = (640, 480)
    fps: int = pydantic.Field(30, ge=6, le=90)
    accel_hz: int = pydantic.Field(250, ge=60, le=400)
    gyro_hz: int = pydantic.Field(200, ge=200, le=400)
    depth: bool = True
    #: The IR dot projector (off: see the module docstring).
    emitter: bool = False
    ring: int = pydantic.Field(30, ge=2)


def import_pyrealsense2() -> Any:
    """The ``pyrealsense2`` module, or a MissionsError saying how to get it."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise MissionsError("--camera realsense needs the Intel RealSense SDK's Python "
                            "package: pip install -e '.[realsense]' (pyrealsense2)") from None
    return rs


def imu_to_body(v: Any) -> F64:
    """A vector of the RealSense IMU frame in the body (FLU) frame."""
    return BODY_FROM_OPTICAL_ROT @ np.asarray(v, float)


def unite_imu(accel: F64, gyro: F64) -> list[ImuSample]:
    """One sample per gyro row (t, x, y, z) inside the accel rows' time span, with the
    accelerometer linearly interpolated to it; both in the body frame."""
    a, g = np.asarray(accel, float).reshape(-1, 4), np.asarray(gyro, float).reshape(-1, 4)
    if len(a) < 2 or not len(g):
        return []
    g = g[(g[:, 0] >= a[0, 0]) & (g[:, 0] <= a[-1, 0])]
    acc = np.column_stack([np.interp(g[:, 0], a[:, 0], a[:, k]) for k in (1, 2, 3)])
    return [ImuSample(float(t), imu_to_body(ac), imu_to_body(gy))
            for t, ac, gy in zip(g[:, 0], acc, g[:, 1:])]


def camera_from_intrinsics(intr: Any) -> PinholeCamera:
    """A pinhole camera of ``rs.intrinsics`` (the rectified IR pair and the colour camera
    are undistorted enough at the pipeline's resolutions: the D435i reports Brown-Conrady
    coefficients near zero for them)."""
    return PinholeCamera(int(intr.width), int(intr.height), float(intr.fx), float(intr.fy),
                         float(intr.ppx), float(intr.ppy))


def extrinsics_matrix(ext: Any) -> F64:
    """``to_from_from`` 4x4 of ``rs.extrinsics`` (rotation column-major, translation m)."""
    R = np.asarray(ext.rotation, float).reshape(3, 3).T
    return se3(R, np.asarray(ext.translation, float))


def make_rig(ir: PinholeCamera, color: PinholeCamera, baseline_m: float,
             imu_from_ir1: F64, imu_from_color: F64) -> StereoRig:
    """The rig on the body (IMU, FLU) frame from the device's calibration."""
    if not baseline_m > 0:
        raise MissionsError(f"RealSense: the IR pair's baseline must be positive, got "
                            f"{baseline_m}")
    return StereoRig(ir, float(baseline_m), BODY_FROM_IMU @ np.asarray(imu_from_ir1, float),
                     color, BODY_FROM_IMU @ np.asarray(imu_from_color, float))


class RealSenseSource:
    """Camera steps of a RealSense (see the module docstring); a ``SensorSource``."""

    def __init__(self, options: RealSenseOptions | None = None, vehicle: Any = None) -> None:
        self.rs = rs = import_pyrealsense2()
        self.options = o = options or RealSenseOptions()
        self.vehicle = vehicle
        cfg = self._profile_config()
        self._pipe = rs.pipeline()
        try:
            self._profile = cfg.resolve(rs.pipeline_wrapper(self._pipe))
        except RuntimeError as err:
            raise MissionsError(f"RealSense: no device offers these streams ({err})") from None
        prof = self._profile
        ir1 = prof.get_stream(rs.stream.infrared, 1).as_video_stream_profile()
        ir2 = prof.get_stream(rs.stream.infrared, 2).as_video_stream_profile()
        col = prof.get_stream(rs.stream.color).as_video_stream_profile()
        acc = prof.get_stream(rs.stream.accel)
        baseline = abs(float(extrinsics_matrix(ir1.get_extrinsics_to(ir2))[0, 3]))
        self.rig = make_rig(camera_from_intrinsics(ir1.get_intrinsics()),
                            camera_from_intrinsics(col.get_intrinsics()), baseline,
                            extrinsics_matrix(ir1.get_extrinsics_to(acc)),
                            extrinsics_matrix(col.get_extrinsics_to(acc)))
        self.info = SourceInfo("realsense", float(o.fps), False, None)
        self.clock_offset_s = math.nan
        self._align = rs.align(rs.stream.color) if o.depth else None
        self._depth_scale = 0.001
        self._t0: float | None = None
        self._ring: deque[tuple[int, float, Any]] = deque(maxlen=o.ring)
        self._stamps: dict[int, float] = {}
        self._captured = -1
        self._accel: list[list[float]] = []
        self._gyro: list[list[float]] = []
        self._cond = threading.Condition()
        self._last_index: int | None = None
        self._started = False

    # ------------------------------------------------------------------ device thread
    def _on_frame(self, frame: Any) -> None:
        rs = self.rs
        try:
            t_dev = float(frame.get_timestamp()) / 1000.0
            with self._cond:
                if self._t0 is None:
                    self._t0 = t_dev
                    if self.vehicle is not None:
                        self.clock_offset_s = float(self.vehicle.vehicle_time)
                # on the nanosecond grid of a recording's stamps (a replay: the same times)
                t = round((t_dev - self._t0) * 1e9) / 1e9
            if frame.is_motion_frame():
                d = frame.as_motion_frame().get_motion_data()
                row = [t, float(d.x), float(d.y), float(d.z)]
                kind = frame.get_profile().stream_type()
                with self._cond:
                    (self._accel if kind == rs.stream.accel else self._gyro).append(row)
                    self._cond.notify_all()
                return
            if frame.is_frameset():
                fs = frame.as_frameset()
                if self._align is not None:
                    fs = self._align.process(fs)
                left = np.asanyarray(fs.get_infrared_frame(1).get_data()).copy()
                right = np.asanyarray(fs.get_infrared_frame(2).get_data()).copy()
                color = np.asanyarray(fs.get_color_frame().get_data()).copy()
                depth = None
                if self._align is not None:
                    raw = np.asanyarray(fs.get_depth_frame().get_data())
                    depth = raw.astype(np.float32) * np.float32(self._depth_scale)
                    depth[raw == 0] = np.nan  # no depth measured there
                with self._cond:
                    self._captured += 1
                    self._stamps[self._captured] = t
                    self._ring.append((self._captured, t, (left, right, color, depth)))
                    self._cond.notify_all()
        except Exception:
            logging.getLogger(__name__).exception("RealSense: a frame could not be read")

    # ------------------------------------------------------------------ protocol
    def start(self) -> None:
        """Start streaming (IR projector as configured); the first frame is the run's zero."""
        if self._started:
            return
        rs = self.rs
        profile = self._pipe.start(self._profile_config(), self._on_frame)
        depth_sensor = profile.get_device().first_depth_sensor()
        self._depth_scale = float(depth_sensor.get_depth_scale())
        if depth_sensor.supports(rs.option.emitter_enabled):
            depth_sensor.set_option(rs.option.emitter_enabled, 1.0 if self.options.emitter
                                    else 0.0)
        if self.vehicle is None:
            self.clock_offset_s = 0.0
        self._started = True

    def _profile_config(self) -> Any:
        rs, o = self.rs, self.options
        cfg = rs.config()  # a config serves one resolve/start: make one each time
        if o.serial:
            cfg.enable_device(o.serial)
        w, h = o.stereo_size
        cfg.enable_stream(rs.stream.infrared, 1, w, h, rs.format.y8, o.fps)
        cfg.enable_stream(rs.stream.infrared, 2, w, h, rs.format.y8, o.fps)
        cfg.enable_stream(rs.stream.color, *o.color_size, rs.format.rgb8, o.fps)
        if o.depth:
            cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, o.fps)
        cfg.enable_stream(rs.stream.accel, rs.format.motion_xyz32f, o.accel_hz)
        cfg.enable_stream(rs.stream.gyro, rs.format.motion_xyz32f, o.gyro_hz)
        return cfg

    def time_of(self, index: int) -> float:
        """Run-clock time of step ``index`` (its frame's stamp; estimated ahead)."""
        with self._cond:
            if index in self._stamps:
                return self._stamps[index]
            last = self._captured
            t_last = self._stamps.get(last, 0.0)
        return t_last + (index - last) / self.info.rate_hz

    def latest_index(self) -> int:
        """The newest frameset whose IMU has caught up with it."""
        with self._cond:
            k = self._captured
            t_imu = min(self._accel[-1][0] if self._accel else -math.inf,
                        self._gyro[-1][0] if self._gyro else -math.inf)
            while k >= 0 and self._stamps.get(k, math.inf) > t_imu:
                k -= 1
            return k

    def read(self, index: int, full: bool = True, timeout_s: float = 10.0) -> SourceStep:
        """Frameset ``index`` with the united IMU samples since the last one read."""
        if not self._started:
            raise MissionsError("RealSense source: read before start()")
        index = int(index)
        if self._last_index is not None and index <= self._last_index:
            raise MissionsError(f"RealSense source: step {index} was asked after step "
                                f"{self._last_index}: steps are read in increasing order")
        deadline = time.monotonic() + timeout_s
        while self.latest_index() < index:
            if time.monotonic() > deadline:
                raise MissionsError(f"RealSense: no frameset {index} within {timeout_s:g} s")
            with self._cond:
                self._cond.wait(0.02)
        with self._cond:
            item = next((x for x in self._ring if x[0] == index), None)
            if item is None:
                raise MissionsError(f"RealSense: frameset {index} is no longer kept (raise "
                                    f"the ring option, now {self.options.ring})")
            _, t, (left, right, color, depth) = item
            prev = t - 1.0 / self.info.rate_hz if self._last_index is None else \
                self._stamps[self._last_index]
            accel = np.array(self._accel, float).reshape(-1, 4)
            gyro = np.array(self._gyro, float).reshape(-1, 4)
            # keep what later steps need: the accel samples around prev for interpolation
            keep = max(0, int(np.searchsorted(accel[:, 0], t)) - 1)
            self._accel = self._accel[keep:]
            self._gyro = [g for g in self._gyro if g[0] > t]
        samples = tuple(s for s in unite_imu(accel, gyro[(gyro[:, 0] > prev)
                                                        & (gyro[:, 0] <= t)]))
        skipped = 0 if self._last_index is None else index - self._last_index - 1
        self._last_index = index
        stereo = StereoFrame(t, left, right)
        col = ColorFrame(t, color, depth) if full else None
        return SourceStep(index, SensorPacket(t, stereo, col, samples), None, skipped)

    def close(self) -> None:
        """Stop streaming (idempotent)."""
        if self._started:
            with contextlib.suppress(RuntimeError):  # already stopped by the device
                self._pipe.stop()
            self._started = False

