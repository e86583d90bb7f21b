"""SE(3)/SO(3) helpers and the camera model obey their algebra."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception import geometry as g
from perception.camera import PinholeCamera, StereoRig


def test_se3_inverse_composes_to_identity():
    rng = np.random.default_rng(0)
    T = g.se3(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
    np.testing.assert_allclose(T @ g.se3_inv(T), np.eye(4), atol=1e-12)


def test_exp_log_round_trip_and_skew():
    phi = np.array([0.3, -0.2, 0.9])
    np.testing.assert_allclose(g.so3_log(g.so3_exp(phi)), phi, atol=1e-12)
    a, b = np.array([1.0, 2, 3]), np.array([-2.0, 0.5, 4])
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b))


def test_closed_form_exp_and_log_agree_with_scipy():
    """Rodrigues' formula (batched) and its inverse against scipy's Rotation, over random
    rotations, tiny ones (the Taylor branch) and ones near a half turn (scipy's branch)."""
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(300, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi - 1e-3, 200), 10 ** rng.uniform(-9, -5, 50),
                             np.pi - 10 ** rng.uniform(-7, -5, 50)])
    phi = axes * angles[:, None]
    R = g.so3_exp(phi)
    np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.so3_exp(phi[7]), R[7], atol=1e-15)  # one vector: (3, 3)
    for Rk, pk in zip(R, phi, strict=True):
        np.testing.assert_allclose(g.so3_log(Rk), pk, atol=1e-9)


def test_quaternion_scalar_first():
    # 90 degrees about z: w = cos(45 deg), z = sin(45 deg).
    q = g.rot_to_quat(g.so3_exp([0, 0, np.pi / 2]))
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rot(q), g.so3_exp([0, 0, np.pi / 2]), atol=1e-12)


@pytest.mark.parametrize("which", ["random", "half_turns"])
def test_closed_form_quaternions_agree_with_scipy(which):
    """Shepperd's method (every branch: the half turns about x, y, z select the others) and
    the closed-form matrix against scipy's Rotation, with the w >= 0 convention."""
    if which == "random":
        rots = Rotation.random(500, random_state=3)
    else:
        rots = Rotation.from_rotvec(np.pi * np.array(
            [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0] / np.sqrt(2), [0, 0, 0]]))
    for R in rots:
        x, y, z, w = R.as_quat()
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        q = g.rot_to_quat(R.as_matrix())
        assert q[0] >= 0
        sign = 1 if abs(ref[0]) > 1e-12 else np.sign(q @ ref)  # w = 0: q and -q both valid
        np.testing.assert_allclose(q, sign * ref, atol=1e-12)
        np.testing.assert_allclose(g.quat_to_rot(2.0 * q), R.as_matrix(), atol=1e-12)
    with pytest.raises(ValueError, match="no direction"):
        g.quat_to_rot([0, 0, 0, 0])


def test_forward_camera_looks_along_body_x():
    # The optical axis (z) of a forward camera is the body's x axis; image right is body -y.
    np.testing.assert_allclose(g.BODY_FROM_OPTICAL_ROT @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(g.BODY_FROM_OPTICAL_ROT @ [1, 0, 0], [0, -1, 0])
    assert np.isclose(np.linalg.det(g.BODY_FROM_OPTICAL_ROT), 1.0)


def test_look_at_points_optical_axis_at_target():
    T = g.look_at([1, 2, 1.5], [4, 6, 1.5])
    z = T[:3, 2]
    np.testing.assert_allclose(z, [0.6, 0.8, 0.0])
    assert T[2, 1] < 0  # image y (down) points to world -z
    with pytest.raises(ValueError, match="parallel"):
        g.look_at([0, 0, 0], [0, 0, 1])


def test_camera_fov_and_projection():
    cam = PinholeCamera.from_fov(640, 480, 69.0, 42.0)
    assert np.isclose(cam.hfov_deg, 69.0) and np.isclose(cam.vfov_deg, 42.0)
    # The principal ray projects to the principal point; a ray at the edge to the edge.
    np.testing.assert_allclose(cam.project([0, 0, 2]), [cam.cx, cam.cy])
    edge = cam.project([np.tan(np.radians(34.5)), 0, 1])
    assert np.isclose(edge[0], cam.cx + 320)
    half = cam.scaled(320, 240)
    assert np.isclose(half.hfov_deg, 69.0) and np.isclose(half.fx, cam.fx / 2)
    with pytest.raises(ValueError, match="camera size must be positive, got 0x10"):
        PinholeCamera(0, 10, 1, 1, 0, 0)


def test_stereo_right_camera_is_baseline_to_the_right():
    rig = StereoRig(PinholeCamera.from_fov(640, 480, 87.0, 58.0), 0.05)
    # The right camera's centre lies 5 cm along the body's -y (to the right of FLU).
    np.testing.assert_allclose(rig.body_from_right[:3, 3] - rig.body_from_left[:3, 3],
                               [0, -0.05, 0], atol=1e-12)
