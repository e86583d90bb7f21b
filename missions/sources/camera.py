"""``CameraSource``: live frames through OpenCV -- a V4L2 device (index or ``/dev/videoN``) or a
video file -- with the IMU and the pose of a vehicle, or without either.

Layouts: ``mono`` (an ordinary colour camera: the colour frame only, no stereo pair) or
``side_by_side`` (a USB stereo camera delivering the rectified left and right images side by
side in one frame: the halves become the grey stereo pair, the left half is also the colour
frame). Intrinsics come from ``intrinsics`` (fx, fy, cx, cy of one image: a calibration) or
from the field of view (default: the D435i colour camera's 69 x 42 degrees).

Motion -- the documented degraded modes, since a plain camera has no IMU:

- with a vehicle (any ``flight.vehicle.Vehicle``): the run clock starts at the vehicle's time,
  the IMU is the vehicle's HIGHRES_IMU (samples since the previous step in each packet, as in
  simulation) and every step's ``truth.world_from_body`` is the pose the autopilot reports,
  interpolated to the frame time. With a side-by-side stereo camera VIO runs as usual; with a
  mono camera run the pipeline with ``pose_source = "truth"``: it then uses the vehicle's
  attitude and position (there is no stereo pair for VIO);
- without a vehicle: no IMU (packets carry none), the run clock is the wall clock from
  ``start()``, and ``truth.world_from_body`` is the fixed ``static_pose`` (a camera on a
  tripod): again ``pose_source = "truth"``.

The relay-wall detector needs depth: a side-by-side pair gives it through SGBM; a mono camera
gives none, and the front-end refuses its estimation steps (an ``InputError``), so
``pathfinder fly`` refuses a mono camera up front (use a stereo pair or RealSense).

Timing. A *video file* has step k at ``k / fps`` (the file's rate or the ``fps`` option) and is
read on demand: never behind (``latest_index`` is the next frame) unless ``realtime`` paces
it at the file's rate; with a vehicle, a step is complete once the vehicle's IMU and pose have
passed its time (as the simulator's source). A *device* is captured by a thread into a ring of
the last ``ring`` frames, each stamped on arrival (run clock; with a vehicle, the vehicle's
clock, to within a telemetry period); the loop skips frames when it falls behind, and a
frame older than the ring is an error.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import pydantic
from numpy.typing import NDArray

from missions.errors import MissionsError
from missions.sources.base import SourceInfo, SourceStep, SourceTruth
from perception.camera import PinholeCamera, StereoRig, forward_camera_extrinsics
from perception.config import Options
from perception.types import ColorFrame, ImuSample, SensorPacket, StereoFrame

F64 = NDArray[np.float64]


class CameraOptions(Options):
    """An OpenCV camera (``--camera DEVICE|FILE``)."""

    #: A V4L2 device index ("0") or path ("/dev/video0"), or a video file.
    device: str = "0"
    layout: Literal["mono", "side_by_side"] = "mono"
    #: Capture size (width, height) to ask a device for (a side-by-side frame: both halves).
    size: tuple[int, int] | None = None
    #: Frame rate: asked of a device; for a file, overrides its own (Hz).
    fps: float | None = pydantic.Field(None, gt=0.0, le=1000.0)
    #: Field of view of one image (degrees); ignored when ``intrinsics`` are given.
    hfov_deg: float = pydantic.Field(69.0, gt=1.0, lt=179.0)
    vfov_deg: float | None = pydantic.Field(None, gt=1.0, lt=179.0)
    #: fx, fy, cx, cy (px) of one (rectified) image, from a calibration.
    intrinsics: tuple[float, float, float, float] | None = None
    #: Stereo baseline of a side-by-side camera (m).
    baseline_m: float = pydantic.Field(0.05, gt=0.0)
    #: body_from_camera (4x4) of the (left) camera; default forward-looking at the body origin.
    body_from_camera: list[list[float]] | None = None
    #: world_from_body (4x4) of a camera without a vehicle; default the world origin.
    static_pose: list[list[float]] | None = None
    #: Video files: deliver frames at the file's rate (else as fast as they are asked for).
    realtime: bool = False
    #: Frames a device keeps for a consumer that is behind.
    ring: int = pydantic.Field(30, ge=2)

    @pydantic.field_validator("body_from_camera", "static_pose")
    @classmethod
    def _pose(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None:
            T = np.asarray(v, float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)) or \
                    not np.allclose(T[3], [0, 0, 0, 1]) or \
                    not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
                raise ValueError("must be a rigid 4x4 transform (rotation, translation, "
                                 "last row 0 0 0 1)")
        return v


def open_live_source(camera: str, vehicle: Any = None, options: CameraOptions | None = None,
                     realsense: Any = None) -> Any:
    """The source ``--camera`` names: ``realsense`` (a ``RealSenseSource`` with
    ``realsense`` options) or a V4L2 device / video file (a ``CameraSource``; ``options``
    give the rest, their ``device`` is replaced by ``camera``)."""
    if camera == "sim":
        raise MissionsError("--camera sim is the simulator's source (missions.sources.sim)")
    if camera == "realsense":
        from missions.sources.realsense import RealSenseSource

        return RealSenseSource(realsense, vehicle)
    o = (options or CameraOptions()).model_copy(update={"device": camera})
    return CameraSource(o, vehicle)


class VehicleFeed:
    """A vehicle's telemetry poses and IMU samples on the run clock, thread-safe: what a live
    camera borrows from the autopilot."""

    def __init__(self, vehicle: Any, max_poses: int = 4096) -> None:
        from sim.trajectory import InterpolatedPoseSource

        self.vehicle = vehicle
        self.clock_offset_s = math.nan
        self._poses = InterpolatedPoseSource(max_poses)
        self._imu: list[tuple[float, F64, F64]] = []
        self._lock = threading.Lock()
        self.cond = threading.Condition()
        self.last_pose_t = -math.inf
        self.last_imu_t = -math.inf
        self._subs: list[Any] = []

    def start(self) -> None:
        """Fix the run clock at the vehicle's time now and subscribe."""
        t = float(self.vehicle.vehicle_time)
        if not math.isfinite(t):
            raise MissionsError("camera source: the vehicle has not reported its time yet "
                                "(connect and wait_ready first)")
        self.clock_offset_s = t
        self._subs = [self.vehicle.subscribe(self._on_state),
                      self.vehicle.subscribe_imu(self._on_imu)]

    def now(self) -> float:
        """The vehicle's newest time on the run clock."""
        return float(self.vehicle.vehicle_time) - self.clock_offset_s

    def _on_state(self, s: Any) -> None:
        t = float(s.t) - self.clock_offset_s
        with self._lock:
            if t > self.last_pose_t:
                self._poses.append(t, np.asarray(s.world_from_body, float),
                                   np.asarray(s.velocity, float))
                self.last_pose_t = t
        with self.cond:
            self.cond.notify_all()

    def _on_imu(self, m: Any) -> None:
        # on the nanosecond grid of a recording's stamps, so a replay gives VIO the same times
        t = round((float(m.t) - self.clock_offset_s) * 1e9) / 1e9
        with self._lock:
            if t <= self.last_imu_t:
                return
            self._imu.append((t, np.asarray(m.accel, float), np.asarray(m.gyro, float)))
            self.last_imu_t = t
        with self.cond:
            self.cond.notify_all()

    def complete_until(self) -> float:
        """Run-clock time up to which both pose and IMU have arrived."""
        with self._lock:
            return min(self.last_pose_t, self.last_imu_t)

    def imu_between(self, t0: float, t1: float) -> tuple[ImuSample, ...]:
        """The samples in (t0, t1]; older ones are dropped."""
        with self._lock:
            keep = [s for s in self._imu if s[0] > t0]
            out = tuple(ImuSample(s[0], s[1], s[2]) for s in keep if s[0] <= t1 + 1e-9)
            self._imu = [s for s in keep if s[0] > t1 + 1e-9]
        return out

    def pose(self, t: float) -> F64 | None:
        """The reported pose interpolated to ``t`` (None before the first sample)."""
        with self._lock:
            if not len(self._poses):
                return None
            return self._poses.state(t).world_from_body

    def close(self) -> None:
        """Unsubscribe (idempotent)."""
        for s in self._subs:
            s.cancel()
        self._subs = []


def open_capture(device: str, options: CameraOptions) -> tuple[Any, bool]:
    """An opened ``cv2.VideoCapture`` and whether it is a file (MissionsError if it fails)."""
    is_file = Path(device).is_file() and not device.startswith("/dev/")
    if device.isdigit():
        cap = cv2.VideoCapture(int(device), cv2.CAP_V4L2)
    elif is_file:
        cap = cv2.VideoCapture(device)
    elif device.startswith("/dev/"):
        cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
    else:
        raise MissionsError(f"camera {device!r}: no such video file or device (a V4L2 index "
                            "like 0, a /dev/videoN path or a video file)")
    if not cap.isOpened():
        cap.release()
        raise MissionsError(f"camera {device!r}: OpenCV cannot open it"
                            + ("" if is_file else " (is the device connected and free?)"))
    if not is_file:
        if options.size is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, options.size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, options.size[1])
        if options.fps is not None:
            cap.set(cv2.CAP_PROP_FPS, options.fps)
    return cap, is_file


class CameraSource:
    """Camera steps from OpenCV (see the module docstring); a ``SensorSource``."""

    def __init__(self, options: CameraOptions | None = None, vehicle: Any = None) -> None:
        self.options = o = options or CameraOptions()
        self._cap, self.is_file = open_capture(o.device, o)
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise MissionsError(f"camera {o.device!r}: no frame could be read")
        fps = o.fps if (o.fps and self.is_file) else float(self._cap.get(cv2.CAP_PROP_FPS))
        if not (math.isfinite(fps) and fps > 0):
            fps = o.fps or 30.0
        self.fps = float(fps)
        self.frame_count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)) if self.is_file else -1
        h, w = first.shape[:2]
        if o.layout == "side_by_side" and w % 2:
            raise MissionsError(f"camera {o.device!r}: a side-by-side frame needs an even width,"
                                f" got {w}")
        self.rig = self._make_rig(w // 2 if o.layout == "side_by_side" else w, h)
        self.info = SourceInfo("camera", self.fps, False, None)
        self.feed = VehicleFeed(vehicle) if vehicle is not None else None
        self.clock_offset_s = math.nan
        self._pending = first  # frame 0, already read
        self._next_file_index = 0
        self._last_index: int | None = None
        self._started = False
        self._wall0 = math.nan
        self._ended = False
        # device capture
        self._ring: deque[tuple[int, float, NDArray]] = deque(maxlen=o.ring)
        self._stamps: dict[int, float] = {}
        self._captured = -1
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._capture_error: str | None = None

    def _make_rig(self, w: int, h: int) -> StereoRig:
        o = self.options
        if o.intrinsics is not None:
            fx, fy, cx, cy = o.intrinsics
            cam = PinholeCamera(w, h, fx, fy, cx, cy)
        else:
            cam = PinholeCamera.from_fov(w, h, o.hfov_deg, o.vfov_deg)
        mount = np.asarray(o.body_from_camera, float) if o.body_from_camera else \
            forward_camera_extrinsics()
        return StereoRig(cam, o.baseline_m, mount, cam, mount.copy())

    # ------------------------------------------------------------------ protocol
    def start(self) -> None:
        """Start the run clock (the vehicle's, or the wall clock) and the capture."""
        if self._started:
            return
        if self.feed is not None:
            self.feed.start()
            self.clock_offset_s = self.feed.clock_offset_s
        else:
            self.clock_offset_s = 0.0
        self._wall0 = time.monotonic()
        self._started = True
        if not self.is_file:
            self._store(self._pending)
            self._pending = None
            self._thread = threading.Thread(target=self._capture, name="camera-capture",
                                            daemon=True)
            self._thread.start()

    def _now(self) -> float:
        return self.feed.now() if self.feed is not None else time.monotonic() - self._wall0

    def time_of(self, index: int) -> float:
        """Run-clock time of step ``index``."""
        if self.is_file:
            return index / self.fps
        with self._cond:
            if index in self._stamps:
                return self._stamps[index]
            last = self._captured
            t_last = self._stamps.get(last, 0.0)
        return t_last + (index - last) / self.fps

    @property
    def final_index(self) -> int | None:
        """The last frame of a video file (None: a device, or a file of unknown length)."""
        return self.frame_count - 1 if self.is_file and self.frame_count > 0 else None

    @property
    def exhausted(self) -> bool:
        """True once a video file has no frame left."""
        return self._ended or (self.is_file and self.frame_count > 0 and
                               self._last_index is not None and
                               self._last_index >= self.frame_count - 1)

    def latest_index(self) -> int:
        """The newest complete step (files: see the module docstring)."""
        if not self._started:
            return -1
        if not self.is_file:
            with self._cond:
                return self._captured
        nxt = 0 if self._last_index is None else self._last_index + 1
        last = self.frame_count - 1 if self.frame_count > 0 else nxt
        if self.feed is not None:
            t = self.feed.complete_until()
            k = math.floor(t * self.fps + 1e-9) if math.isfinite(t) and t >= 0 else -1
            return min(k, last)
        if self.options.realtime:
            return min(math.floor((time.monotonic() - self._wall0) * self.fps + 1e-9), last)
        return min(nxt, last)

    def read(self, index: int, full: bool = True, timeout_s: float = 10.0) -> SourceStep:
        """Step ``index`` (waiting for it up to ``timeout_s``), with the IMU since the last."""
        if not self._started:
            raise MissionsError("camera source: read before start()")
        index = int(index)
        if self._last_index is not None and index <= self._last_index:
            raise MissionsError(f"camera source: step {index} was asked after step "
                                f"{self._last_index}: steps are read in increasing order")
        deadline = time.monotonic() + timeout_s
        on_demand = self.is_file and self.feed is None and not self.options.realtime
        while not on_demand and self.latest_index() < index:
            if self._ended or (self.is_file and 0 < self.frame_count <= index):
                raise MissionsError(f"camera {self.options.device!r}: the video ended before "
                                    f"frame {index}")
            if self._capture_error:
                raise MissionsError(f"camera {self.options.device!r}: {self._capture_error}")
            if time.monotonic() > deadline:
                raise MissionsError(f"camera {self.options.device!r}: no frame {index} within "
                                    f"{timeout_s:g} s")
            if self.feed is not None:
                with self.feed.cond:
                    self.feed.cond.wait(0.02)
            else:
                with self._cond:
                    self._cond.wait(0.01)
        frame, t = self._file_frame(index) if self.is_file else self._device_frame(index)
        prev = t - 1.0 / self.fps if self._last_index is None else \
            self.time_of(self._last_index)
        skipped = 0 if self._last_index is None else index - self._last_index - 1
        self._last_index = index
        imu: tuple[ImuSample, ...] = ()
        pose = np.asarray(self.options.static_pose, float) if self.options.static_pose \
            else np.eye(4)
        if self.feed is not None:
            imu = self.feed.imu_between(prev, t)
            reported = self.feed.pose(t)
            pose = reported if reported is not None else pose
        stereo, color = self._split(frame, t, full)
        return SourceStep(index, SensorPacket(t, stereo, color, imu),
                          SourceTruth(t, pose), skipped)

    def close(self) -> None:
        """Stop the capture and release the device (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        if self.feed is not None:
            self.feed.close()

    # ------------------------------------------------------------------ frames
    def _split(self, bgr: NDArray, t: float, full: bool
               ) -> tuple[StereoFrame | None, ColorFrame | None]:
        if bgr.ndim == 2:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
        if self.options.layout == "side_by_side":
            w = bgr.shape[1] // 2
            left, right = bgr[:, :w], bgr[:, w:]
            stereo = StereoFrame(t, cv2.cvtColor(left, cv2.COLOR_BGR2GRAY),
                                 cv2.cvtColor(right, cv2.COLOR_BGR2GRAY))
            color = ColorFrame(t, cv2.cvtColor(left, cv2.COLOR_BGR2RGB)) if full else None
            return stereo, color
        return None, ColorFrame(t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)) if full else None

    def _file_frame(self, index: int) -> tuple[NDArray, float]:
        """Frame ``index`` of the file: skipped frames are grabbed, not decoded."""
        frame = None
        while self._next_file_index <= index:
            if self._pending is not None:
                frame, self._pending = self._pending, None
            elif self._next_file_index < index:
                if not self._cap.grab():
                    frame = None
                    self._ended = True
                    break
            else:
                ok, frame = self._cap.read()
                if not ok:
                    frame = None
                    self._ended = True
                    break
            self._next_file_index += 1
        if frame is None or self._next_file_index != index + 1:
            self._ended = True
            raise MissionsError(f"camera {self.options.device!r}: the video ended before "
                                f"frame {index}")
        return frame, index / self.fps

    def _store(self, frame: NDArray) -> None:
        t = self._now()
        with self._cond:
            self._captured += 1
            self._stamps[self._captured] = t
            self._ring.append((self._captured, t, frame))
            self._cond.notify_all()

    def _capture(self) -> None:
        while not self._stop.is_set():
            ok, frame = self._cap.read()
            if not ok:
                self._capture_error = "the device stopped delivering frames"
                self._ended = True
                with self._cond:
                    self._cond.notify_all()
                return
            self._store(frame)

    def _device_frame(self, index: int) -> tuple[NDArray, float]:
        with self._cond:
            for k, t, frame in self._ring:
                if k == index:
                    return frame, t
            oldest = self._ring[0][0] if self._ring else -1
        raise MissionsError(f"camera {self.options.device!r}: frame {index} is no longer kept"
                            f" (the oldest is {oldest}; raise the ring option, now "
                            f"{self.options.ring})")
