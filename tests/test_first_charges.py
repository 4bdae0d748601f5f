"""First charges as an assignment (edge/planning.py `_seed_station_groups`): while robots have not charged, the AP
spreads their first stations over the station groups with victims (stations a robot walked between share one), so
that no group with victims that fit only from it is left without a robot."""

import numpy as np

from common.world import FULL_ENERGY
from edge.planning import RobotPlanState, _best_cover, knowledge_distances, plan_routes, seed_groups

# Four stations 45 cells apart on a blank line: a tethered hop on the bare estimate (2 * 44 + 4 <= 100), not with
# `HOP_SLACK` (1.2 * 45 = 54): separate groups for the first charges.
STATIONS = np.array([[10, 5], [55, 5], [100, 5], [145, 5]])
VICTIMS = np.array([[8, 5], [12, 4], [57, 5], [53, 6], [102, 5], [98, 4], [147, 5], [143, 6]])


def line_plan(starts: list[int], orders: dict[int, list[int]], linked=()):
    grid = np.zeros((10, 156), dtype=np.uint8)
    targets = np.concatenate([VICTIMS, STATIONS])
    states = [RobotPlanState(r, (x, 5), FULL_ENERGY) for r, x in enumerate(starts)]
    dist = knowledge_distances(grid, targets, states)
    return plan_routes(orders, [], states, dist, len(VICTIMS), linked=linked)


def test_groups_follow_hops_with_slack_and_the_ways_robots_walked():
    d = np.array([[0, 45, 90], [45, 0, 45], [90, 45, 0]], dtype=float)
    assert seed_groups(d) == [0, 1, 2]  # 45 fits the tether on the bare estimate, not with HOP_SLACK
    assert seed_groups(d, [(1, 2)]) == [0, 1, 1]  # a robot charged at 1, then at 2: the way is shown
    assert seed_groups(np.array([[0, 40.0], [40.0, 0]])) == [0, 0]  # 2 * (1.2 * 40 - 1) + 4 <= 100
    assert seed_groups(d, [(0, 7)]) == [0, 1, 2]  # a pair outside the stations is ignored


def test_two_robots_at_one_station_spread_to_the_group_nobody_would_be_in():
    """Robots 0 and 1 both start by station 0; robot 1's victims are by station 1, 45 cells on (a hop on the bare
    estimate, not with slack: a wall between would leave them to nobody). So robot 1 charges first at station 1;
    robots 2 and 3 keep theirs."""
    n_v = len(VICTIMS)
    plan = line_plan([12, 14, 98, 143], {0: [0, 1], 1: [2, 3], 2: [4, 5], 3: [6, 7]})
    assert plan.seeded == {1: [n_v + 1]}, plan.seeded
    assert plan.sequences[1][0] == n_v + 1 and {2, 3} <= set(plan.sequences[1]), plan.sequences
    assert set(plan.seeded) == {1} and not plan.unplaced
    # A robot walked between stations 0 and 1 already: one group, robot 0 covers it, nobody moves.
    assert line_plan([12, 14, 98, 143], {0: [0, 1], 1: [2, 3], 2: [4, 5], 3: [6, 7]}, linked=[(0, 1)]).seeded == {}


def test_the_assignment_moves_the_robot_that_only_it_can_move(monkeypatch):
    """warehouse-10-20-10-2-1 seed 2 in small: only robot 0 can enter group 1; robots 1-3 can enter 0 and 2, robot
    2 also 3. Victims by group: 8, 4, 1, 3. Every group covered: robot 0 to 1, robot 2 to 3, robots 1 and 3 to 0
    and 2 (one each)."""
    masks = {0: 0xFF, 1: 0xF00, 2: 0x1000, 3: 0xE000}
    enter = [[1, 2, 3], [0, 2], [0, 2, 3], [0, 2]]
    natural = [0, 0, 0, 2]  # where the allocator's routes start: three robots in group 0
    options = [[(natural[k], 0.0, None)] + [(g, 10.0 + g, 100 + g) for g in enter[k] if g != natural[k]]
               for k in range(4)]
    choice = _best_cover(options, masks, 0)
    groups = [options[k][c][0] for k, c in enumerate(choice)]
    assert groups[0] == 1 and groups[2] == 3 and sorted(groups) == [0, 1, 2, 3], groups
    assert choice[3] == 0  # robot 3 keeps its natural group: fewest moved
    # Greedy (too many options for the exact search) still covers what one move at a time can.
    monkeypatch.setattr("edge.planning.SEED_SEARCH_LIMIT", 1)
    greedy = _best_cover(options, masks, 0)
    assert {options[k][c][0] for k, c in enumerate(greedy)} == {0, 1, 2, 3}


def test_charged_robots_are_never_moved():
    n_v = len(VICTIMS)
    grid = np.zeros((10, 156), dtype=np.uint8)
    states = [RobotPlanState(0, (12, 5), 90.0, back=2.0, last_station=n_v),
              RobotPlanState(1, (14, 5), 90.0, back=4.0, last_station=n_v)]
    dist = knowledge_distances(grid, np.concatenate([VICTIMS, STATIONS]), states)
    assert plan_routes({0: [0, 1], 1: [2, 3]}, [], states, dist, n_v).seeded == {}
