"""Pre-flight checks of a real vehicle, each refusal provoked on the built-in SITL over real
MAVLink (loopback UDP): a lost link, a failed GPS, a low battery, no geofence, a vehicle
outside the fence, a vehicle that ignores breaches; and the position-source rules."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from flight.geofence import Geofence, Polygon
from flight.links import api_url
from flight.mission import DEFAULT_HOME, Mission, MissionItem, waypoint
from flight.sitl import SitlOptions, SitlVehicle
from flight.vehicle import VehicleOptions, connect_vehicle
from missions.errors import MissionsError
from missions.preflight import (
    CHECKS,
    PreflightOptions,
    check_geofence,
    check_health,
    check_position,
    position_sources,
    read_param,
    run_preflight,
)
from tests.flight.conftest import free_instance

#: Short waits (a parameter the SITL lacks costs param_timeout_s of wall time).
FAST = PreflightOptions(param_timeout_s=1.0, rate_window_s=0.5, health_timeout_s=1.0,
                        link_timeout_s=3.0)
HALL = Geofence(polygons=(Polygon(np.array([[-3.0, -2.0], [7.0, -2.0], [7.0, 6.0],
                                            [-3.0, 6.0]])),), max_altitude_m=3.0)


def mission(fence: Geofence = HALL) -> Mission:
    return Mission((MissionItem("takeoff", np.array([0.0, 0.0, 1.5])),
                    waypoint([2.0, 2.0, 1.5], None), MissionItem("land", np.array([0.0, 0.0, 0.0]))),
                   home=DEFAULT_HOME, geofence=fence, name="hall")


@pytest.fixture(scope="module")
def vehicle():
    instance = free_instance()
    sitl = SitlVehicle(SitlOptions(speed=4.0, instance=instance)).start()
    v = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0)
    try:
        v.wait_ready(timeout=30.0)
        yield sitl, v
    finally:
        v.close()
        sitl.stop()


def wait_for(predicate, what: str, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_healthy_vehicle_passes_every_check(vehicle):
    sitl, v = vehicle
    report = run_preflight(v, mission(), FAST)
    assert [r.name for r in report.results] == list(CHECKS)
    assert report.ok, report.failures
    assert report.failures == []
    report.raise_if_failed()
    assert report["link"].details["telemetry_hz"] >= 5.0
    assert report["battery"].details["remaining"] == pytest.approx(1.0, abs=0.01)
    assert report["geofence"].details["GF_ACTION"] == 2.0  # the SITL holds on a breach
    assert "does not report EKF2" in report["position"].reason  # the SITL has no EKF2
    assert not sitl.armed  # checks never arm


def test_a_low_battery_is_refused(vehicle):
    sitl, v = vehicle
    sitl.set_battery(0.2)
    try:
        wait_for(lambda: v.latest().battery.remaining < 0.25, "the low charge in telemetry")
        report = run_preflight(v, mission(), FAST)
        assert not report.ok and not report["battery"].ok
        assert report["battery"].reason == "20 % left, below the 30 % a flight needs"
        assert [r.name for r in report.results if not r.ok] == ["battery"]
        with pytest.raises(MissionsError, match="pre-flight checks failed, not flying: "
                                                "battery: 20 % left"):
            report.raise_if_failed()
    finally:
        sitl.set_battery(1.0)
        wait_for(lambda: v.latest().battery.remaining > 0.95, "the full charge again")


def test_a_failed_gps_fails_the_pre_arm_checks(vehicle):
    sitl, v = vehicle
    sitl.inject_failure("gps")
    try:
        report = run_preflight(v, mission(), FAST)
        assert not report["health"].ok and "pre-arm checks fail" in report["health"].reason
        assert "GPS" in report["health"].reason
        assert report["battery"].ok and report["geofence"].ok
    finally:
        sitl.inject_failure("gps", failed=False)
    wait_for(lambda: check_health(v, FAST).ok, "health back", 20.0)


def fence_check(v, m):
    """The geofence check on the vehicle's live state and GF_ACTION."""
    return check_geofence(v.latest(), m, read_param(v, "GF_ACTION", 2.0))


def test_a_mission_without_a_geofence_is_refused(vehicle):
    _, v = vehicle
    report = run_preflight(v, mission(Geofence()), FAST)
    assert [r.name for r in report.results if not r.ok] == ["geofence"]
    assert "no inclusion area" in report["geofence"].reason
    no_ceiling = Geofence(polygons=HALL.polygons)
    assert "no maximum altitude" in fence_check(v, mission(no_ceiling)).reason


def test_a_vehicle_outside_the_geofence_is_refused(vehicle):
    _, v = vehicle
    far = Geofence(polygons=(Polygon(np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0],
                                               [10.0, 20.0]])),), max_altitude_m=3.0)
    result = fence_check(v, mission(far))
    assert not result.ok
    assert "the vehicle is outside the mission's geofence" in result.reason
    tight = Geofence(polygons=(Polygon(np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0],
                                                 [-1.0, 1.0]])),), max_altitude_m=3.0)
    reason = fence_check(v, mission(tight)).reason
    assert "mission position [2.0, 2.0, 1.5] is outside the geofence" in reason


def test_a_vehicle_that_ignores_breaches_is_refused(vehicle):
    sitl, v = vehicle
    sitl.set_param("GF_ACTION", 0)
    try:
        assert fence_check(v, mission()).reason == ("the vehicle does nothing on a geofence "
                                                    "breach (GF_ACTION = 0)")
    finally:
        sitl.set_param("GF_ACTION", 2)


def test_a_lost_link_is_refused_without_asking_more():
    lost = free_instance()
    sitl = SitlVehicle(SitlOptions(speed=4.0, instance=lost)).start()
    v = connect_vehicle(api_url(lost), "pymavlink", timeout=15.0,
                        options=VehicleOptions(link_timeout_s=1.0))
    try:
        v.wait_ready(timeout=30.0)
        sitl.stop()  # the radio link drops
        report = run_preflight(v, mission(), FAST)
    finally:
        v.close()
        sitl.stop()
    assert not report["link"].ok and "udpin" in report["link"].reason
    assert all(r.reason == "not checked: no working link" for r in report.results[1:])
    assert len(report.failures) == 5


def test_position_needs_a_home_a_current_pose_and_gps_or_vision(vehicle):
    _, v = vehicle
    state = v.latest()
    now = state.t
    assert check_position(state, now, {}).ok
    no_home = check_position(dataclasses.replace(state, home=None), now, {})
    assert not no_home.ok and "neither a GPS fix nor a vision position" in no_home.reason
    stale = check_position(state, now + 5.0, {})
    assert not stale.ok and "5.0 s old" in stale.reason
    blind = check_position(state, now, {"EKF2_GPS_CTRL": 0.0, "EKF2_EV_CTRL": 0.0})
    assert not blind.ok and "neither GPS" in blind.reason
    vision = check_position(state, now, {"EKF2_GPS_CTRL": 0.0, "EKF2_EV_CTRL": 15.0})
    assert vision.ok and vision.reason.endswith("EKF2 fuses vision")
    # PX4 before 1.14: one aiding bitmask (bit 0 GPS, bit 3 vision position)
    assert position_sources({"EKF2_AID_MASK": 8.0}) == {"gps": False, "vision": True}
    assert position_sources({"EKF2_AID_MASK": 1.0}) == {"gps": True, "vision": False}
    assert position_sources({}) is None
    assert not check_position(None, now, {}).ok
