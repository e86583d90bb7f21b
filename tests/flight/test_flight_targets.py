"""Issue 3's flight targets, flown against the built-in SITL over loopback UDP.

1. A MAVSDK client written as a user would write it (plain ``mavsdk`` 4.x API, PX4's
   ``udpin://127.0.0.1:14540+N``): arm, take off to 3 m, upload and fly a 4-waypoint .plan
   (imported by MAVSDK's own QGC importer), land. Every waypoint reached within 1.0 m with
   the plan's default acceptance radius, hover error <= 0.2 m RMS, the track within a 1.5 m
   corridor of the legs.
2. The same flight through our Vehicle API, over MAVSDK and over pymavlink.

Wall time is not asserted (no timed tests): ``pathfinder mission fly ... --speed 4 --json``
measures it. Every wait counts vehicle time.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from flight.links import api_url
from flight.mission import write_plan
from flight.mission_controller import MissionController, corridor_deviation, hover_rms, mission_path
from flight.vehicle import VehicleOptions, connect_vehicle
from missions.cli.mission import SitlProcess
from tests.flight.conftest import SPEED, TARGET_WAYPOINTS, target_mission

HOVER_S = 3.0
HOVER_RMS_M = 0.2
WAYPOINT_MISS_M = 1.0
CORRIDOR_M = 1.5


def track_figures(track: np.ndarray, t_mission: tuple[float, float],
                  start: np.ndarray) -> dict[str, float]:
    """Waypoint misses and corridor deviation of a (t, x, y, z) track."""
    pts = track[:, 1:4]
    misses = [float(np.min(np.linalg.norm(pts - np.array(wp), axis=1)))
              for wp in TARGET_WAYPOINTS]
    t0, t1 = t_mission
    legs = np.vstack([start, np.array(TARGET_WAYPOINTS)])
    sel = track[(track[:, 0] >= t0) & (track[:, 0] <= t1)]
    dev = corridor_deviation(sel[:, 1:4], legs) if len(sel) else np.array([np.inf])
    return {"max_waypoint_miss_m": max(misses), "max_corridor_deviation_m": float(dev.max()),
            "mission_samples": len(sel)}


def check(fig: dict[str, float]) -> None:
    """Assert the flight targets on the figures of one flight."""
    assert fig["mission_samples"] > 50
    assert fig["hover_rms_m"] <= HOVER_RMS_M, fig
    assert fig["max_waypoint_miss_m"] <= WAYPOINT_MISS_M, fig
    assert fig["max_corridor_deviation_m"] <= CORRIDOR_M, fig


def fly_like_a_user(plan, instance: int, speed: float) -> dict[str, float]:
    """The plain-MAVSDK flight; returns its figures (wall time from SITL start to landed)."""
    wall0 = time.monotonic()
    with SitlProcess({"speed": speed, "instance": instance}):
        # ---- as a user writes it, with the plain mavsdk 4.x API
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mission_raw import MissionRaw
        from mavsdk.plugins.telemetry import Telemetry

        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            mavsdk.add_any_connection(f"udpin://127.0.0.1:{14540 + instance}")
            drone = mavsdk.first_autopilot(15.0)
            assert drone is not None, "no autopilot"
            action, telemetry, mission = Action(drone), Telemetry(drone), MissionRaw(drone)
            clock = [0.0]  # vehicle time from ATTITUDE_QUATERNION's time_boot_ms
            track: list[tuple[float, float, float, float]] = []
            telemetry.subscribe_attitude_quaternion(
                lambda q, _ud: clock.__setitem__(0, q.timestamp_us / 1e6))
            telemetry.subscribe_position_velocity_ned(
                lambda pv, _ud: track.append((clock[0], pv.position.east_m,
                                              pv.position.north_m, -pv.position.down_m)))

            def wait_for(pred, vehicle_s: float, what: str) -> None:
                t0 = clock[0]
                while not pred():
                    assert clock[0] - t0 < vehicle_s, f"timed out: {what}"
                    time.sleep(0.01)

            wait_for(lambda: telemetry.health().is_armable and clock[0] > 0, 30, "armable")
            action.set_takeoff_altitude(3.0)
            action.arm()
            action.takeoff()
            wait_for(lambda: telemetry.position().relative_altitude_m > 2.9, 30, "takeoff")
            t_settle = clock[0] + 2.0
            wait_for(lambda: clock[0] >= t_settle + HOVER_S, 10, "hover")
            hover = hover_rms(np.array(track), [0.0, 0.0, 3.0], t_settle, t_settle + HOVER_S)

            imported = mission.import_qgroundcontrol_mission(str(plan))
            assert len(imported.mission_items) == 4
            mission.upload_mission(imported.mission_items)
            t_start = clock[0]
            mission.start_mission()
            wait_for(mission.is_mission_finished, 120, "mission")
            t_end = clock[0]
            action.land()
            wait_for(lambda: not telemetry.in_air(), 60, "landing")
            wall = time.monotonic() - wall0
        finally:
            mavsdk.destroy()
    tr = np.array(track)
    fig = {"hover_rms_m": hover, **track_figures(tr, (t_start, t_end), np.array([0, 0, 3.0])),
           "landed_altitude_m": float(tr[-1, 3]), "vehicle_s": float(tr[-1, 0]),
           "wall_s": wall, "speed": speed}
    return fig


def test_plain_mavsdk_client_flies_the_plan(tmp_path, instance):
    plan = write_plan(target_mission(takeoff_and_land=False), tmp_path / "square3m.plan")
    fig = fly_like_a_user(plan, instance, SPEED)
    check(fig)
    assert abs(fig["landed_altitude_m"]) < 0.2


def fly_vehicle_api(backend: str, instance: int, speed: float) -> tuple[dict, Any]:
    """The same flight through our Vehicle API; returns figures and the report."""
    wall0 = time.monotonic()
    with SitlProcess({"speed": speed, "instance": instance}):
        # MAVSDK hands every sample to a Python callback: 50 Hz keeps a loaded CI machine
        # from dropping callbacks at 10x speed; pymavlink must deliver the full 200 Hz.
        imu_hz = 50.0 if backend == "mavsdk" else 200.0
        vehicle = connect_vehicle(api_url(instance), backend, timeout=15.0,
                                  options=VehicleOptions(imu_rate_hz=imu_hz))
        try:
            ready = vehicle.wait_ready(30.0)
            assert ready.home is not None and not ready.armed
            states, imus = [], []
            vehicle.subscribe(states.append)
            vehicle.subscribe_imu(imus.append)
            vehicle.arm()
            vehicle.takeoff(3.0)
            t_settle = vehicle.vehicle_time + 1.0
            vehicle.sleep(1.0 + HOVER_S)
            track = np.array([(s.t, *s.position) for s in states])
            hover = hover_rms(track, [0.0, 0.0, 3.0], t_settle, t_settle + HOVER_S)

            report = MissionController(vehicle, target_mission(takeoff_and_land=False)).fly()
            vehicle.land()
            landed = not vehicle.latest().in_air
            wall = time.monotonic() - wall0
        finally:
            vehicle.close()
    fig = {"hover_rms_m": hover,
           **track_figures(report.track, (report.t_start, report.t_end), np.array([0, 0, 3.0])),
           "landed": landed, "wall_s": wall, "speed": speed, "backend": backend}
    return fig, (report, states, imus)


@pytest.mark.parametrize("backend", ["mavsdk", "pymavlink"])
def test_vehicle_api_flies_the_plan(instance, backend):
    fig, (report, states, imus) = fly_vehicle_api(backend, instance, SPEED)
    check(fig)
    assert fig["landed"]
    assert report.finished and [r.index for r in report.reached] == [0, 1, 2, 3]
    assert max(report.closest_approach().values()) <= WAYPOINT_MISS_M
    # Telemetry carries the vehicle's own clock: strictly increasing, 30 Hz-ish poses.
    t = np.array([s.t for s in states])
    assert np.all(np.diff(t) > 0)
    assert 20 <= (len(t) - 1) / (t[-1] - t[0]) <= 60
    ti = np.array([m.t for m in imus])
    assert np.all(np.diff(ti) > 0)
    if backend == "pymavlink":  # MAVSDK may drop Python callbacks under load; pymavlink not
        rate = (len(ti) - 1) / (ti[-1] - ti[0])
        assert 190 <= rate <= 210, f"HIGHRES_IMU at {rate:.1f} Hz of vehicle time"
    # Attitude: the quaternion and the pose's rotation agree; the vehicle faces north
    # (world yaw 90 deg) as the plan asks. The battery drains but is reported.
    last = states[-1]
    from scipy.spatial.transform import Rotation
    w, x, y, z = last.q_world_flu
    np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(),
                               last.world_from_body[:3, :3], atol=1e-6)
    assert abs(last.yaw - np.pi / 2) < 0.15
    assert last.battery is not None and 0.0 < last.battery.remaining <= 1.0
    assert last.battery.voltage_v > 10.0  # 4 cells
    # Hovering, the IMU measures gravity as +9.8 m/s^2 along body up (FLU z).
    acc = np.array([m.accel for m in imus[-50:]])
    assert abs(acc[:, 2].mean() - 9.81) < 0.3
    # The takeoff-hover-mission legs, as mission_path builds them, hold the corridor too.
    path = mission_path(report.mission, [0.0, 0.0, 3.0])
    assert corridor_deviation(report.track[:, 1:4], path).max() <= CORRIDOR_M


if __name__ == "__main__":
    # The target figures: python -m tests.flight.test_flight_targets [--speed 4]
    import argparse
    import json
    import tempfile
    from pathlib import Path

    from tests.flight.conftest import free_instance

    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", type=float, default=4.0)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        plan = write_plan(target_mission(takeoff_and_land=False), Path(d) / "square3m.plan")
        print(json.dumps({"flight": "plain mavsdk", **fly_like_a_user(plan, free_instance(),
                                                                       a.speed)}))
    for b in ("mavsdk", "pymavlink"):
        print(json.dumps({"flight": "vehicle api", **fly_vehicle_api(b, free_instance(),
                                                                      a.speed)[0]}))
