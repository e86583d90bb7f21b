"""The running wall background and the relative change against it."""

import math

import numpy as np
import pydantic
import pytest

from perception.planes.background import WallBackgrounds
from perception.planes.options import BackgroundOptions
from perception.planes.rectify import WallGrid


def _wall(rng: np.random.Generator, shape=(20, 30)) -> np.ndarray:
    # a strongly textured wall (+-40 %): the texture must divide out
    return (0.2 * (0.6 + 0.8 * rng.random(shape + (3,)))).astype(np.float32)


def test_relative_divides_the_texture_out_and_keeps_a_small_change():
    rng = np.random.default_rng(0)
    wall = _wall(rng)
    grid = WallGrid(0, 30, 0, 20, 0.05)
    valid = np.ones((20, 30), bool)
    bg = WallBackgrounds(BackgroundOptions(time_s=10.0, min_views=2.0))
    first = bg.relative(3, 0.0, wall, valid, grid)
    second = bg.relative(3, 0.5, wall, valid, grid)
    assert not first.any() and not second.any()  # less than min_views of background
    bg.relative(3, 1.0, wall, valid, grid)
    shadow = wall.copy()
    shadow[5:10, 10:20] *= 0.99  # the person darkens part of the wall by 1 %
    rel = bg.relative(3, 1.5, shadow, valid, grid)
    np.testing.assert_allclose(rel[5:10, 10:20], -0.01, atol=1e-5)
    np.testing.assert_allclose(np.delete(rel, np.s_[5:10], 0), 0.0, atol=1e-6)


def test_background_is_the_exponentially_weighted_mean_of_earlier_views():
    grid = WallGrid(0, 4, 0, 4, 0.05)
    valid = np.ones((4, 4), bool)
    bg = WallBackgrounds(BackgroundOptions(time_s=2.0, min_views=0.5))
    levels = [(0.0, 0.10), (1.0, 0.20), (3.0, 0.30)]
    for t, v in levels:
        bg.relative(1, t, np.full((4, 4, 3), v, np.float32), valid, grid)
    t_now = 4.0
    w = [math.exp(-(t_now - t) / 2.0) for t, _ in levels]
    want = sum(wi * v for wi, (_, v) in zip(w, levels)) / sum(w)
    rel = bg.relative(1, t_now, np.full((4, 4, 3), 0.25, np.float32), valid, grid)
    np.testing.assert_allclose(rel, 0.25 / want - 1.0, rtol=1e-5)


def test_a_grown_wall_frame_keeps_each_pixel_background_in_place():
    rng = np.random.default_rng(1)
    big = _wall(rng, (12, 16))
    small_grid = WallGrid(4, 12, 0, 8, 0.05)  # columns 4..12, rows 0..8 of the big wall
    big_grid = WallGrid(0, 16, -4, 8, 0.05)  # grown left by 4 and down by 4
    # rows count down from v max: small grid's row 0 is big grid's row (8 - 8) = 0
    r, c = small_grid.offset_in(big_grid)
    small = big[r:r + 8, c:c + 8]
    bg = WallBackgrounds(BackgroundOptions(min_views=1.0))
    bg.relative(7, 0.0, small, np.ones((8, 8), bool), small_grid)
    rel = bg.relative(7, 0.5, big * 1.02, np.ones((12, 16), bool), big_grid)
    np.testing.assert_allclose(rel[r:r + 8, c:c + 8], 0.02, atol=1e-5)
    outside = np.ones((12, 16), bool)
    outside[r:r + 8, c:c + 8] = False
    assert not rel[outside].any()  # no background there yet


def test_unseen_walls_are_forgotten():
    bg = WallBackgrounds(BackgroundOptions(forget_after_s=5.0))
    grid = WallGrid(0, 2, 0, 2, 0.05)
    bg.relative(1, 0.0, np.ones((2, 2, 3), np.float32), np.ones((2, 2), bool), grid)
    bg.relative(2, 4.0, np.ones((2, 2, 3), np.float32), np.ones((2, 2), bool), grid)
    bg.prune(6.0)
    assert len(bg) == 1
    with pytest.raises(pydantic.ValidationError, match="time_s"):
        BackgroundOptions(time_s=0.0)


def test_covered_says_where_the_next_relative_change_is_defined():
    rng = np.random.default_rng(1)
    wall = _wall(rng, (6, 8))
    grid = WallGrid(0, 8, 0, 6, 0.05)
    full, half = np.ones((6, 8), bool), np.zeros((6, 8), bool)
    half[:, :4] = True
    bg = WallBackgrounds(BackgroundOptions(min_views=1.5))
    assert not bg.covered(1, grid).any()  # an unknown wall
    bg.relative(1, 0.0, wall, full, grid)
    bg.relative(1, 0.1, wall, half, grid)
    cov = bg.covered(1, grid)
    assert cov[:, :4].all() and not cov[:, 4:].any()  # two views on the left half only
    rel = bg.relative(1, 0.2, wall * 1.02, full, grid)
    assert np.array_equal(np.all(rel != 0, -1), cov)
    # in a grown frame the old pixels keep their place and the new ones have none
    bigger = WallGrid(-2, 8, 0, 6, 0.05)
    cov = bg.covered(1, bigger)
    assert cov[:, 2:].all() and not cov[:, :2].any()


def test_the_mean_is_the_weighted_background_on_a_grown_grid_where_any_view_was():
    # registration's reference: the exponentially weighted mean, one view already enough,
    # placed on the wall's grown grid (old pixels keep their wall coordinates)
    small, grown = WallGrid(0, 4, 0, 4, 0.05), WallGrid(0, 6, 0, 4, 0.05)
    bg = WallBackgrounds(BackgroundOptions(time_s=2.0, min_views=2.0))
    assert bg.mean(1, small) is None and 1 not in bg
    bg.relative(1, 0.0, np.full((4, 4, 3), 0.1, np.float32), np.ones((4, 4), bool), small)
    image, seen = bg.mean(1, small)
    assert seen.all() and 1 in bg
    np.testing.assert_allclose(image, 0.1, rtol=1e-6)
    bg.relative(1, 2.0, np.full((4, 4, 3), 0.4, np.float32), np.ones((4, 4), bool), small)
    image, seen = bg.mean(1, grown)
    assert seen[:, :4].all() and not seen[:, 4:].any() and not image[:, 4:].any()
    w = math.exp(-1.0)  # the first view, 2 s older, at time constant 2 s
    np.testing.assert_allclose(image[:, :4], (0.1 * w + 0.4) / (w + 1), rtol=1e-5)
