"""Fly a mission: upload, arm, start, follow progress, and change the plan in flight.

:class:`MissionController` drives one :class:`flight.vehicle.Vehicle` through one
:class:`flight.mission.Mission`. It records the track (vehicle time, world position) and every
progress event, and lets a planner change the *upcoming* part of the plan while the vehicle
flies it (:meth:`insert_viewpoints`, :meth:`replace_upcoming`), as the relay-wall planner will.

In-flight changes follow the MAVLink mission protocol as PX4 implements it: the whole
mission is re-uploaded with the item to fly next flagged ``current`` (PX4 continues from the
flagged item when a mission is replaced in AUTO.MISSION), then MAV_CMD_DO_SET_MISSION_CURRENT
confirms it. Items already flown are kept in the list unchanged, so the vehicle's sequence
numbers stay meaningful in the report. If the vehicle reaches its current item while the
upload is in flight, the inserted items are still flown next and the old item is flown again
after them: a wasted leg, never a skipped viewpoint.

Timeouts count vehicle time (:meth:`Vehicle.wait_until`), so the same code holds at any
``--speed`` of the built-in SITL.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flight.errors import FlightError, MissionFileError, VehicleError
from flight.mission import Mission, MissionItem
from flight.vehicle import Vehicle, VehicleState

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProgressEvent:
    """Something that happened during the flight (vehicle time ``t``)."""

    t: float
    kind: str  # uploaded | armed | started | current | reached | replanned | finished | landed
    index: int = -1
    total: int = 0
    position: F64 | None = None
    message: str = ""


@dataclass(frozen=True)
class ReachedItem:
    """A mission item the vehicle reported reached, and where the vehicle was then."""

    index: int
    t: float
    kind: str
    target: F64 | None
    position: F64


@dataclass
class FlightReport:
    """What a flight did: the track, the events, the items reached, the final plan."""

    mission: Mission
    track: F64 = field(default_factory=lambda: np.zeros((0, 4)))
    events: list[ProgressEvent] = field(default_factory=list)
    reached: list[ReachedItem] = field(default_factory=list)
    finished: bool = False
    replans: int = 0
    t_start: float = math.nan
    t_end: float = math.nan
    wall_s: float = math.nan

    @property
    def duration_s(self) -> float:
        """Vehicle seconds from the mission start to its end."""
        return self.t_end - self.t_start

    def closest_approach(self) -> dict[int, float]:
        """For each positional item: the smallest distance (m) of the track to it."""
        out: dict[int, float] = {}
        if len(self.track) == 0:
            return out
        pts = self.track[:, 1:4]
        for i, it in enumerate(self.mission.items):
            if it.position is not None and it.kind in ("waypoint", "loiter_time", "takeoff"):
                out[i] = float(np.min(np.linalg.norm(pts - it.position, axis=1)))
        return out


@dataclass(frozen=True)
class ControllerOptions:
    """Options of the mission controller."""

    #: How often progress is polled and the track sampled (wall Hz).
    poll_hz: float = 20.0
    #: Vehicle seconds the whole mission may take before the controller gives up.
    mission_timeout_s: float = 900.0
    #: Arm before starting if the vehicle is disarmed.
    arm: bool = True
    #: After the last item, wait until the vehicle has landed (if the mission lands).
    wait_landed: bool = True
    #: Upload the mission's geofence zones so the vehicle enforces them (GF_ACTION).
    upload_geofence: bool = True
    #: Also set GF_MAX_VER_DIST to the fence's altitude limit (persistent on a real PX4).
    fence_altitude_param: bool = False


class MissionController:
    """Uploads and flies a mission on a vehicle, reporting progress; replans in flight."""

    def __init__(self, vehicle: Vehicle, mission: Mission,
                 on_progress: Callable[[ProgressEvent], None] | None = None,
                 options: ControllerOptions | None = None) -> None:
        self.vehicle = vehicle
        self.options = options or ControllerOptions()
        self.on_progress = on_progress
        self._mission = mission
        self._lock = threading.RLock()
        # The track has its own lock: _on_state runs on the vehicle's receive thread, which
        # must never wait for a replanning upload (that upload needs the receive thread).
        self._track_lock = threading.Lock()
        self._track: list[tuple[float, float, float, float]] = []
        self.report = FlightReport(mission=mission)
        self._seen_reached: set[int] = set()
        self._last_current = -1
        self._sub = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._done = threading.Event()

    @property
    def done(self) -> bool:
        """The monitor has seen the mission finished and, for a mission that lands, the
        vehicle on the ground (its ``landed`` event is out), or it stopped on an error."""
        return self._done.is_set()

    # ------------------------------------------------------------------ the plan
    @property
    def mission(self) -> Mission:
        """The plan as the vehicle has it now (after any in-flight change)."""
        return self._mission

    def _emit(self, kind: str, index: int = -1, message: str = "") -> None:
        s = self.vehicle.latest()
        ev = ProgressEvent(t=self.vehicle.vehicle_time, kind=kind, index=index,
                           total=len(self._mission.items),
                           position=None if s is None else s.position.copy(), message=message)
        self.report.events.append(ev)
        log.info("mission %s %s %s", kind, index if index >= 0 else "", message)
        if self.on_progress is not None:
            try:
                self.on_progress(ev)
            except Exception:  # the caller's display must not stop the flight
                log.exception("progress callback failed")

    # ------------------------------------------------------------------ flying
    def start(self) -> None:
        """Rebase onto the vehicle's frame, upload, arm, start the mission; returns at once."""
        home = self.vehicle.home()
        if home is None:
            raise VehicleError(f"mission: the vehicle at {self.vehicle.url} has no home yet "
                               "(call wait_ready first)")
        self._mission = self._mission.rebased(home.origin())
        self.report.mission = self._mission
        self._sub = self.vehicle.subscribe(self._on_state)
        fence = self._mission.geofence
        if self.options.upload_geofence and (fence.areas or (
                self.options.fence_altitude_param and fence.max_altitude_m is not None)):
            self.vehicle.upload_geofence(fence, self.options.fence_altitude_param)
            self._emit("fence", message=f"{len(fence.polygons)} polygon(s), "
                                        f"{len(fence.circles)} circle(s)")
        self.vehicle.upload_mission(self._mission)
        self._emit("uploaded", message=f"{len(self._mission.items)} items")
        s = self.vehicle.latest()
        if self.options.arm and (s is None or not s.armed):
            self.vehicle.arm()
            self._emit("armed")
        self.report.t_start = self.vehicle.vehicle_time
        self._wall0 = time.monotonic()
        self.vehicle.start_mission()
        self._emit("started")
        self._thread = threading.Thread(target=self._monitor, name="mission-monitor",
                                        daemon=True)
        self._thread.start()

    def fly(self) -> FlightReport:
        """Fly the whole mission and return the report (blocks until done)."""
        self.start()
        return self.wait()

    def wait(self, timeout: float | None = None) -> FlightReport:
        """Wait until the mission is done (``timeout`` in vehicle seconds; default: options)."""
        timeout = self.options.mission_timeout_s if timeout is None else timeout
        try:
            self.vehicle.wait_until(lambda: self._done.is_set() or None,
                                    timeout, "mission")
        finally:
            self._done.set()
            if self._thread is not None:
                self._thread.join(timeout=2.0)
            if self._sub is not None:
                self._sub.cancel()
            self._finish_report()
        if self._error is not None:
            raise self._error
        return self.report

    def _on_state(self, s: VehicleState) -> None:
        p = s.position
        with self._track_lock:
            self._track.append((s.t, float(p[0]), float(p[1]), float(p[2])))

    def _monitor(self) -> None:
        try:
            period = 1.0 / self.options.poll_hz
            while not self._done.is_set():
                self._poll()
                if self.report.finished and self._landed_if_landing():
                    self._done.set()
                    break
                time.sleep(period)
        except BaseException as err:  # noqa: BLE001 - re-raised by wait() in the caller
            self._error = err
            self._done.set()

    def _poll(self) -> None:
        with self._lock:
            prog = self.vehicle.mission_progress()
            items = self._mission.items
            if prog.current != self._last_current and 0 <= prog.current < len(items):
                self._last_current = prog.current
                self._emit("current", prog.current, items[prog.current].kind)
            for seq in prog.reached:
                if seq not in self._seen_reached and 0 <= seq < len(items):
                    self._seen_reached.add(seq)
                    s = self.vehicle.latest()
                    it = items[seq]
                    self.report.reached.append(ReachedItem(
                        seq, self.vehicle.vehicle_time, it.kind,
                        None if it.position is None else it.position.copy(),
                        np.full(3, np.nan) if s is None else s.position.copy()))
                    self._emit("reached", seq, it.kind)
            if prog.finished and not self.report.finished:
                self.report.finished = True
                self._emit("finished")

    def _landed_if_landing(self) -> bool:
        last = self._mission.items[-1].kind
        if not self.options.wait_landed or last not in ("land", "rtl"):
            return True
        s = self.vehicle.latest()
        if s is not None and not s.in_air:
            self._emit("landed")
            return True
        return False

    def _finish_report(self) -> None:
        with self._track_lock:
            self.report.track = np.array(self._track).reshape(-1, 4)
        self.report.t_end = self.vehicle.vehicle_time
        self.report.wall_s = time.monotonic() - getattr(self, "_wall0", time.monotonic())
        self.report.mission = self._mission

    # ------------------------------------------------------------------ replanning
    def upcoming_index(self) -> int:
        """Index of the item the vehicle flies to now (the first one still to come).

        MISSION_ITEM_REACHED can arrive before the MISSION_CURRENT that follows it, so an
        item reported reached counts as flown even if ``current`` still names it.
        """
        prog = self.vehicle.mission_progress()
        return max(0, prog.current, max(prog.reached, default=-1) + 1)

    def insert_viewpoints(self, viewpoints: Sequence[MissionItem | ArrayLike],
                          yaw: float | None = None, index: int | None = None) -> int:
        """Insert viewpoints (items or world positions) to be flown next; returns their index.

        ``index`` (default: the current item) must not lie among the items already flown.
        """
        with self._lock:
            cur = self.upcoming_index()
            at = cur if index is None else index
            if at < cur or at > len(self._mission.items):
                raise VehicleError(f"insert_viewpoints: index {at} is not an upcoming item "
                                   f"(current {cur}, {len(self._mission.items)} items)")
            new = [_as_item(v, yaw, f"inserted[{k}]") for k, v in enumerate(viewpoints)]
            items = list(self._mission.items)
            items[at:at] = new
            self._replace_plan(items, at, f"inserted {len(new)} viewpoint(s) at {at}")
            return at

    def replace_upcoming(self, viewpoints: Sequence[MissionItem | ArrayLike],
                         yaw: float | None = None) -> int:
        """Replace the upcoming viewpoints (all waypoints/loiters before the final land or
        RTL) by ``viewpoints``; returns the index of the first new one."""
        with self._lock:
            cur = self.upcoming_index()
            items = list(self._mission.items)
            tail_start = len(items)
            while tail_start > cur and items[tail_start - 1].kind in ("land", "rtl"):
                tail_start -= 1
            new = [_as_item(v, yaw, f"replacement[{k}]") for k, v in enumerate(viewpoints)]
            if not new and tail_start == len(items):
                raise VehicleError("replace_upcoming: nothing to fly after the replacement")
            items[cur:tail_start] = new
            self._replace_plan(items, cur, f"replaced upcoming with {len(new)} viewpoint(s)")
            return cur

    def _replace_plan(self, items: list[MissionItem], current: int, message: str) -> None:
        try:
            mission = self._mission.with_items(items)
        except MissionFileError as err:
            raise FlightError(f"replanning refused: {err}") from None
        self._poll()  # report what was reached under the old numbering before it is replaced
        # Forget "reached" flags of the renumbered part; keep the flown prefix.
        self._seen_reached = {s for s in self._seen_reached if s < current}
        self.vehicle.upload_mission(mission, current=current)
        self.vehicle.set_current_mission_item(current)
        self._mission = mission
        self._last_current = -1
        self.report.replans += 1
        self._emit("replanned", current, message)


def _as_item(v: MissionItem | ArrayLike, yaw: float | None, origin: str) -> MissionItem:
    if isinstance(v, MissionItem):
        return v if v.origin else replace(v, origin=origin)
    p = np.asarray(v, dtype=float).reshape(3)
    return MissionItem("waypoint", p, yaw, origin=origin)


# ============================================================================ metrics
def corridor_deviation(track_xyz: ArrayLike, path: ArrayLike) -> F64:
    """Distance (m) of each track point to the nearest point of the polyline ``path``."""
    p = np.asarray(track_xyz, dtype=float).reshape(-1, 3)
    v = np.asarray(path, dtype=float).reshape(-1, 3)
    if len(v) == 1:
        return np.linalg.norm(p - v[0], axis=1)
    a, b = v[:-1], v[1:]
    ab = b - a
    len2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    s = np.clip(np.einsum("nij,ij->ni", p[:, None, :] - a[None], ab) / len2, 0.0, 1.0)
    closest = a[None] + s[..., None] * ab[None]
    return np.min(np.linalg.norm(p[:, None, :] - closest, axis=2), axis=1)


def mission_path(mission: Mission, start: ArrayLike) -> F64:
    """The legs a mission flies, as a polyline from ``start`` (vertical take-off and landing
    included; RTL returns to the start's ground point)."""
    pts = [np.asarray(start, dtype=float).reshape(3)]
    for it in mission.items:
        if it.kind == "takeoff":
            pts.append(np.array([pts[-1][0], pts[-1][1], it.position[2]]))
            pts.append(it.position.copy())
        elif it.kind == "land":
            pts.append(np.array([it.position[0], it.position[1], pts[-1][2]]))
            pts.append(it.position.copy())
        elif it.kind == "rtl":
            pts.append(np.array([pts[0][0], pts[0][1], pts[-1][2]]))
            pts.append(pts[0].copy())
        elif it.position is not None:
            pts.append(it.position.copy())
    return np.array(pts)


def flight_metrics(report: FlightReport, start: ArrayLike | None = None) -> dict[str, float]:
    """The figures the flight targets are stated in (closest approach, corridor, duration)."""
    track = report.track
    out: dict[str, float] = {"finished": float(report.finished),
                             "duration_vehicle_s": report.duration_s,
                             "wall_s": report.wall_s, "replans": float(report.replans)}
    if len(track) == 0:
        return out
    start = track[0, 1:4] if start is None else np.asarray(start, dtype=float)
    ca = report.closest_approach()
    out["max_waypoint_miss_m"] = max(ca.values()) if ca else math.nan
    t0 = report.t_start
    flying = track[track[:, 0] >= t0]
    dev = corridor_deviation(flying[:, 1:4], mission_path(report.mission, start))
    out["max_corridor_deviation_m"] = float(np.max(dev)) if len(dev) else math.nan
    return out


def hover_rms(track: ArrayLike, target: ArrayLike, t0: float, t1: float) -> float:
    """RMS distance (m) of the track to ``target`` over vehicle times ``[t0, t1]``."""
    tr = np.asarray(track, dtype=float).reshape(-1, 4)
    sel = tr[(tr[:, 0] >= t0) & (tr[:, 0] <= t1)]
    if len(sel) == 0:
        return math.nan
    d = np.linalg.norm(sel[:, 1:4] - np.asarray(target, dtype=float), axis=1)
    return float(np.sqrt(np.mean(d ** 2)))
