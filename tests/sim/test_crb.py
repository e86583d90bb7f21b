"""The forward-model Fisher information (sim/crb.py) against the physics it claims.

One small occluded scene (coarse transport, 128 x 128 colour camera) keeps this file fast.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.geometry import look_at
from sim import crb
from sim.render import RadianceAtlas, compose_radiance
from sim.rig import SimRig
from sim.scenario import Scenario

#: A small hall and hidden room joined by a doorway, coarse light transport: fast to build.
SMALL = {
    "name": "small", "seed": 3, "duration": 30.0,
    "world": {
        "camera_space": {"lo": [-1.5, -1.5, 0.0], "hi": [4.5, 3.5, 3.0]},
        "hidden_space": {"lo": [-0.5, 3.65, 0.0], "hi": [3.5, 7.65, 2.8]},
        "opening": {"lo": 1.0, "hi": 2.0, "height": 2.1},
        "keep_clear": [{"lo": [-1.0, -1.0, 0.0], "hi": [4.0, 3.0, 3.0]}],
        "lights": {"camera_grid": [2, 1], "hidden_grid": [1, 1]},
        "partitions": {"count": [0, 0]},
        "furniture": {"camera_count": [0, 0], "hidden_count": [0, 1]},
    },
    "path": {"min_walk_s": 30.0},
    "transport": {"patch_size": 1.0, "relay_texel": 0.1, "relay_sample": 0.3,
                  "relay_indirect": 0.5, "other_texel": 0.5, "perturbation_patch_size": 1.5,
                  "map_size": 8},
    "camera": {"color": {"width": 128, "height": 128},
               "stereo": {"width": 160, "height": 120}},
}
T = 6.0


@pytest.fixture(scope="module")
def rig():
    r = SimRig.from_scenario(Scenario.model_validate(SMALL))
    yield r
    r.close()


def test_shifted_person_moves_the_whole_body(rig):
    p = rig.person.pose(T)
    q = crb.shifted_person(p, (0.3, -0.2))
    assert np.allclose(q.position, p.position + [0.3, -0.2])
    for a, b in zip(p.parts, q.parts):
        assert np.allclose(b.a - a.a, [0.3, -0.2, 0.0]) and np.allclose(b.b - a.b, [0.3, -0.2, 0])
        assert b.radius == a.radius
    r = crb.person_at(p, (1.0, 5.0))
    assert np.allclose(r.position, [1.0, 5.0])


def test_fisher_is_symmetric_positive_definite_and_bounds_are_consistent(rig):
    f = crb.frame_fisher(rig, T)
    assert np.allclose(f.fim, f.fim.T)
    assert np.all(np.linalg.eigvalsh(f.fim) > 0)
    assert f.pixels > 0
    assert f.crb_m == pytest.approx(math.sqrt(np.trace(np.linalg.inv(f.fim))), rel=1e-9)
    trial = crb.trial_fisher(rig, [T, T + 0.5])
    # frame-wise bound over a trial is the RMS of the frames' bounds; pooling information
    # (a person standing still) can only tighten it
    assert trial.crb_m == pytest.approx(math.sqrt(np.mean([g.crb_m ** 2 for g in trial.frames])))
    assert trial.static_crb_m < min(g.crb_m for g in trial.frames)
    # the exposure is metered once, on the trial's first frame
    assert trial.frames[1].exposure_s == trial.frames[0].exposure_s


def test_quantisation_adds_noise(rig):
    with_q = crb.frame_fisher(rig, T, crb.CrbOptions(quantisation=True))
    without = crb.frame_fisher(rig, T, crb.CrbOptions(quantisation=False))
    assert with_q.crb_m > without.crb_m


def test_shot_noise_limited_information_grows_with_exposure(rig):
    # var = mean electrons when shot noise dominates: F scales as the exposure time
    o = crb.CrbOptions(quantisation=False)
    base = crb.frame_fisher(rig, T, o)
    double = crb.frame_fisher(rig, T, o, exposure_s=2 * base.exposure_s)
    assert np.trace(double.fim) / np.trace(base.fim) == pytest.approx(2.0, rel=0.05)


def test_coarse_evaluation_agrees_with_full_resolution(rig):
    for t in (2.0, T):
        full = crb.frame_fisher(rig, t)
        coarse = crb.frame_fisher(rig, t, sample_camera=rig.color_camera.scaled(32, 32),
                                  exposure_s=full.exposure_s)
        assert np.trace(coarse.fim) / np.trace(full.fim) == pytest.approx(1.0, abs=0.15)
        assert coarse.crb_m / full.crb_m == pytest.approx(1.0, abs=0.15)


def test_a_view_without_relay_walls_carries_no_information(rig):
    person = rig.person.pose(T)
    jac = crb.texture_jacobian(rig.transport, person)
    up = look_at([1.5, 1.0, 1.0], [1.5, 1.01, 3.0], up=(0.0, 1.0, 0.0))  # at the ceiling
    f = crb.view_fisher(rig.scene, rig.transport, rig.renderer, rig.color_sensor, up, jac,
                        detail=rig.detail)
    assert f.pixels == 0 and np.all(f.fim == 0) and math.isinf(f.crb_m)


def test_linearised_estimator_is_unbiased_and_attains_the_bound(rig):
    """Monte Carlo: frames rendered with the person really moved, Gaussian shot and read
    noise at the sensor's levels; the efficient (linearised weighted least-squares) estimator
    built from the Jacobian finds the shift without bias, with covariance F^-1."""
    o = crb.CrbOptions(quantisation=False)
    sensor, cam, scene, tr = rig.color_sensor, rig.color_camera, rig.scene, rig.transport
    person = rig.person.pose(T)
    pose = rig.camera_poses(T)["color"]
    vis = rig.renderer.visibility(cam, pose, None)
    mask = crb.relay_mask(scene, vis)
    jac = crb.texture_jacobian(tr, person, o.step_m)
    f = crb.view_fisher(scene, tr, rig.renderer, sensor, pose, jac, detail=rig.detail,
                        options=o)
    k = sensor.electrons_per_radiance_s * np.float32(f.exposure_s)
    fall = crb.falloff(cam, sensor.options.vignetting_exponent)

    def electrons(textures):
        rad = compose_radiance(vis, RadianceAtlas(scene.rects, textures, rig.detail),
                               np.zeros(3), scene.ambient)
        return (rad * fall * k)[mask].astype(np.float64).reshape(-1)

    def deriv(axis):
        rad = compose_radiance(vis, RadianceAtlas(scene.rects, jac.textures(tr, axis),
                                                  rig.detail), np.zeros(3), np.zeros(3))
        return (rad * fall * k)[mask].astype(np.float64).reshape(-1)

    mu0 = electrons(tr.radiance(person))
    delta = np.array([0.10, -0.05])
    mu1 = electrons(tr.radiance(crb.shifted_person(person, delta)))
    J = np.stack([deriv(0), deriv(1)], axis=1)
    var = crb.noise_variance(sensor, mu0, quantisation=False)
    rng = np.random.default_rng(7)
    n = 300
    est = np.empty((n, 2))
    F = J.T @ (J / var[:, None])
    for i in range(n):
        z = mu1 + np.sqrt(var) * rng.standard_normal(mu1.shape)
        est[i] = np.linalg.solve(F, J.T @ ((z - mu0) / var))
    cov_bound = np.linalg.inv(f.fim)
    # the same information as view_fisher's (which takes the noise at the empty room's level)
    assert np.allclose(F, f.fim, rtol=0.02)
    sigma_mean = np.sqrt(np.diag(cov_bound) / n)
    assert np.all(np.abs(est.mean(0) - delta) < 4 * sigma_mean + 0.15 * np.abs(delta))
    assert np.trace(np.cov(est.T)) / np.trace(cov_bound) == pytest.approx(1.0, abs=0.2)


def test_the_velocity_bound_of_a_frame_pair_is_the_two_position_bounds_over_the_step():
    rng = np.random.default_rng(3)
    A, B = rng.normal(size=(2, 2, 2))
    F_now, F_prev = A @ A.T + np.eye(2), B @ B.T + 0.5 * np.eye(2)
    dt = 0.5
    expected = (np.trace(np.linalg.inv(F_now)) + np.trace(np.linalg.inv(F_prev))) / dt ** 2
    assert crb.velocity_bound_sq(F_now, F_prev, dt) == pytest.approx(expected, rel=1e-9)
    # Monte Carlo: position estimates with covariances F^-1 of X and X - V dt; their difference
    # over dt is the efficient velocity estimator, whose error covariance has that trace
    X, V = np.array([1.0, 2.0]), np.array([0.8, -0.3])
    n = 20000
    z_now = X + rng.multivariate_normal(np.zeros(2), np.linalg.inv(F_now), n)
    z_prev = X - V * dt + rng.multivariate_normal(np.zeros(2), np.linalg.inv(F_prev), n)
    err = (z_now - z_prev) / dt - V
    assert np.mean(np.sum(err ** 2, axis=1)) == pytest.approx(expected, rel=0.03)


def test_the_bayesian_velocity_bound_lies_between_the_data_and_the_prior():
    F = np.diag([2.0, 0.5])
    J_x, J_v = np.eye(2) / 1.2 ** 2, np.eye(2) / 0.8 ** 2
    prior_only = float(np.trace(np.linalg.inv(J_v)))
    b = crb.velocity_bound_sq(F, F, 0.5, J_x, J_v)
    assert b < min(prior_only, crb.velocity_bound_sq(F, F, 0.5))
    # frames with almost no information leave the prior of the velocities
    tiny = 1e-6 * np.eye(2)
    assert crb.velocity_bound_sq(tiny, tiny, 0.5, J_x, J_v) == pytest.approx(prior_only, rel=1e-4)
    # a frame that sees nothing: no unbiased velocity at all, but the prior still bounds it
    assert math.isinf(crb.velocity_bound_sq(F, np.zeros((2, 2)), 0.5))
    assert crb.velocity_bound_sq(F, np.zeros((2, 2)), 0.5, J_x, J_v) <= prior_only
    with pytest.raises(ValueError, match="dt must be positive"):
        crb.velocity_bound_sq(F, F, 0.0)


def test_a_trials_velocity_bound_is_the_rms_over_consecutive_pairs():
    frames = tuple(crb.FrameFisher(t, np.zeros(2), np.eye(2) * (k + 1), 10, 0.01)
                   for k, t in enumerate([0.0, 0.5, 1.5]))
    trial = crb.TrialFisher(frames)
    pairs = [crb.velocity_bound_sq(frames[1].fim, frames[0].fim, 0.5),
             crb.velocity_bound_sq(frames[2].fim, frames[1].fim, 1.0)]
    assert trial.velocity_crb_m_s == pytest.approx(math.sqrt(np.mean(pairs)))
    assert math.isinf(crb.TrialFisher(frames[:1]).velocity_crb_m_s)
