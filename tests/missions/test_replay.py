"""``pathfinder replay``: a recording of rendered camera steps replayed through the same
pipeline gives the live run's estimates; ROS 1/2 bags with other topic names read through
rosbags; a truncated recording still replays; mistakes are clear errors."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
import torch
from test_sources_sim import SMALL

from flight.vehicle import FlightMode, VehicleState
from missions.cli.main import main
from missions.errors import MissionsError
from missions.recording import McapRecorder, RecordingOptions, RecordingReader
from missions.recording_api import RunInfo
from missions.sources.base import SensorSource, SourceInfo, SourceStep, SourceTruth
from missions.sources.replay import ReplayOptions, ReplaySource
from perception.nlos.checkpoint import save_checkpoint
from perception.nlos.model import NlosPatchNet
from perception.nlos.normalise import Normalisation
from perception.nlos.options import preset
from perception.pipeline import PerceptionPipeline, PipelineOptions, echo_options
from sim.rig import SimRig
from sim.scenario import Scenario

FRAMES, DROPPED, OFFSET = 22, 5, 50.0
SCENARIO = {**SMALL,
            "trajectory": {"pattern": "sweep_x", "origin": [1.5, 0.5, 1.5], "sweep_m": 1.0,
                           "sweep_speed_mps": 0.5},
            "camera": {"color": {"width": 128, "height": 128},
                       "stereo": {"width": 320, "height": 240}}}


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A live run: rendered steps (one VIO-only frame dropped as the loop drops them, its
    IMU carried to the next step) through VIO -> planes -> NLOS -> fusion, recorded."""
    out = tmp_path_factory.mktemp("live")
    torch.manual_seed(0)
    tiny = preset("tiny")
    ckpt = save_checkpoint(out / "tiny.safetensors", NlosPatchNet(tiny.net).eval(),
                           {"options": tiny.model_dump(mode="json"),
                            "normalisation": Normalisation().to_dict()})
    rig = SimRig.from_scenario(Scenario.model_validate(SCENARIO))
    try:
        rendered = list(rig.run(FRAMES))
    finally:
        rig.close()
    popts = PipelineOptions.model_validate({"planes": {"detector": {"kind": "oracle"}}})
    pipe = PerceptionPipeline.from_checkpoint(rig.rig, str(ckpt), popts,
                                              initial_pose=rendered[0][1].world_from_body)
    rec = McapRecorder(out, RecordingOptions(flush_period_s=0.25))  # several chunks
    hs = rig.scene.hidden_space
    rec.start(RunInfo(rig.rig, SourceInfo("sim", 20.0, True, (hs.lo[:2], hs.hi[:2])), OFFSET,
                      {"pipeline": echo_options(popts), "checkpoint": str(ckpt),
                       "scenario": "small"}))
    steps, outs, states = [], [], []
    carry: tuple = ()
    for k, (p, tr) in enumerate(rendered):
        if k == DROPPED:
            carry = p.imu
            continue
        full = pipe.is_estimation_time(p.t)
        p = dataclasses.replace(p, imu=carry + p.imu, color=p.color if full else None)
        carry = ()
        step = SourceStep(k, p, SourceTruth(p.t, tr.world_from_body, tr.person_position,
                                            tr.person_velocity), int(k == DROPPED + 1))
        state = VehicleState(OFFSET + p.t, tr.world_from_body, np.zeros(3), np.zeros(3),
                             np.array([1.0, 0, 0, 0]), True, True, FlightMode.OFFBOARD, None,
                             None)
        out_k = pipe.step(p)
        rec.camera_step(step, out_k.pose, state)
        if out_k.estimation:
            rec.estimation_step(out_k.t, out_k, step.truth)
        steps.append(step)
        outs.append(out_k)
        states.append(state)
    rec.close({"planner": "fixed"})
    return rec.path, ckpt, steps, outs, states


def _rows(values):
    return np.array([[math.nan if v is None else v for v in row] for row in values], float)


def test_replay_reproduces_the_live_estimates(live, tmp_path, capsys):
    path, _ckpt, _steps, outs, states = live
    rc = main(["replay", str(path), "--out", str(tmp_path), "--json", "--record"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    report = json.loads((tmp_path / "report.json").read_text())
    assert printed["planner"] == "replay" and {"rmse_x_mm", "centre_rmse_x_mm"} <= set(printed)
    est = [o for o in outs if o.estimation]
    assert report["series"]["t"] == [o.t for o in est]
    want = _rows([[math.nan] * 4 if o.person is None else
                  [*o.person.position, *o.person.velocity] for o in est])
    assert any(o.person is not None for o in est)
    np.testing.assert_allclose(_rows(report["series"]["estimate"]), want, atol=1e-9)
    assert report["frames"] == len(outs) and report["frames_skipped"] == 1
    assert report["walls_used"] == sorted({p for o in est if o.person
                                           for p in o.person.planes_used})
    # the recorded telemetry is the vehicle the report shows
    np.testing.assert_allclose(_rows(report["series"]["vehicle"])[:, :3],
                               [s.position for s, o in zip(states, outs) if o.estimation])
    # the replay's own recording: every VIO pose as live
    again = [m.json()["pose"] for m in RecordingReader(tmp_path / "replay.mcap")
             .messages(["/pathfinder/steps"])]
    assert len(again) == len(outs)
    for p, o in zip(again, outs):
        if o.pose is None:
            assert p is None
            continue
        np.testing.assert_allclose(p["world_from_body"], o.pose.world_from_body, atol=1e-9)
        assert p["healthy"] == o.pose.healthy
    assert {"trajectory", "error", "floor_plan", "html"} <= set(report["outputs"])
    assert (tmp_path / "report.html").is_file()


def test_replayed_packets_are_the_recorded_ones(live):
    path, _, steps, outs, _ = live
    src = ReplaySource(path)
    assert isinstance(src, SensorSource)
    assert src.info.kind == "replay" and src.info.has_truth and src.info.rate_hz == 20.0
    assert np.allclose(src.info.hidden_centre_xy, [1.5, 5.65])
    assert src.clock_offset_s == OFFSET
    assert src.recorded_indices == [s.index for s in steps]
    assert src.latest_index() == -1
    src.start()
    try:
        for k, (want, out) in enumerate(zip(steps, outs)):
            assert src.latest_index() == k  # never behind: the next step is the newest
            full = want.packet.color is not None
            got = src.read(k, full=full)
            p, q = got.packet, want.packet
            assert got.index == want.index and got.skipped == want.skipped
            assert p.t == q.t
            assert np.array_equal(p.stereo.left, q.stereo.left)
            assert np.array_equal(p.stereo.right, q.stereo.right)
            assert [s.t for s in p.imu] == pytest.approx([s.t for s in q.imu], abs=1e-9)
            assert all(np.array_equal(a.accel, b.accel) and np.array_equal(a.gyro, b.gyro)
                       for a, b in zip(p.imu, q.imu))
            assert np.allclose(got.truth.world_from_body, want.truth.world_from_body,
                               atol=1e-12)
            assert np.allclose(got.truth.person_position, want.truth.person_position)
            if full:
                c, d = p.color, q.color
                assert np.array_equal(c.image, d.image) and np.array_equal(c.depth, d.depth)
                assert np.array_equal(c.plane_ids, d.plane_ids)
                assert sorted(c.planes) == sorted(d.planes)
                pid = next(iter(d.planes))
                assert np.array_equal(c.planes[pid].world_from_plane,
                                      d.planes[pid].world_from_plane)
            else:
                assert p.color is None
        assert src.exhausted and src.latest_index() == len(steps) - 1
        with pytest.raises(MissionsError, match="in increasing order"):
            src.read(3)
        with pytest.raises(MissionsError, match="outside the recording"):
            src.time_of(len(steps))
    finally:
        src.close()


def test_a_truncated_recording_still_replays(live, tmp_path):
    path = live[0]
    part = tmp_path / "flight.mcap.part"
    data = path.read_bytes()
    part.write_bytes(data[:len(data) // 2])  # what a killed run leaves
    src = ReplaySource(part)
    steps = live[2]
    assert 0 < src.steps < len(steps)
    src.start()
    try:
        # the steps that survived are the first ones recorded, whole
        for k in range(src.steps):
            got, want = src.read(k).packet, steps[k].packet
            assert got.t == want.t
            assert np.array_equal(got.stereo.left, want.stereo.left)
            assert np.array_equal(got.stereo.right, want.stereo.right)
            assert [s.t for s in got.imu] == pytest.approx([s.t for s in want.imu], abs=1e-9)
    finally:
        src.close()


# ============================================================================ foreign bags
T0, N, FX = 1_700_000_000 * 10**9, 8, 60.0  # stamps in ns


def _msg(ts, name, **kw):
    return ts.types[name](**kw)


def _header(ts, t, frame, ros1):
    stamp = _msg(ts, "builtin_interfaces/msg/Time", sec=t // 10**9, nanosec=t % 10**9)
    if ros1:
        return _msg(ts, "std_msgs/msg/Header", seq=0, stamp=stamp, frame_id=frame)
    return _msg(ts, "std_msgs/msg/Header", stamp=stamp, frame_id=frame)


def _image(ts, t, frame, img, enc, ros1):
    ch = 1 if img.ndim == 2 else img.shape[2]
    return _msg(ts, "sensor_msgs/msg/Image", header=_header(ts, t, frame, ros1),
                height=img.shape[0], width=img.shape[1], encoding=enc, is_bigendian=0,
                step=img.shape[1] * ch, data=np.ascontiguousarray(img).reshape(-1))


def _info(ts, t, frame, tx, ros1):
    k = np.array([FX, 0, 31.5, 0, FX, 23.5, 0, 0, 1.0])
    p = np.array([FX, 0, 31.5, tx, 0, FX, 23.5, 0, 0, 0, 1.0, 0])
    roi = _msg(ts, "sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0,
               width=0, do_rectify=False)
    mats = {"D": np.zeros(5), "K": k, "R": np.eye(3).reshape(-1), "P": p}
    if not ros1:
        mats = {key.lower(): v for key, v in mats.items()}
    return _msg(ts, "sensor_msgs/msg/CameraInfo", header=_header(ts, t, frame, ros1),
                height=48, width=64, distortion_model="plumb_bob", binning_x=0, binning_y=0,
                roi=roi, **mats)


def _imu(ts, t, ros1, k):
    v = _msg(ts, "geometry_msgs/msg/Vector3", x=0.01 * k, y=0.0, z=9.81)
    w = _msg(ts, "geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.1)
    q = _msg(ts, "geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)
    return _msg(ts, "sensor_msgs/msg/Imu", header=_header(ts, t, "imu", ros1), orientation=q,
                orientation_covariance=np.zeros(9), angular_velocity=w,
                angular_velocity_covariance=np.zeros(9), linear_acceleration=v,
                linear_acceleration_covariance=np.zeros(9))


def write_bag(path, ros1: bool):
    """A RealSense-like bag with other topic names: raw mono8 IR pair, a bgr8 colour camera
    5 ms after the pair, a 200 Hz IMU from 0.1 s before the first frame; log times 3 ms after
    the stamps. Returns the frames written."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(1)
    frames = []
    msgs = []
    for k in range(N):
        t = T0 + k * 50_000_000
        left, right = (rng.integers(0, 256, (48, 64), np.uint8) for _ in range(2))
        rgb = rng.integers(0, 256, (48, 64, 3), np.uint8)
        frames.append((left, right, rgb))
        msgs += [("/rs/ir1", t, _image(ts, t, "ir1", left, "mono8", ros1)),
                 ("/rs/ir2", t, _image(ts, t, "ir2", right, "mono8", ros1)),
                 ("/rs/ir1_info", t, _info(ts, t, "ir1", 0.0, ros1)),
                 ("/rs/ir2_info", t, _info(ts, t, "ir2", -FX * 0.05, ros1)),
                 ("/rs/rgb", t + 5_000_000, _image(ts, t + 5_000_000, "rgb", rgb[..., ::-1],
                                                   "bgr8", ros1))]
    for j in range(-20, N * 10):
        t = T0 + j * 5_000_000 + 1_000_000
        msgs.append(("/rs/imu", t, _imu(ts, t, ros1, j)))
    types = {"/rs/ir1": "sensor_msgs/msg/Image", "/rs/ir2": "sensor_msgs/msg/Image",
             "/rs/rgb": "sensor_msgs/msg/Image", "/rs/ir1_info": "sensor_msgs/msg/CameraInfo",
             "/rs/ir2_info": "sensor_msgs/msg/CameraInfo", "/rs/imu": "sensor_msgs/msg/Imu"}
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=8)
    with writer as w:
        conns = {topic: w.add_connection(topic, typ, typestore=ts) for topic, typ in
                 types.items()}
        for topic, t, m in sorted(msgs, key=lambda x: x[1]):
            data = ts.serialize_ros1(m, types[topic]) if ros1 else \
                ts.serialize_cdr(m, types[topic])
            w.write(conns[topic], t + 3_000_000, data)
    return frames


TOPICS = {"stereo_left": "/rs/ir1", "stereo_right": "/rs/ir2", "stereo_left_info": "/rs/ir1_info",
          "stereo_right_info": "/rs/ir2_info", "color": "/rs/rgb", "imu": "/rs/imu"}


@pytest.mark.parametrize("ros1", [False, True], ids=["rosbag2", "ros1"])
def test_a_foreign_bag_with_configured_topics(tmp_path, ros1):
    path = tmp_path / ("rs.bag" if ros1 else "rs")
    frames = write_bag(path, ros1)
    src = ReplaySource(path, ReplayOptions.model_validate({"topics": TOPICS}))
    assert src.steps == N and src.info.rate_hz == pytest.approx(20.0)
    assert [src.time_of(k) for k in range(N)] == pytest.approx([k * 0.05 for k in range(N)],
                                                                abs=1e-9)
    assert src.rig.baseline_m == pytest.approx(0.05) and src.rig.left.fx == FX
    assert src.rig.left.width == 64 and not src.info.has_truth
    # no colour camera_info: a colour image of the IR size is taken as registered to IR 1
    assert src.rig.color == src.rig.left
    assert np.array_equal(src.rig.body_from_color, src.rig.body_from_left)
    src.start()
    for k in range(N):
        got = src.read(k)
        left, right, rgb = frames[k]
        assert np.array_equal(got.packet.stereo.left, left)
        assert np.array_equal(got.packet.stereo.right, right)
        assert np.array_equal(got.packet.color.image, rgb)  # bgr8 back as RGB
        imu = got.packet.imu
        assert len(imu) == 10  # (previous step, step]: 10 samples at 200 Hz
        assert all(k * 0.05 - 0.05 < s.t <= k * 0.05 for s in imu)
        assert imu[-1].accel[2] == pytest.approx(9.81)
        assert got.truth is None
    src.close()


def test_replay_flags_and_topic_files(tmp_path, capsys):
    from missions.cli.replay import replay_options

    f = tmp_path / "topics.yaml"
    f.write_text("topics:\n  imu: /rs/imu\nmatch_tolerance_s: 0.01\n")
    ns = type("A", (), {"topics": str(f), "topic": ["stereo_left=/rs/ir1"], "start": 1.0,
                        "duration": None})()
    o = replay_options(ns)
    assert (o.topics.imu, o.topics.stereo_left, o.match_tolerance_s, o.start_s) == \
        ("/rs/imu", "/rs/ir1", 0.01, 1.0)
    assert o.topics.stereo_right == "/camera/infra2/image_rect_raw"
    f.write_text("topics:\n  imu: no slash\n")
    assert main(["replay", str(tmp_path), "--topics", str(f)]) == 2
    assert "topics.yaml: field 'topics.imu'" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "x.mcap"), "--topic", "camera=/x"]) == 2
    assert "--topic camera: unknown topic key" in capsys.readouterr().err


def test_replay_refuses_what_it_cannot_read(live, tmp_path, capsys):
    assert main(["replay", str(tmp_path / "none.mcap")]) == 2
    assert "no such recording or bag" in capsys.readouterr().err
    other = tmp_path / "notes.txt"
    other.write_text("hello")
    with pytest.raises(MissionsError, match="unknown recording format"):
        ReplaySource(other)
    with pytest.raises(MissionsError, match=r"no stereo pair on /x\[/compressed\].*topics in "
                                            r"the file: /camera/"):
        ReplaySource(live[0], ReplayOptions.model_validate({"topics": {"stereo_left": "/x"}}))
    broken = tmp_path / "broken.mcap"
    shutil.copy(live[0], broken)
    with pytest.raises(MissionsError, match="after start_s"):
        ReplaySource(broken, ReplayOptions(start_s=100.0))
    assert main(["replay", str(live[0]), "--checkpoint", str(tmp_path / "no.safetensors"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "no.safetensors: no such file" in capsys.readouterr().err


def test_replay_refuses_a_corrupted_file_or_one_that_is_not_mcap(live, tmp_path, capsys):
    out = tmp_path / "out"
    data = bytearray(live[0].read_bytes())
    data[300_000:320_000] = bytes(b ^ 0xFF for b in data[300_000:320_000])
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(data)
    assert main(["replay", str(bad), "--quiet", "--out", str(out)]) == 2
    assert "corrupt.mcap: corrupt recording, not a truncated one" in capsys.readouterr().err
    for name, content in (("text.mcap", b"hello\n"), ("empty.mcap", b""),
                          ("eight.mcap", b"12345678")):
        (tmp_path / name).write_bytes(content)
        assert main(["replay", str(tmp_path / name), "--out", str(out)]) == 2
        assert f"{name}: not an MCAP recording" in capsys.readouterr().err
    (tmp_path / "magic.mcap").write_bytes(b"\x89MCAP0\r\n")  # the start of a file, no more
    assert main(["replay", str(tmp_path / "magic.mcap"), "--out", str(out)]) == 2
    assert "magic.mcap: the file holds no messages" in capsys.readouterr().err
    assert not out.exists()


def test_replay_options_errors_name_the_file_or_the_option(live, tmp_path, capsys):
    out = tmp_path / "out"
    rec = str(live[0])
    cases = [(["--topics"], "topics.toml", 'topics = "x"\n',
              "topics.toml: field 'topics': must be a table of topic names"),
             (["--config"], "p.toml", "pipeline = 5\n",
              "p.toml: field 'pipeline': Input should be a valid dictionary"),
             (["--config"], "typo.toml", '[pipelin]\npose_source = "truth"\n',
              "typo.toml: field 'pipelin': Extra inputs are not permitted"),
             (["--config"], "fly.toml",
              '[pipeline]\npose_source = "truth"\n[source]\nrender_process = false\n',
              "fly.toml: field 'source': Extra inputs")]
    for flag, name, text, want in cases:
        (tmp_path / name).write_text(text)
        assert main(["replay", rec, *flag, str(tmp_path / name), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert want in err, err
    assert main(["replay", rec, "--start", "-5", "--out", str(out)]) == 2
    assert "--start -5: Input should be greater than or equal to 0" in capsys.readouterr().err
    assert main(["replay", rec, "--topic", "imu=camera", "--out", str(out)]) == 2
    assert "--topic imu=camera: Value error, a topic name starts with '/'" in \
        capsys.readouterr().err
    # a topic named by the user must be there (the defaults may be absent)
    assert main(["replay", rec, "--topic", "imu=/nonexistent", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "flight.mcap: topic imu=/nonexistent (set with --topics or --topic) is not in the " \
        "file; topics in the file: /camera/aligned_depth_to_color/image_raw," in err
    assert not out.exists()
    # --out a file: refused before any work (not a traceback once the replay is done)
    afile = tmp_path / "afile"
    afile.write_text("keep")
    for where in (afile, afile / "sub"):
        assert main(["replay", rec, "--quiet", "--out", str(where)]) == 2
        err = capsys.readouterr().err
        assert f"--out {where}: " in err and "not a directory" in err
    assert afile.read_text() == "keep"


def test_a_replay_whose_recorder_failed_does_not_exit_0(capsys, tmp_path, monkeypatch):
    # (what replay() returns when a recorder failed on the way: the loop dropped it)
    import missions.cli.replay as replay_cli

    summary = {"estimation_steps": 4, "duration_s": 2.0, "rmse_x_mm": 800.0,
               "centre_rmse_x_mm": 900.0,
               "recorders_failed": ["McapRecorder: [Errno 28] No space left on device"]}
    monkeypatch.setattr(replay_cli, "replay", lambda args, status=None: dict(summary))
    recording = tmp_path / "flight.mcap"
    recording.write_bytes(b"")
    assert main(["replay", str(recording), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    assert f"the outputs in {tmp_path / 'o'} are incomplete: McapRecorder: [Errno 28]" in \
        capsys.readouterr().err
