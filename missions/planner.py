"""Who flies the vehicle during the closed loop: the mission as written, or the relay-wall
planner that steers toward the walls that tell the most about the hidden person.

Two pilots behind one small interface (:class:`Pilot`: ``start``, ``update``, ``done``,
``abort``), driven by the loop at every camera step:

- :class:`MissionPilot` (``--planner fixed``): uploads the mission and flies it in
  AUTO.MISSION through :class:`flight.mission_controller.MissionController`.
- :class:`ActivePilot` (``--planner active``): takes off to the mission's altitude, then flies
  the planner's viewpoints in OFFBOARD (position setpoints that move toward the chosen
  viewpoint at the mission's cruise speed and turn at ``yaw_rate_dps``, so the motion stays as
  gentle as the mission's for VIO), re-plans every ``replan_period_s`` of vehicle time (on a
  thread of its own, so the camera steps go on meanwhile), falls
  back to the mission's waypoints (in order) when no viewpoint is informative, and returns to
  the mission's landing point and lands so as to touch down ``budget_s`` after take-off
  (default: the mission's own estimated flight time, so both pilots fly about equally long;
  ``pathfinder bench planner`` gives it the fixed flight's measured duration).

The planner (:class:`RelayWallPlanner`) scores candidate viewpoints (position on a grid over
the camera space at the mission's altitude, ``yaws`` headings) by the information they would
give about the person's floor position, minus the cost of getting there:

    score(c) = E_s[ 1/2 log det(I + P F_c(s) n) ] - time_cost_nats_per_s * travel_time(c)

- ``F_c(s)``: the Fisher information of one colour frame from viewpoint c about a person at
  belief sample s -- the simulator's forward model (``sim.crb``: the light transport's texture
  Jacobian, the sensor's shot, read and quantisation noise) over the relay-wall pixels the
  view would see; ``n`` the frames seen over ``horizon_s`` at the estimation rate;
- the belief: the fused estimate's mean and covariance P (5 sigma points, clipped into the
  hidden space), or before any estimate a uniform belief over the hidden space (a 3 x 3 grid,
  P its uniform covariance). The expected information gain ``1/2 log det(I + P F n)`` is in
  nats: the mutual information of a linear-Gaussian measurement with that prior;
- constraints: candidates keep ``margin_m`` from every surface and obstacle, stay in the
  camera space (out of the hidden space) and inside the mission's geofence, reach the
  candidate on a straight leg clear of walls and partitions, and see enough texture for VIO
  (``min_texture_fraction`` of a coarse stereo view on textured surfaces within 6 m);
- a new viewpoint replaces the current one only if it scores ``hysteresis_nats`` better;
  when the best gain is below ``min_gain_nats`` the mission's next waypoint is flown.

The proxy (measured in ``tests/missions/test_planner.py`` against ``sim.crb.view_fisher``):
views are rendered once, at start-up, at ``view_size`` (default 48 x 32, the colour camera's
field of view) and the information per pixel is taken from the nearest texel of the texture
Jacobian (the exact evaluation interpolates bilinearly at full resolution), scaled by the
pixel-count ratio. So a re-plan costs a sparse matrix product per belief sample; the texture
Jacobians are computed per ``jacobian_grid_m`` cell of the hidden floor, once, and cached.
The person's body for the Jacobian is the scenario's person standing at the sample.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
import pydantic
import scipy.sparse as sp
from numpy.typing import NDArray

from missions.errors import MissionsError
from perception.config import Options
from perception.geometry import yaw_pitch_roll_to_rot
from perception.types import PersonEstimate
from sim import crb

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)


class PlannerOptions(Options):
    """The relay-wall planner and the active pilot."""

    kind: Literal["active", "fixed"] = "fixed"
    #: Vehicle seconds between re-plans.
    replan_period_s: float = pydantic.Field(2.0, gt=0.0)
    #: Candidate positions: grid spacing (m) and clearance to surfaces and obstacles (m).
    grid_m: float = pydantic.Field(1.0, gt=0.1)
    margin_m: float = pydantic.Field(0.7, ge=0.2)
    #: Candidates' height (m); None: the mission's first waypoint altitude.
    altitude_m: float | None = pydantic.Field(None, gt=0.2)
    #: Headings per candidate position (evenly spaced).
    yaws: int = pydantic.Field(8, ge=1, le=72)
    #: Resolution (width, height) at which candidate views are evaluated.
    view_size: tuple[int, int] = (48, 32)
    #: Cell size of the cached texture Jacobians over the hidden floor (m).
    jacobian_grid_m: float = pydantic.Field(0.75, gt=0.05)
    #: A viewpoint is worth the frames seen over this long (s).
    horizon_s: float = pydantic.Field(4.0, gt=0.0)
    estimation_rate_hz: float = pydantic.Field(2.0, gt=0.0)
    #: Travel-time cost (nats per second of travel).
    time_cost_nats_per_s: float = pydantic.Field(0.2, ge=0.0)
    #: Below this expected gain nothing is informative: fly the mission's next waypoint.
    min_gain_nats: float = pydantic.Field(0.5, ge=0.0)
    #: A new viewpoint must beat the current one by this much.
    hysteresis_nats: float = pydantic.Field(0.3, ge=0.0)
    #: VIO: fraction of a coarse stereo view on textured surfaces (within 6 m) required.
    min_texture_fraction: float = pydantic.Field(0.2, ge=0.0, le=1.0)
    #: Speeds of the active pilot (cruise: default the mission's, else 1 m/s).
    cruise_speed_mps: float | None = pydantic.Field(None, gt=0.0)
    yaw_rate_dps: float = pydantic.Field(45.0, gt=0.0)
    #: Seconds from take-off to touch-down; None: the mission's estimated flight time.
    budget_s: float | None = pydantic.Field(None, gt=0.0)
    #: Climb and descent speeds for the flight-time estimates (PX4's MPC_TKO_SPEED is 1.5,
    #: MPC_LAND_SPEED 0.7 m/s; the climb to a low altitude rarely reaches full speed).
    climb_speed_mps: float = pydantic.Field(1.0, gt=0.0)
    land_speed_mps: float = pydantic.Field(0.7, gt=0.0)
    #: Seconds the return and landing take beyond the legs at those speeds (braking, the last
    #: slow metres of the descent, landing detection; measured: ~2-3 s in the built-in SITL).
    return_margin_s: float = pydantic.Field(3.0, ge=0.0)
    #: Prior standard deviation floor of the belief (m).
    belief_floor_m: float = pydantic.Field(0.1, gt=0.0)


# ============================================================================ pilots
class Pilot(Protocol):
    """Flies the vehicle during the loop; the loop calls ``update`` every camera step and
    sets ``on_event`` to its own event log (``on_event(kind, message)``)."""

    name: str
    on_event: Callable[[str, str], None]

    def start(self) -> None:
        """Arm, take off and begin (returns at once, the flight goes on)."""
        ...

    def update(self, t_vehicle: float, person: PersonEstimate | None, state: Any) -> None:
        """One loop step: the newest fused estimate and vehicle state."""
        ...

    @property
    def done(self) -> bool:
        """True once the flight is over and the vehicle has landed."""
        ...

    def abort(self) -> None:
        """Land now (Ctrl-C), waiting until on the ground."""
        ...

    def summary(self) -> dict[str, Any]:
        """Figures of the flight for the report."""
        ...


Events = Callable[[str, str], None]


def _no_events(kind: str, message: str) -> None:
    pass


class MissionPilot:
    """``--planner fixed``: the mission as written, in AUTO.MISSION."""

    name = "fixed"

    def __init__(self, vehicle: Any, mission: Any, on_event: Events = _no_events,
                 timeout_s: float = 900.0) -> None:
        from flight.mission_controller import ControllerOptions, MissionController

        self.vehicle = vehicle
        self.on_event = on_event
        self.controller = MissionController(
            vehicle, mission, on_progress=lambda ev: self.on_event(ev.kind, ev.message),
            options=ControllerOptions(mission_timeout_s=timeout_s))
        self._started = False
        self._in_air_seen = False

    def start(self) -> None:
        """Upload, arm and start the mission."""
        self.controller.start()
        self._started = True

    def update(self, t_vehicle: float, person: PersonEstimate | None, state: Any) -> None:
        """Nothing to steer: the autopilot flies the mission."""
        if state is not None and state.in_air:
            self._in_air_seen = True

    @property
    def done(self) -> bool:
        """The mission is finished and the vehicle is on the ground again (after flying: a
        vehicle still reporting the previous mission finished is not done with this one),
        as the controller has reported it: its ``landed`` event comes from its monitor's
        poll, so a loop that ended on the telemetry alone stopped before that event (by up
        to a poll period, 0.2 s of vehicle time at 4x) and its estimates missed the steps
        between."""
        if not (self._started and self._in_air_seen and self.controller.report.finished
                and self.controller.done):
            return False
        s = self.vehicle.latest()
        return s is not None and not s.in_air

    def abort(self) -> None:
        """Land where the vehicle is."""
        self.vehicle.land(wait=True, timeout=30.0)

    def summary(self) -> dict[str, Any]:
        """Mission progress figures."""
        r = self.controller.report
        return {"mission_finished": bool(r.finished), "reached": [x.index for x in r.reached],
                "replans": r.replans}


# ============================================================================ geometry
def mission_altitude(mission: Any) -> float:
    """The altitude of the mission's first waypoint (or take-off), m."""
    for it in mission.items:
        if it.kind in ("waypoint", "loiter_time", "takeoff") and it.position is not None:
            return float(it.position[2])
    return 1.5


def mission_flight_time(mission: Any, start: F64, speed_mps: float, climb_mps: float = 1.0,
                        land_mps: float = 0.7) -> float:
    """Estimated seconds from take-off to touch-down: the mission's horizontal legs from
    ``start`` at ``speed_mps``, its climbs at ``climb_mps`` and descents at ``land_mps``, plus
    the holds (the autopilot's accelerations add a little). The active pilot's default
    budget, so that both pilots fly about as long."""
    from flight.mission_controller import mission_path

    d = np.diff(mission_path(mission, start), axis=0)
    horizontal = float(np.linalg.norm(d[:, :2], axis=1).sum())
    up, down = float(np.clip(d[:, 2], 0, None).sum()), float(np.clip(-d[:, 2], 0, None).sum())
    holds = sum(it.hold_s for it in mission.items)
    return horizontal / speed_mps + up / climb_mps + down / land_mps + holds


def mission_viewpoints(mission: Any) -> list[tuple[F64, float | None]]:
    """The mission's waypoints (position, world yaw) in flight order: the planner's fallback."""
    return [(np.asarray(it.position, float), it.yaw) for it in mission.items
            if it.kind in ("waypoint", "loiter_time") and it.position is not None]


def _landing_point(mission: Any, home_xy: F64) -> F64:
    for it in reversed(mission.items):
        if it.kind == "land" and it.position is not None:
            return np.asarray(it.position[:2], float)
    return np.asarray(home_xy, float)


# ============================================================================ the planner
@dataclass(frozen=True)
class Candidate:
    """A viewpoint: body position (m) and world yaw (rad)."""

    position: F64
    yaw: float


@dataclass(frozen=True)
class Plan:
    """A re-plan's outcome: the chosen viewpoint (None: fall back to the mission), its
    expected gain (nats) and score, and how many candidates were feasible."""

    candidate: Candidate | None
    gain_nats: float
    score: float
    feasible: int
    reason: str


class RelayWallPlanner:
    """Scores viewpoints by the expected Fisher information of the relay walls they see."""

    def __init__(self, sim_rig: Any, mission: Any, options: PlannerOptions | None = None,
                 exposure_s: float | None = None) -> None:
        self.options = o = options or PlannerOptions(kind="active")
        self.rig = sim_rig
        self.scene, self.transport = sim_rig.scene, sim_rig.transport
        self.mission = mission
        self.altitude = o.altitude_m if o.altitude_m is not None else mission_altitude(mission)
        self.template = sim_rig.person.pose(0.0)
        self._jacobians: dict[tuple[int, int], Any] = {}
        self.candidates = self._candidates()
        if not self.candidates:
            raise MissionsError("relay-wall planner: no feasible candidate viewpoint in the "
                                "camera space (lower planner.margin_m or planner.grid_m)")
        self._views()
        self.set_exposure(exposure_s)

    # ------------------------------------------------------------------ candidates
    def _candidates(self) -> list[Candidate]:
        o, scene = self.options, self.scene
        c = scene.camera_space
        xs = np.arange(c.lo[0] + o.margin_m, c.hi[0] - o.margin_m + 1e-9, o.grid_m)
        ys = np.arange(c.lo[1] + o.margin_m, c.hi[1] - o.margin_m + 1e-9, o.grid_m)
        pts = np.array([[x, y, self.altitude] for x in xs for y in ys]).reshape(-1, 3)
        ok = self._clear(pts)
        fence = getattr(self.mission, "geofence", None)
        if fence is not None:
            ok &= np.asarray(fence.contains(pts), bool)
        ok &= ~scene.hidden_space.contains(pts)
        yaws = [2 * math.pi * k / o.yaws - math.pi for k in range(o.yaws)]
        return [Candidate(p, yaw) for p in pts[ok] for yaw in yaws]

    def _clear(self, pts: F64) -> NDArray[np.bool_]:
        """Points at least ``margin_m`` from every surface and obstacle (ray probes)."""
        m = self.options.margin_m
        dirs = np.array([[math.cos(a), math.sin(a), 0.0]
                         for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)]
                        + [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
        starts = np.repeat(pts, len(dirs), axis=0)
        ends = starts + np.tile(dirs * m, (len(pts), 1))
        blocked = self.transport.rectset.occluded(starts, ends).reshape(len(pts), len(dirs))
        ok = ~blocked.any(axis=1)
        for b in self.scene.obstacles:
            ok &= ~np.all((pts > b.lo - m) & (pts < b.hi + m), axis=1)
        return ok

    def reachable(self, start: F64, ends: F64) -> NDArray[np.bool_]:
        """Whether straight legs from ``start`` to each of ``ends`` (N, 3) are clear of
        every surface, with the vehicle's half-width (0.3 m) on either side."""
        ends = np.atleast_2d(ends)
        d = ends[:, :2] - np.asarray(start, float)[None, :2]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        side = np.where(n > 1e-9, np.column_stack([-d[:, 1], d[:, 0]]) / np.maximum(n, 1e-9),
                        0.0)
        ok = np.ones(len(ends), bool)
        for off in (-0.3, 0.0, 0.3):
            o3 = np.column_stack([side * off, np.zeros(len(ends))])
            ok &= ~self.transport.rectset.occluded(np.asarray(start, float)[None] + o3,
                                                   ends + o3)
        return ok

    # ------------------------------------------------------------------ views (once)
    def _views(self) -> None:
        """Render every candidate's coarse colour and stereo views; keep what the
        information and the texture constraint need per pixel."""
        from sim.render import RadianceAtlas, compose_radiance

        o, rig, scene = self.options, self.rig, self.scene

        w, h = o.view_size
        self.view_camera = rig.color_camera.scaled(w, h)
        stereo_cam = rig.stereo_camera.scaled(max(8, w), max(6, round(w * rig.stereo_camera.height
                                                                      / rig.stereo_camera.width)))
        rects = scene.rects
        tr = self.transport
        textured = np.array([_textured(r) for r in rects] + [False, False])
        ones = {r.name: np.ones((tr.grids[r.name].rows, tr.grids[r.name].cols, 3), np.float32)
                for r in rects}
        bg_atlas = RadianceAtlas(rects, tr.background, rig.detail)
        detail_atlas = RadianceAtlas(rects, ones, rig.detail)
        fall = crb.falloff(self.view_camera, rig.color_sensor.options.vignetting_exponent)
        rows_of = np.array([tr.grids[r.name].rows for r in rects])
        cols_of = np.array([tr.grids[r.name].cols for r in rects])
        size = np.array([r.size for r in rects], float)
        cand_idx, texel, bg, gain = [], [], [], []
        self.texture_fraction = np.zeros(len(self.candidates))
        zero = np.zeros(3)
        for i, c in enumerate(self.candidates):
            T = np.eye(4)
            T[:3, :3] = yaw_pitch_roll_to_rot(c.yaw)
            T[:3, 3] = c.position
            vis = rig.renderer.visibility(self.view_camera, T @ rig.rig.body_from_color, None)
            m = crb.relay_mask(scene, vis)
            ids = vis.ids[m]
            a, b = vis.a[m].astype(float), vis.b[m].astype(float)
            col = np.clip((a / size[ids, 0] * cols_of[ids]).astype(int), 0, cols_of[ids] - 1)
            row = np.clip(((size[ids, 1] - b) / size[ids, 1] * rows_of[ids]).astype(int), 0,
                          rows_of[ids] - 1)
            texel.append(tr.texel_offset[ids] + row * cols_of[ids] + col)
            bg.append(compose_radiance(vis, bg_atlas, zero, scene.ambient)[m])
            gain.append((compose_radiance(vis, detail_atlas, zero, zero) * fall)[m])
            cand_idx.append(np.full(len(ids), i))
            svis = rig.renderer.visibility(stereo_cam, T @ rig.rig.body_from_left, None)
            near = (svis.depth > 0.2) & (svis.depth < 6.0)
            self.texture_fraction[i] = float(np.mean(textured[svis.ids] & near))
        self._cand = np.concatenate(cand_idx)
        self._texel = np.concatenate(texel)
        self._bg = np.concatenate(bg).astype(np.float64)        # radiance (P, 3)
        self._gain = np.concatenate(gain).astype(np.float64)    # falloff x detail (P, 3)
        self.pixel_ratio = (rig.color_camera.width * rig.color_camera.height) / (w * h)

    def set_exposure(self, exposure_s: float | None) -> None:
        """Build the per-candidate information weights for the colour sensor's exposure
        (None: the exposure the sensor would meter on the mission's first viewpoint; the loop
        sets the flight's own once its first frame is metered)."""
        sensor = self.rig.color_sensor
        if exposure_s is None:
            exposure_s = self._metered_exposure()
        self.exposure_s = float(exposure_s)
        k = sensor.electrons_per_radiance_s.astype(np.float64) * self.exposure_s
        e = self._bg * self._gain * k + sensor.options.dark_current_e_s * self.exposure_s
        var = crb.noise_variance(sensor, e, quantisation=True)
        wpix = (self._gain * k) ** 2 / var
        wpix[e >= sensor.full_well] = 0.0
        n_tex = int(self.transport.n_texels)
        cols = (self._texel[:, None] * 3 + np.arange(3)[None]).ravel()
        rows = np.repeat(self._cand, 3)
        self._W = sp.csr_matrix((wpix.ravel() * self.pixel_ratio, (rows, cols)),
                                shape=(len(self.candidates), n_tex * 3))

    def _metered_exposure(self) -> float:
        from sim.render import RadianceAtlas, compose_radiance

        rig = self.rig
        views = mission_viewpoints(self.mission)
        p, yaw = views[0] if views else (self.candidates[0].position, self.candidates[0].yaw)
        T = np.eye(4)
        T[:3, :3] = yaw_pitch_roll_to_rot(math.pi / 2 if yaw is None else yaw)
        T[:3, 3] = p
        vis = rig.renderer.visibility(self.view_camera, T @ rig.rig.body_from_color, None)
        rad = compose_radiance(vis, RadianceAtlas(self.scene.rects, self.transport.background,
                                                  rig.detail), np.zeros(3), self.scene.ambient)
        return crb.metered_exposure(rig.color_sensor, rad, self.view_camera)

    # ------------------------------------------------------------------ information
    def jacobian(self, xy: F64) -> Any:
        """The texture Jacobian of a person standing in ``xy``'s cell (cached)."""
        hs = self.scene.hidden_space
        g = self.options.jacobian_grid_m
        key = tuple(np.floor((np.asarray(xy, float)[:2] - hs.lo[:2]) / g).astype(int))
        if key not in self._jacobians:
            centre = hs.lo[:2] + (np.array(key) + 0.5) * g
            centre = np.clip(centre, hs.lo[:2] + 0.3, hs.hi[:2] - 0.3)
            person = crb.person_at(self.template, centre)
            self._jacobians[key] = crb.texture_jacobian(self.transport, person)
        return self._jacobians[key]

    def fisher(self, xy: F64) -> F64:
        """Per-candidate Fisher information (C, 2, 2) of one colour frame about a person at
        ``xy`` (the proxy: coarse views, nearest texel)."""
        jac = self.jacobian(xy)
        jx, jy = jac.dx.astype(np.float64).ravel(), jac.dy.astype(np.float64).ravel()
        fxx, fxy, fyy = self._W @ (jx * jx), self._W @ (jx * jy), self._W @ (jy * jy)
        return np.stack([np.stack([fxx, fxy], -1), np.stack([fxy, fyy], -1)], -2)

    def belief(self, person: PersonEstimate | None) -> tuple[F64, F64]:
        """Belief samples (S, 2) and the prior covariance (2, 2) of the person's position."""
        hs = self.scene.hidden_space
        lo, hi = hs.lo[:2] + 0.3, hs.hi[:2] - 0.3
        floor = self.options.belief_floor_m ** 2 * np.eye(2)
        if person is None:
            fr = np.array([1 / 6, 1 / 2, 5 / 6])
            g = lo + np.stack(np.meshgrid(fr, fr, indexing="ij"), -1).reshape(-1, 2) * (hi - lo)
            return g, np.diag((hs.hi[:2] - hs.lo[:2]) ** 2 / 12.0) + floor
        mu = np.asarray(person.position, float)[:2]
        P = np.asarray(person.covariance, float)[:2, :2]
        P = 0.5 * (P + P.T) + floor
        vals, vecs = np.linalg.eigh(P)
        pts = [mu]
        for lam, v in zip(vals, vecs.T):
            pts += [mu + math.sqrt(max(lam, 0.0)) * v, mu - math.sqrt(max(lam, 0.0)) * v]
        return np.clip(np.array(pts), lo, hi), P

    def gains(self, person: PersonEstimate | None) -> F64:
        """Expected information gain (nats) of every candidate under the belief."""
        samples, P = self.belief(person)
        n = self.options.horizon_s * self.options.estimation_rate_hz
        total = np.zeros(len(self.candidates))
        for s in samples:
            F = self.fisher(s) * n
            M = np.eye(2)[None] + np.einsum("ij,cjk->cik", P, F)
            det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
            total += 0.5 * np.log(np.maximum(det, 1.0))
        return total / len(samples)

    def travel_time(self, position: F64, yaw: float) -> F64:
        """Seconds from (position, yaw) to every candidate at the pilot's speeds."""
        o = self.options
        speed = o.cruise_speed_mps or self.mission.cruise_speed_m_s or 1.0
        p = np.array([c.position for c in self.candidates])
        dyaw = np.abs((np.array([c.yaw for c in self.candidates]) - yaw + math.pi)
                      % (2 * math.pi) - math.pi)
        return np.maximum(np.linalg.norm(p - np.asarray(position, float), axis=1) / speed,
                          dyaw / math.radians(o.yaw_rate_dps))

    def plan(self, position: F64, yaw: float, person: PersonEstimate | None,
             current: Candidate | None = None) -> Plan:
        """The best viewpoint from (position, yaw) under the belief ``person``."""
        o = self.options
        gain = self.gains(person)
        p = np.array([c.position for c in self.candidates])
        ok = (self.texture_fraction >= o.min_texture_fraction) & self.reachable(position, p)
        if not ok.any():
            return Plan(None, 0.0, -math.inf, 0, "no feasible viewpoint")
        score = np.where(ok, gain - o.time_cost_nats_per_s * self.travel_time(position, yaw),
                         -np.inf)
        best = int(np.argmax(score))
        if gain[best] < o.min_gain_nats:
            return Plan(None, float(gain[best]), float(score[best]), int(ok.sum()),
                        f"best gain {gain[best]:.2f} nats < {o.min_gain_nats:g}")
        if current is not None:
            k = self._index(current)
            if k is not None and ok[k] and score[best] < score[k] + o.hysteresis_nats:
                return Plan(current, float(gain[k]), float(score[k]), int(ok.sum()), "keep")
        return Plan(self.candidates[best], float(gain[best]), float(score[best]),
                    int(ok.sum()), "best")

    def _index(self, c: Candidate) -> int | None:
        for k, d in enumerate(self.candidates):
            if d is c or (np.allclose(d.position, c.position) and abs(d.yaw - c.yaw) < 1e-9):
                return k
        return None


def _textured(rect: Any) -> bool:
    """Whether a rect's texture has the contrast VIO corners need."""
    tex = getattr(rect, "texture", None)
    if tex is None:
        return False
    t = np.asarray(tex, dtype=np.float32)
    grey = t.mean(axis=-1) if t.ndim == 3 else t
    return float(grey.std() / max(float(grey.mean()), 1e-6)) >= 0.08


# ============================================================================ active pilot
class ActivePilot:
    """``--planner active``: take off, fly the planner's viewpoints in OFFBOARD, land."""

    name = "active"

    def __init__(self, vehicle: Any, mission: Any, planner: RelayWallPlanner,
                 options: PlannerOptions | None = None, on_event: Events = _no_events) -> None:
        self.vehicle, self.mission, self.planner = vehicle, mission, planner
        self.options = o = options or planner.options
        self.on_event = on_event
        self.altitude = planner.altitude
        self.speed = o.cruise_speed_mps or mission.cruise_speed_m_s or 1.0
        self.fallback = mission_viewpoints(mission)
        self._fallback_next = 0
        self._on_fallback = False
        self.phase = "idle"
        self.target: Candidate | None = None
        self.target_yaw = math.pi / 2
        self.setpoint: F64 | None = None
        self.setpoint_yaw = 0.0
        self._t_last: float | None = None
        self._t_active: float | None = None
        self._t_takeoff: float | None = None
        self._next_replan = -math.inf
        self._pool: ThreadPoolExecutor | None = None
        self._planning: tuple[float, Future] | None = None
        self._exposure: Future | None = None
        self.budget_s = o.budget_s
        self.plans: list[dict[str, Any]] = []
        self.fallbacks = 0

    def start(self) -> None:
        """Arm and take off to the mission's altitude (not waiting)."""
        # The colour sensor metered its exposure on the run's first frame: plan with it. Its
        # information weights take 0.1-0.2 s to build alone and 0.8 s in a busy flight
        # (default scenario), so they are built on the planner's thread while the vehicle
        # arms and climbs; the first plan, queued behind them on that one thread, uses them.
        self._exposure = self._planner_pool().submit(
            self.planner.set_exposure, self.planner.rig.color_sensor.exposure_s)
        s = self.vehicle.latest()
        if s is not None and s.home is not None:
            self.mission = self.mission.rebased(s.home.origin())
            self.fallback = mission_viewpoints(self.mission)
        if self.budget_s is None:
            start = np.zeros(3) if s is None else np.asarray(s.position, float)
            o = self.options
            self.budget_s = mission_flight_time(self.mission, start, self.speed,
                                                o.climb_speed_mps, o.land_speed_mps)
        self._t_takeoff = float(self.vehicle.vehicle_time)
        self.vehicle.arm()
        self.on_event("armed", "")
        self.vehicle.takeoff(self.altitude, wait=False)
        self.phase = "takeoff"
        self.on_event("takeoff", f"to {self.altitude:g} m")

    def update(self, t_vehicle: float, person: PersonEstimate | None, state: Any) -> None:
        """Advance the flight: climb, re-plan and steer, return and land."""
        if state is None or self.phase in ("idle", "done"):
            return
        dt = 0.0 if self._t_last is None else max(t_vehicle - self._t_last, 0.0)
        self._t_last = t_vehicle
        if self.phase == "takeoff":
            if state.in_air and state.position[2] > self.altitude - 0.15:
                self.setpoint = np.asarray(state.position, float).copy()
                self.setpoint_yaw = float(state.yaw)
                self.vehicle.set_position_setpoint(self.setpoint, self.setpoint_yaw)
                self.vehicle.offboard_start()
                self.phase, self._t_active = "active", t_vehicle
                self.on_event("offboard", "planner in control")
            return
        if self.phase == "active":
            land = _landing_point(self.mission, np.zeros(2))
            # Return when flying home and descending would use up the rest of the budget.
            home = float(np.linalg.norm(np.asarray(state.position[:2], float) - land))
            o = self.options
            needed = home / self.speed + state.position[2] / o.land_speed_mps + o.return_margin_s
            if t_vehicle - self._t_takeoff + needed >= self.budget_s:
                self.target = Candidate(np.array([land[0], land[1], self.altitude]),
                                        self.setpoint_yaw)
                self.target_yaw = self.setpoint_yaw
                self.phase = "return"
                self._stop_planning()
                self.on_event("return", f"to land {self.budget_s:.1f} s after take-off")
            else:
                if self._planning is None and t_vehicle >= self._next_replan:
                    self._replan(t_vehicle, person, state)
                self._take_plan(state)
        if self.phase in ("active", "return"):
            self._steer(dt)
            if self.phase == "return" and np.linalg.norm(
                    np.asarray(state.position, float) - self.target.position) < 0.25:
                self.vehicle.land(wait=False)
                self.phase = "landing"
                self.on_event("landing", "")
        elif self.phase == "landing" and not state.in_air:
            self.phase = "done"
            self.on_event("landed", "")

    def _replan(self, t: float, person: PersonEstimate | None, state: Any) -> None:
        """Plan from this state on the planner's thread: a re-plan takes 40-280 ms (texture
        Jacobians of new belief cells; measured in the default flight), which on the loop's
        thread stalled that many camera steps. The loop steers toward the current target
        meanwhile and takes the plan at the first step after it is ready."""
        self._next_replan = t + self.options.replan_period_s
        self._planning = (t, self._planner_pool().submit(
            self._plan, np.asarray(state.position, float).copy(), float(state.yaw),
            person, self.target if self.phase == "active" else None))

    def _planner_pool(self) -> ThreadPoolExecutor:
        """The planner's one thread (its tasks run in the order they were submitted)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="planner")
        return self._pool

    def _plan(self, *args: Any) -> Plan:
        """The planner's plan, once the start's exposure weights are built (queued before it
        on the same thread, so already done: their error becomes the plan's)."""
        if self._exposure is not None:
            self._exposure.result()
        return self.planner.plan(*args)

    def _take_plan(self, state: Any) -> None:
        """Apply the pending plan once it is ready (its error is raised here)."""
        if self._planning is None or not self._planning[1].done():
            return
        t, future = self._planning
        self._planning = None
        plan = future.result()
        record = {"t": t, "gain_nats": plan.gain_nats, "feasible": plan.feasible,
                  "reason": plan.reason}
        if plan.candidate is None:
            # Nothing informative: the mission's waypoints in order, each flown to the end.
            reached = self.target is None or np.linalg.norm(
                np.asarray(state.position, float) - self.target.position) < 0.3
            if self.fallback and (not self._on_fallback or reached):
                p, yaw = self.fallback[self._fallback_next % len(self.fallback)]
                self._fallback_next += 1
                self.target = Candidate(p, float(math.pi / 2 if yaw is None else yaw))
                self._on_fallback = True
                self.fallbacks += 1
                plan = Plan(self.target, plan.gain_nats, plan.score, plan.feasible,
                            f"mission waypoint ({plan.reason})")
            record["fallback"] = True
        else:
            self.target, self._on_fallback = plan.candidate, False
        if self.target is not None:
            self.target_yaw = self.target.yaw
            record["target"] = [float(x) for x in self.target.position] + [self.target.yaw]
            if plan.reason != "keep":
                self.on_event("replanned", f"viewpoint ({self.target.position[0]:.1f}, "
                              f"{self.target.position[1]:.1f}) yaw "
                              f"{math.degrees(self.target.yaw):.0f} deg, gain "
                              f"{plan.gain_nats:.2f} nats ({plan.reason})")
        self.plans.append(record)

    def _steer(self, dt: float) -> None:
        """Move the setpoint toward the target at cruise speed and the yaw rate."""
        if self.target is None or self.setpoint is None:
            return
        d = self.target.position - self.setpoint
        n = float(np.linalg.norm(d))
        step = self.speed * dt
        self.setpoint = self.target.position.copy() if n <= step else self.setpoint + d * step / n
        dy = (self.target_yaw - self.setpoint_yaw + math.pi) % (2 * math.pi) - math.pi
        turn = math.radians(self.options.yaw_rate_dps) * dt
        self.setpoint_yaw += float(np.clip(dy, -turn, turn))
        self.vehicle.set_position_setpoint(self.setpoint, self.setpoint_yaw)

    @property
    def done(self) -> bool:
        """Landed after the active flight."""
        return self.phase == "done"

    def _stop_planning(self) -> None:
        """Forget a pending plan (the flight no longer takes one) and end the thread."""
        self._planning = None
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def abort(self) -> None:
        """Land where the vehicle is."""
        self.phase = "landing"
        self._stop_planning()
        self.vehicle.land(wait=True, timeout=30.0)
        self.phase = "done"

    def summary(self) -> dict[str, Any]:
        """The planner's decisions."""
        return {"budget_s": self.budget_s, "replans": len(self.plans),
                "fallbacks": self.fallbacks, "plans": self.plans,
                "candidates": len(self.planner.candidates)}
