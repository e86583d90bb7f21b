"""The Vehicle API against the built-in SITL: actions, offboard, replanning, external vision,
and every error path (timeouts in vehicle time, refusals naming the command, link loss)."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from flight.errors import FlightError, LinkError, VehicleError
from flight.geofence import Geofence, Polygon
from flight.links import api_url
from flight.mission import MissionItem, load_mission
from flight.mission_controller import MissionController
from flight.sitl import SitlOptions, SitlVehicle
from flight.vehicle import FlightMode, VehicleOptions, connect_vehicle
from missions.cli.mission import SitlProcess
from tests.flight.conftest import ROOT_PLANS, SPEED

BACKENDS = ["mavsdk", "pymavlink"]
NO_IMU = VehicleOptions(imu_rate_hz=0)  # the IMU stream is tested in test_flight_targets


@pytest.mark.parametrize("backend", BACKENDS)
def test_actions_and_offboard(instance, backend):
    # COM_OF_LOSS_T long: see test_uploaded_geofence_is_enforced_by_the_vehicle.
    with SitlProcess({"speed": SPEED, "instance": instance, "params": {"COM_OF_LOSS_T": 5.0}}):
        v = connect_vehicle(api_url(instance), backend, timeout=15.0, options=NO_IMU)
        try:
            v.wait_ready(30.0)
            v.arm()
            assert v.latest().armed
            v.takeoff(1.5)
            s = v.latest()
            assert s.in_air and abs(s.position[2] - 1.5) < 0.3
            assert s.mode in (FlightMode.TAKEOFF, FlightMode.HOLD)  # PX4 holds once up

            v.goto([1.0, 0.5, 2.0])
            s = v.latest()
            assert np.linalg.norm(s.position - [1.0, 0.5, 2.0]) < 0.3
            assert s.mode is FlightMode.HOLD  # DO_REPOSITION holds there, as PX4

            # Offboard velocity: 0.5 m/s east (world +x) for 2 s of vehicle time.
            v.set_velocity_setpoint([0.5, 0.0, 0.0], yaw=0.0)
            v.offboard_start()
            assert v.latest().mode is FlightMode.OFFBOARD
            p0, t0 = v.latest().position.copy(), v.vehicle_time
            v.sleep(2.0)
            s = v.latest()
            moved = s.position - p0
            assert 0.6 < moved[0] < 1.2 and abs(moved[1]) < 0.15 and abs(moved[2]) < 0.15
            assert abs(s.velocity[0] - 0.5) < 0.1 and s.t - t0 > 1.9
            assert abs(s.yaw) < 0.2  # yaw 0: facing east

            # Offboard position with a yaw: facing north (+y) at (2, 2, 1.5).
            v.set_position_setpoint([2.0, 2.0, 1.5], yaw=math.pi / 2)
            v.wait_until(lambda: np.linalg.norm(v.latest().position - [2, 2, 1.5]) < 0.15
                         or None, 20.0, "offboard position")
            v.wait_until(lambda: abs(v.latest().yaw - math.pi / 2) < 0.1 or None, 10.0,
                         "offboard yaw")

            if backend == "mavsdk":
                # A world yaw rate (MAVSDK has no NED-velocity-plus-yaw-rate setpoint: the
                # Vehicle integrates it into yaw setpoints). Counter-clockwise, ~0.5 rad/s.
                v.set_velocity_setpoint([0.0, 0.0, 0.0], yaw_rate=0.5)
                y0 = v.latest().yaw
                v.sleep(3.0)
                turned = math.remainder(v.latest().yaw - y0, 2 * math.pi)
                assert 0.6 < turned < 1.9, turned

            v.offboard_stop()
            assert v.latest().mode is FlightMode.HOLD
            v.rtl()
            v.wait_until(lambda: not v.latest().in_air or None, 60.0, "rtl")
            s = v.latest()
            assert np.linalg.norm(s.position[:2]) < 0.3 and s.mode is FlightMode.RTL
            v.wait_until(lambda: not v.latest().armed or None, 10.0, "auto-disarm")

            # A mission can be uploaded and cleared again.
            v.upload_mission(load_mission(ROOT_PLANS / "default.plan"))
            assert v.mission_progress().total == 6
            v.clear_mission()
            assert v.mission_progress().total == 0 and not v.mission_progress().finished

            # Parameters, in the vehicle's own type.
            assert v.get_param("NAV_ACC_RAD") == pytest.approx(2.0)
            v.set_param("NAV_ACC_RAD", 0.5)
            assert v.get_param("NAV_ACC_RAD") == pytest.approx(0.5)
        finally:
            v.close()


def test_px4_yaw_semantics_over_pymavlink(instance):
    """DO_REPOSITION's yaw is in radians, and a rate-only yaw setpoint turns the vehicle."""
    with SitlProcess({"speed": 4.0, "instance": instance}):
        v = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0)
        try:
            v.wait_ready(30.0)
            v.arm()
            v.takeoff(1.5)
            v.goto([0.0, 0.0, 1.5], yaw=0.0)  # world yaw 0: face east
            v.sleep(2.0)
            goto_yaw = v.latest().yaw
            v.set_velocity_setpoint([0.0, 0.0, 0.0], yaw_rate=0.5)
            v.offboard_start()
            y0 = v.latest().yaw
            v.sleep(2.0)
            turned = math.remainder(v.latest().yaw - y0, 2 * math.pi)
        finally:
            v.close()
    assert abs(goto_yaw) < 0.1, goto_yaw
    assert 0.6 < turned < 1.3, turned


def _types_within(v, seconds: float) -> set[str]:
    q = v._expect(lambda m: True)
    time.sleep(seconds)
    v._unexpect(q)
    return {q.get().get_type() for _ in range(q.qsize())}


def _settled_types(v, done, deadline_s: float = 15.0) -> set[str]:
    """The message types of the first 0.5 s window for which ``done(types)`` holds (the
    vehicle takes interval requests when it gets to them: on a loaded host, later), or of
    the last window at the deadline."""
    end = time.monotonic() + deadline_s
    got = _types_within(v, 0.5)
    while not done(got) and time.monotonic() < end:
        got = _types_within(v, 0.5)
    return got


def test_the_client_switches_off_the_streams_it_does_not_read(instance):
    quiet = {"ATTITUDE", "GLOBAL_POSITION_INT", "ODOMETRY"}
    with SitlProcess({"speed": 4.0, "instance": instance}):
        v = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0, options=NO_IMU)
        try:
            v.wait_ready(30.0)
            got = _settled_types(v, lambda types: not types & quiet)
        finally:
            v.close()
        assert "LOCAL_POSITION_NED" in got and "ATTITUDE_QUATERNION" in got
        assert not got & quiet
        # a client that keeps them (the first one switched them off on this link: asked back)
        v = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0,
                            options=VehicleOptions(imu_rate_hz=0, quiet_streams=()))
        try:
            v.wait_ready(30.0)
            v.set_message_interval(mavlink2.MAVLINK_MSG_ID_ATTITUDE, 50.0)
            v.set_message_interval(mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50.0)
            v.set_message_interval(mavlink2.MAVLINK_MSG_ID_ODOMETRY, 30.0)
            got = _settled_types(v, lambda types: quiet <= types)
        finally:
            v.close()
        assert quiet <= got
    with pytest.raises(ValueError, match="quiet_streams.*'ATTITUDES'"):
        VehicleOptions(quiet_streams=("ATTITUDES",))


def test_replanning_in_flight(instance):
    """Insert two viewpoints after the first waypoint; once they are flown, replace the rest.

    Each change is made while the vehicle's current target is metres away; at 1 m/s and 5x
    speed the upload (tens of wall milliseconds, hundreds on a loaded machine) cannot race
    the vehicle to it.
    """
    mission = load_mission(ROOT_PLANS / "default.plan")
    mission = mission.with_items([mission.items[0], MissionItem("speed", speed_m_s=1.0),
                                  *mission.items[1:]])
    with SitlProcess({"speed": 5.0, "instance": instance}):
        v = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0, options=NO_IMU)
        try:
            v.wait_ready(30.0)
            events = []
            ctl = MissionController(v, mission, on_progress=events.append)
            ctl.start()
            v.wait_until(lambda: 2 in v.mission_progress().reached or None, 60.0, "item 2")
            at = ctl.insert_viewpoints([[2.0, 3.0, 1.5], [1.0, 3.0, 2.0]], yaw=0.0)
            assert at == 3
            v.wait_until(lambda: 4 in v.mission_progress().reached or None, 60.0, "item 4")
            first = ctl.replace_upcoming([[3.0, 1.0, 1.0]])
            assert first == 5
            with pytest.raises(FlightError, match="replanning refused.*outside the geofence"):
                ctl.insert_viewpoints([[30.0, 1.0, 1.0]])
            report = ctl.wait()
        finally:
            v.close()
    kinds = [it.kind for it in report.mission.items]
    assert kinds == ["takeoff", "speed", "waypoint", "waypoint", "waypoint", "waypoint", "land"]
    assert report.finished and report.replans == 2
    flown = [r for r in report.reached if r.kind == "waypoint"]
    assert [r.index for r in flown] == [2, 3, 4, 5]
    # Flown in the new order: (0,2) -> inserted (2,3), (1,3) -> replacement (3,1) -> land.
    expected = [(0, 2, 1.5), (2, 3, 1.5), (1, 3, 2.0), (3, 1, 1.0)]
    for r, target in zip(flown, expected):
        assert np.linalg.norm(r.position - target) < 0.5
    # The replaced viewpoints (4, 4) and (0, 4) were never flown to.
    track = report.track[:, 1:4]
    for gone in ([4.0, 4.0, 1.5], [0.0, 4.0, 1.5]):
        assert np.min(np.linalg.norm(track - gone, axis=1)) > 1.0
    assert [e.kind for e in events].count("replanned") == 2


# ---------------------------------------------------------------------- external vision
class Relay:
    """A UDP relay between the vehicle and a client that decodes what the client sends."""

    def __init__(self, vehicle_port: int, listen_port: int, client_port: int) -> None:
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the vehicle
        self.a.bind(("127.0.0.1", listen_port))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the client
        self.b.bind(("127.0.0.1", 0))
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.client = ("127.0.0.1", client_port)
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.odometry: list = []
        self.stop = False
        self.threads = [threading.Thread(target=self._pump, args=(self.a, self.b, self.client,
                                                                 False), daemon=True),
                        threading.Thread(target=self._pump, args=(self.b, self.a, self.vehicle,
                                                                 True), daemon=True)]
        for t in self.threads:
            t.start()

    def _pump(self, src, dst, to, decode):
        src.settimeout(0.05)
        while not self.stop:
            try:
                data, _ = src.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if decode:
                for m in self.mav.parse_buffer(data) or []:
                    if m.get_type() == "ODOMETRY":
                        self.odometry.append(m)
            dst.sendto(data, to)

    def close(self):
        self.stop = True
        for t in self.threads:
            t.join()
        self.a.close()
        self.b.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_vision_odometry_as_ekf2_reads_it(instance, backend):
    from tests.flight.conftest import free_instance
    client_port = 14540 + free_instance()
    with SitlVehicle(SitlOptions(speed=SPEED, instance=instance)) as sitl:
        relay = Relay(sitl.ports.api_local, sitl.ports.api_remote, client_port)
        v = connect_vehicle(f"udpin://127.0.0.1:{client_port}", backend, timeout=15.0,
                            options=VehicleOptions(imu_rate_hz=0))
        try:
            v.wait_ready(30.0)
            T = np.eye(4)
            T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # facing north (+y)
            T[:3, 3] = [0.5, 0.25, 0.0]
            cov = np.diag([0.01, 0.04, 0.09, 1e-3, 2e-3, 3e-3])
            t = v.vehicle_time
            v.send_vision_odometry(T, [0.0, 0.2, 0.0], cov, t, np.eye(3) * 0.01,
                                   reset_counter=1, quality=90)
            ok = sitl.wait_until(lambda: sitl.vision() is not None, 2.0)
            sample = sitl.vision()
        finally:
            v.close()
            relay.close()
    assert ok and sample.source == "ODOMETRY"
    np.testing.assert_allclose(sample.position_ned, [0.25, 0.5, 0.0], atol=1e-6)
    np.testing.assert_allclose(sample.q, [1, 0, 0, 0], atol=1e-6)
    assert sample.time_usec == round(t * 1e6)
    m = relay.odometry[-1]
    assert m.frame_id == mavlink2.MAV_FRAME_LOCAL_FRD
    assert m.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD
    assert m.estimator_type == mavlink2.MAV_ESTIMATOR_TYPE_VIO and m.reset_counter == 1
    np.testing.assert_allclose([m.vx, m.vy, m.vz], [0.2, 0.0, 0.0], atol=1e-6)  # forward
    np.testing.assert_allclose([m.pose_covariance[i] for i in (0, 6, 11, 15, 18, 20)],
                               [0.04, 0.01, 0.09, 1e-3, 2e-3, 3e-3], rtol=1e-5)
    np.testing.assert_allclose([m.velocity_covariance[i] for i in (0, 6, 11)], [0.01] * 3,
                               rtol=1e-5)


# ---------------------------------------------------------------------- errors
@pytest.mark.parametrize("backend", BACKENDS)
def test_connect_timeout_names_the_url(instance, backend):
    url = api_url(instance)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match=f"no autopilot heartbeat on {url}"):
        connect_vehicle(url, backend, timeout=0.5)
    assert time.monotonic() - t0 < 10


def test_bad_url_and_backend():
    with pytest.raises(LinkError, match="unknown scheme 'http'"):
        connect_vehicle("http://x:1", "pymavlink")
    with pytest.raises(VehicleError, match="unknown vehicle backend 'ros'"):
        connect_vehicle(api_url(0), "ros")


@pytest.mark.parametrize("backend", BACKENDS)
def test_refusals_timeouts_and_link_loss(instance, backend):
    sitl = SitlVehicle(SitlOptions(speed=SPEED, instance=instance)).start()
    v = connect_vehicle(api_url(instance), backend, timeout=15.0,
                        options=VehicleOptions(link_timeout_s=1.0, imu_rate_hz=0))
    try:
        v.wait_ready(30.0)
        # A refused command names the command and the vehicle's answer.
        sitl.inject_failure("gps")
        sitl.wait(0.5)
        with pytest.raises(VehicleError, match=r"arm: refused by the vehicle at udpin://"):
            v.arm()
        sitl.inject_failure("gps", failed=False)
        # Bad input never reaches the wire.
        with pytest.raises(VehicleError, match="takeoff: altitude must be > 0"):
            v.takeoff(-1.0)
        with pytest.raises(VehicleError, match="goto position must be finite"):
            v.goto([np.nan, 0.0, 1.0])
        # Waits count vehicle seconds.
        t0 = v.vehicle_time
        with pytest.raises(VehicleError, match="never: timed out after 2 s of vehicle time"):
            v.wait_until(lambda: None, 2.0, "never")
        assert 2.0 <= v.vehicle_time - t0 < 3.0
        # The vehicle goes silent: the wall-clock watchdog names the URL.
        sitl.stop()
        with pytest.raises(LinkError, match=f"no telemetry from {api_url(instance)}"):
            v.wait_until(lambda: None, 100.0, "after loss")
    finally:
        v.close()
        sitl.stop()


@pytest.mark.parametrize("backend", BACKENDS)
def test_uploaded_geofence_is_enforced_by_the_vehicle(instance, backend):
    fence = Geofence(polygons=(Polygon(np.array([[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5],
                                                 [-1.5, 1.5]])),))
    # A long COM_OF_LOSS_T: at --speed 4 MAVSDK's 20 Hz setpoint resend is 0.2 s of vehicle
    # time apart, and a busy host (the suite on 2 cores) stalls it past 1 s: the vehicle then
    # took the offboard-loss action (tested elsewhere) instead of the geofence's Hold.
    with SitlProcess({"speed": SPEED, "instance": instance, "params": {"COM_OF_LOSS_T": 5.0}}):
        v = connect_vehicle(api_url(instance), backend, timeout=15.0, options=NO_IMU)
        try:
            v.wait_ready(30.0)
            v.upload_geofence(fence)
            v.arm()
            v.takeoff(1.5)
            xs: list[float] = []
            v.subscribe(lambda s: xs.append(s.position[0]))
            v.set_velocity_setpoint([1.0, 0.0, 0.0], yaw=0.0)  # east, out of the fence
            v.offboard_start()
            # The vehicle's own breach action (GF_ACTION 2: Hold) stops it at the fence.
            v.wait_until(lambda: v.latest().mode is FlightMode.HOLD or None, 10.0, "breach")
            v.sleep(2.0)
            assert v.latest().mode is FlightMode.HOLD
            assert 1.5 < max(xs) < 2.5  # crossed the fence line, then stopped
            # PX4's Hold holds where the vehicle stopped, not at an earlier hold point.
            assert abs(xs[-1] - max(xs)) < 0.3, (xs[-1], max(xs))
        finally:
            v.close()
