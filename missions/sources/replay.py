"""``ReplaySource``: camera steps read back from a recording -- our MCAP files, any MCAP with
ROS 2 messages on the configured topics, or a ROS 1/2 bag (through ``rosbags``, the ``[ros]``
extra).

What a step is:

- in a PathFinder recording, the steps the live loop processed (``/pathfinder/steps``), each
  with what its packet held: the stereo pair, the colour frame (with depth, and the
  simulator's plane IDs/truth), and the IMU samples since the previous processed step; so
  the same pipeline on the replayed packets gives the live run's estimates (the images are
  lossless, IMU samples and time stamps exact to the nanosecond);
- in a foreign bag, every stereo pair (left image stamps); the colour frame and depth whose
  stamps are nearest within ``match_tolerance_s``, the IMU samples in (previous step, step].
  The cameras come from the bag's ``camera_info`` topics (rectified: ``P``; the right
  camera's ``P[3] = -fx * baseline``) and, for the mounting on the IMU body, from the options
  (default: forward-looking cameras at the body origin). Stamps are header stamps; the run
  clock starts at the first stereo pair.

Protocol details: a replay is never behind -- ``latest_index`` is the next unread step (so the
loop never skips one) and the last step once everything was read; ``exhausted`` says when.
Images are decoded only for the steps delivered; ``read(k, full=False)`` leaves the colour
frame out, as a live source does.

The reader looks ``lookahead_s`` past a step's time (in log time) before delivering it, so
messages logged a little after their stamps (a ROS bag's receive times) still reach their
step.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pydantic
from numpy.typing import NDArray

from missions.errors import MissionsError
from missions.recording import (
    RecordingReader,
    RecordingTopics,
    camera_from_info,
    decode_image,
    pose_from_msg,
)
from missions.sources.base import SourceInfo, SourceStep, SourceTruth
from perception.camera import StereoRig, forward_camera_extrinsics
from perception.config import Options
from perception.types import ColorFrame, ImuSample, PlaneTruth, SensorPacket, StereoFrame

F64 = NDArray[np.float64]


class ReplayOptions(Options):
    """How a recording or bag is read (``pathfinder replay --topics FILE``)."""

    topics: RecordingTopics = RecordingTopics()
    #: Largest stamp difference (s) between a stereo pair and the colour/depth frame it gets.
    match_tolerance_s: float = pydantic.Field(0.02, ge=0.0)
    #: Log-time seconds read past a step before it is delivered.
    lookahead_s: float = pydantic.Field(0.2, ge=0.0)
    #: Replay only steps from this run-clock time on, and for at most this long (s).
    start_s: float = pydantic.Field(0.0, ge=0.0)
    duration_s: float | None = pydantic.Field(None, gt=0.0)
    #: Foreign bags: cameras' mountings on the IMU body (4x4 body_from_camera; default a
    #: forward camera at the body origin) and the stereo baseline if camera_info lacks it.
    body_from_left: list[list[float]] | None = None
    body_from_color: list[list[float]] | None = None
    baseline_m: float | None = pydantic.Field(None, gt=0.0)
    #: Where the run clock's zero is: "auto" (0 for our recordings, else the first pair).
    time_origin: Literal["auto", "recording", "first"] = "auto"


@dataclass(frozen=True)
class BagMessage:
    """One message of any reader: topic, schema (``pkg/msg/Type``), log time (ns), message."""

    topic: str
    schema: str
    log_ns: int
    message: Any


# ============================================================================ readers
def is_ros_bag(path: Path) -> bool:
    """A ROS 1 ``.bag``, a rosbag2 directory or a ``.db3`` (read through rosbags)."""
    return path.is_dir() or path.suffix in (".bag", ".db3")


class _RosbagsReader:
    """ROS 1/2 bags through ``rosbags.highlevel.AnyReader`` (the ``[ros]`` extra)."""

    def __init__(self, path: Path) -> None:
        try:
            from rosbags.highlevel import AnyReader
        except ImportError:
            raise MissionsError(f"{path}: reading ROS bags needs the rosbags package: "
                                "pip install -e '.[ros]'") from None
        self.path = path
        self._cls = AnyReader
        try:
            with AnyReader([path]) as r:
                self._topics = {c.topic: c.msgtype for c in r.connections}
        except Exception as err:  # noqa: BLE001 - rosbags raises several unrelated types
            raise MissionsError(f"{path}: not a readable ROS bag: {err}") from None
        self.metadata: dict[str, dict[str, str]] = {}

    def topics(self) -> dict[str, str]:
        return dict(self._topics)

    def messages(self, topics: list[str]) -> Iterator[BagMessage]:
        with self._cls([self.path]) as r:
            conns = [c for c in r.connections if c.topic in topics]
            for c, ts, raw in r.messages(connections=conns):
                yield BagMessage(c.topic, c.msgtype, int(ts), r.deserialize(raw, c.msgtype))


class _McapReader:
    """MCAP files (finished or truncated) through mcap + mcap_ros2."""

    def __init__(self, path: Path) -> None:
        self.rec = RecordingReader(path)
        self.metadata = self.rec.metadata

    def topics(self) -> dict[str, str]:
        return {k: v[0] for k, v in self.rec.topics().items()}

    def messages(self, topics: list[str]) -> Iterator[BagMessage]:
        for m in self.rec.messages(topics):
            yield BagMessage(m.topic, m.schema, m.log_time_ns, m.message)


def open_reader(path: str | Path) -> Any:
    """A message reader for an MCAP file or a ROS bag (MissionsError if neither)."""
    p = Path(path)
    if not p.exists():
        raise MissionsError(f"{p}: no such recording or bag")
    if is_ros_bag(p):
        return _RosbagsReader(p)
    if p.suffix in (".mcap", ".part"):
        return _McapReader(p)
    raise MissionsError(f"{p}: unknown recording format (an .mcap file, a ROS 1 .bag, a "
                        "rosbag2 directory or .db3)")


def _field(msg: Any, *names: str) -> Any:
    """The first of ``names`` the message has (ROS 1 CameraInfo says K/P, ROS 2 k/p)."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise MissionsError(f"message {type(msg).__name__} has none of the fields {names}")


def _stamp_ns(msg: Any) -> int:
    """A header stamp in integer ns (epoch stamps as float seconds lose 0.2 us)."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


# ============================================================================ the source
@dataclass
class _Buffers:
    """Messages read ahead, by kind: (stamp, schema, message), in arrival order."""

    left: list = field(default_factory=list)
    right: list = field(default_factory=list)
    color: list = field(default_factory=list)
    depth: list = field(default_factory=list)
    plane_ids: list = field(default_factory=list)
    planes: list = field(default_factory=list)
    imu: list = field(default_factory=list)
    true_pose: list = field(default_factory=list)
    true_person: list = field(default_factory=list)
    true_velocity: list = field(default_factory=list)
    vehicle: list = field(default_factory=list)
    vehicle_state: list = field(default_factory=list)


class ReplaySource:
    """Camera steps of a recording (see the module docstring); a ``SensorSource``."""

    def __init__(self, path: str | Path, options: ReplayOptions | None = None) -> None:
        self.path = Path(path)
        self.options = o = options or ReplayOptions()
        self.reader = open_reader(self.path)
        self.recorded = self.reader.rec.run if isinstance(self.reader, _McapReader) else {}
        t = o.topics
        have = self.reader.topics()
        if not have:
            raise MissionsError(f"{self.path}: the file holds no messages (an empty recording, "
                                "or one truncated before its first message)")
        self._resolved = {name: self._resolve(getattr(t, name), have) for name in (
            "stereo_left", "stereo_right", "color", "depth", "plane_ids")}
        for name in ("stereo_left_info", "stereo_right_info", "color_info", "imu",
                     "planes_truth", "steps", "true_pose", "true_person",
                     "true_person_velocity", "vehicle_pose", "vehicle_state", "tf_static"):
            topic = getattr(t, name)
            self._resolved[name] = topic if topic in have else None
        if self._resolved["stereo_left"] is None or self._resolved["stereo_right"] is None:
            raise MissionsError(
                f"{self.path}: no stereo pair on {t.stereo_left}[/compressed] and "
                f"{t.stereo_right}[/compressed]; topics in the file: {', '.join(sorted(have))}"
                " (set the topic names with --topics FILE or --topic KEY=NAME)")
        # a default topic may be absent (a bag without IMU, a run without truth), but one the
        # user named is meant to be read: missing, it is a typo, not an absence
        missing = [f"{name}={getattr(t, name)}" for name in sorted(t.model_fields_set)
                   if self._resolved.get(name, "") is None]
        if missing:
            raise MissionsError(
                f"{self.path}: topic {', '.join(missing)} (set with --topics or --topic) is "
                f"not in the file; topics in the file: {', '.join(sorted(have))}")
        self._origin_ns = 0
        self._times, self._indices = self._index()
        if not self._times:
            raise MissionsError(f"{self.path}: no camera step to replay (after start_s / "
                                "duration_s)")
        self.rig = self._make_rig()
        dt = np.diff(self._times)
        rate = 1.0 / float(np.median(dt)) if len(dt) else 1.0
        src = self.recorded.get("source") or {}
        hs = src.get("hidden_space_xy")
        has_truth = self._resolved["true_person"] is not None
        self.info = SourceInfo("replay", round(rate, 6), has_truth,
                               None if hs is None else (np.array(hs[0], float),
                                                        np.array(hs[1], float)))
        self.clock_offset_s = float(self.recorded.get("clock_offset_s", 0.0)) \
            if self.recorded else 0.0
        self._it: Iterator[BagMessage] | None = None
        self._buf = _Buffers()
        self._ended = False
        self._last_index: int | None = None
        self._last_log_t = -math.inf
        self._log_offset_ns: int | None = None
        self._started = False

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _resolve(base: str, have: dict[str, str]) -> str | None:
        for topic in (base + "/compressed", base):
            if topic in have:
                return topic
        return None

    def _index(self) -> tuple[list[float], list[int]]:
        """Run-clock times and recorded indices of the steps to replay."""
        o = self.options
        steps_topic = self._resolved["steps"]
        times: list[float] = []
        stamps: list[int] = []
        indices: list[int] = []
        origin_known = bool(self.recorded) and o.time_origin != "first"
        if steps_topic is not None and self.recorded:
            for m in self.reader.messages([steps_topic]):
                d = json.loads(m.message.data)
                times.append(float(d["t"]))
                indices.append(int(d["index"]))
        else:
            for m in self.reader.messages([self._resolved["stereo_left"]]):
                stamps.append(_stamp_ns(m.message))
            stamps = sorted(set(stamps))
            if not origin_known and stamps:
                self._origin_ns = stamps[0]
            times = [(ns - self._origin_ns) / 1e9 for ns in stamps]
            indices = list(range(len(times)))
        keep = [(t, k) for t, k in zip(times, indices) if t >= o.start_s - 1e-9
                and (o.duration_s is None or t <= o.start_s + o.duration_s + 1e-9)]
        return [t for t, _ in keep], [k for _, k in keep]

    def _make_rig(self) -> StereoRig:
        rig = self.recorded.get("rig") if self.recorded else None
        if rig is not None:
            from missions.recording import rig_from_dict

            return rig_from_dict(rig)
        o = self.options
        infos = {}
        for name in ("stereo_left_info", "stereo_right_info", "color_info"):
            topic = self._resolved[name]
            if topic is None:
                continue
            for m in self.reader.messages([topic]):
                infos[name] = m.message
                break
        if "stereo_left_info" not in infos:
            raise MissionsError(f"{self.path}: no camera_info on {o.topics.stereo_left_info}:"
                                " the stereo intrinsics are unknown")
        left = _camera(infos["stereo_left_info"])
        baseline = o.baseline_m
        if baseline is None and "stereo_right_info" in infos:
            p = [float(x) for x in _field(infos["stereo_right_info"], "p", "P")]
            if p[0] > 0 and p[3] != 0:
                baseline = -p[3] / p[0]
        if baseline is None or not baseline > 0:
            raise MissionsError(f"{self.path}: the stereo baseline is unknown (no P[3] in "
                                f"{o.topics.stereo_right_info}); set baseline_m")
        color = _camera(infos["color_info"]) if "color_info" in infos else None
        bl = np.array(o.body_from_left, float) if o.body_from_left else \
            forward_camera_extrinsics()
        bc = np.array(o.body_from_color, float) if o.body_from_color else \
            forward_camera_extrinsics()
        if color is None and self._resolved["color"] is not None:
            # No colour intrinsics: only a colour image of the IR camera's size can be taken
            # as registered to the left IR camera (as the D4xx's RGB-on-IR1 mode is).
            first = next(iter(self.reader.messages([self._resolved["color"]])))
            shape = decode_image(first.schema, first.message).shape[:2]
            if shape != (left.height, left.width):
                raise MissionsError(f"{self.path}: no camera_info on {o.topics.color_info} "
                                    f"and the colour images ({shape[1]}x{shape[0]}) are not "
                                    f"the IR camera's size: the colour intrinsics are unknown "
                                    "(set --topic color_info=TOPIC)")
            color = left
            if not o.body_from_color:
                bc = bl.copy()
        for name, T in (("body_from_left", bl), ("body_from_color", bc)):
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise MissionsError(f"replay option {name} must be a finite 4x4 matrix")
        return StereoRig(left, float(baseline), bl, color, bc)

    # ------------------------------------------------------------------ protocol
    def start(self) -> None:
        """Open the message stream (the run clock is the recording's)."""
        if self._started:
            return
        topics = [v for k, v in self._resolved.items()
                  if v is not None and k not in ("steps", "stereo_left_info",
                                                 "stereo_right_info", "color_info",
                                                 "tf_static")]
        self._it = iter(self.reader.messages(topics))
        self._started = True

    def time_of(self, index: int) -> float:
        """Run-clock time of step ``index``."""
        if not 0 <= index < len(self._times):
            raise MissionsError(f"replay: step {index} is outside the recording's "
                                f"{len(self._times)} steps")
        return self._times[index]

    @property
    def steps(self) -> int:
        """Number of steps to replay."""
        return len(self._times)

    @property
    def recorded_indices(self) -> list[int]:
        """The live run's camera-step index of every replayed step."""
        return list(self._indices)

    @property
    def final_index(self) -> int:
        """The last step."""
        return len(self._times) - 1

    @property
    def exhausted(self) -> bool:
        """True once the last step was read."""
        return self._last_index is not None and self._last_index >= len(self._times) - 1

    def latest_index(self) -> int:
        """The next unread step (a replay is never behind); the last one at the end."""
        if not self._started:
            return -1
        nxt = 0 if self._last_index is None else self._last_index + 1
        return min(nxt, len(self._times) - 1)

    def read(self, index: int, full: bool = True, timeout_s: float = 10.0) -> SourceStep:
        """Step ``index`` with the IMU samples since the last step read."""
        if not self._started:
            raise MissionsError("replay source: read before start()")
        index = int(index)
        if self._last_index is not None and index <= self._last_index:
            raise MissionsError(f"replay source: step {index} was asked after step "
                                f"{self._last_index}: steps are read in increasing order")
        t = self.time_of(index)
        prev = t - 1.0 / self.info.rate_hz if self._last_index is None else \
            self.time_of(self._last_index)
        # skipped steps of the live run (the recorded indices' gap) and of this replay
        skipped = 0 if self._last_index is None else \
            self._indices[index] - self._indices[self._last_index] - 1
        self._fill(t + self.options.lookahead_s)
        packet, truth = self._assemble(t, prev, full)
        self._last_index = index
        return SourceStep(self._indices[index], packet, truth, skipped)

    def close(self) -> None:
        """Drop the stream (idempotent)."""
        if self._it is not None and hasattr(self._it, "close"):
            self._it.close()
        self._it = None

    # ------------------------------------------------------------------ internals
    def _fill(self, until: float) -> None:
        """Read messages until the log time passes ``until`` (run clock) or the end."""
        if self._it is None:
            return
        r = self._resolved
        kinds = {r["stereo_left"]: "left", r["stereo_right"]: "right", r["color"]: "color",
                 r["depth"]: "depth", r["plane_ids"]: "plane_ids", r["imu"]: "imu",
                 r["planes_truth"]: "planes", r["true_pose"]: "true_pose",
                 r["true_person"]: "true_person", r["true_person_velocity"]: "true_velocity",
                 r["vehicle_pose"]: "vehicle", r["vehicle_state"]: "vehicle_state"}
        kinds.pop(None, None)
        while not self._ended and self._last_log_t <= until:
            try:
                m = next(self._it)
            except StopIteration:
                self._ended = True
                break
            kind = kinds.get(m.topic)
            if kind is None:
                continue
            if kind in ("planes", "vehicle_state"):
                d = json.loads(m.message.data)
                stamp = float(d["t"])
            else:
                stamp = (_stamp_ns(m.message) - self._origin_ns) / 1e9
            if self._log_offset_ns is None:
                # log times of a foreign bag are receive times, maybe in another epoch
                self._log_offset_ns = m.log_ns - round(stamp * 1e9) - self._origin_ns \
                    if not self.recorded else 0
            self._last_log_t = (m.log_ns - self._origin_ns - self._log_offset_ns) / 1e9
            getattr(self._buf, kind).append((stamp, m.schema, m.message))

    @staticmethod
    def _nearest(items: list, t: float, tol: float) -> tuple | None:
        best = None
        for it in items:
            d = abs(it[0] - t)
            if d <= tol + 1e-9 and (best is None or d < abs(best[0] - t)):
                best = it
        return best

    def _assemble(self, t: float, prev: float, full: bool
                  ) -> tuple[SensorPacket, SourceTruth | None]:
        b, tol = self._buf, self.options.match_tolerance_s
        exact = 1e-6
        left = self._nearest(b.left, t, exact if self.recorded else tol)
        right = self._nearest(b.right, t, exact if self.recorded else tol)
        stereo = None
        if left is not None and right is not None:
            stereo = StereoFrame(t, _grey(decode_image(left[1], left[2])),
                                 _grey(decode_image(right[1], right[2])))
        color = None
        if full:
            c = self._nearest(b.color, t, exact if self.recorded else tol)
            if c is not None:
                color = self._color(c, t)
        imu = sorted((s for s in b.imu if prev + 1e-12 < s[0] <= t + 1e-12),
                     key=lambda s: s[0])
        samples = tuple(ImuSample(s, _vec(_field(m, "linear_acceleration")),
                                  _vec(_field(m, "angular_velocity"))) for s, _, m in imu)
        truth = None
        tp = self._nearest(b.true_pose, t, exact)
        pp = self._nearest(b.true_person, t, exact)
        if tp is not None or pp is not None:
            pv = self._nearest(b.true_velocity, t, exact)
            truth = SourceTruth(
                t, None if tp is None else pose_from_msg(tp[2].pose),
                None if pp is None else _vec(pp[2].point)[:2],
                None if pv is None else _vec(pv[2].vector)[:2])
        self._vehicle = self._vehicle_state(t)
        # drop what no later step needs (stamps up to t; the IMU after t stays)
        for name in ("left", "right", "color", "depth", "plane_ids", "planes", "true_pose",
                     "true_person", "true_velocity"):
            items = getattr(b, name)
            setattr(b, name, [x for x in items if x[0] > t + tol + 1e-9])
        b.imu = [s for s in b.imu if s[0] > t + 1e-12]
        return SensorPacket(t, stereo, color, samples), truth

    def _color(self, c: tuple, t: float) -> ColorFrame:
        b, tol = self._buf, self.options.match_tolerance_s
        exact = 1e-6 if self.recorded else tol
        image = decode_image(c[1], c[2])
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        depth = None
        d = self._nearest(b.depth, c[0], exact)
        if d is not None:
            depth = decode_image(d[1], d[2])
            if depth.dtype == np.uint16:  # 16UC1 depth is millimetres (REP 118)
                depth = depth.astype(np.float32) / 1000.0
            depth = depth.astype(np.float32, copy=False)
        plane_ids, planes = None, None
        pi = self._nearest(b.plane_ids, c[0], 1e-6)
        pt = self._nearest(b.planes, c[0], 1e-6)
        if pi is not None:
            plane_ids = decode_image(pi[1], pi[2]).astype(np.int32, copy=False)
            planes = {}
            if pt is not None:
                for p in json.loads(pt[2].data)["planes"]:
                    planes[int(p["plane_id"])] = PlaneTruth(
                        int(p["plane_id"]), np.array(p["normal"], float), float(p["offset"]),
                        np.array(p["world_from_plane"], float),
                        (float(p["size_m"][0]), float(p["size_m"][1])), bool(p["relay"]))
        return ColorFrame(t, image, depth, plane_ids, planes)

    def _vehicle_state(self, t: float) -> Any:
        """The recorded telemetry at or before ``t`` as a ``flight.vehicle.VehicleState``."""
        b = self._buf
        poses = [x for x in b.vehicle if x[0] <= t + 1e-9]
        if not poses:
            return getattr(self, "_vehicle", None)
        from flight.vehicle import Battery, FlightMode, VehicleState

        stamp, _, msg = poses[-1]
        states = [x for x in b.vehicle_state if x[0] <= t + 1e-9]
        d = states[-1][2] if states else None
        info: dict[str, Any] = {}
        if d is not None:
            info = json.loads(d.data)
        T = pose_from_msg(msg.pose)
        bat = info.get("battery")
        try:
            mode = FlightMode(info.get("mode", "unknown"))
        except ValueError:
            mode = FlightMode.UNKNOWN
        state = VehicleState(
            t=float(info.get("vehicle_t", stamp + self.clock_offset_s)), world_from_body=T,
            velocity=np.array(info.get("velocity") or [0.0, 0.0, 0.0], float),
            angular_velocity=np.zeros(3), q_world_flu=np.array([1.0, 0, 0, 0]),
            armed=bool(info.get("armed", False)), in_air=bool(info.get("in_air", False)),
            mode=mode, battery=None if not bat else Battery(
                float(bat["voltage_v"] if bat["voltage_v"] is not None else math.nan),
                float(bat["remaining"] if bat["remaining"] is not None else math.nan)),
            home=None)
        b.vehicle = [x for x in b.vehicle if x[0] >= stamp]
        b.vehicle_state = [x for x in b.vehicle_state if x[0] >= (states[-1][0] if states
                                                                   else -math.inf)]
        return state

    @property
    def vehicle_state(self) -> Any:
        """The recorded telemetry at the last step read (None if the file has none)."""
        return getattr(self, "_vehicle", None)

    @property
    def initial_pose(self) -> F64 | None:
        """A starting pose for VIO: the one the live run's VIO started at (a PathFinder
        recording stores it; not when replaying from ``start_s`` on), else the first recorded
        telemetry pose, else the first true pose, else None (VIO starts at the origin)."""
        rec = self.recorded.get("initial_pose")
        if rec is not None and self.options.start_s == 0.0:
            return np.array(rec, float)
        for name in ("vehicle_pose", "true_pose"):
            topic = self._resolved[name]
            if topic is None:
                continue
            for m in self.reader.messages([topic]):
                return pose_from_msg(m.message.pose)
        return None


def _camera(info: Any) -> Any:
    class _Info:  # CameraInfo of ROS 1 (K, P) or ROS 2 (k, p)
        width, height = info.width, info.height
        k = _field(info, "k", "K")
        p = _field(info, "p", "P")
    return camera_from_info(_Info)


def _vec(v: Any) -> F64:
    return np.array([float(v.x), float(v.y), float(v.z)])


def _grey(img: NDArray) -> NDArray[np.uint8]:
    if img.ndim == 3:
        import cv2

        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        raise MissionsError(f"stereo images must be 8-bit, got {img.dtype}")
    return img


# ============================================================================ loop adapters
class ReplayClock:
    """What ``missions.loop.ClosedLoop`` needs of a vehicle, for a replay: the clock is the
    recording's (vehicle time = run time of the last step read + the recorded offset),
    telemetry is the recorded one (or None), and nothing is sent anywhere."""

    def __init__(self, source: ReplaySource) -> None:
        self.source = source

    @property
    def vehicle_time(self) -> float:
        """The recorded vehicle clock at the last step read."""
        s = self.source
        k = s._last_index if s._last_index is not None else 0
        return s.time_of(k) + s.clock_offset_s

    def latest(self) -> Any:
        """The recorded telemetry at the last step read (None if the file has none)."""
        return self.source.vehicle_state

    def send_vision_odometry(self, *args: Any, **kwargs: Any) -> None:
        """A replay flies nothing: external vision goes nowhere."""


class ReplayPilot:
    """The pilot of a replay: flies nothing, done once every step was read."""

    name = "replay"
    mission = None

    def __init__(self, source: ReplaySource) -> None:
        self.source = source

    def start(self) -> None:
        """Nothing to start."""

    def update(self, t_vehicle: float, person: Any, state: Any) -> None:
        """Nothing to steer."""

    @property
    def done(self) -> bool:
        """True once the last step was read."""
        return self.source.exhausted

    def abort(self) -> None:
        """Nothing to land."""

    def summary(self) -> dict[str, Any]:
        """The replayed steps."""
        return {"steps": self.source.steps}
