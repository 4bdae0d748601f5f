import numpy as np

from edge.grouping import group_robots


def test_grouping_is_deterministic_balanced_and_ordered_by_position():
    pts = np.array([[1, 1], [2, 1], [40, 40], [41, 39], [1, 3], [42, 41]])
    g = group_robots(pts, 2)
    assert g.tolist() == [0, 0, 1, 1, 0, 1]
    assert np.array_equal(g, group_robots(pts.copy(), 2))


def test_every_group_gets_a_robot():
    pts = np.array([[0, 0], [0, 1], [0, 2], [30, 30]])
    for k in (1, 2, 3, 4):
        assert set(group_robots(pts, k).tolist()) == set(range(k))
    assert group_robots(pts, 8).max() == 3  # more groups than robots: one robot each
