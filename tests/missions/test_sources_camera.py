"""Live camera sources: a video file written by the test read through the OpenCV source (mono
and side by side, alone and with the built-in SITL's IMU and pose over MAVLink); the
RealSense source's error without pyrealsense2 and its calibration helpers."""

from __future__ import annotations

import math
import sys
import time

import cv2
import numpy as np
import pytest

from flight.links import api_url
from flight.sitl import SitlOptions, SitlVehicle
from flight.vehicle import connect_vehicle
from missions.errors import MissionsError
from missions.sources.base import SensorSource
from missions.sources.camera import CameraOptions, CameraSource, open_live_source
from missions.sources.realsense import (
    BODY_FROM_IMU,
    RealSenseSource,
    imu_to_body,
    make_rig,
    unite_imu,
)
from perception.camera import PinholeCamera
from perception.config import validate
from perception.errors import ConfigError
from tests.flight.conftest import free_instance

W, H, FPS, FRAMES = 64, 48, 20.0, 12


def square_x(k: int) -> float:
    """Column of the moving square's centre in frame k."""
    return 10.0 + 4.0 * k


def frame(k: int, width: int = W) -> np.ndarray:
    """BGR frame k: red top band, blue bottom band, a white 8x8 square moving right."""
    img = np.zeros((H, width, 3), np.uint8)
    img[:8] = (0, 0, 255)      # red in BGR
    img[-8:] = (255, 0, 0)     # blue
    c = int(square_x(k))
    img[20:28, c - 4:c + 4] = 255
    return img


def write_video(path, frames=FRAMES, width=W, make=frame):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (width, H))
    assert vw.isOpened()
    for k in range(frames):
        vw.write(make(k))
    vw.release()
    return path


def centroid_x(grey: np.ndarray) -> float:
    band = grey[18:30].astype(float)
    w = np.clip(band - 128, 0, None)
    return float((w.sum(axis=0) * np.arange(grey.shape[1])).sum() / w.sum())


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return write_video(tmp_path_factory.mktemp("cam") / "clip.avi")


def test_a_video_file_reads_through_the_source(video):
    src = CameraSource(CameraOptions(device=str(video)))
    assert isinstance(src, SensorSource)
    assert src.info.kind == "camera" and src.info.rate_hz == FPS and not src.info.has_truth
    assert (src.rig.color.width, src.rig.color.height) == (W, H)
    assert src.rig.color.hfov_deg == pytest.approx(69.0)
    assert src.latest_index() == -1
    src.start()
    try:
        assert src.latest_index() == 0  # a file is never behind: the next frame is complete
        s0 = src.read(0)
        img = s0.packet.color.image
        assert s0.packet.t == 0.0 and s0.packet.stereo is None and s0.packet.imu == ()
        assert img.shape == (H, W, 3)
        assert img[2, 30, 0] > 200 and img[2, 30, 2] < 60  # RGB: the top band is red
        assert img[-2, 30, 2] > 200 and img[-2, 30, 0] < 60
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        assert centroid_x(grey) == pytest.approx(square_x(0) - 0.5, abs=1.0)
        assert np.array_equal(s0.truth.world_from_body, np.eye(4))  # static, at the origin
        assert src.read(1, full=False).packet.color is None
        s5 = src.read(5)  # frames 2-4 skipped (grabbed, not decoded)
        assert s5.skipped == 3 and s5.packet.t == pytest.approx(5 / FPS)
        grey = cv2.cvtColor(s5.packet.color.image, cv2.COLOR_RGB2GRAY)
        assert centroid_x(grey) == pytest.approx(square_x(5) - 0.5, abs=1.0)
        with pytest.raises(MissionsError, match="in increasing order"):
            src.read(4)
        src.read(FRAMES - 1)
        assert src.exhausted
        with pytest.raises(MissionsError, match="the video ended"):
            src.read(FRAMES, timeout_s=1.0)
    finally:
        src.close()


def test_side_by_side_frames_are_a_stereo_pair(tmp_path):
    def sbs(k):
        f = np.zeros((H, 2 * W, 3), np.uint8)
        f[:, :W] = frame(k)
        f[:, W:] = frame(k + 1)  # the right image: the square 4 px further
        return f

    path = write_video(tmp_path / "sbs.avi", 3, 2 * W, sbs)
    o = CameraOptions(device=str(path), layout="side_by_side", baseline_m=0.06,
                      intrinsics=(50.0, 50.0, 31.5, 23.5))
    src = CameraSource(o)
    assert (src.rig.left.width, src.rig.left.fx, src.rig.baseline_m) == (W, 50.0, 0.06)
    src.start()
    s = src.read(0)
    src.close()
    st = s.packet.stereo
    assert st.left.shape == st.right.shape == (H, W) and st.left.dtype == np.uint8
    assert centroid_x(st.left) == pytest.approx(square_x(0) - 0.5, abs=1.0)
    assert centroid_x(st.right) == pytest.approx(square_x(1) - 0.5, abs=1.0)
    assert s.packet.color.image.shape == (H, W, 3)


def test_realtime_pacing_and_static_pose(video):
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 1.5]
    src = CameraSource(CameraOptions(device=str(video), realtime=True,
                                     static_pose=pose.tolist()))
    t0 = time.monotonic()
    src.start()
    try:
        s = src.read(3, timeout_s=5.0)  # paced by the file's rate: frame 3 is due at 0.15 s
        assert time.monotonic() - t0 >= 3 / FPS - 1e-3
        assert src.latest_index() >= 3
        assert np.array_equal(s.truth.world_from_body, pose)
    finally:
        src.close()


def test_a_video_with_the_vehicles_imu_and_pose(video):
    instance = free_instance()
    sitl = SitlVehicle(SitlOptions(speed=4.0, instance=instance)).start()
    vehicle = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0)
    src = None
    try:
        vehicle.wait_ready(timeout=30.0)
        src = CameraSource(CameraOptions(device=str(video)), vehicle)
        src.start()
        assert src.clock_offset_s == pytest.approx(vehicle.vehicle_time, abs=0.5)
        steps = [src.read(k, timeout_s=10.0) for k in range(6)]
        for k, s in enumerate(steps):
            t = k / FPS
            assert s.packet.t == pytest.approx(t)
            imu = s.packet.imu
            lo = -1 / FPS if k == 0 else (k - 1) / FPS
            assert all(lo < x.t <= t + 1e-9 for x in imu)
            if k == 0:
                continue  # the run starts at frame 0: no IMU from before it was subscribed
            # 200 Hz HIGHRES_IMU: about ten samples per 50 ms step, the vehicle standing still
            assert len(imu) >= 8
            acc = np.mean([x.accel for x in imu], axis=0)
            assert acc[2] == pytest.approx(9.81, abs=0.5)  # specific force, FLU z up
            # the pose is the one the autopilot reports: on the floor at home
            assert np.allclose(s.truth.world_from_body[:3, 3], 0.0, atol=0.05)
        # every IMU sample arrives exactly once across the steps
        times = [x.t for s in steps for x in s.packet.imu]
        assert times == sorted(set(times))
        assert float(np.median(np.diff(times))) == pytest.approx(0.005, abs=1e-3)
    finally:
        if src is not None:
            src.close()
        vehicle.close()
        sitl.stop()


def test_live_sources_by_name(video, monkeypatch):
    src = open_live_source(str(video), None, CameraOptions(device="7", fps=10.0))
    assert isinstance(src, CameraSource) and src.options.device == str(video)
    assert src.info.rate_hz == 10.0  # the option overrides the file's rate
    src.close()
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(MissionsError, match="pyrealsense2"):
        open_live_source("realsense")
    with pytest.raises(MissionsError, match="simulator's source"):
        open_live_source("sim")


def test_camera_refusals(tmp_path):
    with pytest.raises(MissionsError, match="no such video file or device"):
        CameraSource(CameraOptions(device=str(tmp_path / "none.avi")))
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video")
    with pytest.raises(MissionsError, match="junk.avi"):
        CameraSource(CameraOptions(device=str(junk)))
    with pytest.raises(ConfigError, match="field 'static_pose'"):
        validate({"static_pose": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
                 CameraOptions, "camera.toml")


def test_realsense_without_pyrealsense2_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # as if not installed
    with pytest.raises(MissionsError, match=r"pip install -e '\.\[realsense\]'"):
        RealSenseSource()


def test_realsense_imu_and_mounting_in_the_body_frame():
    # at rest the D435i's accelerometer reads the gravity reaction along -y (y down)
    assert imu_to_body([0.0, -9.81, 0.0]) == pytest.approx([0.0, 0.0, 9.81])
    assert imu_to_body([0.0, 0.0, 1.0]) == pytest.approx([1.0, 0.0, 0.0])  # forward
    # one sample per gyro sample, accel interpolated linearly to its time
    accel = np.array([[0.0, 0.0, -9.0, 0.0], [0.1, 0.0, -10.0, 1.0]])
    gyro = np.array([[-0.01, 0, 0, 0.5], [0.025, 0, 0, 0.5], [0.075, 0.1, 0, 0],
                     [0.2, 0, 0, 0]])
    u = unite_imu(accel, gyro)
    assert [s.t for s in u] == [0.025, 0.075]  # only inside the accel's span
    assert u[0].accel == pytest.approx([0.25, 0.0, 9.25])
    assert u[0].gyro == pytest.approx([0.5, 0.0, 0.0])  # yaw rate about optical z = body x
    assert u[1].gyro == pytest.approx([0.0, -0.1, 0.0])
    cam = PinholeCamera(640, 480, 380.0, 380.0, 319.5, 239.5)
    imu_from_ir1 = np.eye(4)
    imu_from_ir1[:3, 3] = [-0.005, 0.0, 0.0]
    rig = make_rig(cam, cam, 0.05, imu_from_ir1, np.eye(4))
    ahead = rig.body_from_left @ np.array([0.0, 0.0, 2.0, 1.0])  # 2 m along the optical axis
    assert ahead[:3] == pytest.approx([2.0, 0.005, 0.0])
    assert np.allclose(rig.body_from_color, BODY_FROM_IMU)
    with pytest.raises(MissionsError, match="baseline"):
        make_rig(cam, cam, 0.0, np.eye(4), np.eye(4))
    assert math.isclose(rig.right.fx, 380.0)
