"""Where the walk goes (docs/energy.md, "Walked against planned"): the known map steers the learned pathfinder, the
fleet's cells come first at equal length, and a planned charging stop gives way to the robot's own better choice."""

import numpy as np
import pytest

from common.config import RobotConfig
from common.world import World
from policy.pathfinding import AStarReplanPathfinder
from robot.body import RobotBody
from robot.executor import TaskExecutor


class NorthboundPathfinder:
    """A pathfinder that always proposes to move north (action 0) when it can: a policy that wanders off."""

    name = "northbound"
    corner_cutting = False

    def __init__(self) -> None:
        self.proposed = 0

    def set_goal(self, pos: tuple[int, int], goal: tuple[int, int], battery: float) -> None:
        pass

    def next_action(self, pos: tuple[int, int], bits: np.ndarray, battery: float) -> int | None:
        self.proposed += 1
        return 0 if not bits[0] else None

    def record_step(self, *args: object) -> None:
        pass

    def expanded_cells(self) -> int:
        return 0


def walk(ex: TaskExecutor, limit: int = 10_000) -> tuple[list, list[tuple[int, int]]]:
    events, cells = [], [ex.body.position]
    for _ in range(limit):
        if not ex.busy:
            break
        events += ex.step()
        if ex.body.position != cells[-1]:
            cells.append(ex.body.position)
    assert not ex.busy, "executor did not finish within its step limit"
    return events, cells


def open_world(width: int, height: int, victims: list, stations: list, start: tuple[int, int]) -> World:
    return World(np.zeros((height, width), dtype=np.uint8), np.array(victims), np.array(stations),
                 np.array([start]), seed=0)


def test_a_policy_move_off_every_shortest_way_is_not_taken():
    world = open_world(20, 16, [[12, 8]], [[2, 8]], (2, 8))
    pf = NorthboundPathfinder()
    ex = TaskExecutor(RobotBody(world, 0), pf, world.targets(), 1, RobotConfig())
    ex.assign([1, 0], 1)  # a charge first: from then on the hard rule holds, and the policy chooses
    events, _ = walk(ex)
    assert [e.kind for e in events if e.kind == "rescued"] == ["rescued"]
    assert pf.proposed > 0, "the policy was asked"
    # North leads away from a victim due east: the known map's best move each time, so the way is the shortest.
    assert ex.body.distance == pytest.approx(10.0)


def test_at_equal_length_the_walk_keeps_to_cells_the_fleet_has_seen():
    # From (2, 2) to (12, 6): four diagonals and six straight moves, in any order, are all equally short.
    seen = [(x, 2) for x in range(2, 9)] + [(9, 3), (10, 4), (11, 5), (12, 6)]  # straight first, then diagonal

    def walked(fleet_knows: bool) -> list[tuple[int, int]]:
        world = open_world(16, 10, [[12, 6]], [[2, 2]], (2, 2))
        ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(16, 10), world.targets(), 1, RobotConfig())
        if fleet_knows:
            ex.merge_knowledge(np.zeros((0, 2), dtype=np.int64), np.array(seen))
        ex.assign([1, 0], 1)
        _, cells = walk(ex)
        assert ex.body.distance == pytest.approx(6 + 4 * np.sqrt(2))
        return cells

    def near_seen(cells: list[tuple[int, int]]) -> bool:  # on the seen way or next to it (sensed on the way)
        return all(min(max(abs(x - a), abs(y - b)) for a, b in seen) <= 1 for x, y in cells)

    assert near_seen(walked(fleet_knows=True)), "a way as short over cells another robot has seen comes first"
    assert not near_seen(walked(fleet_knows=False)), "alone, the robot takes another of the shortest ways"


def test_a_planned_stop_gives_way_to_a_nearer_station_in_reach():
    # Stations A (2, 5) and B (30, 5); victims at (18, 5) and (36, 5). The plan charges at A between them: 16 back and
    # 34 on. B is 12 on, in the tether's reach, and the second victim fits from it: the robot charges there.
    world = open_world(40, 12, [[18, 5], [36, 5]], [[2, 5], [30, 5]], (2, 5))
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(40, 12), world.targets(), 2, RobotConfig())
    ex.assign([2, 0, 2, 1], 1)
    events, _ = walk(ex)
    assert sorted(ex.rescued) == [0, 1] and not ex.out_of_energy
    assert [e.target_id for e in events if e.kind == "charged"] == [2, 3]
    assert ex.planned_stops_changed == 1
    assert ex.body.distance == pytest.approx(16 + 12 + 6)


def test_a_planned_stop_the_robot_would_choose_too_is_kept():
    # The same, with no second station: the plan's stop is the only one, and the robot keeps to it.
    world = open_world(40, 12, [[18, 5], [36, 5]], [[2, 5]], (2, 5))
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(40, 12), world.targets(), 2, RobotConfig())
    ex.assign([2, 0, 2, 1], 1)
    events, _ = walk(ex)
    assert [e.target_id for e in events if e.kind == "charged"][:2] == [2, 2]
    assert ex.planned_stops_changed == 0
