"""Flight recordings: an MCAP file of ROS 2 messages read back with the mcap reader and the
mcap_ros2 decoder, with rosbags (its MCAP storage), after a kill -9 and after a writer failure."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from flight.vehicle import Battery, FlightMode, VehicleState
from missions.errors import MissionsError
from missions.recording import (
    _MSGS,
    MESSAGE_TYPES,
    McapRecorder,
    RecordingOptions,
    RecordingReader,
    decode_image,
    encode_imu,
    pose_from_msg,
    recover_recording,
    ros_type_name,
    schema_text,
)
from missions.recording_api import RecorderSet, RunInfo
from missions.sources.base import SourceInfo, SourceStep, SourceTruth
from perception.camera import PinholeCamera, StereoRig
from perception.config import load_config
from perception.errors import ConfigError
from perception.geometry import se3, yaw_pitch_roll_to_rot
from perception.pipeline import PipelineStep
from perception.planes.base import DetectedPlane
from perception.planes.frontend import PlanesResult, TrackedPlane
from perception.planes.rectify import WallGrid
from perception.types import (
    ColorFrame,
    ImuSample,
    PersonEstimate,
    PlaneEstimate,
    PlaneTruth,
    PoseEstimate,
    SensorPacket,
    StereoFrame,
)

RATE, IMU_RATE, EST_EVERY = 20.0, 200.0, 10
HIDDEN = (np.array([-0.5, 3.65]), np.array([3.5, 7.65]))
#: A wall along x at y = 3.5, facing -y (into the hall): u = +x, v = up, n = -y.
WALL = se3(np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]), [-1.0, 3.5, 0.0])


def rig() -> StereoRig:
    cam = PinholeCamera.from_fov(64, 48, 87.0, 58.0)
    return StereoRig(cam, 0.05, color=PinholeCamera.from_fov(32, 24, 69.0, 42.0))


def body_pose(t: float) -> np.ndarray:
    return se3(yaw_pitch_roll_to_rot(math.pi / 2 + 0.2 * t), [0.5 * t, 1.0, 1.5])


def synthetic_run(n: int = 30, seed: int = 0):
    """``n`` camera steps of a drone moving east with random images and a full estimation
    record every ``EST_EVERY`` steps: (steps, poses, vehicle states, estimation results)."""
    rng = np.random.default_rng(seed)
    rig()
    steps, poses, states, results = [], [], [], []
    for k in range(n):
        t = k / RATE
        imu = tuple(ImuSample(t - j / IMU_RATE, rng.normal(size=3) + [0, 0, 9.81],
                              rng.normal(size=3) * 0.1) for j in reversed(range(10)))
        stereo = StereoFrame(t, rng.integers(0, 256, (48, 64), np.uint8),
                             rng.integers(0, 256, (48, 64), np.uint8))
        color = None
        if k % EST_EVERY == 0:
            ids = np.full((24, 32), -1, np.int32)
            ids[:12] = 0
            color = ColorFrame(t, rng.integers(0, 256, (24, 32, 3), np.uint8),
                               rng.uniform(0.5, 4.0, (24, 32)).astype(np.float32), ids,
                               {0: PlaneTruth(0, np.array([0, -1.0, 0]), -3.5, WALL,
                                              (5.0, 3.0), True)})
        T = body_pose(t)
        person = np.array([1.0 + 0.1 * t, 5.0]), np.array([0.1, 0.0])
        steps.append(SourceStep(k, SensorPacket(t, stereo, color, imu),
                                SourceTruth(t, T, *person)))
        poses.append(PoseEstimate(t, T @ se3(None, [0.01, 0, 0]), np.array([0.5, 0, 0]),
                                  np.eye(6) * 1e-3, k > 2, "ok" if k > 2 else "init"))
        states.append(VehicleState(100.0 + t - 0.01, T, np.array([0.5, 0, 0]), np.zeros(3),
                                   np.array([1.0, 0, 0, 0]), True, True, FlightMode.MISSION,
                                   Battery(15.8, 0.8), None))
        if k % EST_EVERY == 0:
            det = DetectedPlane(ids == 0, np.array([0, -1.0, 0]), -3.5, 0.0, 384, 0, True,
                                "oracle", 0)
            tracked = TrackedPlane(0, det, "new", WALL, np.eye(3), WallGrid(10, 60, 5, 35, 0.1))
            est = PlaneEstimate(0, t, np.array([2.0 + 0.1 * t, -1.5]), np.array([0.1, 0.0]),
                                np.array([-2.0, -2.0]), np.array([-1.0, -1.0]), WALL, 384)
            fused = PersonEstimate(t, np.array([1.0 + 0.1 * t, 5.0]), np.array([0.1, 0.0]),
                                   np.eye(4) * 0.01, (0,)) if k else None
            results.append(PipelineStep(t, poses[-1], True, PlanesResult(t, (tracked,), ()),
                                        (), (est,) if k else (), fused,
                                        {"total": 0.01}, ()))
        else:
            results.append(PipelineStep(t, poses[-1]))
    return steps, poses, states, results


def record(out_dir: Path, options: RecordingOptions | None = None, n: int = 30,
           summary: dict | None = None, floor_plan: dict | None = None) -> tuple:
    """Write a synthetic run through the recorder as the loop calls it."""
    steps, poses, states, results = synthetic_run(n)
    rec = McapRecorder(out_dir, options, floor_plan)
    rec.start(RunInfo(rig(), SourceInfo("sim", RATE, True, HIDDEN), 100.0,
                      {"scenario": "synthetic", "pipeline": "pose_source = 'vio'"}))
    for step, pose, state, res in zip(steps, poses, states, results):
        rec.camera_step(step, pose, state)
        if res.estimation:
            rec.estimation_step(res.t, res, step.truth)
    rec.event(0.3, "armed", "")
    rec.event(math.nan, "landing", "the end")
    summary = summary if summary is not None else {"rmse_x_mm": 12.5, "planner": "fixed"}
    rec.close(summary)
    return rec, steps, poses, states, results, summary


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return record(tmp_path_factory.mktemp("rec"), floor_plan={"walls": [], "boxes": []})


def test_a_recording_reads_back_with_mcap_and_mcap_ros2(recorded):
    rec, steps, _poses, _states, _results, summary = recorded
    assert rec.path.is_file() and not rec.part_path.exists()
    r = RecordingReader(rec.path)
    assert r.complete
    from mcap.reader import make_reader

    with open(rec.path, "rb") as f:  # a valid MCAP: ros2 profile, every chunk's CRC right
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == "ros2"
        assert sum(1 for _ in reader.iter_messages()) == sum(v[1] for v in r.topics().values())
    topics = r.topics()
    n, n_color, n_est = len(steps), sum(s.packet.color is not None for s in steps), 3
    expect = {
        "/camera/infra1/image_rect_raw/compressed": ("sensor_msgs/msg/CompressedImage", n),
        "/camera/infra2/image_rect_raw/compressed": ("sensor_msgs/msg/CompressedImage", n),
        "/camera/infra1/camera_info": ("sensor_msgs/msg/CameraInfo", n),
        "/camera/color/image_raw/compressed": ("sensor_msgs/msg/CompressedImage", n_color),
        "/camera/aligned_depth_to_color/image_raw": ("sensor_msgs/msg/Image", n_color),
        "/sim/plane_ids": ("sensor_msgs/msg/Image", n_color),
        "/camera/imu": ("sensor_msgs/msg/Imu", 10 * n),
        "/tf": ("tf2_msgs/msg/TFMessage", n), "/tf_static": ("tf2_msgs/msg/TFMessage", 1),
        "/pathfinder/vio/pose": ("geometry_msgs/msg/PoseStamped", n),
        "/pathfinder/truth/pose": ("geometry_msgs/msg/PoseStamped", n),
        "/pathfinder/vehicle/pose": ("geometry_msgs/msg/PoseStamped", n),
        "/pathfinder/truth/person": ("geometry_msgs/msg/PointStamped", n),
        "/pathfinder/planes/walls": ("visualization_msgs/msg/MarkerArray", n_est),
        "/pathfinder/nlos/plane_estimates": ("visualization_msgs/msg/MarkerArray", n_est),
        "/pathfinder/nlos/estimates": ("std_msgs/msg/String", n_est),
        "/pathfinder/nlos/person": ("geometry_msgs/msg/PointStamped", n_est - 1),
        "/pathfinder/nlos/person_path": ("nav_msgs/msg/Path", n_est - 1),
        "/pathfinder/truth/person_path": ("nav_msgs/msg/Path", n_est),
        "/pathfinder/events": ("rcl_interfaces/msg/Log", 2),
    }
    for topic, want in expect.items():
        assert topics[topic] == want, topic
    # the run's configuration as metadata; the summary written at close
    run = r.run
    assert run["clock"] == "run" and run["clock_offset_s"] == 100.0
    assert run["options"]["scenario"] == "synthetic"
    assert run["source"]["hidden_space_xy"] == [HIDDEN[0].tolist(), HIDDEN[1].tolist()]
    got, want = r.rig, rig()
    assert (got.left, got.color, got.baseline_m) == (want.left, want.color, want.baseline_m)
    assert np.array_equal(got.body_from_left, want.body_from_left)
    assert r.summary["rmse_x_mm"] == 12.5
    assert summary["recording"]["file"] == "flight.mcap"
    assert summary["recording"]["topics"]["/camera/imu"] == 10 * n


def test_time_stamps_are_the_run_clock_and_poses_decode(recorded):
    rec, steps, poses, states, *_ = recorded
    r = RecordingReader(rec.path)
    vio = list(r.messages(["/pathfinder/vio/pose"]))
    assert [m.log_time_ns for m in vio] == [round(p.t * 1e9) for p in poses]
    for m, p in zip(vio, poses):
        h = m.message.header
        assert h.frame_id == "world"
        assert h.stamp.sec * 1_000_000_000 + h.stamp.nanosec == m.log_time_ns
        assert np.allclose(pose_from_msg(m.message.pose), p.world_from_body, atol=1e-12)
    # telemetry is stamped on the run clock: vehicle time minus the clock offset
    veh = list(r.messages(["/pathfinder/vehicle/pose"]))
    assert [m.t for m in veh] == pytest.approx([max(0.0, s.t - 100.0) for s in states], abs=1e-9)
    imu = list(r.messages(["/camera/imu"]))
    samples = [s for st in steps for s in st.packet.imu]
    assert [m.log_time_ns for m in imu] == [round(s.t * 1e9) if s.t > 0 else 0
                                            for s in samples]
    m, s = imu[25], samples[25]
    acc = m.message.linear_acceleration
    assert [acc.x, acc.y, acc.z] == s.accel.tolist()  # exact float64
    assert m.message.header.frame_id == "body" and m.message.orientation_covariance[0] == -1
    # messages come in log-time order
    times = [x.log_time_ns for x in r.messages()]
    assert times == sorted(times)


def test_images_are_lossless_and_cameras_described(recorded):
    rec, steps, *_ = recorded
    r = RecordingReader(rec.path)
    left = list(r.messages(["/camera/infra1/image_rect_raw/compressed"]))
    assert left[7].message.format == "png"
    assert np.array_equal(decode_image(left[7].schema, left[7].message), steps[7].packet.stereo.left)
    color = list(r.messages(["/camera/color/image_raw/compressed"]))
    assert np.array_equal(decode_image(color[1].schema, color[1].message),
                          steps[10].packet.color.image)  # RGB back as RGB
    depth = next(iter(r.messages(["/camera/aligned_depth_to_color/image_raw"])))
    assert depth.message.encoding == "32FC1"
    assert np.array_equal(decode_image(depth.schema, depth.message), steps[0].packet.color.depth)
    ids = next(iter(r.messages(["/sim/plane_ids"])))
    assert np.array_equal(decode_image(ids.schema, ids.message), steps[0].packet.color.plane_ids)
    info = next(iter(r.messages(["/camera/infra2/camera_info"])))
    cam = rig().left
    assert list(info.message.k) == [cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1]
    assert info.message.p[3] == pytest.approx(-cam.fx * 0.05)  # the right camera's baseline
    tf = next(iter(r.messages(["/tf_static"]))).message.transforms
    assert [x.child_frame_id for x in tf] == ["camera_left_optical", "camera_right_optical",
                                              "camera_color_optical"]
    assert np.allclose(pose_from_msg(tf[1].transform), rig().body_from_right)


def test_estimates_are_markers_points_paths_and_json(recorded):
    rec, _steps, _poses, _states, results, _ = recorded
    r = RecordingReader(rec.path)
    est = [m.json() for m in r.messages(["/pathfinder/nlos/estimates"])]
    assert [e["t"] for e in est] == [0.0, 0.5, 1.0]
    e = est[1]
    assert e["person"]["planes_used"] == [0]
    # the per-plane estimate in the world: wall origin + u U + n N (N = -y)
    assert e["estimates"][0]["world_position"] == pytest.approx([-1.0 + 2.05, 3.5 + 1.5])
    assert e["walls"][0]["extent_m"] == pytest.approx([0.0, 5.0, 0.0, 3.0])
    markers = list(r.messages(["/pathfinder/nlos/plane_estimates"]))[1].message.markers
    assert markers[0].action == 3  # DELETEALL first: only this step's estimates show
    assert markers[1].pose.position.x == pytest.approx(1.05)
    walls = list(r.messages(["/pathfinder/planes/walls"]))[1].message.markers
    assert walls[1].type == 4 and len(walls[1].points) == 5  # a closed outline
    person = list(r.messages(["/pathfinder/nlos/person"]))
    assert person[1].message.point.x == pytest.approx(results[20].person.position[0])
    path = list(r.messages(["/pathfinder/nlos/person_path"]))[-1].message
    assert len(path.poses) == 2
    events = [m.message for m in r.messages(["/pathfinder/events"])]
    assert [x.msg for x in events] == ["armed", "landing: the end"]
    assert events[1].stamp.sec == 1  # an event without a clock takes the last time


def test_rosbags_reads_every_message(recorded):
    from rosbags.highlevel import AnyReader

    rec, _steps, poses, *_ = recorded
    counts = RecordingReader(rec.path).topics()
    seen: dict[str, int] = {}
    with AnyReader([rec.path]) as ar:
        for c, _ts, raw in ar.messages(connections=ar.connections):
            msg = ar.deserialize(raw, c.msgtype)
            seen[c.topic] = seen.get(c.topic, 0) + 1
            if c.topic == "/pathfinder/vio/pose" and seen[c.topic] == 5:
                p = msg.pose.position
                assert [p.x, p.y, p.z] == pytest.approx(poses[4].world_from_body[:3, 3])
    assert seen == {k: v[1] for k, v in counts.items()}


@pytest.mark.parametrize("short", list(_MSGS))
def test_message_definitions_are_ros2_humbles(short):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    name = ros_type_name(short)
    ours = get_typestore(Stores.EMPTY)
    ours.register(get_types_from_msg(schema_text(short), name))
    assert ours.hash_rihs01(name) == get_typestore(Stores.ROS2_HUMBLE).hash_rihs01(name)


def test_the_fast_imu_encoder_writes_ros2_cdr():
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    rng = np.random.default_rng(3)
    for t in (0.0, 1.25, 12345.000000001):
        a, g = rng.normal(size=3), rng.normal(size=3)
        ns = round(t * 1e9)
        msg = T["sensor_msgs/msg/Imu"](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
                sec=ns // 10**9, nanosec=ns % 10**9), frame_id="body"),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.array([-1.0] + [0.0] * 8),
            angular_velocity=T["geometry_msgs/msg/Vector3"](*g),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=T["geometry_msgs/msg/Vector3"](*a),
            linear_acceleration_covariance=np.zeros(9))
        assert encode_imu(t, a, g) == bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/Imu"))


def test_every_written_type_has_a_definition():
    assert set(MESSAGE_TYPES) <= set(_MSGS)
    with pytest.raises(KeyError, match="no message definition"):
        schema_text("std_msgs/Bool")


def test_decimation_and_image_formats(tmp_path):
    o = RecordingOptions(image_every=4, color_every=2, image_format="jpeg", depth=False,
                         sim_planes=False, imu=False)
    rec, steps, *_ = record(tmp_path / "a", o)
    topics = RecordingReader(rec.path).topics()
    assert topics["/camera/infra1/image_rect_raw/compressed"][1] == 8  # steps 0, 4, ..., 28
    assert topics["/camera/color/image_raw/compressed"][1] == 2  # colour frames 0 and 2
    assert "/camera/imu" not in topics and "/sim/plane_ids" not in topics
    m = next(iter(RecordingReader(rec.path).messages(["/camera/color/image_raw/compressed"])))
    assert m.message.format == "jpeg"
    rec, steps, *_ = record(tmp_path / "b", RecordingOptions(image_format="raw"))
    r = RecordingReader(rec.path)
    assert r.topics()["/camera/infra1/image_rect_raw"] == ("sensor_msgs/msg/Image", 30)
    m = next(iter(r.messages(["/camera/color/image_raw"])))
    assert m.message.encoding == "rgb8"
    assert np.array_equal(decode_image(m.schema, m.message), steps[0].packet.color.image)


def test_a_slow_writer_drops_images_not_poses(tmp_path, monkeypatch):
    # the writer stalls on its first camera step until the run closes (a disk that cannot
    # keep up, on any host): with a queue of 1 every later step's images are dropped
    gate = threading.Event()
    write_camera, close = McapRecorder._write_camera, McapRecorder.close

    def stalled(self, *args):
        gate.wait(30.0)
        return write_camera(self, *args)

    def opening(self, summary):
        gate.set()
        return close(self, summary)

    monkeypatch.setattr(McapRecorder, "_write_camera", stalled)
    monkeypatch.setattr(McapRecorder, "close", opening)
    rec, _steps, *_ = record(tmp_path, RecordingOptions(queue_max=1), n=60)
    topics = RecordingReader(rec.path).topics()
    images = topics.get("/camera/infra1/image_rect_raw/compressed", ("", 0))[1]
    assert rec.stats["images_dropped"] >= 57  # all but the first two or three
    assert images + rec.stats["images_dropped"] == 60
    assert topics["/pathfinder/vio/pose"][1] == 60 and topics["/camera/imu"][1] == 600


def test_a_writer_failure_is_reported_and_leaves_a_complete_file(tmp_path):
    steps, poses, _states, _ = synthetic_run(4)
    rec = McapRecorder(tmp_path)
    rec.start(RunInfo(rig(), SourceInfo("sim", RATE, True), 0.0))
    rec.camera_step(steps[0], poses[0], None)
    bad = steps[1].packet
    broken = SourceStep(1, SensorPacket(bad.t, StereoFrame(bad.t, np.zeros((4, 4, 7)),
                                                           bad.stereo.right), None, ()))
    rec.camera_step(broken, poses[1], None)  # an image no codec can write
    deadline = time.monotonic() + 10
    while rec._error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    with pytest.raises(MissionsError, match="the writer failed"):
        rec.camera_step(steps[2], poses[2], None)
    with pytest.raises(MissionsError, match="the writer failed"):
        rec.close({})
    r = RecordingReader(rec.path)
    assert r.complete and r.topics()["/pathfinder/vio/pose"][1] == 1


class Calls:
    """A recorder that logs its calls and can fail in one of them."""

    def __init__(self, log: list[str], name: str, fail_in: str | None = None) -> None:
        self.log, self.name, self.fail_in = log, name, fail_in

    def __getattr__(self, call: str):
        def f(*args):
            self.log.append(f"{self.name}.{call}")
            if call == self.fail_in:
                raise OSError(28, "No space left on device")
        return f


def test_a_recorder_that_cannot_start_stops_the_run_and_closes_the_started_ones(tmp_path):
    calls: list[str] = []
    rs = RecorderSet([Calls(calls, "a"), Calls(calls, "b", "start"), Calls(calls, "c")])
    with pytest.raises(MissionsError, match="the recorder Calls cannot start, so the run "
                                            "does not begin: .*No space left"):
        rs.start(None)
    assert calls == ["a.start", "b.start", "a.close"] and not rs.recorders
    # the flight recording into a file: the OSError names the path
    afile = tmp_path / "afile"
    afile.write_text("")
    rs = RecorderSet([McapRecorder(afile)])
    with pytest.raises(MissionsError, match=f"cannot start.*{afile}"):
        rs.start(RunInfo(rig(), SourceInfo("sim", RATE, True), 0.0))


def test_a_recorder_failing_in_flight_is_dropped_and_listed():
    calls: list[str] = []
    rs = RecorderSet([Calls(calls, "a", "event"), Calls(calls, "b")])
    rs.start(None)
    rs.event(1.0, "armed")
    rs.event(2.0, "landing")
    rs.close({})
    assert calls == ["a.start", "b.start", "a.event", "b.event", "b.event", "b.close"]
    assert [(type(r).__name__, str(e)) for r, e in rs.failed] == [
        ("Calls", "[Errno 28] No space left on device")]


KILLED = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_recording import synthetic_run, rig, RATE
    from missions.recording import McapRecorder, RecordingOptions
    from missions.recording_api import RecorderSet, RunInfo
    from missions.sources.base import SourceInfo
    steps, poses, states, results = synthetic_run(400)
    rec = McapRecorder({out!r}, RecordingOptions(flush_period_s=0.1))
    rec.start(RunInfo(rig(), SourceInfo("sim", RATE, True), 0.0))
    for k, (s, p) in enumerate(zip(steps, poses)):
        rec.camera_step(s, p, None)
        if k == 40:  # on the disk up to step 38 at least (the flush comes every 2 steps)
            while rec._last_flush < 38 / RATE:
                time.sleep(0.01)
            print("written", flush=True)
        time.sleep(0.002)
    time.sleep(60)
""")


def test_a_killed_recorder_leaves_a_readable_part_that_recovers(tmp_path):
    code = KILLED.format(tests=str(Path(__file__).parent), out=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
        proc.kill()  # SIGKILL: no close(), no summary, no rename
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    part = tmp_path / "flight.mcap.part"
    assert part.is_file() and not (tmp_path / "flight.mcap").exists()
    r = RecordingReader(part)
    assert not r.complete and r.run["format"] == "pathfinder-recording"
    n = r.topics()["/pathfinder/vio/pose"][1]
    assert n >= 38  # everything flushed up to step 40 (flush period 2 steps)
    times = [m.t for m in r.messages(["/pathfinder/vio/pose"])]
    assert times == pytest.approx([k / RATE for k in range(len(times))])
    fixed = recover_recording(part)
    assert fixed == tmp_path / "flight.mcap"
    r2 = RecordingReader(fixed)
    assert r2.complete and r2.topics()["/pathfinder/vio/pose"][1] == len(times)
    from rosbags.highlevel import AnyReader

    with AnyReader([fixed]) as ar:
        assert sum(1 for _ in ar.messages()) == sum(v[1] for v in r2.topics().values())


def test_options_errors_name_the_file_and_field(tmp_path):
    bad = tmp_path / "rec.toml"
    bad.write_text('image_every = 0\n[topics]\nimu = "camera imu"\n')
    with pytest.raises(ConfigError) as err:
        load_config(bad, RecordingOptions)
    assert "rec.toml: field 'image_every'" in str(err.value)
    assert "rec.toml: field 'topics.imu'" in str(err.value)
    with pytest.raises(MissionsError, match="no such recording"):
        RecordingReader(tmp_path / "missing.mcap")


def test_a_corrupted_recording_is_an_error_not_a_truncation(tmp_path):
    from mcap.reader import make_reader

    # uncompressed chunks: a flipped bit in an image reads back silently without the CRCs
    rec = record(tmp_path, RecordingOptions(compression="none", chunk_size=4096))[0]
    data = bytearray(rec.path.read_bytes())
    with open(rec.path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[2]
    at = data.index(b"IDAT", chunk.chunk_start_offset) + 20
    assert at < chunk.chunk_start_offset + chunk.chunk_length
    data[at] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data)
    with open(bad, "rb") as f:  # what the reader used to do: every message, no complaint
        assert sum(1 for _ in make_reader(f).iter_messages()) > 0
    with pytest.raises(MissionsError, match=r"bad.mcap: corrupt recording, not a truncated "
                                            r"one \(crc validation failed in Chunk"):
        RecordingReader(bad)
    # the same damage in a killed run's .part: not taken for its end
    part = tmp_path / "bad.mcap.part"
    part.write_bytes(data[:len(data) * 3 // 4])
    with pytest.raises(MissionsError, match="bad.mcap.part: corrupt recording"):
        RecordingReader(part)
    with pytest.raises(MissionsError, match="bad.mcap.part: corrupt recording"):
        recover_recording(part)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.mcap", "bad.mcap.part",
                                                          "flight.mcap"]  # nothing written
    # ... while the undamaged part reads and recovers up to where it ends
    part.write_bytes(rec.path.read_bytes()[:len(data) * 3 // 4])
    assert not RecordingReader(part).complete
    assert RecordingReader(recover_recording(part)).complete
    # a damaged summary (channels, chunk index) is caught by its CRC too
    data = bytearray(rec.path.read_bytes())
    footer = len(data) - 8 - 29
    summary_start = int.from_bytes(data[footer + 9:footer + 17], "little")
    data[summary_start + 12] ^= 0x01
    bad.write_bytes(data)
    with pytest.raises(MissionsError, match="bad.mcap: corrupt recording.*in the summary"):
        RecordingReader(bad)


@pytest.mark.parametrize("content", [b"", b"12345678", b"topics = 'not a recording'\n"],
                         ids=["empty", "8 bytes", "text"])
def test_a_file_that_is_not_mcap_says_so(tmp_path, content):
    path = tmp_path / "flight.mcap"
    path.write_bytes(content)
    with pytest.raises(MissionsError, match="flight.mcap: not an MCAP recording"):
        RecordingReader(path)
    with pytest.raises(MissionsError, match="flight.mcap: not an MCAP recording"):
        recover_recording(path)
