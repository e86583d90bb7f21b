"""The whole filter on synthetic stereo tracks: accurate, consistent, in the documented world
frame, from a static and from a moving start."""

import numpy as np
import pytest

from perception.metrics import trajectory_errors
from perception.vio import StereoMsckf, VioOptions
from perception.vio.initializer import yaw_of
from perception.vio.so3 import log_so3


def run(seq, options=None, initial_pose=None):
    vio = StereoMsckf(seq.rig, options, initial_pose=initial_pose)
    return vio, [vio.process_features(imu, ff) for imu, ff in zip(seq.imu, seq.frames)]


def pose_errors(est, truth):
    """World-frame rotation error (rad, 3) and position error (m, 3) per frame."""
    return np.array([np.r_[log_so3(T[:3, :3] @ e.world_from_body[:3, :3].T),
                           T[:3, 3] - e.world_from_body[:3, 3]] for e, T in zip(est, truth)])


@pytest.fixture(scope="module")
def static_run(static_seq):
    return run(static_seq, initial_pose=static_seq.truth[0])


def test_static_start_tracks_fast_drone_motion_accurately(static_seq, static_run):
    _, est = static_run
    assert est[0].status.startswith("initialised")  # 1 s still IMU before the first frame
    assert all(e.healthy for e in est)
    E = np.array([e.world_from_body for e in est])
    err = trajectory_errors(E, static_seq.truth)
    assert err.path_length_m > 6.0
    assert err.drift_percent < 0.5
    assert np.degrees(np.linalg.norm(pose_errors(est, static_seq.truth)[:, :3], axis=1)).max() < 1.0
    # Velocity is estimated too (world frame).
    v_true = np.array([static_seq.traj.state(e.t)[2] for e in est])
    v_est = np.array([e.velocity for e in est])
    assert np.sqrt(((v_est - v_true) ** 2).sum(1).mean()) < 0.05


def test_covariance_is_consistent_with_the_errors(static_seq, static_run):
    _, est = static_run
    e = pose_errors(est, static_seq.truth)[20:]  # after the first second
    cov = np.array([x.covariance for x in est])[20:]
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0])
    # 6 dof: a consistent filter averages 6; MSCKFs run somewhat optimistic (features are
    # triangulated from the same data). Far above this would mean a broken covariance.
    assert 2.0 < nees.mean() < 18.0
    # Tilt is observable (gravity): its sigma stays small; yaw and position are not: theirs
    # grow over the run.
    sig = np.sqrt(np.array([np.diag(c) for c in cov]))
    assert sig[-1, 0] < np.radians(0.5) and sig[-1, 1] < np.radians(0.5)
    assert sig[-1, 2] > sig[0, 2] and sig[-1, 3] > sig[0, 3]


def test_world_frame_origin_and_yaw_are_the_first_pose(static_seq):
    seq = static_seq
    vio = StereoMsckf(seq.rig)
    first = vio.process_features(seq.imu[0], seq.frames[0])
    assert first.healthy
    assert np.allclose(first.world_from_body[:3, 3], 0.0, atol=1e-12)
    assert abs(yaw_of(first.world_from_body[:3, :3])) < 1e-9
    # Roll/pitch are not a convention: they come from gravity and match the truth's.
    up_est = first.world_from_body[:3, :3].T @ [0, 0, 1]
    up_true = seq.truth[0][:3, :3].T @ [0, 0, 1]
    assert np.degrees(np.arccos(up_est @ up_true)) < 0.5
    # With an initial pose, its position and yaw define the frame.
    vio2 = StereoMsckf(seq.rig, initial_pose=seq.truth[0])
    e2 = vio2.process_features(seq.imu[0], seq.frames[0])
    assert np.allclose(e2.world_from_body[:3, 3], seq.truth[0][:3, 3], atol=1e-12)
    assert abs(yaw_of(e2.world_from_body[:3, :3]) - yaw_of(seq.truth[0][:3, :3])) < 1e-9


def test_moving_start_initialises_within_a_second_and_stays_accurate(moving_seq):
    _, est = run(moving_seq)
    ready = [i for i, e in enumerate(est) if e.healthy]
    assert ready and moving_seq.frames[ready[0]].t < 1.0
    assert all(not e.healthy for e in est[:ready[0]])
    assert all("initialising" in e.status for e in est[:ready[0]])
    assert est[ready[0]].status.startswith("initialised")
    assert all(e.healthy for e in est[ready[0]:])
    E = np.array([e.world_from_body for e in est[ready[0]:]])
    err = trajectory_errors(E, moving_seq.truth[ready[0]:])
    assert err.drift_percent < 0.6


def test_consistency_option_changes_only_the_linearisation(moving_seq):
    # Both variants work on good data; FEJ is the default, and the plain EKF is selectable.
    assert VioOptions().update.consistency == "fej"
    opts = VioOptions(update={"consistency": "none"})
    _, est = run(moving_seq, opts)
    E = np.array([e.world_from_body for e in est if e.healthy])
    truth = moving_seq.truth[[i for i, e in enumerate(est) if e.healthy]]
    assert trajectory_errors(E, truth).drift_percent < 1.0
    # Same propagation, same first update (the first estimates are the current ones); they
    # part only once FEJ keeps a Jacobian at an older estimate than the plain EKF's.
    _, fej = run(moving_seq)
    gap = [np.abs(a.world_from_body - b.world_from_body).max() for a, b in zip(fej, est)]
    first = next(i for i, g in enumerate(gap) if g > 1e-9)
    ready = next(i for i, e in enumerate(est) if e.healthy)
    assert first > ready and max(gap) > 1e-6
