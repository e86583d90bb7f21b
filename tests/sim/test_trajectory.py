"""Camera trajectories and the PoseSource interface: clear of obstacles, consistent
derivatives, looking at relay walls, the paper's motion patterns."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.geometry import se3, skew
from sim.errors import ScenarioError
from sim.scenario import load_scenario
from sim.trajectory import (
    AnalyticTrajectory,
    InterpolatedPoseSource,
    PoseSource,
    StaticPose,
    TrajectoryOptions,
    facing_yaw,
    make_trajectory,
)
from sim.world import STREAM_TRAJECTORY, build_scene, rng_for


@pytest.fixture(scope="module")
def scene():
    return build_scene(load_scenario("default"))


def _traj(scene, seed=0, duration=20.0, **kw):
    return make_trajectory(scene, TrajectoryOptions(**kw), duration,
                           rng_for(seed, STREAM_TRAJECTORY))


@pytest.mark.parametrize("seed", range(3))
def test_random_trajectory_stays_clear_and_within_limits(scene, seed):
    o = TrajectoryOptions()
    tr = _traj(scene, seed)
    s = tr.states(np.linspace(0, 20, 2001))
    assert np.all(scene.camera_space.contains(s.position[:, :2], margin=o.margin_m - 1e-9))
    assert s.position[:, 2].min() >= 1.0 - 1e-9 and s.position[:, 2].max() <= 2.0 + 1e-9
    camera_obstacles = [b for b in scene.obstacles if b.hi[1] <= scene.camera_space.hi[1]]
    assert camera_obstacles
    for b in camera_obstacles:
        inside = np.all((s.position > b.lo - o.margin_m + 1e-9)
                        & (s.position < b.hi + o.margin_m - 1e-9), axis=1)
        assert not inside.any()
    assert np.linalg.norm(s.velocity, axis=1).max() <= o.max_speed_mps
    # Starts and ends at rest, so a VIO can initialise on a still IMU.
    for k in (0, -1):
        assert np.allclose(s.velocity[k], 0) and np.allclose(s.acceleration[k], 0)
        assert np.allclose(s.angular_velocity[k], 0)
    assert np.all(np.abs(np.linalg.det(s.rotation) - 1) < 1e-9)


def test_random_trajectory_stays_in_the_flight_space(scene):
    # The drone never leaves the flight space, so the hidden person stays out of its sight.
    f = scene.flight_space
    assert f is not None
    for seed in range(3):
        s = _traj(scene, seed).states(np.linspace(0, 20, 2001))
        assert np.all(f.contains(s.position, -1e-9))
    with pytest.raises(ScenarioError, match="trajectory.origin"):
        _traj(scene, pattern="static", origin=(5.5, 2.0, 1.5))  # in the hall, not the space


def test_derivatives_are_consistent_with_the_poses(scene):
    tr = _traj(scene, 1, fast_yaw_segments=1)
    t = np.linspace(0.1, 19.9, 400)
    h = 1e-5
    s, sp, sm = tr.states(t), tr.states(t + h), tr.states(t - h)
    np.testing.assert_allclose(s.velocity, (sp.position - sm.position) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(s.acceleration, (sp.velocity - sm.velocity) / (2 * h), atol=1e-5)
    # Body rates: R^T dR/dt = [w]x.
    for k in range(0, len(t), 7):
        W = s.rotation[k].T @ (sp.rotation[k] - sm.rotation[k]) / (2 * h)
        np.testing.assert_allclose(W, skew(s.angular_velocity[k]), atol=1e-5)


def _hits_relay(scene, origin, direction):
    for r in scene.relay_walls():
        denom = r.normal @ direction
        if denom >= -1e-9:
            continue
        lam = r.normal @ (r.origin - origin) / denom
        p = origin + lam * direction - r.origin
        if lam > 0 and 0 <= p @ r.u <= r.size[0] and 0 <= p @ r.v <= r.size[1]:
            return True
    return False


def test_random_trajectory_looks_at_relay_walls(scene):
    tr = _traj(scene, 2)
    times = np.linspace(0, 20, 10)  # the control points: the body looks at a relay wall
    s = tr.states(times)
    for k in range(len(times)):
        assert _hits_relay(scene, s.position[k], s.rotation[k][:, 0])
    dense = tr.states(np.linspace(0, 20, 201))
    frac = np.mean([_hits_relay(scene, p, R[:, 0]) for p, R in zip(dense.position,
                                                                     dense.rotation)])
    assert frac > 0.9


def test_random_trajectory_looks_at_relay_walls_in_sight_hidden_ones_included(scene):
    from sim.raycast import RectSet

    rs = RectSet.from_rects(scene.rects)
    hits, hidden = [], 0
    for seed in range(3):
        tr = _traj(scene, seed)
        s = tr.states(np.linspace(0, 20, 10))  # the control points
        h = rs.closest_hit(s.position, s.rotation[:, :, 0])
        hits += [scene.rects[k].relay for k in h.index]
        hidden += sum(scene.rects[k].region == "hidden" for k in h.index)
    assert np.mean(hits) > 0.8  # the first surface on the line of sight is a relay wall
    assert hidden >= 2  # ... now and then one of the hidden room's, through the opening


def test_more_gaze_candidates_look_through_the_opening_more_often(scene):
    from sim.raycast import RectSet

    rs = RectSet.from_rects(scene.rects)

    def hidden_looks(**kw):
        n = 0
        for seed in range(4):
            s = _traj(scene, seed, hidden_relay_weight=100.0, **kw).states(np.linspace(0, 20, 10))
            h = rs.closest_hit(s.position, s.rotation[:, :, 0])
            n += sum(scene.rects[k].region == "hidden" for k in h.index)
        return n

    # One candidate, nearly always a hidden wall's point, is mostly out of sight (the body
    # then looks at it through the wall between); many give one in sight more often
    # (measured: 7, 23 and 34 of the 40 control points for 1, 12 and 96 candidates).
    assert hidden_looks(gaze_candidates=96) >= hidden_looks(gaze_candidates=1) + 10


def test_yaw_spin_turns_once_per_second_in_place(scene):
    tr = _traj(scene, pattern="yaw_spin", duration=10.0)
    s = tr.states(np.linspace(0, 10, 2001))
    np.testing.assert_allclose(s.position - s.position[0], 0.0, atol=1e-12)
    mid = (s.t > 1.0) & (s.t < 9.0)
    np.testing.assert_allclose(s.angular_velocity[mid], [[0, 0, 2 * math.pi]] * mid.sum(),
                               atol=1e-9)
    yaw = tr.angles(np.array([0.0, 10.0]))[:, 0]
    assert (yaw[1] - yaw[0]) / (2 * math.pi) == pytest.approx(9.0)  # 10 s minus the ramps


@pytest.mark.parametrize("pattern, axis", [("sweep_x", 0), ("sweep_y", 1)])
def test_sweeps_go_back_and_forth_one_metre_at_one_metre_per_second(scene, pattern, axis):
    tr = _traj(scene, pattern=pattern, duration=10.0)
    s = tr.states(np.linspace(0, 10, 10001))
    other = [k for k in range(3) if k != axis]
    np.testing.assert_allclose(s.position[:, other] - s.position[0, other], 0.0, atol=1e-12)
    assert np.ptp(s.position[:, axis]) == pytest.approx(1.0, abs=1e-6)
    assert np.mean(np.abs(s.velocity[:, axis])) == pytest.approx(1.0, rel=1e-3)
    assert np.allclose(s.angular_velocity, 0)
    np.testing.assert_allclose(s.rotation[:, :, 0], [[0, 1, 0]] * len(s.t), atol=1e-12)
    assert facing_yaw(scene) == pytest.approx(math.pi / 2)  # the door wall is north


def test_fast_yaw_segments_add_full_turns(scene):
    base = _traj(scene, 4)
    fast = _traj(scene, 4, fast_yaw_segments=2)
    t = np.linspace(0, 20, 4001)  # 5 ms apart
    dyaw = np.unwrap(fast.angles(t)[:, 0] - base.angles(t)[:, 0])
    # two separate turns, each a whole +-360 deg in 1 s (360 deg/s mean), nothing between
    turning = np.abs(np.diff(dyaw)) > 1e-12
    edges = np.flatnonzero(np.diff(np.r_[0, turning.astype(int), 0]))
    runs = edges.reshape(-1, 2)
    assert len(runs) == 2
    for a, b in runs:
        assert abs(dyaw[b] - dyaw[a]) == pytest.approx(2 * math.pi, abs=1e-6)
        assert (b - a) * 0.005 == pytest.approx(1.0, abs=0.011)
    rate = np.abs(fast.states(t).angular_velocity[:, 2])
    assert rate.max() > math.radians(360)  # the peak of a smootherstep turn at 360 deg/s mean


def test_static_pose_and_protocol(scene):
    tr = _traj(scene, pattern="static")
    assert isinstance(tr, PoseSource) and isinstance(StaticPose(np.eye(4)), PoseSource)
    a, b = tr.state(0.0), tr.state(7.5)
    np.testing.assert_array_equal(a.world_from_body, b.world_from_body)
    assert np.allclose(b.velocity, 0) and np.allclose(b.angular_velocity, 0)
    np.testing.assert_allclose(a.position, [2.0, 2.0, 1.5])


def test_interpolated_source_follows_reported_poses(scene):
    truth = _traj(scene, 5)
    src = InterpolatedPoseSource()
    for t in np.arange(0, 20.0001, 0.02):  # 50 Hz telemetry with velocities
        st = truth.state(float(t))
        src.append(float(t), st.world_from_body, st.velocity)
    for t in np.linspace(0.011, 19.97, 97):
        got, want = src.state(float(t)), truth.state(float(t))
        np.testing.assert_allclose(got.position, want.position, atol=1e-5)
        np.testing.assert_allclose(got.velocity, want.velocity, atol=2e-3)
        dR = Rotation.from_matrix(got.rotation.T @ want.rotation).magnitude()
        assert dR < 1e-4
        np.testing.assert_allclose(got.angular_velocity, want.angular_velocity, atol=2e-2)
    held = src.state(25.0)
    np.testing.assert_allclose(held.world_from_body, truth.state(20.0).world_from_body)
    # between two samples: scipy's slerp and its constant body rate
    from scipy.spatial.transform import Slerp

    two = InterpolatedPoseSource()
    rots = Rotation.from_rotvec([[0.1, -0.4, 0.3], [0.5, 0.2, -1.1]])
    for tk, rk in zip((0.0, 0.5), rots, strict=True):
        two.append(tk, se3(rk.as_matrix(), [0.0, 0.0, 1.0]))
    mid = two.state(0.2)
    np.testing.assert_allclose(mid.rotation, Slerp([0.0, 0.5], rots)([0.2]).as_matrix()[0],
                               atol=1e-12)
    np.testing.assert_allclose(mid.angular_velocity, (rots[0].inv() * rots[1]).as_rotvec() / 0.5,
                               atol=1e-12)
    with pytest.raises(ValueError, match="increasing"):
        src.append(1.0, se3())


def test_same_seed_same_trajectory(scene):
    t = np.linspace(0, 20, 50)
    a, b = _traj(scene, 3).states(t), _traj(scene, 3).states(t)
    assert a.position.tobytes() == b.position.tobytes()
    assert a.rotation.tobytes() == b.rotation.tobytes()
    assert not np.allclose(a.position, _traj(scene, 4).states(t).position)
    assert isinstance(_traj(scene, 3), AnalyticTrajectory)


def test_blocked_pattern_origin_is_a_scenario_error(scene):
    with pytest.raises(ScenarioError, match="trajectory.origin"):
        _traj(scene, pattern="sweep_x", origin=(6.9, 2.0, 1.5))
