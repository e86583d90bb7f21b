"""Which planes the network reads: walls facing and nearest the hidden space first."""

import numpy as np
import pytest

from perception.nlos.selection import plane_order


def wall(origin, u, n, width=2.0):
    """world_from_plane of a vertical wall: axes (u, up, n), origin at its bottom-left."""
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = u, [0.0, 0.0, 1.0], n
    T[:3, 3] = origin
    return T, (width, 2.5)


# The default scene's layout: the hidden room's centre (2.5, 8.65); its east wall x = 6 facing
# west (seen through the opening), the hall's south wall y = -2 facing north (large, far) and
# the wall between the spaces, y = 6, facing the hall (its back to the hidden room).
HIDDEN_EAST = wall([6.0, 6.2, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], 1.2)
HALL_SOUTH = wall([-3.0, -2.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 10.0)
DIVIDER = wall([4.0, 6.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], 7.0)
CENTRE = (2.5, 8.65)


def order(walls, px, centre):
    T = [w[0] for w in walls]
    size = [w[1] for w in walls]
    return plane_order(T, size, px, centre).tolist()


def test_the_hidden_rooms_wall_comes_first_though_smallest():
    walls = [HALL_SOUTH, DIVIDER, HIDDEN_EAST]
    assert order(walls, [60000, 40000, 1500], CENTRE) == [2, 0, 1]


def test_a_wall_with_its_back_to_the_hidden_space_comes_last_however_near():
    # The divider's middle is 2.6 m from the centre, the south wall's 10.7 m.
    assert order([DIVIDER, HALL_SOUTH], [40000, 100], CENTRE) == [1, 0]


def test_without_a_centre_the_order_is_the_papers_largest_first():
    walls = [HALL_SOUTH, DIVIDER, HIDDEN_EAST]
    assert order(walls, [60000, 40000, 1500], None) == [0, 1, 2]
    assert order(walls, [5, 5, 5], None) == [0, 1, 2]  # ties: stored order


def test_mismatched_tables_are_refused():
    with pytest.raises(ValueError, match="2 poses, 1 sizes"):
        plane_order(np.stack([np.eye(4)] * 2), [(1.0, 1.0)], [1, 2], CENTRE)
