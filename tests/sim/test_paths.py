"""The hidden person's walking path: inside the hidden space, clear of furniture, at the
configured speed, with V the exact derivative of X."""

import dataclasses

import numpy as np
import pytest

from sim.errors import ScenarioError
from sim.paths import (
    Curve,
    PathOptions,
    RampProfile,
    WalkPath,
    WalkProfile,
    clearance_ok,
    hidden_floor,
    hidden_obstacles,
    make_path,
    seen_through_openings,
    standing_path,
)
from sim.person import Person
from sim.raycast import RectSet
from sim.scenario import load_scenario, shipped_scenarios
from sim.scene import Box
from sim.world import STREAM_PATH, STREAM_PERSON, build_scene, rng_for
from tests.sim.test_world import _scene  # scenes built once per test run


@pytest.fixture(scope="module")
def scene():
    return build_scene(load_scenario("default").model_copy(update={}), seed=3)


def _path(scene, seed=0, **kw):
    return make_path(scene, PathOptions(**kw), rng_for(seed, STREAM_PATH))


@pytest.mark.parametrize("seed", range(4))
def test_path_stays_in_the_hidden_space_with_margin_and_avoids_obstacles(scene, seed):
    p = _path(scene, seed)
    t = np.linspace(0, p.end_s + 1, 4000)
    X = p.position(t)
    assert np.all(scene.hidden_space.contains(X, margin=0.4 - 1e-9))
    obstacles = hidden_obstacles(scene)
    assert obstacles  # the default scene furnishes the hidden room
    for b in obstacles:
        inside = np.all((X > b.lo[:2] - 0.4 + 1e-9) & (X < b.hi[:2] + 0.4 - 1e-9), axis=1)
        assert not inside.any()
    assert clearance_ok(X, scene.hidden_space, obstacles, 0.4 - 1e-9)


def test_walking_speed_matches_the_drawn_speed_away_from_the_ends_and_tight_turns(scene):
    p = _path(scene, 1, speed_mps=(1.1, 1.1), ramp_s=1.0)
    assert p.speed == pytest.approx(1.1)
    t = np.linspace(0.0, p.end_s, 20001)
    speed = np.linalg.norm(p.velocity(t), axis=1)
    assert speed.max() <= 1.1 + 1e-9
    # Where the curve allows the cruising speed (radius of curvature R with v^2 / R within
    # the lateral limit and v / R within the turn-rate limit, over +-0.5 m of arc), the person
    # walks at exactly the drawn speed.
    o = PathOptions()
    s = p.distance(t)
    u = p.curve.param(s)
    d1, d2 = p.curve.tangent(u), p.curve.second(u)
    kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
    gentle = kappa <= min(o.max_lateral_accel_mps2 / 1.1**2, np.radians(o.max_turn_rate_dps) / 1.1)
    grid = np.linspace(0, p.length, 4001)
    k_grid = np.interp(grid, s, gentle.astype(float))
    window = np.convolve(k_grid == 1.0, np.ones(201), "same") == 201  # +-0.5 m all gentle
    free = np.interp(s, grid, window.astype(float)) == 1.0
    away = (t > 1.0 + 1.1 / o.max_accel_mps2 + 0.5) & (t < p.end_s - 2.5)
    assert (free & away).sum() > 1000
    np.testing.assert_allclose(speed[free & away], 1.1, rtol=1e-9)
    # At rest at both ends, and the distance walked is the curve's length.
    np.testing.assert_allclose(p.velocity(np.array([0.0, p.end_s, p.end_s + 5])), 0.0,
                               atol=1e-12)
    assert p.distance(p.end_s) == pytest.approx(p.length)


def test_a_straight_walk_cruises_at_the_speed_between_smooth_ramps():
    curve = Curve(np.array([[0.0, 0.0], [8.0, 0.0]]), "spline")
    o = PathOptions(ramp_s=1.0, max_accel_mps2=5.0)
    walk = WalkPath(curve, WalkProfile(curve, 1.3, o))
    t = np.linspace(0, walk.end_s, 4001)
    v = walk.velocity(t)
    cruise = (t > 1.0 + 1e-3) & (t < walk.end_s - 1.0 - 1e-3)
    np.testing.assert_allclose(v[cruise], [[1.3, 0.0]] * cruise.sum(), atol=1e-9)
    # Smooth start: the acceleration rises from zero (smoothstep), never above 1.5 v / ramp.
    a = np.gradient(v[:, 0], t)
    assert abs(a[1]) < 0.2 and a.max() < 1.5 * 1.3 + 0.1
    assert walk.end_s == pytest.approx(8.0 / 1.3 + 1.0, rel=2e-3)


def test_velocity_is_the_derivative_of_position(scene):
    p = _path(scene, 2)
    t = np.linspace(0.05, p.end_s - 0.05, 500)
    # Small h: the speed profile is C1 (its acceleration steps at 1 cm cells), so a central
    # difference straddling a step errs by ~h * step / 4.
    h = 1e-6
    fd = (p.position(t + h) - p.position(t - h)) / (2 * h)
    np.testing.assert_allclose(p.velocity(t), fd, atol=1e-6)
    # The distance walked is the length of the traced curve.
    tt = np.linspace(0, p.end_s, 20001)
    traced = np.linalg.norm(np.diff(p.position(tt), axis=0), axis=1).sum()
    assert traced == pytest.approx(p.length, rel=1e-4)


def test_path_is_smooth_acceleration_stays_bounded(scene):
    p = _path(scene, 0)
    t = np.linspace(0.0, p.end_s, 20001)
    V = p.velocity(t)
    A = np.diff(V, axis=0) / np.diff(t)[:, None]
    # Speed changes within max_accel, turns within the lateral limit: |A| stays bounded.
    o = PathOptions()
    assert np.abs(A).max() < 1.05 * np.hypot(o.max_accel_mps2, o.max_lateral_accel_mps2) + 0.1
    heading = np.unwrap(p.heading(t))
    rate = np.abs(np.diff(heading) / np.diff(t))
    moving = p.speed_at(t[:-1]) > 0.05
    assert rate[moving].max() < np.radians(o.max_turn_rate_dps) * 1.05


def test_ramp_profile_integrates_its_speed_to_its_distance():
    prof = RampProfile(10.0, 1.2, 1.5, start_s=2.0)
    t = np.linspace(0, prof.end + 1, 200001)
    s, v, a = prof.evaluate(t)
    assert s[0] == 0 and s[-1] == pytest.approx(10.0)
    np.testing.assert_allclose(np.cumsum(v[:-1] * np.diff(t))[-1], 10.0, rtol=1e-4)
    np.testing.assert_allclose(np.gradient(v, t)[1:-1], a[1:-1], atol=2e-3)
    assert v.max() == pytest.approx(1.2)
    short = RampProfile(0.5, 1.2, 1.0)  # too short to reach the speed: goes slower
    assert short.speed == pytest.approx(0.5) and short.evaluate(short.end)[0] == \
        pytest.approx(0.5)


def test_bezier_curve_is_supported_and_stays_inside(scene):
    p = _path(scene, 0, curve="bezier")
    X = p.position(np.linspace(0, p.end_s, 1000))
    assert np.all(scene.hidden_space.contains(X, margin=0.4 - 1e-9))
    assert p.length > 1.0


def test_doorway_clearance_keeps_the_walk_away_from_the_passage(scene):
    p = _path(scene, 0, doorway_clearance_m=1.5)
    X = p.position(np.linspace(0, p.end_s, 3000))
    door = scene.openings[0]
    nearest = np.clip(X, door.lo[:2], door.hi[:2])
    assert np.linalg.norm(X - nearest, axis=1).min() >= 1.5 - 1e-6


def test_min_walk_draws_more_control_points_to_keep_walking(scene):
    p = _path(scene, 0, min_walk_s=60.0)
    assert p.end_s >= 60.0 and len(p.curve.control) > 10
    t = np.linspace(0, p.end_s, 6000)
    assert np.all(scene.hidden_space.contains(p.position(t), margin=0.4 - 1e-9))
    assert np.mean(p.speed_at(t) > 0.3) > 0.7  # walking, not turning on the spot, mostly


def test_same_seed_same_walk(scene):
    a, b = _path(scene, 5), _path(scene, 5)
    t = np.linspace(0, 10, 50)
    assert a.position(t).tobytes() == b.position(t).tobytes()
    assert not np.allclose(a.position(t), _path(scene, 6).position(t))


def test_impossible_margin_is_a_scenario_error_naming_the_field(scene):
    with pytest.raises(ScenarioError, match="path.margin_m"):
        _path(scene, 0, margin_m=3.0)
    # Furniture filling the hidden room but for a strip narrower than the body.
    h = scene.hidden_space
    bed = Box([h.lo[0], h.lo[1] + 0.9, 0.0], [h.hi[0], h.hi[1], 0.5])
    blocked = dataclasses.replace(scene, obstacles=[bed])
    with pytest.raises(ScenarioError, match="field 'path'"):
        _path(blocked, 0, max_tries=5)


def test_person_walks_at_a_nearly_constant_speed(scene):
    # Control points drawn with a minimum turn radius: the walk seldom slows for a turn.
    # (Round 1's independent points averaged ~78 % of the drawn speed on this room.)
    fractions = []
    for seed in range(4):
        p = _path(scene, seed, min_walk_s=30.0)
        fractions.append(p.length / p.end_s / p.speed)
    assert np.mean(fractions) > 0.85 and min(fractions) > 0.8, fractions


# --- the person stays hidden from the flight space ------------------------------------------

def _body_points(pose, ring=8, along=4):
    """Points on the surface of every capsule of a PersonPose (rings along it, both tips)."""
    out = []
    ang = np.linspace(0, 2 * np.pi, ring, endpoint=False)
    for c in pose.parts:
        a, b, r = np.asarray(c.a), np.asarray(c.b), c.radius
        ax = b - a
        ax = ax / np.linalg.norm(ax) if np.linalg.norm(ax) > 1e-9 else np.array([0, 0, 1.0])
        e1 = np.cross(ax, [1.0, 0, 0] if abs(ax[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(ax, e1)
        ring_pts = r * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
        out += [a + s * (b - a) + ring_pts for s in np.linspace(0, 1, along)]
        out.append(np.array([a - r * ax, b + r * ax]))
    return np.concatenate(out)


def _flight_points(scene, n=(5, 5, 3)):
    f = scene.flight_space
    axes = [np.linspace(f.lo[k], f.hi[k], n[k]) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _rays_reaching(rs, cams, pts):
    s, e = np.repeat(cams, len(pts), axis=0), np.tile(pts, (len(cams), 1))
    return int((~rs.occluded(s, e)).sum())


@pytest.mark.parametrize("name", [p.stem for p in shipped_scenarios()])
def test_no_sight_line_from_the_flight_space_reaches_the_walking_person(name):
    sc = load_scenario(name)
    s = _scene(name)
    rs = RectSet.from_rects(s.rects)
    cams = _flight_points(s)
    p = make_path(s, sc.path, rng_for(1, STREAM_PATH))
    person = Person(p, sc.person, rng_for(1, STREAM_PERSON))
    mask = hidden_floor(s, sc.path.hidden_margin_m)
    # The instants when the walk comes nearest to the floor the flight space sees.
    t = np.linspace(0, p.end_s, 2000)
    seen_pts = mask.lo + (np.argwhere(mask.seen) + 0.5) * mask.step
    X = p.position(t)
    gap = np.array([np.min(np.linalg.norm(seen_pts - x, axis=1)) for x in X[::10]])
    assert gap.min() >= sc.path.hidden_margin_m
    closest = t[::10][np.argsort(gap)[:12]]
    for tk in np.r_[closest, np.linspace(0, p.end_s, 12)]:
        assert _rays_reaching(rs, cams, _body_points(person.pose(tk))) == 0, tk
    # The same check sees a person who stands where the flight space looks.
    i, j = np.argwhere(mask.seen)[len(np.argwhere(mask.seen)) // 2]
    where = mask.lo + (np.array([i, j]) + 0.5) * mask.step
    visible = Person(standing_path(where, 0.0), sc.person, rng_for(1, STREAM_PERSON))
    assert _rays_reaching(rs, cams, _body_points(visible.pose(1.0))) > 0


def test_seen_floor_contains_every_floor_point_a_sight_line_reaches(scene):
    # Exact in plan view, so it holds all that ray casting through the opening finds (at the
    # height of a body), and it is not vacuous: most of it is seen at 1 m too.
    rs = RectSet.from_rects(scene.rects)
    cams = _flight_points(scene, (6, 6, 2))
    h = scene.hidden_space
    rng = np.random.default_rng(0)
    xy = rng.uniform(h.lo[:2] + 0.05, h.hi[:2] - 0.05, (400, 2))
    pts = np.c_[xy, np.full(len(xy), 1.0)]
    s, e = np.repeat(pts, len(cams), axis=0), np.tile(cams, (len(pts), 1))
    reached = (~rs.occluded(s, e)).reshape(len(pts), len(cams)).any(axis=1)
    analytic = seen_through_openings(scene, xy, scene.flight_space)
    assert reached.sum() > 20
    assert np.all(analytic[reached])
    assert reached.sum() >= 0.5 * analytic.sum()


@pytest.mark.parametrize("path", shipped_scenarios(), ids=lambda p: p.stem)
def test_every_shipped_scenario_hides_most_of_its_room(path):
    sc = load_scenario(path)
    s = _scene(path)
    mask = hidden_floor(s, sc.path.hidden_margin_m)
    assert mask is not None and mask.seen_fraction > 0.05  # the opening shows the room...
    assert mask.allowed_area > 0.4 * float(np.prod(s.hidden_space.size[:2]))  # ...not all


def test_a_flight_space_that_sees_the_whole_room_is_a_scenario_error(scene):
    # Right in front of a wide opening, the flight space sees all of the room.
    o = scene.openings[0]
    wide = Box([o.lo[0] - 1.0, o.lo[1] - 1.0, 0.5], [o.hi[0], o.lo[1] - 0.2, 2.0])
    whole = dataclasses.replace(scene, openings=[Box([-1.0, 6.0, 0.0], [6.0, 6.15, 2.1])],
                                flight_space=wide)
    with pytest.raises(ScenarioError, match="path.hidden_margin_m"):
        _path(whole, 0)
    assert _path(whole, 0, hidden=False).length > 1.0  # unless hiding is off
