"""Fusion: frame lifting, the plane combinations and the Kalman tracker obey their maths."""

import numpy as np
import pytest

from perception.errors import InputError
from perception.fusion import FusionOptions, PersonFuser, combine
from perception.fusion.world import reflect_across_plane, to_world
from perception.geometry import se3
from perception.types import PlaneEstimate


def wall_frame(origin_xy, yaw):
    """A vertical wall frame: u horizontal at angle ``yaw``, v up, n = u x v."""
    u = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    v = np.array([0.0, 0.0, 1.0])
    return se3(np.column_stack([u, v, np.cross(u, v)]), [*origin_xy, 0.0])


def est(pid, T, pos, vel=(0.0, 0.0), sp=0.1, sv=0.1, area=1000, t=0.0):
    return PlaneEstimate(pid, t, np.asarray(pos, float), np.asarray(vel, float),
                         np.full(2, np.log(sp**2)), np.full(2, np.log(sv**2)), T, area)


def test_to_world_places_person_in_front_of_wall():
    # Wall along +x at y = 0; n = u x v = (1,0,0) x (0,0,1) = (0,-1,0).
    T = wall_frame((2.0, 0.0), 0.0)
    w = to_world(est(1, T, (1.5, 3.0), (0.2, -0.1), sp=0.2))
    np.testing.assert_allclose(w.position, [3.5, -3.0])
    np.testing.assert_allclose(w.velocity, [0.2, 0.1])
    np.testing.assert_allclose(w.position_cov, np.eye(2) * 0.04)


def test_to_world_rotates_anisotropic_covariance():
    T = wall_frame((0.0, 0.0), np.pi / 2)  # u = +y, n = +x
    e = PlaneEstimate(1, 0.0, np.zeros(2), np.zeros(2), np.log([0.01, 1.0]), np.zeros(2), T)
    cov = to_world(e).position_cov
    # Along the wall (u = world y) small, away from it (n = world x) large.
    np.testing.assert_allclose(np.diag(cov), [1.0, 0.01], atol=1e-12)


def test_bad_estimates_are_named():
    T = wall_frame((0, 0), 0)
    with pytest.raises(InputError, match="plane 4: position"):
        to_world(est(4, T, (np.nan, 0.0)))
    with pytest.raises(InputError, match="plane 5: world_from_plane"):
        to_world(est(5, np.eye(3), (0.0, 0.0)))


def test_reflection_is_an_involution_fixing_the_plane():
    T = wall_frame((1.0, 2.0), 0.3)
    p = np.array([4.0, -1.0])
    np.testing.assert_allclose(reflect_across_plane(reflect_across_plane(p, T), T), p)
    on_plane = T[:2, 3] + 2.0 * T[:2, 0]
    np.testing.assert_allclose(reflect_across_plane(on_plane, T), on_plane)


def test_weighted_mean_follows_inverse_variance():
    T = wall_frame((0, 0), 0)
    a = to_world(est(1, T, (0.0, 1.0), sp=0.1))
    b = to_world(est(2, T, (1.0, 1.0), sp=0.2))
    c = combine.weighted([a, b])
    # Weights 1/0.01 and 1/0.04: the mean lies 1/5 of the way from a to b.
    np.testing.assert_allclose(c.position[0], 0.2, atol=1e-12)
    np.testing.assert_allclose(c.position_cov, np.eye(2) * 0.008, atol=1e-12)


def test_weighted_rejects_an_outlier_plane():
    T = wall_frame((0, 0), 0)
    good = [to_world(est(i, T, (1.0 + 0.05 * i, 2.0))) for i in range(4)]
    bad = to_world(est(9, T, (4.0, -1.0)))
    c = combine.weighted([*good, bad])
    assert 9 not in c.planes_used and len(c.planes_used) == 4
    assert np.linalg.norm(c.position - [1.075, -2.0]) < 0.05


def test_paper_mode_resolves_a_mirrored_plane():
    ref_T = wall_frame((0, 0), 0)           # wall on y = 0
    side_T = wall_frame((5.0, -5.0), np.pi / 2)  # wall on x = 5, n = +x
    truth = np.array([2.0, -3.0])
    ref = to_world(est(1, ref_T, (2.0, 3.0), area=3000))
    # The side plane reports the person's mirror image across x = 5: (8, -3).
    mirror_uv = np.linalg.solve(side_T[:2][:, [0, 2]], np.array([8.0, -3.0]) - side_T[:2, 3])
    side = to_world(est(2, side_T, mirror_uv, area=2000))
    c = combine.paper([ref, side], {1: ref_T, 2: side_T})
    np.testing.assert_allclose(c.position, truth, atol=1e-9)
    assert combine.mean_of_largest([ref, side], 3).position[0] == pytest.approx(5.0)


def test_largest_uses_one_plane():
    T = wall_frame((0, 0), 0)
    c = combine.mean_of_largest([to_world(est(1, T, (1, 1), area=10)),
                                 to_world(est(2, T, (3, 1), area=99))], 1)
    assert c.planes_used == (2,)


def test_tracker_beats_measurement_noise_on_constant_velocity():
    rng = np.random.default_rng(0)
    T = wall_frame((0, 0), 0)
    fuser = PersonFuser(FusionOptions(accel_std=0.05))
    sigma, errors, raw = 0.2, [], []
    for k in range(200):
        t = 0.5 * k
        truth = np.array([0.5 + 0.02 * t, 1.0 + 0.01 * t])
        z = truth + rng.normal(0, sigma, 2)
        # A wall at y=0 facing -y: world (x, y) = (u, -n).
        e = est(1, T, (z[0], -z[1]), (0.02, -0.01), sp=sigma, sv=0.05, t=t)
        out = fuser.update(t, [e])
        if k >= 50:
            errors.append(np.linalg.norm(out.position - truth))
            raw.append(np.linalg.norm(z - truth))
    assert np.sqrt(np.mean(np.square(errors))) < 0.5 * np.sqrt(np.mean(np.square(raw)))


def test_tracker_predicts_through_a_gap_and_refuses_time_travel():
    T = wall_frame((0, 0), 0)
    fuser = PersonFuser()
    assert fuser.update(0.0, []) is None
    fuser.update(0.0, [est(1, T, (0.0, -1.0), (1.0, 0.0), sp=0.01, sv=0.01)])
    pred = fuser.update(1.0, [])
    np.testing.assert_allclose(pred.position, [1.0, 1.0], atol=1e-3)
    assert pred.planes_used == ()
    with pytest.raises(InputError, match="older"):
        fuser.update(-1.0, [est(1, T, (0.0, 1.0))])


def test_no_velocity_mode_ignores_the_velocity_stream():
    T = wall_frame((0, 0), 0)
    fuser = PersonFuser(FusionOptions(use_velocity=False, track=False))
    out = fuser.update(0.0, [est(1, T, (0.0, -1.0), (5.0, 5.0))])
    np.testing.assert_allclose(out.velocity, 0.0)
