"""``pathfinder fly``: refusals, pre-flight checks, a whole flight from the command line with
its recording and report, the same flight replayed, Ctrl-C on a real ``pathfinder fly``
process, a side-by-side stereo video as the camera, and the default mission in CI with the
shipped checkpoint."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from test_loop import MISSION
from test_sources_sim import SMALL

import missions.cli.fly as fly_cli
from flight.sitl import SitlOptions, SitlVehicle
from missions.cli.fly import DEFAULT_CHECKPOINT, JSON_KEYS
from missions.cli.main import main
from missions.recording import RecordingReader
from perception.nlos.checkpoint import save_checkpoint
from perception.nlos.model import NlosPatchNet
from perception.nlos.normalise import Normalisation
from perception.nlos.options import preset
from tests.flight.conftest import free_instance

ROOT = Path(__file__).resolve().parents[2]
#: A mission without a geofence (a real flight must have one).
NO_FENCE = MISSION.replace("[geofence]\nmax_altitude = 2.5\n", "").replace(
    "polygons = [{points = [[-1.5, -1.5], [4.5, -1.5], [4.5, 3.5], [-1.5, 3.5]]}]\n", "")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fly")
    scenario = d / "small.yaml"
    scenario.write_text(yaml.safe_dump(SMALL))
    mission = d / "short.toml"
    mission.write_text(MISSION)
    opts = preset("tiny")
    torch.manual_seed(0)
    ckpt = save_checkpoint(d / "tiny.safetensors", NlosPatchNet(opts.net).eval(), {
        "options": opts.model_dump(mode="json"), "normalisation": Normalisation().to_dict()})
    # short pre-flight waits (the SITL lacks EKF2's parameters: each costs the timeout)
    preflight = d / "fast_preflight.toml"
    preflight.write_text("[preflight]\nparam_timeout_s = 0.5\nrate_window_s = 0.5\n"
                         "health_timeout_s = 1.0\n")
    return {"scenario": str(scenario), "mission": str(mission), "checkpoint": str(ckpt),
            "preflight": str(preflight), "dir": d}


def flags(files, instance, out):
    """A short fixed-planner flight of the small scenario at 4x."""
    return ["--speed", "4", "--instance", str(instance), "--planner", "fixed",
            "--scenario", files["scenario"], "--mission", files["mission"],
            "--checkpoint", files["checkpoint"], "--stereo-size", "160x120", "--out", str(out)]


# ============================================================================ refusals
def test_a_vehicle_that_may_be_real_is_refused(capsys, files):
    rc = main(["fly", "--connect", "udpin://127.0.0.1:14599", "--checkpoint", files["checkpoint"]])
    assert rc == 2
    err = capsys.readouterr().err
    assert "refusing to fly the vehicle at udpin://127.0.0.1:14599" in err and "--real" in err
    assert "Traceback" not in err


def test_a_missing_checkpoint_is_named(capsys, tmp_path):
    assert main(["fly", "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert "none.safetensors: no such file" in capsys.readouterr().err


def test_a_mono_camera_and_the_active_planner_on_live_frames_are_refused(capsys, files,
                                                                         tmp_path):
    video = tmp_path / "mono.avi"
    assert main(["fly", "--camera", str(video), "--checkpoint", files["checkpoint"]]) == 2
    err = capsys.readouterr().err
    assert "a mono camera gives neither the stereo pair" in err and "side_by_side" in err
    assert main(["fly", "--camera", str(video), "--planner", "active"]) == 2
    assert "--planner active needs the simulator's forward model" in capsys.readouterr().err


def test_realsense_without_its_sdk_is_refused_before_anything_starts(capsys):
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("pyrealsense2 is installed here: the refusal cannot happen")
    t0 = time.monotonic()
    assert main(["fly", "--camera", "realsense"]) == 2
    assert "pyrealsense2" in capsys.readouterr().err
    assert time.monotonic() - t0 < 5.0  # no vehicle was started to find out


def test_an_output_that_is_a_file_is_refused_before_anything_starts(capsys, tmp_path,
                                                                    monkeypatch):
    import missions.loop

    def started(*args, **kwargs):
        raise AssertionError("started before --out was checked")

    monkeypatch.setattr(missions.loop.BuiltinSitl, "start", started)
    monkeypatch.setattr(fly_cli, "build_config", started)
    afile = tmp_path / "afile"
    afile.write_text("not a directory\n")
    for out, why in ((afile, "exists and is not a directory"),
                     (afile / "sub", f"cannot be created, {afile} is not a directory")):
        assert main(["fly", "--out", str(out), "--speed", "4", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"--out {out}: {why}" in err and "Traceback" not in err
    assert afile.read_text() == "not a directory\n"


def test_a_damaged_checkpoint_is_refused_before_the_vehicle_starts(capsys, tmp_path,
                                                                   monkeypatch):
    import missions.loop

    def started(*args, **kwargs):
        raise AssertionError("the vehicle started before the checkpoint was read")

    monkeypatch.setattr(missions.loop.BuiltinSitl, "start", started)
    bad = tmp_path / "bad.safetensors"
    data = bytearray(DEFAULT_CHECKPOINT.read_bytes())
    data[-1000:] = bytes(1000)  # weights zeroed at the end: the digest fails
    bad.write_bytes(bytes(data))
    assert main(["fly", "--checkpoint", str(bad), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 2
    assert f"{bad}: checksum mismatch: the weights are corrupted" in capsys.readouterr().err


def test_a_bad_sitl_option_is_one_line_naming_it(capsys, tmp_path):
    assert main(["fly", "--instance", "-1", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("pathfinder: error: built-in SITL: --instance: Input should be "
                       "greater than or equal to 0")
    assert not any("Traceback" in line or "pydantic" in line for line in err)


def test_a_flight_whose_recorder_failed_does_not_exit_0(capsys, tmp_path, monkeypatch):
    # (what fly() returns when a recorder failed in the air: the flight landed, the
    # RecorderSet dropped the recorder, and fly() lists it)
    summary = {"planner": "fixed", "duration_s": 12.0, "run": {"nlos_network": "loaded"},
               "recorders_failed": ["McapRecorder: [Errno 28] No space left on device"]}
    monkeypatch.setattr(fly_cli, "fly", lambda args, status=None: dict(summary))
    assert main(["fly", "--out", str(tmp_path), "--quiet"]) == 1
    captured = capsys.readouterr()
    assert f"its recording in {tmp_path} is incomplete: McapRecorder: [Errno 28]" in \
        captured.err
    assert "no report written" in captured.out and "report.html" not in captured.out
    assert main(["fly", "--out", str(tmp_path), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["recorders_failed"] == summary[
        "recorders_failed"]


def test_a_real_vehicle_failing_preflight_checks_is_not_flown(capsys, files):
    no_fence = files["dir"] / "no_fence.toml"
    no_fence.write_text(NO_FENCE)
    instance = free_instance()
    sitl = SitlVehicle(SitlOptions(speed=2.0, instance=instance)).start()
    try:
        common = ["fly", "--connect", f"udpin://127.0.0.1:{14540 + instance}", "--real",
                  "--scenario", files["scenario"], "--checkpoint", files["checkpoint"],
                  "--out", str(files["dir"] / "real"), "--config", files["preflight"]]
        # a mission without a geofence
        rc_fence = main([*common, "--mission", str(no_fence)])
        err_fence = capsys.readouterr().err
        # a low battery
        sitl.set_battery(0.12)
        rc_battery = main([*common, "--mission", files["mission"]])
        err_battery = capsys.readouterr().err
        armed = sitl.armed
    finally:
        sitl.stop()
    assert rc_fence == rc_battery == 2 and not armed
    assert "pre-flight checks failed, not flying" in err_fence
    assert "geofence: the mission has no inclusion area" in err_fence
    assert "battery: 12 % left" in err_battery and "geofence" not in err_battery
    assert "Traceback" not in err_fence + err_battery
    assert not (files["dir"] / "real" / "flight.mcap").exists()  # refused before recording


# ============================================================================ a flight
@pytest.fixture(scope="module")
def flight(files):
    out = files["dir"] / "flight"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = main(["fly", "--json", *flags(files, free_instance(), out)])
    return rc, out, printed.getvalue()


def test_a_flight_writes_its_recording_report_plots_and_html(flight):
    rc, out, stdout = flight
    assert rc == 0
    printed = json.loads(stdout.strip().splitlines()[-1])
    report = json.loads((out / "report.json").read_text())
    # --json prints the figures, and they are the report's
    assert set(JSON_KEYS) <= set(printed)
    assert {k: printed[k] for k in JSON_KEYS} == {k: report[k] for k in JSON_KEYS}
    assert report["planner"] == "fixed" and report["duration_s"] > 3.0
    assert 0.5 < report["realtime_factor"] < 8.0  # a 4x vehicle, followed by the loop
    assert math.isfinite(report["rmse_x_mm"]) and report["rmse_x_mm"] > 0
    assert math.isfinite(report["rmse_v_mm_s"]) and report["rmse_v_mm_s"] >= 0
    # the room centre's error: the hidden space of SMALL, x 1.5, y 5.65, against the truth
    truth = np.array(report["series"]["truth"], dtype=float)
    ok = np.isfinite(np.array(report["series"]["estimate"], dtype=float)).all(1)
    assert report["centre_rmse_x_mm"] == pytest.approx(1000 * np.sqrt(np.mean(np.sum(
        (truth[ok, :2] - [1.5, 5.65]) ** 2, axis=1))))
    # the walls used are the walls that fed estimation steps, each counted there
    assert report["walls_used"] and all(isinstance(w, int) for w in report["walls_used"])
    assert {str(w) for w in report["walls_used"]} == set(report["wall_steps"])
    assert all(n > 0 for n in report["wall_steps"].values())
    # the estimates cover the flight up to the touch-down (behind, the loop catches up)
    landed = max(e["t"] for e in report["events"] if e["kind"] == "landed")
    assert report["series"]["t"][-1] >= landed - 0.5 - 1e-6, (report["series"]["t"][-1], landed)
    assert report["realtime_factor"] <= report["vehicle_rate"] + 0.05  # perception's pace
    assert report["run"]["scenario"] == "small" and report["run"]["nlos_network"] == "loaded"
    # landed and disarmed at the end, as the telemetry says
    final = report["vehicle_final"]
    assert not final["in_air"] and not final["armed"] and final["position"][2] < 0.1
    # the outputs: plots (PNG), a self-contained HTML page, the MCAP recording
    assert {"trajectory", "error", "floor_plan", "vio", "html"} <= set(report["outputs"])
    for name in ("trajectory", "error", "floor_plan", "vio"):
        assert cv2.imread(str(out / f"{name}.png")) is not None, name
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 4
    assert not re.search(r'(src|href)="(?!data:)[^"#]', page)  # nothing outside the file
    src = re.search(r'data:image/png;base64,([^"]+)"', page).group(1)
    assert base64.b64decode(src)[:8] == b"\x89PNG\r\n\x1a\n"
    rec = RecordingReader(out / "flight.mcap")
    assert rec.complete and rec.summary["rmse_x_mm"] == report["rmse_x_mm"]
    topics = rec.topics()
    for topic in ("/camera/infra1/image_rect_raw/compressed",
                  "/camera/color/image_raw/compressed", "/camera/imu", "/pathfinder/vio/pose",
                  "/pathfinder/truth/pose", "/pathfinder/nlos/estimates",
                  "/pathfinder/nlos/person_path", "/pathfinder/truth/person"):
        assert topics[topic][1] > 0, topic
    assert topics["/pathfinder/steps"][1] == report["frames"]
    assert topics["/pathfinder/nlos/estimates"][1] == report["estimation_steps"]
    # every IMU sample of the flown time, processed frames or not (200 Hz)
    assert topics["/camera/imu"][1] >= 0.9 * 200 * report["series"]["t"][-1]
    assert report["recording"]["file"] == "flight.mcap"


def test_the_recorded_flight_replays_to_its_estimates(capsys, flight, tmp_path):
    _, out, _ = flight
    live = json.loads((out / "report.json").read_text())
    assert main(["replay", str(out / "flight.mcap"), "--json", "--out", str(tmp_path)]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    again = json.loads((tmp_path / "report.json").read_text())
    assert set(JSON_KEYS) <= set(printed) and printed["planner"] == "replay"
    # the same steps through the same pipeline (VIO started where the flight's did)
    assert again["frames"] == live["frames"]
    assert again["series"]["t"] == live["series"]["t"]
    est = np.array(again["series"]["estimate"], dtype=float)
    # bit for bit, up to float summation: lossless images, IMU samples on the recording's
    # nanosecond grid (a sub-ns difference in the stamps grows to millimetres through VIO)
    np.testing.assert_allclose(est, np.array(live["series"]["estimate"], dtype=float),
                               atol=1e-9)
    assert again["vio"]["position_rmse_m"] == pytest.approx(live["vio"]["position_rmse_m"],
                                                            abs=1e-9)
    assert again["rmse_x_mm"] == pytest.approx(live["rmse_x_mm"], abs=1e-3)
    assert again["walls_used"] == live["walls_used"]
    # and the same report files
    assert {"trajectory", "error", "floor_plan", "html"} <= set(again["outputs"])
    assert (tmp_path / "report.html").is_file()


# ============================================================================ Ctrl-C
def side_by_side_video(path: Path, frames: int, fps: float) -> None:
    """A textured fronto-parallel wall seen by a side-by-side stereo pair (8 px disparity),
    drifting sideways."""
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((200, 400)) * 255).astype(np.uint8), (5, 5), 0)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (320, 120))
    assert w.isOpened()
    for k in range(frames):
        left, right = tex[40:160, 20 + k:180 + k], tex[40:160, 28 + k:188 + k]
        w.write(cv2.cvtColor(np.hstack([left, right]), cv2.COLOR_GRAY2BGR))
    w.release()


def test_ctrl_c_lands_the_vehicle_and_keeps_the_recording(files, tmp_path):
    # The built-in SITL flies; the camera is a stereo video, so the process does not spend
    # its time building the simulated room (the loop is the same; the in-process Ctrl-C test
    # in test_loop.py flies the simulator's cameras)
    out, video = tmp_path / "interrupted", tmp_path / "sbs.avi"
    side_by_side_video(video, 150, 10.0)  # 15 s: longer than the flight until Ctrl-C
    config = tmp_path / "fly.toml"
    config.write_text('[camera]\nlayout = "side_by_side"\n[report]\nplots = false\n')
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl", "PYTHONUNBUFFERED": "1"}
    # A reserved instance: a fixed one (69) shares a port with instance 29 of the flight
    # tests (14580 + 29 = 14540 + 69): under -n 2 two CI runs flew to the end without the
    # Ctrl-C taking effect.
    proc = subprocess.Popen([sys.executable, "-m", "missions.cli.main", "fly", "--speed", "4",
                             "--instance", str(free_instance()), "--camera", str(video), "--config",
                             str(config), "--mission", files["mission"], "--checkpoint",
                             files["checkpoint"], "--out", str(out)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # the vehicle is flying once it reached take-off
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "reached takeoff" in line:
                break
        assert any("reached takeoff" in x for x in lines), "".join(lines[-20:])
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, "".join(lines[-10:]) + rest
    report = json.loads((out / "report.json").read_text())
    assert report["interrupted"]
    kinds = [e["kind"] for e in report["events"]]
    assert kinds.index("interrupted") < kinds.index("landed")
    final = report["vehicle_final"]
    assert not final["in_air"] and not final["armed"]
    # the recording is complete and readable, and says the same
    rec = RecordingReader(out / "flight.mcap")
    assert rec.complete and rec.summary["interrupted"]
    logs = [m.message.msg for m in rec.messages(["/pathfinder/events"])]
    assert any(x.startswith("interrupted") for x in logs)
    assert any(x.startswith("landed: after the interruption: on the ground") for x in logs)
    assert rec.topics()["/pathfinder/steps"][1] == report["frames"] > 0
    assert not (out / "flight.mcap.part").exists()
    assert (out / "report.html").is_file() and "trajectory" not in report["outputs"]


def test_a_stereo_video_flies_without_the_network_and_lands_when_it_ends(capsys, files,
                                                                         tmp_path, monkeypatch):
    video, config, out = tmp_path / "sbs.avi", tmp_path / "camera.toml", tmp_path / "video"
    side_by_side_video(video, 60, 10.0)  # 6 s: it ends while the vehicle flies
    config.write_text('[camera]\nlayout = "side_by_side"\nbaseline_m = 0.05\n')
    # the shipped checkpoint is not there: a warning, then perception without the network
    monkeypatch.setattr(fly_cli, "DEFAULT_CHECKPOINT", tmp_path / "absent.safetensors")
    rc = main(["fly", "--json", "--speed", "4", "--instance", str(free_instance()),
               "--camera", str(video),
               "--config", str(config), "--mission", files["mission"], "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "flying without the NLOS network" in captured.err
    s = json.loads(captured.out.strip().splitlines()[-1])
    assert s["run"]["nlos_network"] == "absent" and s["estimates"] == 0
    assert s["rmse_x_mm"] is None and s["centre_rmse_x_mm"] is None  # no truth, no estimate
    assert s["planner"] == "fixed"  # live frames: the mission as written
    kinds = [e["kind"] for e in json.loads((out / "report.json").read_text())["events"]]
    assert "source_ended" in kinds and kinds.index("source_ended") < kinds.index("landed")
    assert not s["vehicle_final"]["in_air"]
    # every frame of the file was read or skipped, none past its end
    assert s["frames"] + s["frames_skipped"] == 60
    assert s["vio"]["odometry_sent"] > 0  # VIO ran on the video's stereo pair
    rec = RecordingReader(out / "flight.mcap")
    topics = rec.topics()
    assert topics["/camera/infra1/image_rect_raw/compressed"][1] == s["frames"]
    assert "/pathfinder/truth/person" not in topics and "/sim/plane_ids" not in topics
    img = next(rec.messages(["/camera/color/image_raw/compressed"])).message
    assert cv2.imdecode(np.frombuffer(bytes(img.data), np.uint8), cv2.IMREAD_COLOR).shape == \
        (120, 160, 3)


# ============================================================================ the target
@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(),
                    reason=f"the shipped NLOS checkpoint {DEFAULT_CHECKPOINT} is not in this "
                           "checkout yet")
# Issue 7's target. The default loop (active planner) flown at 4x with the shipped model:
# 1729/1805, 1656/1805, 1682/1822 mm against the centre (three runs; the loop drops VIO
# frames it cannot afford, so runs differ a little). The mission as written (--planner
# fixed) is a coin toss: 1875/1805, 1712/1823, 1775/1796 mm
# (perception/nlos/checkpoints/MODEL_CARD.md).
def test_the_default_mission_tracks_the_person_better_than_the_room_centre(capsys, tmp_path):
    # the default scenario, mission, planner and shipped checkpoint at 4x (the loop keeps
    # every estimation frame and drops VIO frames it cannot afford); no plots (checked by
    # the short flight's test)
    config = tmp_path / "no_plots.toml"
    config.write_text("[report]\nplots = false\n")
    rc = main(["fly", "--json", "--speed", "4", "--instance", str(free_instance()),
               "--config", str(config), "--out", str(tmp_path / "out")])
    assert rc == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["run"]["nlos_network"] == "loaded" and s["scored_steps"] >= 10
    assert s["planner"] == "active"
    assert math.isfinite(s["rmse_x_mm"]) and s["rmse_x_mm"] < s["centre_rmse_x_mm"]
    # VIO drifts against the walls, and their registration takes the drift out
    reg = s["registration"]
    assert reg["views"] >= 10 and 0 < reg["registered_fraction"] <= 1
    assert 0 < reg["shift_px_rms"] < 16  # a few wall pixels (measured 2.4-3.0)
