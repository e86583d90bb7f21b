"""MAVSDK (4.x, the C library binding) flies the built-in vehicle as it flies PX4 SITL."""

import time

import numpy as np
import pytest
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.geofence import FenceType, Geofence, GeofenceData, Point, Polygon
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
from mavsdk.plugins.telemetry import Telemetry
from sitl_client import free_instance

from flight.sitl import SitlOptions, SitlVehicle
from flight.sitl.modes import FlightMode

SPEED = 8.0


@pytest.fixture(scope="module")
def vehicle():
    # MAVSDK streams offboard setpoints at 20 Hz of wall time (2.5 Hz of vehicle time at
    # speed 8): a long COM_OF_LOSS_T keeps a busy host from looking like a lost link.
    with SitlVehicle(SitlOptions(speed=SPEED, instance=free_instance(),
                                 params={"COM_OF_LOSS_T": 5.0})) as v:
        yield v


@pytest.fixture(scope="module")
def system(vehicle):
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(vehicle.ports.api_url)  # udpin://127.0.0.1:14540+N, as for PX4
    autopilot = sdk.first_autopilot(10.0)
    assert autopilot is not None
    yield autopilot
    sdk.destroy()


def until(vehicle, predicate, timeout):
    """Poll ``predicate`` until true or ``timeout`` vehicle seconds pass."""
    end = vehicle.clock() + timeout
    while vehicle.clock() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


def test_connect_arm_takeoff_land(vehicle, system):
    tel, act = Telemetry(system), Action(system)
    assert until(vehicle, tel.health_all_ok, 10.0)
    health = tel.health()
    assert health.is_armable and health.is_home_position_ok and health.is_global_position_ok
    act.set_takeoff_altitude(3.0)
    assert act.get_takeoff_altitude() == pytest.approx(3.0)
    act.arm()
    act.takeoff()
    assert until(vehicle, lambda: tel.in_air() and tel.position().relative_altitude_m > 2.9,
                 15.0)
    assert vehicle.truth().position[2] == pytest.approx(3.0, abs=0.15)
    assert until(vehicle, lambda: vehicle.mode is FlightMode.HOLD, 5.0)
    act.land()
    assert until(vehicle, lambda: not tel.armed(), 20.0)
    assert not tel.in_air() and vehicle.truth().on_ground


def test_mission_upload_fly_and_finish(vehicle, system):
    tel, act, mission = Telemetry(system), Action(system), Mission(system)
    items = []
    for x, y in [(0, 2), (4, 2), (4, 4), (0, 4)]:
        lat, lon, _ = vehicle.origin.geodetic_from_world([x, y, 0.0])
        items.append(MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=1.5,
                                 yaw_deg=0.0))
    mission.set_return_to_launch_after_mission(True)
    mission.upload_mission(MissionPlan(items))
    act.arm()
    mission.start_mission()  # from the ground: PX4 climbs first, then flies the legs
    assert until(vehicle, mission.is_mission_finished, 60.0)
    progress = mission.mission_progress()
    assert progress.current == progress.total == 4  # MAVSDK counts its own 4 items
    assert until(vehicle, lambda: not tel.armed(), 30.0)  # RTL after the mission, landed
    home_ned = vehicle.call(lambda ap: ap.home_ned)
    assert np.hypot(*(vehicle.truth().position_ned[:2] - home_ned[:2])) < 0.3


def test_offboard_velocity(vehicle, system):
    tel, act, off = Telemetry(system), Action(system), Offboard(system)
    act.set_takeoff_altitude(2.0)
    act.arm()
    act.takeoff()
    assert until(vehicle, lambda: vehicle.mode is FlightMode.HOLD
                 and vehicle.truth().position[2] > 1.9, 15.0)
    off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    off.start()
    assert until(vehicle, lambda: vehicle.mode is FlightMode.OFFBOARD, 2.0)
    off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))  # north
    vehicle.wait(3.0)
    v = vehicle.truth().velocity  # world ENU: north is +y
    assert v[1] == pytest.approx(1.0, abs=0.15) and abs(v[0]) < 0.15
    off.stop()
    assert until(vehicle, lambda: vehicle.mode is FlightMode.HOLD, 3.0)
    act.land()
    assert until(vehicle, lambda: not tel.armed(), 20.0)


def test_goto_hold_and_return_to_launch(vehicle, system):
    tel, act = Telemetry(system), Action(system)
    act.set_takeoff_altitude(2.0)
    act.arm()
    act.takeoff()
    assert until(vehicle, lambda: vehicle.mode is FlightMode.HOLD
                 and vehicle.truth().position[2] > 1.9, 15.0)
    target = np.array([15.0, 0.0, 2.5])  # a 15 m leg east
    lat, lon, _ = vehicle.origin.geodetic_from_world([*target[:2], 0.0])
    start = vehicle.truth().position
    act.goto_location(lat, lon, vehicle.options.home[2] + 2.5, 0.0)  # AMSL, as for PX4
    # HOLD a metre into the leg: the vehicle brakes (jerk-limited, so still accelerating it
    # takes some metres), holds short of the target, and stays
    assert until(vehicle, lambda: np.linalg.norm(vehicle.truth().position - start) > 1.0, 10.0)
    act.hold()
    assert until(vehicle, lambda: vehicle.mode is FlightMode.HOLD
                 and np.linalg.norm(vehicle.truth().velocity) < 0.05, 10.0)
    vehicle.wait(4.0)  # settled on the setpoint
    held = vehicle.truth().position
    vehicle.wait(2.0)
    assert np.linalg.norm(vehicle.truth().position - held) < 0.05
    assert np.linalg.norm(held - target) > 4.0  # (measured: 8.3-8.6 m along)
    act.goto_location(lat, lon, vehicle.options.home[2] + 2.5, 0.0)
    assert until(vehicle, lambda: np.linalg.norm(vehicle.truth().position - target) < 0.15,
                 30.0)
    act.return_to_launch()
    assert until(vehicle, lambda: not tel.armed(), 30.0)
    home_ned = vehicle.call(lambda ap: ap.home_ned)  # where it armed (this module's vehicle
    end_ned = vehicle.truth().position_ned  # flew earlier tests)
    assert np.hypot(*(end_ned[:2] - home_ned[:2])) < 0.2


def test_geofence_upload(vehicle, system):
    fence = Geofence(system)
    points = []
    for x, y in [(-3, -2), (7, -2), (7, 6), (-3, 6)]:
        lat, lon, _ = vehicle.origin.geodetic_from_world([x, y, 0.0])
        points.append(Point(lat, lon))
    fence.upload_geofence(GeofenceData(polygons=[Polygon(points, FenceType.INCLUSION)]))
    polygons = vehicle.call(lambda ap: ap.missions.geofence.inclusion_polygons)
    assert len(polygons) == 1 and len(polygons[0]) == 4
    north, east = polygons[0][2]
    assert (east, north) == pytest.approx((7.0, 6.0), abs=0.01)  # world x = east
    fence.clear_geofence()
    assert vehicle.call(lambda ap: ap.missions.geofence.empty)


def test_gps_global_origin_is_home(vehicle, system):
    origin = Telemetry(system).get_gps_global_origin()
    lat, lon, alt = vehicle.options.home
    assert origin.latitude_deg == pytest.approx(lat, abs=1e-7)
    assert origin.longitude_deg == pytest.approx(lon, abs=1e-7)
    assert origin.altitude_m == pytest.approx(alt, abs=1e-3)  # a float32 on the way
