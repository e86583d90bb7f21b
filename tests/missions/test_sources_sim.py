"""The simulated sensor source against the built-in SITL over real MAVLink (loopback UDP):
frames rendered from the pose the autopilot reports, the IMU from its HIGHRES_IMU."""

from __future__ import annotations

import math
import threading

import numpy as np
import pydantic
import pytest

from flight.links import api_url
from flight.sitl import SitlOptions, SitlVehicle
from flight.vehicle import connect_vehicle
from missions.errors import MissionsError
from missions.sources.base import SensorSource
from missions.sources.sim import SimSource, SimSourceOptions
from sim.scenario import Scenario
from tests.flight.conftest import free_instance

#: A small hall (the camera space, door wall at y = 3.5) and hidden room; coarse transport.
#: Shared by the missions tests (imported from here).
SMALL = {
    "name": "small", "seed": 3, "duration": 30.0,
    "world": {
        "camera_space": {"lo": [-1.5, -1.5, 0.0], "hi": [4.5, 3.5, 3.0]},
        "hidden_space": {"lo": [-0.5, 3.65, 0.0], "hi": [3.5, 7.65, 2.8]},
        "opening": {"lo": 1.0, "hi": 2.0, "height": 2.1},
        "keep_clear": [{"lo": [-1.0, -1.0, 0.0], "hi": [4.0, 3.0, 3.0]}],
        "lights": {"camera_grid": [2, 1], "hidden_grid": [1, 1]},
        "partitions": {"count": [0, 0]},
        "furniture": {"camera_count": [0, 0], "hidden_count": [0, 1]},
    },
    "path": {"min_walk_s": 30.0},
    "transport": {"patch_size": 1.0, "relay_texel": 0.1, "relay_sample": 0.3,
                  "relay_indirect": 0.5, "other_texel": 0.5, "perturbation_patch_size": 1.5,
                  "map_size": 8},
    "camera": {"color": {"width": 128, "height": 128}},
}
DOOR_WALL_Y = 3.5


@pytest.fixture(scope="module")
def flying():
    # xdist may run this module's tests on two workers, each with its own vehicle
    instance = free_instance()
    sitl = SitlVehicle(SitlOptions(speed=2.0, instance=instance)).start()
    vehicle = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0)
    source = None
    try:
        vehicle.wait_ready(timeout=30.0)
        source = SimSource(Scenario.model_validate(SMALL), vehicle,
                           SimSourceOptions(stereo_size=(160, 120)))
        seen: list = []
        lock = threading.Lock()

        def keep(m):
            with lock:
                seen.append(m)

        sub = vehicle.subscribe_imu(keep)
        source.start()
        yield sitl, vehicle, source, seen, lock
        sub.cancel()
    finally:
        if source is not None:
            source.close()
        vehicle.close()
        sitl.stop()


def test_the_source_meets_the_interface(flying):
    _, _, source, _, _ = flying
    assert isinstance(source, SensorSource)
    assert source.info.kind == "sim" and source.info.has_truth
    assert np.allclose(source.info.hidden_centre_xy, [1.5, 5.65])
    # the cameras sit camera_height_m above the body (the autopilot reports it on the floor)
    assert source.rig.body_from_left[2, 3] == pytest.approx(0.1)
    assert source.rig.left.width == 160 and source.rig.left.height == 120


def test_imu_is_the_vehicles_highres_imu_without_gaps(flying):
    _, _, source, seen, lock = flying
    first = source.read(max(source.latest_index(), 0))
    k = first.index
    later = source.read(k + 5, full=False)  # four steps skipped: their IMU still arrives
    assert later.skipped == 4
    assert later.packet.color is None and later.packet.stereo is not None
    imu = first.packet.imu + later.packet.imu
    t = np.array([s.t for s in imu])
    assert np.all(np.diff(t) > 0)
    assert np.allclose(np.diff(t[len(first.packet.imu):]), 0.005, atol=1e-4)  # 200 Hz, no gap
    assert t[-1] <= later.packet.t + 1e-9 and t[-1] > later.packet.t - 0.0051
    # the very samples the vehicle reported, on the run clock; the vehicle stands still
    with lock:
        by_t = {round(m.t - source.clock_offset_s, 4): m for m in seen}
    for s in later.packet.imu:
        m = by_t[round(s.t, 4)]
        assert np.array_equal(s.accel, m.accel) and np.array_equal(s.gyro, m.gyro)
    acc = np.array([s.accel for s in later.packet.imu])
    assert np.mean(acc[:, 2]) == pytest.approx(9.81, abs=0.3)


def test_vio_only_steps_are_the_rigs_stereo_pair_without_colour(flying):
    _, _, source, _, _ = flying
    step = source.read(source.latest_index() + 1, full=False)
    assert step.packet.color is None
    packet, truth = source.sim_rig.packet(step.index, stereo=True, with_person=False)
    assert np.array_equal(step.packet.stereo.left, packet.stereo.left)
    assert np.array_equal(step.packet.stereo.right, packet.stereo.right)
    assert np.allclose(step.truth.world_from_body, truth.world_from_body)
    assert np.allclose(step.truth.person_position, truth.person_position)


def test_frames_render_from_the_reported_pose(flying):
    _, vehicle, source, _, _ = flying
    vehicle.arm()
    vehicle.takeoff(1.0, wait=True, timeout=30.0)
    state = vehicle.latest()
    step = source.read(source.latest_index())
    T = step.truth.world_from_body
    assert step.truth.t == pytest.approx(source.time_of(step.index))
    # the reported pose: the vehicle hovers 1 m up, facing north (+y, the door wall)
    assert np.linalg.norm(T[:3, 3] - state.position) < 0.1
    assert T[2, 3] == pytest.approx(1.0, abs=0.1)
    assert T[:3, 0] @ [0.0, 1.0, 0.0] > 0.99
    # the colour camera's depth at the image centre is the distance to the door wall
    color = step.packet.color
    h, w = color.depth.shape
    cam_y = (T @ source.rig.body_from_color)[1, 3]
    assert color.depth[h // 2, w // 2] == pytest.approx(DOOR_WALL_Y - cam_y, abs=0.03)
    # the person is where the simulator's path has them, in the hidden room
    lo, hi = source.info.hidden_space_xy
    assert np.all(step.truth.person_position >= lo) and np.all(step.truth.person_position <= hi)
    vehicle.land(wait=True, timeout=30.0)


def test_complete_steps_only_and_in_order(flying):
    _, _, source, _, _ = flying
    k = source.latest_index()
    assert source.time_of(k) <= source._poses.last_t + 1e-9
    step = source.read(k + 1, timeout_s=10.0)  # waits for the telemetry of the next step
    assert step.index == k + 1
    # that wait is idle time, reported apart from the rendering (at 2x: one step is 25 ms)
    assert 0.0 < source.last_wait_s < 1.0
    ahead = source.latest_index() + 4
    source.read(ahead, full=False, timeout_s=10.0)
    assert source.last_wait_s > 0.05  # four steps ahead: three or more periods to wait
    while source.latest_index() < ahead + 2:
        threading.Event().wait(0.01)
    source.read(ahead + 1, full=False)  # complete already: no wait
    assert source.last_wait_s == 0.0
    with pytest.raises(MissionsError, match="increasing order"):
        source.read(k)
    with pytest.raises(MissionsError, match="no telemetry"):
        source.read(step.index + 10**6, timeout_s=0.2)
    assert math.isfinite(source.clock_offset_s)


def test_a_prefetched_step_is_the_step_a_read_renders(flying):
    _, _, source, _, _ = flying
    k = source.latest_index() + 1
    source.prefetch(k, full=True)
    pre = source.read(k, full=True)  # takes the render thread's frame
    assert pre.index == k and pre.packet.color is not None and pre.packet.imu
    packet, truth = source.sim_rig.packet(k, stereo=True, with_person=True)
    assert np.array_equal(pre.packet.stereo.left, packet.stereo.left)
    assert np.array_equal(pre.packet.color.image, packet.color.image)
    assert np.allclose(pre.truth.world_from_body, truth.world_from_body)
    # a prefetch the read does not ask for (another step, or stereo only) is dropped: the
    # read renders what it asked for
    source.prefetch(k + 2, full=False)
    other = source.read(k + 1, full=True)
    assert other.index == k + 1 and other.packet.color is not None
    source.prefetch(k + 3, full=False)
    full = source.read(k + 3, full=True)
    assert full.packet.color is not None and full.skipped == 1
    # IMU continuity across prefetched reads: each sample once, in order
    t = np.array([s.t for s in pre.packet.imu + other.packet.imu + full.packet.imu])
    assert np.all(np.diff(t) > 0)
    assert t[-1] <= full.packet.t + 1e-9
    # the idle time a read reports is its wait for the telemetry, not for the rendering
    ahead = source.latest_index() + 4
    source.prefetch(ahead, full=False)
    source.read(ahead, full=False)
    assert source.last_wait_s > 0.05  # three or more periods (25 ms at 2x) to wait
    while source.latest_index() < ahead + 1:
        threading.Event().wait(0.01)
    source.prefetch(ahead + 1, full=True)
    source.read(ahead + 1, full=True)  # complete before the prefetch began: no idle time
    assert source.last_wait_s == 0.0
    # the read reports the rendering's own time, and that the render thread did it
    assert source.last_prefetched and 0.0 < source.last_render_s < 5.0
    source.read(ahead + 2, full=False)
    assert not source.last_prefetched and 0.0 < source.last_render_s < 5.0


@pytest.mark.parametrize("size", [(-320, 240), (320, 0), (10_000, 240)])
def test_image_size_overrides_are_checked_when_the_config_loads(tmp_path, capsys, size):
    from missions.cli.main import main

    # Rejected with the configuration, before the flight's SITL vehicle starts.
    cfg = tmp_path / "fly.toml"
    cfg.write_text(f"[source]\nstereo_size = [{size[0]}, {size[1]}]\n")
    assert main(["fly", "--config", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}: field 'source.stereo_size." in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()
    with pytest.raises(pydantic.ValidationError):
        SimSourceOptions(color_size=size)
