"""Every frame conversion of flight.frames, and their round trips."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flight import frames


def test_enu_ned_axes():
    # East in ENU is +y in NED; up is -down.
    np.testing.assert_allclose(frames.enu_to_ned([1, 0, 0]), [0, 1, 0])
    np.testing.assert_allclose(frames.enu_to_ned([0, 1, 0]), [1, 0, 0])
    np.testing.assert_allclose(frames.enu_to_ned([0, 0, 1]), [0, 0, -1])


def test_flu_frd_axes():
    np.testing.assert_allclose(frames.flu_to_frd([1, 2, 3]), [1, -2, -3])
    np.testing.assert_allclose(frames.frd_to_flu([1, -2, -3]), [1, 2, 3])


def test_vector_round_trips():
    v = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)


def test_level_attitude_facing_north():
    # A level vehicle facing north: FLU forward = world +y; MAVLink quaternion is identity.
    R_world_flu = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    q = frames.quat_world_flu_to_ned_frd(frames._rot_to_quat(R_world_flu))
    np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-12)


def test_attitude_maps_vectors_consistently():
    rng = np.random.default_rng(1)
    for _ in range(20):
        R_world_flu = Rotation.random(random_state=rng).as_matrix()
        R_ned_frd = frames.rot_world_flu_to_ned_frd(R_world_flu)
        v_flu = rng.normal(size=3)
        # Rotating a body vector then changing frames equals changing frames then rotating.
        np.testing.assert_allclose(frames.enu_to_ned(R_world_flu @ v_flu),
                                   R_ned_frd @ frames.flu_to_frd(v_flu), atol=1e-12)
        q = frames._rot_to_quat(R_world_flu)
        back = frames.quat_ned_frd_to_world_flu(frames.quat_world_flu_to_ned_frd(q))
        np.testing.assert_allclose(back, q, atol=1e-12)
        # the closed-form matrix of the quaternion: the matrix it came from, and scipy's
        np.testing.assert_allclose(frames.quat_to_rot(q), R_world_flu, atol=1e-12)
        q_ned = frames.quat_world_flu_to_ned_frd(q)
        np.testing.assert_allclose(frames.quat_to_rot(q_ned), R_ned_frd, atol=1e-12)
        np.testing.assert_allclose(frames.quat_to_rot(q_ned), Rotation.from_quat(
            [*q_ned[1:], q_ned[0]]).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("yaw_ned,yaw_world", [(0.0, math.pi / 2), (math.pi / 2, 0.0),
                                               (math.pi, -math.pi / 2), (-math.pi / 2, math.pi)])
def test_yaw_conventions(yaw_ned, yaw_world):
    assert math.isclose(frames.yaw_ned_to_world(yaw_ned), yaw_world, abs_tol=1e-12)
    assert math.isclose(frames.yaw_world_to_ned(yaw_world), frames._wrap(yaw_ned), abs_tol=1e-12)


def test_yaw_matches_attitude():
    # A vehicle with NED heading psi has its FLU x axis at world yaw pi/2 - psi.
    psi = 0.7
    R_ned_frd = Rotation.from_euler("z", psi).as_matrix()
    R_world_flu = frames.rot_ned_frd_to_world_flu(R_ned_frd)
    fwd = R_world_flu[:, 0]
    assert math.isclose(math.atan2(fwd[1], fwd[0]), frames.yaw_ned_to_world(psi), abs_tol=1e-12)


def test_geodetic_home_is_origin():
    home = frames.GeodeticHome(47.397742, 8.545594, 488.0)
    np.testing.assert_allclose(home.ned_from_geodetic(47.397742, 8.545594, 488.0), 0, atol=1e-9)


def test_geodetic_distances():
    home = frames.GeodeticHome(47.397742, 8.545594, 488.0)
    # One arc-minute of latitude is R * pi / 10800 m north.
    ned = home.ned_from_geodetic(47.397742 + 1 / 60, 8.545594, 498.0)
    assert math.isclose(ned[0], frames.EARTH_RADIUS_M * math.pi / 10800, rel_tol=1e-9)
    assert abs(ned[1]) < 1e-6
    assert math.isclose(ned[2], -10.0)
    # East displacement shrinks with cos(latitude).
    ned = home.ned_from_geodetic(47.397742, 8.545594 + 1e-3, 488.0)
    expect = frames.EARTH_RADIUS_M * math.radians(1e-3) * math.cos(math.radians(47.397742))
    assert math.isclose(ned[1], expect, rel_tol=1e-6)


def test_geodetic_round_trips():
    home = frames.GeodeticHome(-33.9, 151.2, 20.0)
    rng = np.random.default_rng(2)
    for p in rng.uniform(-2000, 2000, size=(20, 3)):
        lat, lon, alt = home.geodetic_from_world(p)
        np.testing.assert_allclose(home.world_from_geodetic(lat, lon, alt), p, atol=1e-6)


def test_home_validation():
    with pytest.raises(ValueError, match="out of range"):
        frames.GeodeticHome(91.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        frames.GeodeticHome(0.0, 0.0, float("nan"))
