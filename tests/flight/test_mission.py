"""Missions: .plan and PathFinder-format reading/writing, MAVLink encoding, every validation error."""

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from flight.errors import MissionFileError
from flight.frames import GeodeticHome
from flight.geofence import Geofence, Polygon
from flight.mission import (
    DEFAULT_HOME,
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    Mission,
    MissionItem,
    load_mission,
    plan_to_dict,
    waypoint,
    write_plan,
)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PLAN = ROOT / "missions" / "plans" / "default.plan"
FENCE = Geofence(polygons=(Polygon(np.array([[-3.0, -2], [7, -2], [7, 6], [-3, 6]])),),
                 max_altitude_m=3.2)


def square_mission(alt: float = 1.5) -> Mission:
    yaw = math.pi / 2
    items = [MissionItem("takeoff", [0, 0, alt], yaw),
             MissionItem("speed", speed_m_s=1.5),
             *(waypoint(p, yaw, hold_s=h) for p, h in
               [((0, 2, alt), 0.0), ((4, 2, alt), 1.0), ((4, 4, alt), 0.0), ((0, 4, alt), 0.0)]),
             MissionItem("loiter_time", [0, 3, alt], None, hold_s=2.0),
             MissionItem("land", [0, 0, 0], yaw)]
    return Mission(tuple(items), home=DEFAULT_HOME, geofence=FENCE, cruise_speed_m_s=1.0)


def write_json(tmp_path: Path, doc: dict, name: str = "m.plan") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


# ------------------------------------------------------------------------ round trips
def test_plan_round_trip_keeps_every_item(tmp_path):
    m = square_mission()
    path = write_plan(m, tmp_path / "square.plan")
    back = load_mission(path)
    assert [it.kind for it in back.items] == [it.kind for it in m.items]
    np.testing.assert_allclose(back.positions(), m.positions(), atol=1e-6)
    for a, b in zip(m.items, back.items):
        assert a.hold_s == b.hold_s and a.speed_m_s == b.speed_m_s
        assert (a.yaw is None) == (b.yaw is None)
        if a.yaw is not None:
            assert math.isclose(a.yaw, b.yaw, abs_tol=1e-9)
    assert back.home == DEFAULT_HOME and back.geofence.max_altitude_m == 3.2
    assert back.source == str(path)


def test_plan_file_is_qgc_shaped(tmp_path):
    doc = json.loads(write_plan(square_mission(), tmp_path / "a.plan").read_text())
    assert doc["fileType"] == "Plan" and doc["version"] == 1
    assert doc["mission"]["version"] == 2 and doc["mission"]["firmwareType"] == 12
    wp = doc["mission"]["items"][2]
    assert wp["type"] == "SimpleItem" and wp["command"] == 16 and wp["frame"] == 3
    assert len(wp["params"]) == 7 and wp["params"][6] == 1.5
    # A waypoint without yaw writes QGC's null (NaN) param 4.
    loiter = doc["mission"]["items"][6]
    assert loiter["command"] == 19 and loiter["params"][3] is None


def test_write_is_atomic_and_leaves_nothing_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "x.plan"
    write_plan(square_mission(), target)
    before = target.read_text()

    def fail(*_args):
        raise OSError("disk full")
    monkeypatch.setattr("flight.mission.os.replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_plan(square_mission(alt=2.0), target)
    # The old file is intact and no temporary file is left behind.
    assert target.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["x.plan"]


def test_mavlink_encoding_matches_the_protocol():
    raw = square_mission().to_mavlink(current=2)
    assert [r.seq for r in raw] == list(range(len(raw)))
    assert [r.current for r in raw] == [0, 0, 1, 0, 0, 0, 0, 0]
    to, sp, wp1, wp2 = raw[:4]
    assert to.command == MAV_CMD_NAV_TAKEOFF and to.frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    assert to.z == 1.5 and (to.x, to.y) == (473977420, 85455940)
    assert sp.command == MAV_CMD_DO_CHANGE_SPEED and (sp.param1, sp.param2) == (1.0, 1.5)
    # World yaw 90 deg (facing north) is NED heading 0.
    assert wp1.command == MAV_CMD_NAV_WAYPOINT and abs(wp1.param4) < 1e-9
    assert wp2.param1 == 1.0  # hold time
    # 4 m east of home is +4 m in longitude at this latitude: degE7 quantisation < 1 cm.
    geo = DEFAULT_HOME.geodetic_from_world([4, 2, 0])
    assert abs(wp2.x - geo[0] * 1e7) <= 0.5 and abs(wp2.y - geo[1] * 1e7) <= 0.5
    assert raw[-1].command == MAV_CMD_NAV_LAND and math.isnan(raw[-2].param4)


def test_rebasing_keeps_the_ground_track():
    m = square_mission()
    other = GeodeticHome(*DEFAULT_HOME.geodetic_from_world([1.0, 1.0, 0.0]))
    moved = m.rebased(other)
    np.testing.assert_allclose(moved.positions()[:, :2], m.positions()[:, :2] - 1.0, atol=1e-4)
    np.testing.assert_allclose(moved.positions()[:, 2], m.positions()[:, 2])
    # The MAVLink items of both agree to the wire's degE7 resolution.
    for a, b in zip(m.to_mavlink(), moved.to_mavlink()):
        assert abs(a.x - b.x) <= 1 and abs(a.y - b.y) <= 1


def test_default_plan_matches_the_shared_defaults():
    m = load_mission(DEFAULT_PLAN)
    kinds = [it.kind for it in m.items]
    assert kinds == ["takeoff", "waypoint", "waypoint", "waypoint", "waypoint", "land"]
    np.testing.assert_allclose(m.positions()[1:5], [[0, 2, 1.5], [4, 2, 1.5], [4, 4, 1.5],
                                                    [0, 4, 1.5]], atol=1e-6)
    assert m.items[0].position[2] == 1.5
    for it in m.items[1:5]:  # camera faces the door wall (+y, NED heading 0)
        assert math.isclose(it.yaw, math.pi / 2, abs_tol=1e-9)
        assert it.acceptance_radius_m is None  # the plan's default: the autopilot's own
    assert m.geofence.polygons and m.geofence.max_altitude_m is not None


# ------------------------------------------------------------------------ own format
OWN_TOML = """
name = "square"
cruise_speed = 1.0
acceptance_radius = 0.3
[geofence]
max_altitude = 3.0
polygons = [{points = [[-3, -2], [7, -2], [7, 6], [-3, 6]]}]
[[items]]
type = "takeoff"
altitude = 1.5
[[items]]
type = "waypoint"
position = [0, 2, 1.5]
yaw_deg = 90
speed = 2.0
[[items]]
type = "loiter_time"
position = [4, 2, 1.5]
time = 3
[[items]]
type = "rtl"
"""


def test_own_format_toml_and_yaml_agree(tmp_path):
    import tomllib

    import yaml
    t = tmp_path / "m.toml"
    t.write_text(OWN_TOML)
    y = tmp_path / "m.yaml"
    y.write_text(yaml.safe_dump(tomllib.loads(OWN_TOML)))
    a, b = load_mission(t), load_mission(y)
    assert [it.kind for it in a.items] == ["takeoff", "speed", "waypoint", "loiter_time", "rtl"]
    assert [it.kind for it in b.items] == [it.kind for it in a.items]
    np.testing.assert_allclose(a.positions(), b.positions())
    assert a.home is None  # relative to wherever the vehicle's home is
    assert a.items[1].speed_m_s == 2.0 and a.items[2].acceptance_radius_m == 0.3
    assert math.isclose(a.items[2].yaw, math.pi / 2)
    assert a.items[3].hold_s == 3.0


def test_own_format_converts_to_plan(tmp_path):
    t = tmp_path / "m.toml"
    t.write_text(OWN_TOML)
    m = load_mission(t, home=DEFAULT_HOME)
    back = load_mission(write_plan(m, tmp_path / "m.plan"))
    np.testing.assert_allclose(back.positions(), m.positions(), atol=1e-6)


# ------------------------------------------------------------------------ validation
def plan_doc() -> dict:
    return plan_to_dict(square_mission())


def mutate(doc: dict, path: list, value=None, delete=False) -> dict:
    doc = copy.deepcopy(doc)
    d = doc
    for k in path[:-1]:
        d = d[k]
    if delete:
        del d[path[-1]]
    else:
        d[path[-1]] = value
    return doc


@pytest.mark.parametrize("change,needle", [
    (lambda d: mutate(d, ["mission", "items", 2, "command"], 12345),
     "mission.items[2]: command: unknown or unsupported command 12345"),
    (lambda d: mutate(d, ["mission", "items", 3, "params", 4], float("nan")),
     "mission.items[3]: params[4] (latitude) is NaN"),
    (lambda d: mutate(d, ["mission", "items", 3, "params", 6], None),
     "mission.items[3]: params[6] (altitude) is NaN/null"),
    (lambda d: mutate(d, ["mission", "items", 3, "params", 6], float("inf")),
     "mission.items[3]: params[6] (altitude): is infinite"),
    (lambda d: mutate(d, ["mission", "items", 2, "command"], delete=True),
     "mission.items[2]: command: missing field"),
    (lambda d: mutate(d, ["mission", "items", 2, "params"], delete=True),
     "mission.items[2]: params: missing field"),
    (lambda d: mutate(d, ["mission", "items", 2, "params"], [0, 0, 0]),
     "mission.items[2]: params: expected a list of 7"),
    (lambda d: mutate(d, ["mission", "items", 2, "params", 0], "long"),
     "mission.items[2]: params[0] (param1): expected a number"),
    (lambda d: mutate(d, ["mission", "items", 2, "type"], "ComplexItem"),
     "mission.items[2]: complex item"),
    (lambda d: mutate(d, ["mission", "items", 2, "frame"], 10),
     "mission.items[2]: frame: terrain-relative"),
    (lambda d: mutate(d, ["mission", "items", 2, "params", 6], 5.0),
     "mission.items[2]: waypoint outside the geofence: altitude 5.00 m is above"),
    (lambda d: mutate(d, ["mission", "items", 4, "params", 4], 47.3979),
     "mission.items[4]: waypoint outside the geofence: position"),
    (lambda d: mutate(d, ["mission", "items", 2, "params", 0], -1.0),
     "mission.items[2]: hold time -1 s must be >= 0"),
    (lambda d: mutate(d, ["mission", "items", 1, "params", 1], -1.0),
     "mission.items[1]: params[1] (speed)"),
    (lambda d: mutate(d, ["mission", "plannedHomePosition"], delete=True),
     "mission.plannedHomePosition: missing field"),
    (lambda d: mutate(d, ["mission", "items"], delete=True), "mission.items: missing field"),
    (lambda d: mutate(d, ["fileType"], "Mission"), "fileType: expected 'Plan'"),
    (lambda d: mutate(d, ["geoFence", "polygons", 0, "polygon"], delete=True),
     "geoFence.polygons[0].polygon: missing field"),
    (lambda d: mutate(d, ["geoFence"], "none"), "geoFence: expected an object"),
    (lambda d: mutate(d, ["geoFence", "polygons"], 5), "geoFence.polygons: expected a list"),
    (lambda d: mutate(d, ["geoFence", "circles"], "x"), "geoFence.circles: expected a list"),
])
def test_plan_validation_errors_name_file_item_and_field(tmp_path, change, needle):
    path = write_json(tmp_path, change(plan_doc()))
    with pytest.raises(MissionFileError) as err:
        load_mission(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and needle in msg, msg


def test_plan_leg_leaving_a_non_convex_fence(tmp_path):
    # An L-shaped fence: both waypoints inside, the straight leg between them cuts the corner.
    ell = np.array([[-1, -1], [6, -1], [6, 1], [1, 1], [1, 6], [-1, 6]], dtype=float)
    m = Mission((MissionItem("takeoff", [0, 0, 1], None), waypoint([5, 0, 1]),
                 waypoint([0, 5, 1]), MissionItem("land", [0, 5, 0], None)),
                home=DEFAULT_HOME, geofence=Geofence(polygons=(Polygon(ell),)))
    path = write_json(tmp_path, plan_to_dict(m))
    with pytest.raises(MissionFileError, match=r"mission.items\[2\]: the leg from "
                                               r"mission.items\[1\] leaves the geofence"):
        load_mission(path)


def test_bad_json_and_unknown_suffix_and_missing_file(tmp_path):
    p = tmp_path / "broken.plan"
    p.write_text("{ not json")
    with pytest.raises(MissionFileError, match="broken.plan: not valid JSON"):
        load_mission(p)
    q = tmp_path / "m.txt"
    q.write_text("x")
    with pytest.raises(MissionFileError, match="unknown mission format '.txt'"):
        load_mission(q)
    with pytest.raises(MissionFileError, match="nope.plan: no such file"):
        load_mission(tmp_path / "nope.plan")


@pytest.mark.parametrize("name", ["m.plan", "m.toml", "m.yaml"])
def test_binary_or_unreadable_file_names_the_file(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(b"\xff\xfe\x00\x81binary")
    with pytest.raises(MissionFileError, match=f"{name}: not a UTF-8 text file"):
        load_mission(p)


def test_plan_with_a_bad_caller_altitude_limit_names_it(tmp_path):
    path = write_json(tmp_path, mutate(plan_doc(), ["geoFence"], delete=True))
    with pytest.raises(MissionFileError, match="max altitude must be positive and finite"):
        load_mission(path, max_altitude_m=-5.0)


@pytest.mark.parametrize("snippet,needle", [
    ('[[items]]\ntype = "flip"\n', "items[0].type: unknown item type 'flip'"),
    ('[[items]]\ntype = "waypoint"\n', "items[0].position: Field required"),
    ('[[items]]\nposition = [0, 1, 1]\n', "items[0].type: missing field"),
    ('[[items]]\ntype = "waypoint"\nposition = [0, nan, 1]\n', "items[0].position[1]"),
    ('[[items]]\ntype = "waypoint"\nposition = [0, 1, inf]\n', "items[0].position[2]"),
    ('[[items]]\ntype = "waypoint"\nposition = [0, 1]\n', "items[0].position"),
    ('[[items]]\ntype = "waypoint"\nposition = [0, 1, 1]\nhold = -2\n', "items[0].hold"),
    ('[[items]]\ntype = "waypoint"\nposition = [0, 1, 1]\ncolour = "red"\n',
     "items[0].colour: Extra inputs are not permitted"),
    ('[[items]]\ntype = "speed"\nspeed = 0\n', "items[0].speed"),
    ('[geofence]\nmax_altitude = 1.0\n[[items]]\ntype = "waypoint"\nposition = [0, 1, 2]\n',
     "items[0]: waypoint outside the geofence: altitude 2.00 m"),
    (('[geofence]\npolygons = [{points = [[0, 0], [1, 0], [1, 1], [0, 1]]}]\n'
      '[[items]]\ntype = "waypoint"\nposition = [3, 1, 1]\n'),
     "items[0]: waypoint outside the geofence: position (3.00, 1.00)"),
    ('[geofence]\npolygons = [{points = [[0, 0], [1, 0]]}]\n[[items]]\ntype = "rtl"\n',
     "geofence: a polygon needs at least 3"),
    ('speed = 3\n[[items]]\ntype = "rtl"\n', "speed: Extra inputs are not permitted"),
    ('name = "x"\n', "items: Field required"),
    ('[[items]]\ntype = [1, 2]\n', "items[0].type: expected a string naming the item type"),
])
def test_own_format_validation_errors(tmp_path, snippet, needle):
    p = tmp_path / "m.toml"
    p.write_text(snippet)
    with pytest.raises(MissionFileError) as err:
        load_mission(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: ") and needle in msg, msg


def test_with_items_revalidates_against_the_fence():
    m = square_mission()
    items = list(m.items)
    items.insert(3, waypoint([20.0, 0.0, 1.5], origin="inserted[0]"))
    with pytest.raises(MissionFileError, match=r"inserted\[0\]: waypoint outside the geofence"):
        m.with_items(items)


def test_fence_items_as_px4_reads_them():
    from flight.geofence import Circle
    from flight.mission import (
        MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
        MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
        fence_to_mavlink,
    )
    fence = Geofence(polygons=(Polygon(np.array([[0.0, 0], [4, 0], [4, 3]])),),
                     circles=(Circle(np.array([1.0, 1.0]), 0.5, inclusion=False),))
    items = fence_to_mavlink(fence, DEFAULT_HOME)
    assert [i.seq for i in items] == [0, 1, 2, 3]
    assert all(i.mission_type == 1 for i in items)  # MAV_MISSION_TYPE_FENCE
    assert [i.command for i in items[:3]] == [MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION] * 3
    assert all(i.param1 == 3 for i in items[:3])  # vertex count on every vertex
    assert items[3].command == MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION and items[3].param1 == 0.5
    lat, lon, _ = DEFAULT_HOME.geodetic_from_world([4.0, 3.0, 0.0])
    assert abs(items[2].x - lat * 1e7) <= 0.5 and abs(items[2].y - lon * 1e7) <= 0.5
