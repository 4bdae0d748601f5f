"""The last walk (robot/first_walk.py): a robot about to strand, with no station within its battery less `RESERVE`,
walks to the nearest station while its optimistic rest plus `LAST_WALK_RESERVE` fits: it charges where the way is
as short as it looked, and stops with energy left where it is not; it never runs dry."""

import numpy as np

from common.config import RobotConfig
from common.energy import RESERVE
from common.world import World
from policy.pathfinding import AStarReplanPathfinder
from robot.body import RobotBody
from robot.executor import TaskExecutor
from robot.first_walk import LAST_WALK_RESERVE


def _executor(grid: np.ndarray, station: tuple[int, int], start: tuple[int, int], battery: float) -> TaskExecutor:
    world = World(grid, np.zeros((0, 2), dtype=np.int64), np.array([station]), np.array([start]), seed=0)
    body = RobotBody(world, 0)
    body.battery = battery
    ex = TaskExecutor(body, AStarReplanPathfinder(grid.shape[1], grid.shape[0]), world.targets(), 0, RobotConfig())
    ex.assign([0], 1)
    return ex


def _run(ex: TaskExecutor, limit: int = 500) -> None:
    for _ in range(limit):
        if not ex.busy or ex.stranded or ex.charges:
            return
        ex.step()


def test_a_station_within_the_battery_but_not_the_reserve_is_walked_to_and_charged_at():
    grid = np.zeros((12, 20), dtype=np.uint8)
    ex = _executor(grid, station=(10, 2), start=(2, 2), battery=10.0)  # 8 cells: 8 + RESERVE > 10 >= 8 + 1
    assert 8.0 + RESERVE > 10.0 >= 8.0 + LAST_WALK_RESERVE
    _run(ex)
    assert ex.charges == 1 and ex.last_walks == 1 and not ex.stranded and not ex.out_of_energy
    assert ex.body.position == (10, 2) and not ex.last_walk  # the charge ends the last walk


def test_a_last_walk_that_meets_a_wall_stops_with_energy_left_once():
    grid = np.zeros((20, 20), dtype=np.uint8)
    grid[0:19, 10] = 1  # 4 cells in a straight line, about 38 round the wall
    ex = _executor(grid, station=(12, 1), start=(8, 1), battery=7.0)
    _run(ex)
    assert ex.stranded and ex.state == "stuck" and not ex.out_of_energy and ex.charges == 0
    assert ex.last_walks == 1 and ex.body.battery >= LAST_WALK_RESERVE - 1e-9
    position = ex.body.position
    assert ex.step() == [] and ex.body.position == position  # it stays put
