"""Splitting one plane's mask into walls by their extent along the plane."""

from types import SimpleNamespace

import numpy as np

from perception.camera import PinholeCamera
from perception.planes.masks import split_walls

CAM = PinholeCamera(640, 480, 400.0, 400.0, 319.5, 239.5)
# Camera at the origin looking along world +y (OpenCV axes: x right, y down, z forward).
WORLD_FROM_CAM = np.eye(4)
WORLD_FROM_CAM[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
WALL = SimpleNamespace(normal=np.array([0.0, -1.0, 0.0]), offset=-5.0)  # y = 5, facing us


def _mask(*column_ranges):
    m = np.zeros((CAM.height, CAM.width), bool)
    for a, b in column_ranges:
        m[100:400, a:b] = True
    return m


def test_parts_far_apart_along_the_plane_are_separate_walls():
    # Columns 0-99 and 540-639 at 5 m: u in [-4.0, -2.8] and [2.8, 4.0], 5.5 m apart.
    parts = split_walls(_mask((0, 100), (540, 640)), WALL, CAM, WORLD_FROM_CAM, 3.0, 100)
    assert len(parts) == 2
    cols = sorted(int(np.nonzero(p.any(0))[0].min()) for p in parts)
    assert cols == [0, 540]
    assert not (parts[0] & parts[1]).any()


def test_a_wall_cut_by_an_occluder_stays_one_wall():
    # A 1.75 m gap (an occluder in front): one wall, the mask unchanged.
    mask = _mask((0, 250), (390, 640))
    parts = split_walls(mask, WALL, CAM, WORLD_FROM_CAM, 3.0, 100)
    assert len(parts) == 1 and np.array_equal(parts[0], mask)


def test_specks_below_the_minimum_area_do_not_make_walls():
    mask = _mask((0, 300))
    mask[10:12, 600:602] = True  # 4 pixels far along the wall
    parts = split_walls(mask, WALL, CAM, WORLD_FROM_CAM, 3.0, 100)
    assert len(parts) == 1
