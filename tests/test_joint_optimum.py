"""The report's honest bound: the most victims the fleet as it started could rescue together (the joint optimum of
the energy rule), against the per-victim count no fleet can reach at once."""

import numpy as np

from common.energy import achievable_at_start, reachable_at_start, tether_components
from common.world import FULL_ENERGY

FAR = 500.0  # no hop between two stations this far apart


def singletons(n: int) -> np.ndarray:
    """n stations, each its own tether component."""
    return np.where(np.eye(n, dtype=bool), 0.0, FAR)


def victims_for(counts: list[int]) -> np.ndarray:
    """counts[c] victims that fit (10 away) only from station c."""
    rows = []
    for c, k in enumerate(counts):
        for _ in range(k):
            row = np.full(len(counts), FAR)
            row[c] = 10.0
            rows.append(row)
    return np.array(rows)


def starts_entering(options: list[list[int]], n: int) -> np.ndarray:
    """Robot start distances: 20 to the stations it can enter, FAR to the rest."""
    d = np.full((len(options), n), FAR)
    for r, opts in enumerate(options):
        d[r, opts] = 20.0
    return d


def test_the_warehouse_case_counts_13_not_16():
    """warehouse-10-20-10-2-1 seed 1: four singleton components with 3, 1, 7 and 5 victims; robots can enter
    [[1,3],[1,3],[0,2,3],[1,3]]. Alone, some robot reaches each victim (16); together, three robots share
    components 1 and 3 and one takes 0 or 2: at most 1 + 5 + 7 = 13."""
    stations, victims = singletons(4), victims_for([3, 1, 7, 5])
    starts = starts_entering([[1, 3], [1, 3], [0, 2, 3], [1, 3]], 4)
    assert int(reachable_at_start(stations, starts, victims, [FULL_ENERGY] * 4).sum()) == 16
    joint = achievable_at_start(stations, starts, victims, [FULL_ENERGY] * 4)
    assert joint.exact and len(joint.victims) == 13 and len(joint.independent) == 16
    assert sorted(joint.assignment.values()) == [1, 2, 3] and joint.assignment[2] == 2
    # Every victim of components 1, 2 and 3, none of 0.
    assert set(joint.victims) == set(range(3, 16))


def test_a_fleet_that_can_cover_every_component_gets_every_victim():
    """den312d seed 1: robots can enter [[0,1,2,3],[0,1,2,3],[0,1,3],[0,1,2,3]]: a perfect matching exists."""
    stations, victims = singletons(4), victims_for([7, 1, 3, 5])
    starts = starts_entering([[0, 1, 2, 3], [0, 1, 2, 3], [0, 1, 3], [0, 1, 2, 3]], 4)
    joint = achievable_at_start(stations, starts, victims, [FULL_ENERGY] * 4)
    assert joint.exact and len(joint.victims) == 16
    assert sorted(joint.assignment.values()) == [0, 1, 2, 3]
    assert joint.assignment[2] != 2  # robot 2 cannot enter component 2


def test_a_robot_killed_early_leaves_three_robots_for_four_components():
    """room-64-64-8 seed 1 with robot 0 gone: three robots, four components (7, 3, 2, 4 victims): the two smallest
    cannot both be served; the best leaves out the 2."""
    stations, victims = singletons(4), victims_for([7, 3, 2, 4])
    starts = starts_entering([[0, 3], [0, 1, 2, 3], [0, 1, 3]], 4)
    joint = achievable_at_start(stations, starts, victims, [FULL_ENERGY] * 3)
    assert joint.exact and len(joint.victims) == 14 and len(joint.independent) == 16


def test_components_follow_the_tether_and_victims_shared_by_two_count_once():
    # Stations 0-1 hop (40), 2 alone: components [0, 1] and [2]. One robot, which can enter either.
    stations = np.array([[0, 40, FAR], [40, 0, FAR], [FAR, FAR, 0]])
    assert tether_components(stations) == [[0, 1], [2]]
    victims = np.array([[10.0, FAR, FAR], [FAR, 10.0, FAR], [FAR, FAR, 10.0], [FAR, 30.0, 30.0]])
    starts = np.array([[90.0, FAR, 20.0]])  # station 0 within the battery (90 + 4 <= 100), station 2 too
    joint = achievable_at_start(stations, starts, victims, [FULL_ENERGY])
    assert joint.exact and joint.victims == [0, 1, 3] and joint.assignment == {0: 0}
    # A battery of 80 reaches only station 2.
    assert achievable_at_start(stations, starts, victims, [80.0]).victims == [2, 3]


def test_no_robot_no_station_within_reach_and_too_many_sets():
    stations, victims = singletons(4), victims_for([1, 1, 1, 1])
    assert achievable_at_start(stations, np.zeros((0, 4)), victims, []).victims == []
    far = np.full((2, 4), FAR)
    assert achievable_at_start(stations, far, victims, [FULL_ENERGY] * 2).victims == []
    # Above the cap on candidate sets: the per-victim union, labelled as a bound.
    starts = starts_entering([[0, 1, 2, 3]], 4)
    bound = achievable_at_start(stations, starts, victims, [FULL_ENERGY], max_sets=2)
    assert not bound.exact and bound.victims == [0, 1, 2, 3] and bound.assignment == {}
    exact = achievable_at_start(stations, starts, victims, [FULL_ENERGY])
    assert exact.exact and len(exact.victims) == 1
