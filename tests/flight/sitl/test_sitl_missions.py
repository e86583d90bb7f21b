"""Mission protocol (mission, fence, rally) and a mission flown end to end over UDP."""

import itertools
import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import Client, free_instance, item

from flight.frames import GeodeticHome
from flight.sitl import SitlOptions, SitlVehicle

HOME = GeodeticHome(47.397742, 8.545594, 488.0)
WAYPOINTS = [(0.0, 2.0), (4.0, 2.0), (4.0, 4.0), (0.0, 4.0)]  # world ENU (m), the default plan
ALT = 1.5


def latlon(x: float, y: float) -> tuple[int, int]:
    lat, lon, _ = HOME.geodetic_from_world([x, y, 0.0])
    return round(lat * 1e7), round(lon * 1e7)


def default_plan(hold_s: float = 1.0) -> list:
    """Takeoff to 1.5 m, the four default waypoints (facing north), land at home."""
    items = [item(0, mavlink.MAV_CMD_NAV_TAKEOFF, *latlon(0, 0), ALT)]
    for i, (x, y) in enumerate(WAYPOINTS, start=1):
        items.append(item(i, mavlink.MAV_CMD_NAV_WAYPOINT, *latlon(x, y), ALT,
                          params=(hold_s, 0.0, 0.0, 0.0)))
    items.append(item(5, mavlink.MAV_CMD_NAV_LAND, *latlon(0, 0), 0.0))
    return items


@pytest.fixture
def vehicle():
    with SitlVehicle(SitlOptions(speed=10.0, instance=free_instance(), imu_noise=False)) as v:
        yield v


@pytest.fixture
def client(vehicle):
    c = Client(vehicle)
    c.quiet()
    yield c
    c.close()


def download(client: Client, mission_type: int = 0) -> list:
    client.drain()
    client.mav.mission_request_list_send(*client.target, mission_type)
    count = client.recv("MISSION_COUNT").count
    out = []
    for seq in range(count):
        client.mav.mission_request_int_send(*client.target, seq, mission_type)
        out.append(client.recv("MISSION_ITEM_INT", cond=lambda m, s=seq: m.seq == s))
    client.mav.mission_ack_send(*client.target, 0, mission_type)
    return out


def test_upload_download_set_current_and_clear(client):
    plan = default_plan()
    assert client.upload(plan).type == mavlink.MAV_MISSION_ACCEPTED
    back = download(client)
    assert [(m.command, m.x, m.y, m.z, m.param1) for m in back] == \
        [(m.command, m.x, m.y, m.z, m.param1) for m in plan]
    cur = client.recv("MISSION_CURRENT", cond=lambda m: m.total == len(plan))
    assert cur.seq == 0 and cur.mission_state == mavlink.MISSION_STATE_NOT_STARTED
    client.mav.mission_set_current_send(*client.target, 2)
    assert client.recv("MISSION_CURRENT", cond=lambda m: m.seq == 2) is not None
    assert client.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 3) == 0
    assert client.recv("MISSION_CURRENT", cond=lambda m: m.seq == 3) is not None
    assert client.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 99) == \
        mavlink.MAV_RESULT_DENIED
    client.mav.mission_clear_all_send(*client.target, 0)
    assert client.recv("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
    assert download(client) == []


@pytest.mark.parametrize(
    ("bad", "result"),
    [
        (item(1, 31010, *latlon(1, 1), ALT), mavlink.MAV_MISSION_UNSUPPORTED),
        (item(1, 16, 10, 20, ALT, frame=mavlink.MAV_FRAME_LOCAL_NED),
         mavlink.MAV_MISSION_UNSUPPORTED_FRAME),
        (item(1, 16, *latlon(1, 1), math.nan), mavlink.MAV_MISSION_INVALID_PARAM7),
        (item(1, 16, *latlon(1, 1), ALT, params=(math.inf, 0, 0, 0)),
         mavlink.MAV_MISSION_INVALID_PARAM1),
        (item(1, 16, *latlon(100_000, 0), ALT), mavlink.MAV_MISSION_INVALID_PARAM5_X),
        (item(1, 178, params=(1, math.nan, -1, 0), frame=2), mavlink.MAV_MISSION_INVALID_PARAM2),
    ],
)
def test_invalid_items_are_refused_naming_the_item(client, bad, result):
    assert client.upload(default_plan()).type == mavlink.MAV_MISSION_ACCEPTED
    plan = [item(0, 22, *latlon(0, 0), ALT), bad]
    ack = client.upload(plan)
    assert ack.type == result
    text = client.recv("STATUSTEXT", cond=lambda m: "Mission item" in m.text)
    assert "Mission item 1 rejected" in text.text
    assert len(download(client)) == len(default_plan())  # the old mission is kept


def test_too_many_items_is_no_space(client):
    client.mav.mission_count_send(*client.target, 5000, 0)
    assert client.recv("MISSION_ACK").type == mavlink.MAV_MISSION_NO_SPACE


def test_fence_and_rally_plans(client, vehicle):
    corners = [(-3, -2), (7, -2), (7, 6), (-3, 6)]
    fence = [item(i, mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, *latlon(x, y), 0.0,
                  params=(4, 0, 0, 0), frame=mavlink.MAV_FRAME_GLOBAL_INT, mission_type=1)
             for i, (x, y) in enumerate(corners)]
    assert client.upload(fence, mission_type=1).type == mavlink.MAV_MISSION_ACCEPTED
    assert len(download(client, 1)) == 4
    assert vehicle.call(lambda ap: len(ap.missions.geofence.inclusion_polygons)) == 1
    # A polygon whose vertex count is wrong is not a polygon.
    broken = [item(i, 5001, *latlon(x, y), 0.0, params=(5, 0, 0, 0), frame=5, mission_type=1)
              for i, (x, y) in enumerate(corners)]
    assert client.upload(broken, mission_type=1).type == mavlink.MAV_MISSION_INVALID
    # the whole reason, in MAVLink 2 chunks (it is longer than one STATUSTEXT's 50 bytes)
    text = client.recv_text(lambda t: "fence item" in t)
    assert text == ("Mission rejected: fence item 0: polygon needs >= 3 vertices and "
                    "param1 = its vertex count, got 5.0")
    assert len(download(client, 1)) == 4  # the old fence is kept
    rally = [item(0, mavlink.MAV_CMD_NAV_RALLY_POINT, *latlon(5, 0), 0.0, frame=6,
                  mission_type=2)]
    assert client.upload(rally, mission_type=2).type == mavlink.MAV_MISSION_ACCEPTED
    assert [m.command for m in download(client, 2)] == [mavlink.MAV_CMD_NAV_RALLY_POINT]


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + np.outer(t, ab)), axis=1)


def test_default_mission_flown_in_straight_legs(client, vehicle):
    assert client.upload(default_plan(hold_s=1.0)).type == mavlink.MAV_MISSION_ACCEPTED
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert client.command(mavlink.MAV_CMD_MISSION_START, 0, 0) == 0
    track, heard = [], []
    t0 = vehicle.clock()
    while vehicle.clock() - t0 < 60.0 and (vehicle.armed or vehicle.clock() - t0 < 1.0):
        tr = vehicle.truth()
        track.append((tr.t, *tr.position, tr.q_world_flu[0], tr.q_world_flu[3]))
        m = client.conn.recv_match(type="MISSION_ITEM_REACHED", blocking=False)
        if m is not None:
            heard.append(m.seq)
        time.sleep(0.002)
    heard += [m.seq for m in client.collect("MISSION_ITEM_REACHED", 0.2)]
    assert heard == [0, 1, 2, 3, 4, 5]  # over MAVLink, in order
    reached = [(seq, t) for t, seq in vehicle.call(lambda ap: list(ap.reached_log))]
    assert [s for s, _ in reached] == [0, 1, 2, 3, 4, 5]
    assert not vehicle.armed and vehicle.truth().on_ground
    tr = np.array(track)
    pos = tr[:, 1:4]
    corners = [np.array([0.0, 0.0, ALT])] + [np.array([x, y, ALT]) for x, y in WAYPOINTS]
    for c in corners[1:]:
        assert np.linalg.norm(pos - c, axis=1).min() < 1.0  # every waypoint reached
    # Between the first and the last waypoint, the track stays in a 1.5 m corridor.
    t_first = next(t for s, t in reached if s == 1) - 1.0
    t_last = next(t for s, t in reached if s == 4)
    leg = (tr[:, 0] >= t_first) & (tr[:, 0] <= t_last)
    dist = np.min([segment_distance(pos[leg], a, b) for a, b in itertools.pairwise(corners[1:])],
                  axis=0)
    assert dist.max() < 0.5  # well inside 1.5 m: the legs are flown straight
    # Hovering at each waypoint (the 1 s hold before its MISSION_ITEM_REACHED).
    for seq, c in zip(range(1, 5), corners[1:]):
        t_r = next(t for s, t in reached if s == seq)
        hold = (tr[:, 0] > t_r - 0.9) & (tr[:, 0] <= t_r)
        assert hold.sum() >= 3, "too few samples in the hold (is the host overloaded?)"
        rms = math.sqrt(np.mean(np.sum((pos[hold] - c) ** 2, axis=1)))
        assert rms < 0.2
    # The plan's heading (0 = north) is held at the waypoints: world yaw 90 degrees.
    yaw_world = np.degrees(2 * np.arctan2(tr[:, 5], tr[:, 4]))  # q = (w, 0, 0, z) when level
    for _, t_r in reached[1:5]:
        k = int(np.argmin(np.abs(tr[:, 0] - t_r)))
        assert yaw_world[k] == pytest.approx(90.0, abs=3.0)


def test_change_speed_item_limits_the_following_legs(client, vehicle):
    plan = [item(0, 22, *latlon(0, 0), ALT),
            item(1, mavlink.MAV_CMD_DO_CHANGE_SPEED, params=(1, 1.0, -1, 0), frame=2),
            item(2, 16, *latlon(0, 4), ALT),
            item(3, 16, *latlon(0, 0), ALT)]
    assert client.upload(plan).type == mavlink.MAV_MISSION_ACCEPTED
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert client.command(mavlink.MAV_CMD_MISSION_START, 0, 0) == 0
    speeds = []
    reached = client.recv("MISSION_ITEM_REACHED", 20.0, lambda m: m.seq == 0)
    assert reached is not None
    t0 = vehicle.clock()
    while vehicle.clock() - t0 < 12.0:
        v = vehicle.truth().velocity
        speeds.append(math.hypot(v[0], v[1]))
        time.sleep(0.002)
    speeds = np.array(speeds)
    cruising = speeds[speeds > 0.5]
    assert np.median(cruising) == pytest.approx(1.0, abs=0.05)  # MPC_XY_CRUISE is 5 m/s
    assert speeds.max() < 1.25  # tracking lag only: the setpoint never exceeds 1 m/s


def test_replanning_in_flight_continues_the_current_leg(client, vehicle):
    plan = [item(0, 22, *latlon(0, 0), ALT), item(1, 16, *latlon(0, 6), ALT),
            item(2, 16, *latlon(0, 0), ALT)]
    assert client.upload(plan).type == mavlink.MAV_MISSION_ACCEPTED
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert client.command(mavlink.MAV_CMD_MISSION_START, 0, 0) == 0
    assert client.recv("MISSION_CURRENT", 20.0, lambda m: m.seq == 1) is not None
    assert vehicle.wait_until(lambda: vehicle.truth().position[1] > 2.0, 10.0)
    # Insert a viewpoint after the leg being flown; flag that leg's item as current.
    new = [item(0, 22, *latlon(0, 0), ALT), item(1, 16, *latlon(0, 6), ALT),
           item(2, 16, *latlon(2, 6), ALT), item(3, 16, *latlon(0, 0), ALT)]
    new[1].current = 1
    speeds = []
    assert client.upload(new).type == mavlink.MAV_MISSION_ACCEPTED
    while vehicle.truth().position[1] < 5.0:
        speeds.append(np.linalg.norm(vehicle.truth().velocity))
        time.sleep(0.002)
    assert min(speeds) > 0.5  # no stop: the same leg goes on
    reached = client.recv("MISSION_ITEM_REACHED", 20.0, lambda m: m.seq == 2)
    assert reached is not None
    assert np.linalg.norm(vehicle.truth().position - [2.0, 6.0, ALT]) < 1.0
