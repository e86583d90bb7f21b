"""Camera motion: the ``PoseSource`` interface and smooth 6-DoF trajectories with exact
derivatives.

A ``PoseSource`` answers ``state(t) -> BodyState``: the body (IMU, FLU) frame's pose
``world_from_body``, its velocity and acceleration in the world frame and its angular velocity
in the body frame. The cameras hang rigidly on the body, so whatever drives the body drives
them: a dataset trajectory here, or -- through ``InterpolatedPoseSource`` -- the pose a flying
vehicle reports over MAVLink (``flight/frames.py`` turns it into world ENU / FLU).

Dataset trajectories (``TrajectoryOptions.pattern``):
- ``random`` (the paper's): ``control_points`` (10) random positions in the flight space (the
  scene's ``flight_space``, or the camera space without one: the drone never leaves it, so the
  hidden person stays out of its sight) at equal time steps, joined by a quintic interpolating
  spline that starts and ends at rest (zero velocity and acceleration), so the IMU's specific
  force is continuous; at each control point the body looks at a random point in sight of a
  relay wall facing it (area-weighted, the hidden room's relay walls ``hidden_relay_weight``
  times more), so relay walls stay in view; yaw (unwrapped), pitch and roll are quintic
  splines too. Draws that leave the flight space or the camera space minus ``margin_m``, come
  within ``margin_m`` of an obstacle or exceed ``max_speed_mps`` / ``max_yaw_rate_dps`` are
  redrawn. ``fast_yaw_segments`` adds full turns (smootherstep-shaped, mean rate
  ``fast_yaw_rate_dps``) at random times.
- ``yaw_spin``: the paper's "one revolution per second" test, in place at ``origin``.
- ``sweep_x`` / ``sweep_y``: back and forth over ``sweep_m`` along world x / y, centred on
  ``origin``, at a mean ``sweep_speed_mps`` (sinusoidal, peak pi/2 times the mean), facing
  the relay wall (the paper's translation tests).
- ``static``: a fixed pose (for tests and calibration).

Attitude is intrinsic z-y-x (yaw, pitch, roll) as ``perception.geometry.yaw_pitch_roll_to_rot``
(pitch positive nose-up); body rates come from the Euler-angle rates analytically, so the IMU
derived from a trajectory integrates back to it (tests/sim/test_imu.py checks this).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import pydantic
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import make_interp_spline
from scipy.spatial.transform import Rotation

from perception.config import Options
from perception.geometry import se3, so3_exp, so3_log
from sim.errors import ScenarioError
from sim.paths import RampProfile
from sim.scene import Box, Scene

F64 = NDArray[np.float64]
Vec3 = tuple[float, float, float]


# ----------------------------------------------------------------------------- interface
@dataclass(frozen=True)
class BodyState:
    """The body (FLU) frame's motion at time ``t`` (world frame z up, m, s, rad)."""

    t: float
    world_from_body: F64  # 4x4
    velocity: F64  # world frame, m/s
    angular_velocity: F64  # body frame, rad/s
    acceleration: F64  # world frame, m/s^2 (gravity not included)

    @property
    def position(self) -> F64:
        return self.world_from_body[:3, 3]

    @property
    def rotation(self) -> F64:
        return self.world_from_body[:3, :3]


@dataclass(frozen=True)
class BodyStates:
    """Many ``BodyState`` at once, as arrays over time (N, ...)."""

    t: F64
    rotation: F64  # (N, 3, 3) world_from_body
    position: F64  # (N, 3)
    velocity: F64
    angular_velocity: F64
    acceleration: F64

    def __getitem__(self, k: int) -> BodyState:
        return BodyState(float(self.t[k]), se3(self.rotation[k], self.position[k]),
                         self.velocity[k].copy(), self.angular_velocity[k].copy(),
                         self.acceleration[k].copy())


@runtime_checkable
class PoseSource(Protocol):
    """Anything that says where the body is: ``state(t)`` on the run's clock."""

    def state(self, t: float) -> BodyState:
        """The body's pose, velocity, angular velocity and acceleration at ``t``."""
        ...


def states_of(source: PoseSource, t: ArrayLike) -> BodyStates:
    """Batch states from any source (vectorised where the source offers ``states``)."""
    t = np.asarray(t, dtype=float).reshape(-1)
    batch = getattr(source, "states", None)
    if callable(batch):
        return batch(t)
    items = [source.state(float(x)) for x in t]
    return BodyStates(t, np.array([s.rotation for s in items]),
                      np.array([s.position for s in items]),
                      np.array([s.velocity for s in items]),
                      np.array([s.angular_velocity for s in items]),
                      np.array([s.acceleration for s in items]))


# ----------------------------------------------------------------------------- options
class TrajectoryOptions(Options):
    """The ``[trajectory]`` section: how the camera body moves in dataset runs."""

    pattern: Literal["random", "yaw_spin", "sweep_x", "sweep_y", "static"] = "random"
    control_points: int = pydantic.Field(10, ge=2, le=200)
    #: Clearance from the camera space's walls and from obstacles (m).
    margin_m: float = pydantic.Field(0.6, ge=0)
    #: Flying height range [min, max] (m above the floor).
    height_m: tuple[float, float] = (1.0, 2.0)
    max_speed_mps: float = pydantic.Field(1.5, gt=0)
    max_yaw_rate_dps: float = pydantic.Field(90.0, gt=0)
    max_pitch_deg: float = pydantic.Field(15.0, ge=0, le=60)
    max_roll_deg: float = pydantic.Field(5.0, ge=0, le=45)
    #: Relay walls of the hidden space (seen through the opening) are looked at this many
    #: times as often as hall walls of the same area.
    hidden_relay_weight: float = pydantic.Field(4.0, ge=0)
    #: Candidate gaze points drawn per control point; it looks at the first in sight. The
    #: hidden room's walls are seen only through the opening, so most points drawn on them
    #: are occluded: more candidates make a look through the opening likelier.
    gaze_candidates: int = pydantic.Field(12, ge=1, le=512)
    #: Full turns inserted into a random trajectory, and their mean yaw rate.
    fast_yaw_segments: int = pydantic.Field(0, ge=0, le=20)
    fast_yaw_rate_dps: float = pydantic.Field(360.0, gt=0)
    #: Where the fixed patterns happen (default: the camera space's centre at 1.5 m).
    origin: Vec3 | None = None
    #: Heading of the fixed patterns (deg, counter-clockwise from +x; default: face the
    #: wall between the spaces).
    yaw_deg: float | None = None
    spin_rate_dps: float = pydantic.Field(360.0, gt=0)
    spin_ramp_s: float = pydantic.Field(1.0, ge=0)
    sweep_m: float = pydantic.Field(1.0, gt=0)
    sweep_speed_mps: float = pydantic.Field(1.0, gt=0)
    max_tries: int = pydantic.Field(300, ge=1)

    @pydantic.field_validator("height_m")
    @classmethod
    def _height(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (0 <= v[0] <= v[1]):
            raise ValueError(f"need 0 <= min <= max, got {list(v)}")
        return v


# ----------------------------------------------------------------------------- attitude
def euler_rotation(angles: F64) -> F64:
    """World-from-body rotations (N, 3, 3) of (yaw, pitch, roll) rows (rad)."""
    a = np.atleast_2d(angles)
    return Rotation.from_euler("ZYX", np.column_stack([a[:, 0], -a[:, 1], a[:, 2]])).as_matrix()


def euler_body_rates(angles: F64, rates: F64) -> F64:
    """Body angular velocity (N, 3) from (yaw, pitch, roll) and their time derivatives."""
    a, r = np.atleast_2d(angles), np.atleast_2d(rates)
    psi_d, th, th_d, phi, phi_d = r[:, 0], -a[:, 1], -r[:, 1], a[:, 2], r[:, 2]
    return np.column_stack([
        phi_d - psi_d * np.sin(th),
        th_d * np.cos(phi) + psi_d * np.sin(phi) * np.cos(th),
        -th_d * np.sin(phi) + psi_d * np.cos(phi) * np.cos(th),
    ])


# (p, v, a) at times t -> arrays (N, 3) each.
MotionFn = Callable[[F64], tuple[F64, F64, F64]]
# (angles, rates) at times t -> arrays (N, 3) each, rows (yaw, pitch, roll).
AttitudeFn = Callable[[F64], tuple[F64, F64]]


class AnalyticTrajectory:
    """A ``PoseSource`` from analytic position and Euler-angle functions of time."""

    def __init__(self, motion: MotionFn, attitude: AttitudeFn, duration: float,
                 description: str = ""):
        self._motion, self._attitude = motion, attitude
        self.duration = float(duration)
        self.description = description

    def states(self, t: ArrayLike) -> BodyStates:
        """States at many times at once."""
        t = np.asarray(t, dtype=float).reshape(-1)
        p, v, a = self._motion(t)
        ang, rates = self._attitude(t)
        return BodyStates(t, euler_rotation(ang), p, v, euler_body_rates(ang, rates), a)

    def state(self, t: float) -> BodyState:
        """The body's state at ``t``."""
        return self.states(np.array([t]))[0]

    def angles(self, t: ArrayLike) -> F64:
        """(yaw, pitch, roll) rows at times ``t`` (rad)."""
        return self._attitude(np.asarray(t, dtype=float).reshape(-1))[0]


class StaticPose:
    """A body that does not move."""

    def __init__(self, world_from_body: ArrayLike):
        self.world_from_body = np.asarray(world_from_body, dtype=float)

    def states(self, t: ArrayLike) -> BodyStates:
        t = np.asarray(t, dtype=float).reshape(-1)
        n = t.shape[0]
        z = np.zeros((n, 3))
        return BodyStates(t, np.repeat(self.world_from_body[None, :3, :3], n, 0),
                          np.repeat(self.world_from_body[None, :3, 3], n, 0), z, z.copy(),
                          z.copy())

    def state(self, t: float) -> BodyState:
        return self.states(np.array([t]))[0]


class InterpolatedPoseSource:
    """A ``PoseSource`` fed with timestamped poses (e.g. a vehicle's telemetry).

    Between samples: position by cubic Hermite interpolation (with the reported velocities,
    or central differences where none were given), attitude by slerp; angular velocity is the
    constant rate of that slerp and acceleration the Hermite curve's second derivative.
    Before the first sample and after the last it holds the nearest sample's pose.
    """

    def __init__(self, max_samples: int = 4096):
        self.max_samples = int(max_samples)
        self._t: list[float] = []
        self._T: list[F64] = []
        self._v: list[F64 | None] = []

    def __len__(self) -> int:
        return len(self._t)

    def append(self, t: float, world_from_body: ArrayLike, velocity: ArrayLike | None = None
               ) -> None:
        """Add a sample; times must increase."""
        if self._t and t <= self._t[-1]:
            raise ValueError(f"samples must have increasing times, got {t} after {self._t[-1]}")
        self._t.append(float(t))
        self._T.append(np.asarray(world_from_body, dtype=float).copy())
        self._v.append(None if velocity is None else np.asarray(velocity, dtype=float).copy())
        if len(self._t) > self.max_samples:
            del self._t[0], self._T[0], self._v[0]

    def _vel(self, k: int) -> F64:
        v = self._v[k]
        if v is not None:
            return v
        a, b = max(k - 1, 0), min(k + 1, len(self._t) - 1)
        if a == b:
            return np.zeros(3)
        return (self._T[b][:3, 3] - self._T[a][:3, 3]) / (self._t[b] - self._t[a])

    def state(self, t: float) -> BodyState:
        """The interpolated state at ``t``."""
        if not self._t:
            raise ValueError("InterpolatedPoseSource has no samples yet")
        n = len(self._t)
        k = bisect.bisect_right(self._t, t) - 1
        if k < 0 or k >= n - 1:
            j = 0 if k < 0 else n - 1
            return BodyState(float(t), self._T[j].copy(), self._vel(j) if k >= 0 else
                             np.zeros(3), np.zeros(3), np.zeros(3))
        t0, t1 = self._t[k], self._t[k + 1]
        h = t1 - t0
        x = (t - t0) / h
        p0, p1 = self._T[k][:3, 3], self._T[k + 1][:3, 3]
        m0, m1 = self._vel(k) * h, self._vel(k + 1) * h
        # Cubic Hermite basis and its derivatives in x.
        h00, h10, h01, h11 = 2*x**3 - 3*x**2 + 1, x**3 - 2*x**2 + x, -2*x**3 + 3*x**2, x**3 - x**2
        d00, d10, d01, d11 = 6*x**2 - 6*x, 3*x**2 - 4*x + 1, -6*x**2 + 6*x, 3*x**2 - 2*x
        s00, s10, s01, s11 = 12*x - 6, 6*x - 4, -12*x + 6, 6*x - 2
        p = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
        v = (d00 * p0 + d10 * m0 + d01 * p1 + d11 * m1) / h
        a = (s00 * p0 + s10 * m0 + s01 * p1 + s11 * m1) / h**2
        # slerp: R0 exp(x log(R0^T R1)), at the constant body rate log(R0^T R1) / h (closed
        # forms: scipy's Slerp cost ~100 us per frame, on the render thread, under the GIL)
        R0 = self._T[k][:3, :3]
        phi = so3_log(R0.T @ self._T[k + 1][:3, :3])
        return BodyState(float(t), se3(R0 @ so3_exp(x * phi), p), v, phi / h, a)


# ----------------------------------------------------------------------------- builders
def _smootherstep(x: F64) -> tuple[F64, F64]:
    x = np.clip(x, 0.0, 1.0)
    return 6 * x**5 - 15 * x**4 + 10 * x**3, 30 * x**4 - 60 * x**3 + 30 * x**2


def facing_yaw(scene: Scene) -> float:
    """Yaw (rad) that faces the wall between the camera and the hidden space."""
    c, h = scene.camera_space, scene.hidden_space
    d = h.centre[:2] - c.centre[:2]
    gap = np.maximum(h.lo[:2] - c.hi[:2], c.lo[:2] - h.hi[:2])
    axis = int(np.argmax(gap))
    direction = np.zeros(2)
    direction[axis] = np.sign(d[axis])
    return float(math.atan2(direction[1], direction[0]))


def _camera_obstacles(scene: Scene) -> list[Box]:
    c = scene.camera_space
    return [b for b in scene.obstacles if np.all(b.lo < c.hi) and np.all(b.hi > c.lo)]


def flight_box(scene: Scene) -> Box:
    """Where the body may be: the scene's flight space, or its camera space without one."""
    return scene.flight_space if scene.flight_space is not None else scene.camera_space


def _clear(points: F64, space: Box, z_range: tuple[float, float], obstacles: list[Box],
           margin: float, flight: Box | None = None) -> bool:
    if not np.all(space.contains(points[:, :2], margin)):
        return False
    if flight is not None and not np.all(flight.contains(points, -1e-9)):
        return False
    if np.any(points[:, 2] < z_range[0] - 1e-9) or np.any(points[:, 2] > z_range[1] + 1e-9):
        return False
    for b in obstacles:
        if np.any(np.all((points > b.lo - margin) & (points < b.hi + margin), axis=1)):
            return False
    return True


def _z_range(scene: Scene, options: TrajectoryOptions) -> tuple[float, float]:
    c, f = scene.camera_space, flight_box(scene)
    lo = max(c.lo[2] + options.height_m[0], c.lo[2] + 0.1, f.lo[2])
    hi = min(c.lo[2] + options.height_m[1], c.hi[2] - 0.3, f.hi[2])
    return lo, max(lo, hi)


def _spline(times: F64, values: F64) -> Callable[[F64], tuple[F64, F64, F64]]:
    """A quintic interpolating spline at rest at both ends; clamped outside its span."""
    bc = ([(1, np.zeros(values.shape[1])), (2, np.zeros(values.shape[1]))],) * 2
    spl = make_interp_spline(times, values, k=5, bc_type=bc)
    d1, d2 = spl.derivative(1), spl.derivative(2)

    def f(t: F64) -> tuple[F64, F64, F64]:
        inside = ((t >= times[0]) & (t <= times[-1]))[:, None]
        tc = np.clip(t, times[0], times[-1])
        return spl(tc), np.where(inside, d1(tc), 0.0), np.where(inside, d2(tc), 0.0)

    return f


def _look_angles(p: F64, target: F64, max_pitch: float) -> tuple[float, float]:
    d = target - p
    yaw = math.atan2(d[1], d[0])
    pitch = math.atan2(d[2], math.hypot(d[0], d[1]))
    return yaw, float(np.clip(pitch, -max_pitch, max_pitch))


def _random(scene: Scene, o: TrajectoryOptions, duration: float, rng: np.random.Generator
            ) -> AnalyticTrajectory:
    space = scene.camera_space
    flight = flight_box(scene)
    z_range = _z_range(scene, o)
    obstacles = _camera_obstacles(scene)
    relays = scene.relay_walls()
    if not relays:
        raise ScenarioError(f"scenario {scene.name!r}: field 'trajectory': the scene has no "
                            "relay walls to look at")
    areas = np.array([r.area for r in relays])
    # The hidden room's relay walls, seen through the opening, carry the strongest signal.
    weight = np.array([o.hidden_relay_weight if r.region == "hidden" else 1.0 for r in relays])
    from sim.raycast import RectSet  # numba kernels: only random trajectories need them
    rays = RectSet.from_rects(scene.rects)
    times = np.linspace(0.0, duration, o.control_points)
    lo = np.r_[np.maximum(space.lo[:2] + o.margin_m, flight.lo[:2]), z_range[0]]
    hi = np.r_[np.minimum(space.hi[:2] - o.margin_m, flight.hi[:2]), z_range[1]]
    if np.any(hi[:2] <= lo[:2]):
        raise ScenarioError(f"scenario {scene.name!r}: field 'trajectory.margin_m' leaves no "
                            "room in the camera space (and its flight space)")
    check_t = np.linspace(0.0, duration, max(50, int(duration * 50)))
    # Consecutive control points lie at most this far apart, so the spline between them can
    # keep below max_speed_mps (draws that still exceed it are rejected below).
    step = 0.7 * o.max_speed_mps * (times[1] - times[0])
    nc = o.gaze_candidates
    for _ in range(o.max_tries):
        pts: list[F64] = []
        for _ in range(o.control_points * 100):
            if pts:  # uniform in the ball of radius ``step`` around the previous point
                p = rng.uniform(np.maximum(lo, pts[-1] - step), np.minimum(hi, pts[-1] + step))
                if np.linalg.norm(p - pts[-1]) > step:
                    continue
            else:
                p = rng.uniform(lo, hi)
            if _clear(p[None], space, z_range, obstacles, o.margin_m, flight):
                pts.append(p)
                if len(pts) == o.control_points:
                    break
        if len(pts) < o.control_points:
            break
        pts = np.array(pts)
        motion = _spline(times, pts)
        p, v, _ = motion(check_t)
        if not _clear(p, space, z_range, obstacles, o.margin_m, flight):
            continue
        if np.linalg.norm(v, axis=1).max() > o.max_speed_mps:
            continue
        # Per control point, ``gaze_candidates`` points on relay walls facing it
        # (area-weighted); it looks at the first one in sight (one batched occlusion test).
        cand, cand_n, ok = [], [], True
        for q in pts:
            facing = [k for k, r in enumerate(relays)
                      if r.normal @ (q - r.centre) > 0.3 and np.linalg.norm(q - r.centre) > 1.0]
            if not facing:
                ok = False
                break
            w = areas[facing] * weight[facing]
            for k in rng.choice(len(facing), size=nc, p=w / w.sum()):
                r = relays[facing[int(k)]]
                cand.append(r.points(rng.uniform(0.1, 0.9) * r.size[0],
                                     rng.uniform(0.1, 0.9) * r.size[1]))
                cand_n.append(r.normal)
        if not ok:
            continue
        cand = np.array(cand).reshape(len(pts), nc, 3)
        blocked = rays.occluded(np.repeat(pts, nc, axis=0),
                                (cand + 1e-3 * np.array(cand_n).reshape(cand.shape))
                                .reshape(-1, 3)).reshape(len(pts), nc)
        angles = []
        for q, c, b in zip(pts, cand, blocked):
            target = c[int(np.argmin(b))]  # the first in sight (or the first, if none is)
            yaw, pitch = _look_angles(q, target, math.radians(o.max_pitch_deg))
            if angles:  # unwrap: turn the short way from the previous heading
                prev = angles[-1][0]
                yaw = prev + (yaw - prev + math.pi) % (2 * math.pi) - math.pi
            roll = rng.uniform(-1, 1) * math.radians(o.max_roll_deg)
            angles.append((yaw, pitch, roll))
        att = _spline(times, np.array(angles))
        _, rates, _ = att(check_t)
        if np.abs(rates[:, 0]).max() > math.radians(o.max_yaw_rate_dps):
            continue
        attitude = _with_fast_yaw(lambda t, f=att: f(t)[:2], o, duration, rng)
        return AnalyticTrajectory(motion, attitude, duration, "random")
    raise ScenarioError(
        f"scenario {scene.name!r}: field 'trajectory': no clear trajectory found in "
        f"{o.max_tries} tries (raise trajectory.max_speed_mps or lower trajectory.margin_m)")


def _with_fast_yaw(base: AttitudeFn, o: TrajectoryOptions, duration: float,
                   rng: np.random.Generator) -> AttitudeFn:
    """Add ``fast_yaw_segments`` full turns at random, non-overlapping times."""
    seg = 2 * math.pi / math.radians(o.fast_yaw_rate_dps)
    starts: list[tuple[float, float]] = []
    for _ in range(o.fast_yaw_segments * 100):
        if len(starts) == o.fast_yaw_segments:
            break
        t0 = rng.uniform(0.5, max(0.5, duration - seg - 0.5))
        if all(abs(t0 - s) > seg + 0.5 for s, _ in starts) and t0 + seg <= duration:
            starts.append((t0, float(rng.choice([-1.0, 1.0]))))

    def f(t: F64) -> tuple[F64, F64]:
        ang, rates = base(t)
        ang, rates = ang.copy(), rates.copy()
        for t0, sign in starts:
            s, ds = _smootherstep((t - t0) / seg)
            ang[:, 0] += sign * 2 * math.pi * s
            rates[:, 0] += sign * 2 * math.pi * ds / seg
        return ang, rates

    return f


def _fixed_attitude(yaw: float) -> AttitudeFn:
    def f(t: F64) -> tuple[F64, F64]:
        ang = np.zeros((t.shape[0], 3))
        ang[:, 0] = yaw
        return ang, np.zeros_like(ang)
    return f


def _origin(scene: Scene, o: TrajectoryOptions) -> F64:
    """The fixed patterns' place: as given, or the camera space's centre at 1.5 m, moved into
    the flight space (clipped to it, 0.6 m inside where it is that large: room for a sweep)."""
    c, f = scene.camera_space, flight_box(scene)
    if o.origin is not None:
        return np.array(o.origin, float)
    z = float(np.clip(c.lo[2] + 1.5, *_z_range(scene, o)))
    inset = np.minimum(0.6, f.size / 2)
    inset[2] = 0.0
    return np.clip(np.array([c.centre[0], c.centre[1], z]), f.lo + inset, f.hi - inset)


def make_trajectory(scene: Scene, options: TrajectoryOptions, duration: float,
                    rng: np.random.Generator) -> AnalyticTrajectory:
    """The scenario's camera trajectory over [0, duration] s."""
    o = options
    if o.pattern == "random":
        return _random(scene, o, duration, rng)
    origin = _origin(scene, o)
    yaw0 = facing_yaw(scene) if o.yaw_deg is None else math.radians(o.yaw_deg)
    obstacles = _camera_obstacles(scene)
    zr = (scene.camera_space.lo[2], scene.camera_space.hi[2])

    if o.pattern in ("static", "yaw_spin"):
        def motion(t: F64) -> tuple[F64, F64, F64]:
            z = np.zeros((t.shape[0], 3))
            return np.repeat(origin[None], t.shape[0], 0), z, z.copy()
        extent = origin[None]
        if o.pattern == "static":
            attitude = _fixed_attitude(yaw0)
        else:
            prof = RampProfile.for_duration(math.radians(o.spin_rate_dps), o.spin_ramp_s, 0.0,
                                            duration)

            def attitude(t: F64) -> tuple[F64, F64]:
                s, ds, _ = prof.evaluate(t)
                ang, rates = np.zeros((t.shape[0], 3)), np.zeros((t.shape[0], 3))
                ang[:, 0], rates[:, 0] = yaw0 + s, ds
                return ang, rates
    else:
        axis = 0 if o.pattern == "sweep_x" else 1
        A = o.sweep_m
        omega = math.pi * o.sweep_speed_mps / A  # one stroke of A metres per pi / omega s
        unit = np.zeros(3)
        unit[axis] = 1.0

        def motion(t: F64) -> tuple[F64, F64, F64]:
            c, s = np.cos(omega * t)[:, None], np.sin(omega * t)[:, None]
            p = origin - unit * (A / 2) * c  # centred on the origin, starting at its - end
            return p, unit * (A / 2) * omega * s, unit * (A / 2) * omega**2 * c
        extent = np.stack([origin - unit * A / 2, origin + unit * A / 2])
        attitude = _fixed_attitude(yaw0)
    if not _clear(extent, scene.camera_space, zr, obstacles, 0.2, flight_box(scene)):
        raise ScenarioError(f"scenario {scene.name!r}: field 'trajectory.origin': the "
                            f"{o.pattern} pattern at {origin.round(2).tolist()} leaves the "
                            "flight space or hits an obstacle")
    return AnalyticTrajectory(motion, attitude, duration, o.pattern)
