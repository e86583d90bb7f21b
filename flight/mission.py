"""Waypoint missions: the model, QGroundControl ``.plan`` files, PathFinder's TOML/YAML format.

A :class:`Mission` is a flat list of :class:`MissionItem` in the order the autopilot flies
them; item ``i`` is MAVLink mission sequence number ``i`` (PX4 numbering: no home item at 0).
Positions are world metres (ENU: x east, y north, z up) relative to ``Mission.home``; a
mission without a home (PathFinder's format may omit it) is relative to wherever the
vehicle's home is, which is what an indoor flight wants. Yaw is the world yaw in radians
(counter-clockwise from +x; ``None`` keeps the autopilot's choice, NaN on the wire).

Supported items (MAVLink command, ``.plan`` params p1..p7):

=============  ==================  ===================================================
kind           command             params used
=============  ==================  ===================================================
takeoff        22 NAV_TAKEOFF      p4 yaw, p5-p7 lat/lon/alt
waypoint       16 NAV_WAYPOINT     p1 hold s, p2 acceptance radius (0: default), p4 yaw
loiter_time    19 NAV_LOITER_TIME  p1 loiter time s, p5-p7
land           21 NAV_LAND         p4 yaw, p5-p6 lat/lon
rtl            20 NAV_RETURN_TO_LAUNCH  -
speed          178 DO_CHANGE_SPEED p1 speed type (1: ground), p2 speed m/s
=============  ==================  ===================================================

``.plan`` altitudes in frame 3 (``MAV_FRAME_GLOBAL_RELATIVE_ALT``) are above home and are
the world z; frame 0 (AMSL) is converted with the plan's home; terrain frames are refused
(no terrain model indoors). QGC writes ``null`` for a NaN param; a null yaw means "keep".

PathFinder's own format (``.toml``, ``.yaml``/``.yml``)::

    name = "square"
    home = {lat = 47.397742, lon = 8.545594, alt = 488.0}   # optional
    cruise_speed = 1.0                                       # optional, m/s
    acceptance_radius = 0.3                                  # optional default, m
    [geofence]
    max_altitude = 3.0
    polygons = [{points = [[-3, -2], [7, -2], [7, 6], [-3, 6]]}]
    [[items]]
    type = "takeoff"
    altitude = 1.5
    [[items]]
    type = "waypoint"
    position = [0, 2, 1.5]
    yaw_deg = 90          # world yaw, degrees CCW from east (90 = facing north)
    speed = 1.0           # optional: a DO_CHANGE_SPEED item is inserted before it
    hold = 0.0
    [[items]]
    type = "land"         # position [x, y] optional, default home

Validation (both formats): an unknown command or item type, a NaN or infinity, a missing
field, a position outside the geofence (or a leg between two items that leaves it) raise
:class:`flight.errors.MissionFileError` naming the file and the item (``mission.items[3]``
for ``.plan``, ``items[3]`` for the own format) and the field.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pydantic
import yaml
from numpy.typing import ArrayLike, NDArray

from flight.errors import MissionFileError
from flight.frames import GeodeticHome, yaw_ned_to_world, yaw_world_to_ned
from flight.geofence import Circle, Geofence, Polygon

F64 = NDArray[np.float64]
Kind = Literal["takeoff", "waypoint", "loiter_time", "land", "rtl", "speed"]

# MAVLink constants (common.xml); kept here rather than importing pymavlink for six numbers.
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_GLOBAL_INT = 5
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_FRAME_GLOBAL_TERRAIN_ALT = 10
MAV_FRAME_GLOBAL_TERRAIN_ALT_INT = 11
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION = 5003
MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION = 5004
MAV_MISSION_TYPE_FENCE = 1

COMMANDS: dict[int, Kind] = {
    MAV_CMD_NAV_TAKEOFF: "takeoff",
    MAV_CMD_NAV_WAYPOINT: "waypoint",
    MAV_CMD_NAV_LOITER_TIME: "loiter_time",
    MAV_CMD_NAV_LAND: "land",
    MAV_CMD_NAV_RETURN_TO_LAUNCH: "rtl",
    MAV_CMD_DO_CHANGE_SPEED: "speed",
}
COMMAND_OF: dict[Kind, int] = {v: k for k, v in COMMANDS.items()}
#: Item kinds that have a position the vehicle flies to.
POSITIONAL: frozenset[str] = frozenset({"takeoff", "waypoint", "loiter_time", "land"})

#: Default geodetic home (PX4 SITL's), used when a file has none and the caller gives none.
DEFAULT_HOME = GeodeticHome(47.397742, 8.545594, 488.0)
#: Spacing at which legs are sampled for the geofence check (m).
LEG_CHECK_STEP_M = 0.1


@dataclass(frozen=True)
class MissionItem:
    """One mission item (world frame, relative to the mission's home)."""

    kind: Kind
    position: F64 | None = None
    yaw: float | None = None
    hold_s: float = 0.0
    acceptance_radius_m: float | None = None
    speed_m_s: float | None = None
    autocontinue: bool = True
    origin: str = ""

    def __post_init__(self) -> None:
        if self.kind not in COMMAND_OF:
            raise ValueError(f"unknown mission item kind '{self.kind}'")
        if self.position is not None:
            object.__setattr__(self, "position", np.asarray(self.position, dtype=float).reshape(3))
        if self.kind in POSITIONAL and self.position is None:
            raise ValueError(f"a {self.kind} item needs a position")

    @property
    def command(self) -> int:
        """The MAVLink command of this item."""
        return COMMAND_OF[self.kind]


@dataclass(frozen=True)
class RawItem:
    """A MAVLink ``MISSION_ITEM_INT`` (x, y in degE7; z in m above home in frame 6)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0


@dataclass(frozen=True)
class Mission:
    """A validated waypoint mission."""

    items: tuple[MissionItem, ...]
    home: GeodeticHome | None = None
    geofence: Geofence = field(default_factory=Geofence)
    cruise_speed_m_s: float | None = None
    hover_speed_m_s: float | None = None
    name: str = ""
    source: str = "<memory>"

    def __post_init__(self) -> None:
        object.__setattr__(self, "items", tuple(self.items))

    def positions(self) -> F64:
        """World positions (N x 3) of the positional items, in flight order."""
        pts = [it.position for it in self.items if it.position is not None]
        return np.array(pts).reshape(-1, 3)

    def waypoint_indices(self) -> list[int]:
        """Indices of the waypoint and loiter items (the viewpoints)."""
        return [i for i, it in enumerate(self.items) if it.kind in ("waypoint", "loiter_time")]

    def rebased(self, home: GeodeticHome) -> Mission:
        """The same mission on the ground, with positions relative to ``home``."""
        if self.home is None or self.home == home:
            return replace(self, home=home)
        items = []
        for it in self.items:
            if it.position is None:
                items.append(it)
                continue
            lat, lon, _ = self.home.geodetic_from_world([*it.position[:2], 0.0])
            xy = home.world_from_geodetic(lat, lon, home.alt_m)[:2]
            # Relative altitudes stay relative to the (new) home, as the autopilot flies them.
            items.append(replace(it, position=np.array([xy[0], xy[1], it.position[2]])))
        fence = self.geofence.rebased(self.home, home)
        return replace(self, items=tuple(items), home=home, geofence=fence)

    def with_items(self, items: list[MissionItem] | tuple[MissionItem, ...]) -> Mission:
        """A copy with other items, validated against this mission's geofence."""
        m = replace(self, items=tuple(items))
        validate_mission(m)
        return m

    def to_mavlink(self, home: GeodeticHome | None = None, current: int = 0) -> list[RawItem]:
        """The ``MISSION_ITEM_INT`` list to upload (item ``current`` flagged current)."""
        home = self.home or home or DEFAULT_HOME
        out = []
        for seq, it in enumerate(self.items):
            lat = lon = 0.0
            z = 0.0
            p1 = p2 = p3 = p4 = 0.0
            frame = MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            yaw = math.nan if it.yaw is None else math.degrees(yaw_world_to_ned(it.yaw))
            if it.position is not None:
                lat, lon, _ = home.geodetic_from_world([*it.position[:2], 0.0])
                z = float(it.position[2])
            if it.kind == "waypoint":
                p1, p2, p4 = it.hold_s, it.acceptance_radius_m or 0.0, yaw
            elif it.kind == "loiter_time":
                p1, p4 = it.hold_s, yaw
            elif it.kind in ("takeoff", "land"):
                p4 = yaw
            elif it.kind == "speed":
                p1, p2, p3 = 1.0, float(it.speed_m_s or -1.0), -1.0
                frame = MAV_FRAME_MISSION
            elif it.kind == "rtl":
                frame = MAV_FRAME_MISSION
            out.append(RawItem(seq=seq, frame=frame, command=it.command,
                               current=int(seq == current), autocontinue=int(it.autocontinue),
                               param1=float(p1), param2=float(p2), param3=float(p3),
                               param4=float(p4), x=round(lat * 1e7),
                               y=round(lon * 1e7), z=z))
        return out


def fence_to_mavlink(fence: Geofence, origin: GeodeticHome) -> list[RawItem]:
    """The fence's zones as MAVLink fence items (MAV_MISSION_TYPE_FENCE, as PX4 reads them:
    polygon vertices with ``param1`` = vertex count, circles with ``param1`` = radius).

    The altitude limit has no fence item in PX4 (it is the parameter GF_MAX_VER_DIST).
    """
    out: list[RawItem] = []

    def add(cmd: int, p1: float, xy: ArrayLike) -> None:
        lat, lon, _ = origin.geodetic_from_world([float(xy[0]), float(xy[1]), 0.0])
        out.append(RawItem(seq=len(out), frame=MAV_FRAME_GLOBAL_INT, command=cmd, current=0,
                           autocontinue=0, param1=float(p1), param2=0.0, param3=0.0,
                           param4=0.0, x=round(lat * 1e7), y=round(lon * 1e7), z=0.0,
                           mission_type=MAV_MISSION_TYPE_FENCE))

    for poly in fence.polygons:
        cmd = MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION if poly.inclusion \
            else MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
        for v in poly.vertices:
            add(cmd, len(poly.vertices), v)
    for c in fence.circles:
        add(MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION if c.inclusion
            else MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, c.radius_m, c.center)
    return out


# ============================================================================ validation
def validate_mission(mission: Mission) -> None:
    """Check finiteness, parameters and the geofence; raise ``MissionFileError`` naming the item."""
    src = mission.source
    if not mission.items:
        raise MissionFileError(f"{src}: the mission has no items")
    for i, it in enumerate(mission.items):
        loc = it.origin or f"items[{i}]"
        if it.position is not None:
            if not np.all(np.isfinite(it.position)):
                raise MissionFileError(f"{src}: {loc}: position {it.position.tolist()} "
                                       "contains NaN or infinity")
            why = mission.geofence.violation(it.position)
            if why is not None:
                raise MissionFileError(f"{src}: {loc}: {it.kind} outside the geofence: {why}")
            if it.kind in ("takeoff", "waypoint", "loiter_time") and it.position[2] <= 0.0:
                raise MissionFileError(f"{src}: {loc}: altitude {it.position[2]:g} m must be "
                                       "above home (> 0)")
        for name, value in (("yaw", it.yaw), ("hold", it.hold_s),
                            ("acceptance_radius", it.acceptance_radius_m),
                            ("speed", it.speed_m_s)):
            if value is not None and not math.isfinite(value):
                raise MissionFileError(f"{src}: {loc}: {name} is {value} (must be finite)")
        if it.hold_s < 0:
            raise MissionFileError(f"{src}: {loc}: hold time {it.hold_s:g} s must be >= 0")
        if it.acceptance_radius_m is not None and it.acceptance_radius_m < 0:
            raise MissionFileError(f"{src}: {loc}: acceptance radius must be >= 0")
        if it.kind == "speed" and not (it.speed_m_s is not None and it.speed_m_s > 0):
            raise MissionFileError(f"{src}: {loc}: speed must be > 0 m/s, got {it.speed_m_s}")
    _check_legs(mission)


def _check_legs(mission: Mission) -> None:
    """Sample each straight leg between consecutive positions against the geofence."""
    if not mission.geofence.areas:
        return
    prev: tuple[int, F64] | None = None
    for i, it in enumerate(mission.items):
        if it.kind == "rtl":
            prev = None
            continue
        if it.position is None:
            continue
        if prev is not None:
            a, b = prev[1], it.position
            n = max(2, int(np.ceil(np.linalg.norm(b - a) / LEG_CHECK_STEP_M)) + 1)
            pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
            ok = mission.geofence.contains(pts[:, :2])
            if not np.all(ok):
                bad = pts[int(np.argmin(ok))]
                loc_a = mission.items[prev[0]].origin or f"items[{prev[0]}]"
                loc_b = it.origin or f"items[{i}]"
                raise MissionFileError(
                    f"{mission.source}: {loc_b}: the leg from {loc_a} leaves the geofence "
                    f"near ({bad[0]:.2f}, {bad[1]:.2f}) m")
        prev = (i, it.position)


# ============================================================================ loading
def load_mission(path: str | Path, home: GeodeticHome | None = None,
                 max_altitude_m: float | None = None) -> Mission:
    """Load and validate a ``.plan``, ``.toml``, ``.yaml`` or ``.yml`` mission file."""
    path = Path(path)
    if not path.is_file():
        raise MissionFileError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise MissionFileError(f"{path}: not a UTF-8 text file") from None
    except OSError as err:
        raise MissionFileError(f"{path}: cannot read: {err.strerror or err}") from None
    if suffix == ".plan":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise MissionFileError(f"{path}: not valid JSON: {err}") from None
        mission = plan_from_dict(data, str(path), max_altitude_m=max_altitude_m)
    elif suffix in (".toml", ".yaml", ".yml"):
        try:
            data = tomllib.loads(text) if suffix == ".toml" else yaml.safe_load(text)
        except (tomllib.TOMLDecodeError, yaml.YAMLError) as err:
            raise MissionFileError(f"{path}: cannot parse: {err}") from None
        mission = mission_from_dict(data, str(path), max_altitude_m=max_altitude_m)
    else:
        raise MissionFileError(f"{path}: unknown mission format '{suffix}' "
                               "(use .plan, .toml, .yaml or .yml)")
    if home is not None:
        mission = mission.rebased(home)
    return mission


def plan_from_dict(data: Any, source: str = "<plan>",
                   max_altitude_m: float | None = None) -> Mission:
    """Parse and validate a QGroundControl ``.plan`` document."""
    def fail(msg: str) -> MissionFileError:
        return MissionFileError(f"{source}: {msg}")

    if not isinstance(data, dict):
        raise fail("top level must be a JSON object")
    if data.get("fileType") != "Plan":
        raise fail(f"fileType: expected 'Plan', got {data.get('fileType')!r}")
    m = data.get("mission")
    if not isinstance(m, dict):
        raise fail("mission: missing field (a .plan needs a 'mission' object)")
    hp = m.get("plannedHomePosition")
    if not isinstance(hp, list) or len(hp) != 3:
        raise fail("mission.plannedHomePosition: missing field or not [lat, lon, alt]")
    hp_vals = [_finite(v, f"mission.plannedHomePosition[{k}]", source) for k, v in enumerate(hp)]
    try:
        home = GeodeticHome(*hp_vals)
    except ValueError as err:
        raise fail(f"mission.plannedHomePosition: {err}") from None
    raw_items = m.get("items")
    if not isinstance(raw_items, list):
        raise fail("mission.items: missing field (expected a list)")

    try:
        fence = Geofence(max_altitude_m=max_altitude_m)
    except ValueError as err:
        raise fail(str(err)) from None
    if data.get("geoFence") is not None:
        if not isinstance(data["geoFence"], dict):
            raise fail(f"geoFence: expected an object with 'polygons' and 'circles', "
                       f"got {data['geoFence']!r}")
        try:
            fence = Geofence.from_plan(data["geoFence"], home, max_altitude_m)
        except (KeyError, TypeError, ValueError) as err:
            msg = err.args[0] if err.args else str(err)
            raise fail(f"geoFence.{msg}") from None

    items = [_plan_item(raw, f"mission.items[{i}]", home, source)
             for i, raw in enumerate(raw_items)]
    mission = Mission(
        items=tuple(items), home=home, geofence=fence,
        cruise_speed_m_s=_opt_speed(m.get("cruiseSpeed"), "mission.cruiseSpeed", source),
        hover_speed_m_s=_opt_speed(m.get("hoverSpeed"), "mission.hoverSpeed", source),
        name=Path(source).stem, source=source)
    validate_mission(mission)
    return mission


_PARAM_NAMES = ("param1", "param2", "param3", "param4", "latitude", "longitude", "altitude")


def _plan_item(raw: Any, loc: str, home: GeodeticHome, source: str) -> MissionItem:
    def fail(msg: str) -> MissionFileError:
        return MissionFileError(f"{source}: {loc}: {msg}")

    if not isinstance(raw, dict):
        raise fail("expected an object")
    for key in ("type", "command", "frame", "params", "autoContinue"):
        if key not in raw:
            raise fail(f"{key}: missing field")
    if raw["type"] == "ComplexItem":
        raise fail(f"complex item '{raw.get('complexItemType', '?')}' is not supported "
                   "(only SimpleItem: convert surveys/scans to waypoints in QGC)")
    if raw["type"] != "SimpleItem":
        raise fail(f"type: unknown item type {raw['type']!r} (expected 'SimpleItem')")
    cmd = raw["command"]
    if isinstance(cmd, bool) or not isinstance(cmd, int):
        raise fail(f"command: expected an integer MAV_CMD, got {cmd!r}")
    if cmd not in COMMANDS:
        supported = ", ".join(f"{c} ({k})" for c, k in COMMANDS.items())
        raise fail(f"command: unknown or unsupported command {cmd} (supported: {supported})")
    kind = COMMANDS[cmd]
    params = raw["params"]
    if not isinstance(params, list) or len(params) != 7:
        raise fail("params: expected a list of 7 numbers (null for NaN)")
    p: list[float] = []
    for k, v in enumerate(params):
        if v is None:
            p.append(math.nan)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise fail(f"params[{k}] ({_PARAM_NAMES[k]}): expected a number, got {v!r}")
        elif math.isinf(v):
            raise fail(f"params[{k}] ({_PARAM_NAMES[k]}): is infinite")
        else:
            p.append(float(v))
    frame = raw["frame"]
    if not isinstance(raw["autoContinue"], bool):
        raise fail("autoContinue: expected true or false")

    def need(k: int) -> float:
        if math.isnan(p[k]):
            raise fail(f"params[{k}] ({_PARAM_NAMES[k]}) is NaN/null but the {kind} "
                       "item needs it")
        return p[k]

    position = None
    if kind in POSITIONAL:
        if frame in (MAV_FRAME_GLOBAL_TERRAIN_ALT, MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            raise fail(f"frame: terrain-relative altitude (frame {frame}) is not supported")
        if frame not in (MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_RELATIVE_ALT,
                         MAV_FRAME_GLOBAL_INT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            raise fail(f"frame: unsupported frame {frame} for a {kind} item "
                       "(use 3, MAV_FRAME_GLOBAL_RELATIVE_ALT)")
        lat, lon = need(4), need(5)
        if kind == "land" and math.isnan(p[6]):
            alt = 0.0
        else:
            alt = need(6)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise fail(f"params[4..5]: latitude/longitude out of range: {lat}, {lon}")
        if frame in (MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT):
            alt = alt - home.alt_m  # AMSL -> above home
        xy = home.world_from_geodetic(lat, lon, home.alt_m)[:2]
        position = np.array([xy[0], xy[1], 0.0 if kind == "land" else alt])
    yaw = None if math.isnan(p[3]) else yaw_ned_to_world(math.radians(p[3]))
    if kind == "waypoint":
        hold = need(0)
        radius = 0.0 if math.isnan(p[1]) else p[1]
        return MissionItem("waypoint", position, yaw, hold_s=hold,
                           acceptance_radius_m=radius if radius > 0 else None,
                           autocontinue=raw["autoContinue"], origin=loc)
    if kind == "loiter_time":
        return MissionItem("loiter_time", position, yaw, hold_s=need(0),
                           autocontinue=raw["autoContinue"], origin=loc)
    if kind in ("takeoff", "land"):
        return MissionItem(kind, position, yaw, autocontinue=raw["autoContinue"], origin=loc)
    if kind == "speed":
        speed = need(1)
        if speed <= 0:
            raise fail(f"params[1] (speed): {speed:g} m/s must be > 0 "
                       "(-1, 'no change', is not supported)")
        return MissionItem("speed", speed_m_s=speed, autocontinue=raw["autoContinue"], origin=loc)
    return MissionItem("rtl", autocontinue=raw["autoContinue"], origin=loc)


def _finite(v: Any, loc: str, source: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MissionFileError(f"{source}: {loc}: expected a finite number, got {v!r}")
    return float(v)


def _opt_speed(v: Any, loc: str, source: str) -> float | None:
    if v is None:
        return None
    s = _finite(v, loc, source)
    if s <= 0:
        raise MissionFileError(f"{source}: {loc}: speed must be > 0, got {s:g}")
    return s


# ---------------------------------------------------------------- PathFinder's own format
class _Model(pydantic.BaseModel):
    # Same contract as perception.config.Options (extra="forbid", frozen), declared here
    # because flight/ may not import perception/ (house plan: flight imports no package of ours).
    model_config = pydantic.ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _Home(_Model):
    lat: float
    lon: float
    alt: float


class _PolygonSpec(_Model):
    points: list[tuple[float, float]]
    inclusion: bool = True


class _CircleSpec(_Model):
    center: tuple[float, float]
    radius: float = pydantic.Field(gt=0)
    inclusion: bool = True


class _FenceSpec(_Model):
    max_altitude: float | None = pydantic.Field(default=None, gt=0)
    polygons: list[_PolygonSpec] = []
    circles: list[_CircleSpec] = []


class _Takeoff(_Model):
    type: Literal["takeoff"]
    altitude: float = pydantic.Field(gt=0)
    position: tuple[float, float] = (0.0, 0.0)
    yaw_deg: float | None = None


class _Waypoint(_Model):
    type: Literal["waypoint"]
    position: tuple[float, float, float]
    yaw_deg: float | None = None
    hold: float = pydantic.Field(default=0.0, ge=0)
    acceptance_radius: float | None = pydantic.Field(default=None, ge=0)
    speed: float | None = pydantic.Field(default=None, gt=0)


class _Loiter(_Model):
    type: Literal["loiter_time"]
    position: tuple[float, float, float]
    time: float = pydantic.Field(ge=0)
    yaw_deg: float | None = None


class _Land(_Model):
    type: Literal["land"]
    position: tuple[float, float] = (0.0, 0.0)
    yaw_deg: float | None = None


class _Rtl(_Model):
    type: Literal["rtl"]


class _Speed(_Model):
    type: Literal["speed"]
    speed: float = pydantic.Field(gt=0)


_ItemSpec = _Takeoff | _Waypoint | _Loiter | _Land | _Rtl | _Speed
_ITEM_TYPES = {"takeoff": _Takeoff, "waypoint": _Waypoint, "loiter_time": _Loiter,
               "land": _Land, "rtl": _Rtl, "speed": _Speed}


class _MissionSpec(_Model):
    version: int = 1
    name: str = ""
    home: _Home | None = None
    cruise_speed: float | None = pydantic.Field(default=None, gt=0)
    acceptance_radius: float | None = pydantic.Field(default=None, ge=0)
    geofence: _FenceSpec = _FenceSpec()
    items: list[dict[str, Any]]


def _validate_model(model: type[pydantic.BaseModel], data: Any, source: str,
                    prefix: str = "") -> Any:
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as err:
        lines = []
        for e in err.errors():
            parts = [prefix] if prefix else []
            for p in e["loc"]:
                if isinstance(p, int) and parts:
                    parts[-1] = f"{parts[-1]}[{p}]"
                else:
                    parts.append(str(p))
            where = ".".join(parts) or "(top level)"
            lines.append(f"{source}: {where}: {e['msg']}")
        raise MissionFileError("\n".join(lines)) from None


def mission_from_dict(data: Any, source: str = "<mission>",
                      max_altitude_m: float | None = None) -> Mission:
    """Parse and validate PathFinder's own mission format (as loaded from TOML/YAML)."""
    if not isinstance(data, dict):
        raise MissionFileError(f"{source}: top level must be a table/mapping")
    spec: _MissionSpec = _validate_model(_MissionSpec, data, source)
    items: list[MissionItem] = []
    for i, raw in enumerate(spec.items):
        loc = f"items[{i}]"
        kind = raw.get("type") if isinstance(raw, dict) else None
        if kind is None:
            raise MissionFileError(f"{source}: {loc}.type: missing field")
        if not isinstance(kind, str):
            raise MissionFileError(f"{source}: {loc}.type: expected a string naming the item "
                                   f"type, got {kind!r} (supported: {', '.join(_ITEM_TYPES)})")
        if kind not in _ITEM_TYPES:
            raise MissionFileError(f"{source}: {loc}.type: unknown item type {kind!r} "
                                   f"(supported: {', '.join(_ITEM_TYPES)})")
        it = _validate_model(_ITEM_TYPES[kind], raw, source, prefix=loc)
        yaw = None if getattr(it, "yaw_deg", None) is None else math.radians(it.yaw_deg)
        if isinstance(it, _Takeoff):
            items.append(MissionItem("takeoff", [*it.position, it.altitude], yaw, origin=loc))
        elif isinstance(it, _Waypoint):
            if it.speed is not None:
                items.append(MissionItem("speed", speed_m_s=it.speed, origin=f"{loc}.speed"))
            radius = it.acceptance_radius if it.acceptance_radius is not None \
                else spec.acceptance_radius
            items.append(MissionItem("waypoint", it.position, yaw, hold_s=it.hold,
                                     acceptance_radius_m=radius or None, origin=loc))
        elif isinstance(it, _Loiter):
            items.append(MissionItem("loiter_time", it.position, yaw, hold_s=it.time,
                                     origin=loc))
        elif isinstance(it, _Land):
            items.append(MissionItem("land", [*it.position, 0.0], yaw, origin=loc))
        elif isinstance(it, _Rtl):
            items.append(MissionItem("rtl", origin=loc))
        else:
            items.append(MissionItem("speed", speed_m_s=it.speed, origin=loc))
    home = None
    if spec.home is not None:
        try:
            home = GeodeticHome(spec.home.lat, spec.home.lon, spec.home.alt)
        except ValueError as err:
            raise MissionFileError(f"{source}: home: {err}") from None
    try:
        fence = Geofence(
            polygons=tuple(Polygon(np.array(p.points, dtype=float).reshape(-1, 2), p.inclusion)
                           for p in spec.geofence.polygons),
            circles=tuple(Circle(np.array(c.center), c.radius, c.inclusion)
                          for c in spec.geofence.circles),
            max_altitude_m=spec.geofence.max_altitude if spec.geofence.max_altitude is not None
            else max_altitude_m)
    except ValueError as err:
        raise MissionFileError(f"{source}: geofence: {err}") from None
    mission = Mission(items=tuple(items), home=home, geofence=fence,
                      cruise_speed_m_s=spec.cruise_speed, name=spec.name or Path(source).stem,
                      source=source)
    validate_mission(mission)
    return mission


# ============================================================================ writing
def plan_to_dict(mission: Mission, home: GeodeticHome | None = None) -> dict[str, Any]:
    """The QGroundControl ``.plan`` document (format version 1, mission version 2)."""
    home = mission.home or home or DEFAULT_HOME
    items = []
    for i, raw in enumerate(mission.to_mavlink(home)):
        frame = MAV_FRAME_GLOBAL_RELATIVE_ALT if raw.frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT \
            else raw.frame
        pos = mission.items[i].position
        # Full double precision in the file (as QGC writes), not the wire's degE7.
        lat, lon = home.geodetic_from_world([*pos[:2], 0.0])[:2] if pos is not None \
            else (0.0, 0.0)
        params = [raw.param1, raw.param2, raw.param3, raw.param4, lat, lon, raw.z]
        items.append({
            "AMSLAltAboveTerrain": None,
            "Altitude": raw.z,
            "AltitudeMode": 1,
            "autoContinue": bool(raw.autocontinue),
            "command": raw.command,
            "doJumpId": i + 1,
            "frame": frame,
            "params": [None if isinstance(v, float) and math.isnan(v) else v for v in params],
            "type": "SimpleItem",
        })
    return {
        "fileType": "Plan",
        "geoFence": mission.geofence.to_plan(home),
        "groundStation": "PathFinder",
        "mission": {
            "cruiseSpeed": mission.cruise_speed_m_s or 1.0,
            "firmwareType": 12,  # MAV_AUTOPILOT_PX4
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": mission.hover_speed_m_s or mission.cruise_speed_m_s or 1.0,
            "items": items,
            "plannedHomePosition": [home.lat_deg, home.lon_deg, home.alt_m],
            "vehicleType": 2,  # MAV_TYPE_QUADROTOR
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def write_plan(mission: Mission, path: str | Path, home: GeodeticHome | None = None) -> Path:
    """Write ``mission`` as a QGroundControl ``.plan`` file (atomically: temp file + rename)."""
    path = Path(path)
    text = json.dumps(plan_to_dict(mission, home), indent=4, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def waypoint(position: ArrayLike, yaw: float | None = None, hold_s: float = 0.0,
             acceptance_radius_m: float | None = None, origin: str = "") -> MissionItem:
    """A waypoint item at a world position (m) with an optional world yaw (rad)."""
    return MissionItem("waypoint", np.asarray(position, dtype=float), yaw, hold_s=hold_s,
                       acceptance_radius_m=acceptance_radius_m, origin=origin)
