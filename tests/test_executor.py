"""The robot's task executor: energy rule, charging, unreachable targets, no map reading."""

import numpy as np
import pytest

from common.config import RobotConfig
from common.world import MAP_KINDS, MOVES, World, generate_map, octile, place_pois
from edge.allocation import AllocationProblem, make_allocator
from edge.planning import RobotPlanState, knowledge_distances, plan_routes
from policy.pathfinding import AStarReplanPathfinder
from robot.body import RobotBody
from robot.executor import TaskExecutor


def run(ex: TaskExecutor, limit: int = 100_000) -> tuple[list, float]:
    events, low = [], ex.body.battery
    for _ in range(limit):
        if not ex.busy:
            break
        events += ex.step()
        low = min(low, ex.body.battery)
    assert not ex.busy, "executor did not finish within its step limit"
    return events, low


def nearest_order(world: World, start) -> list[int]:
    order, pos, left = [], tuple(start), set(range(len(world.victims)))
    while left:
        v = min(left, key=lambda v: octile(pos, world.victims[v]))
        order.append(v)
        left.remove(v)
        pos = tuple(world.victims[v])
    return order


@pytest.mark.parametrize("kind", MAP_KINDS)
def test_one_robot_rescues_every_victim_without_running_dry(kind):
    world = place_pois(generate_map(kind, 32, 4), 20, 4, 1, 4)
    body = RobotBody(world, 0)
    ex = TaskExecutor(body, AStarReplanPathfinder(32, 32), world.targets(), 20, RobotConfig())
    ex.assign(nearest_order(world, world.robot_starts[0]), 1)
    events, low = run(ex)
    kinds = [e.kind for e in events]
    assert kinds.count("rescued") == 20 and sorted(ex.rescued) == list(range(20))
    assert kinds[-1] == "sequence_done"
    assert low > 0 and not ex.out_of_energy
    assert "charged" in kinds, "20 victims cannot be done on one battery: the robot must have charged"
    assert body.energy_used == pytest.approx(body.distance + sum(world.rescue_cost(v) for v in range(20)))


def test_walled_in_victim_is_reported_unreachable_within_budget():
    grid = np.zeros((16, 16), dtype=np.uint8)
    grid[5:10, 5] = grid[5:10, 9] = grid[5, 5:10] = grid[9, 5:10] = 1  # a closed box around (7, 7)
    world = World(grid, np.array([[7, 7], [2, 2]]), np.array([[1, 1]]), np.array([[12, 12]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(16, 16), world.targets(), 2,
                      RobotConfig(max_steps_per_target=300))
    ex.assign([0, 1], 1)
    events, low = run(ex, limit=5000)
    kinds = [(e.kind, e.target_id) for e in events]
    assert ("unreachable", 0) in kinds and ("rescued", 1) in kinds
    assert low > 0


def test_newer_allocation_replaces_older_only():
    world = place_pois(generate_map("random", 16, 2, 0.1), 3, 1, 1, 2)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(16, 16), world.targets(), 3, RobotConfig())
    assert ex.assign([0, 1], 2)
    assert not ex.assign([2], 1)
    assert ex.queue == [0, 1]


def test_a_plan_listing_a_victim_already_rescued_does_not_rescue_it_twice():
    # A plan made before the AP heard of a rescue (a takeover, a late status) may list that victim again.
    world = place_pois(generate_map("rubble", 24, 5), 4, 2, 1, 5)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(24, 24), world.targets(), 4, RobotConfig())
    ex.assign([0, 1], 1)
    run(ex)
    assert sorted(ex.rescued) == [0, 1]
    ex.assign([1, 2, 0, 3], 2)
    events, _ = run(ex)
    assert [e.target_id for e in events if e.kind == "rescued"] == [2, 3]
    assert sorted(ex.rescued) == [0, 1, 2, 3] and len(ex.rescued) == len(set(ex.rescued))


def test_a_victim_attempt_that_learnt_nothing_is_not_repeated_from_the_same_station():
    """City seed 52, robot 4 of 6, on the AP's blind plan: victim 44 lies 36.3 cells from the station the robot sets
    out from by the optimistic estimate, 39.8 by the way it finds, so the rescue check (out and back over the way it
    came, the worst-case rescue and the reserve: 103.6 > 100) fails at the victim. An A* attempt from there that
    learnt nothing would fail the same way (it walked it three times before); the next attempt starts from the
    victim's nearest other station, 21.7 away, and rescues it."""
    world = place_pois(generate_map("city", 48, 52), 48, 6, 6, 52)
    v, targets = len(world.victims), world.targets()
    problem = AllocationProblem(world.robot_starts.astype(float), np.full(6, 100.0), world.victims, world.stations,
                                np.zeros(v, bool))
    states = [RobotPlanState(r, tuple(map(int, world.robot_starts[r])), 100.0) for r in range(6)]
    dist = knowledge_distances(np.zeros_like(world.grid), targets, states)
    orders = {r: list(s) for r, s in enumerate(make_allocator("greedy").allocate(problem).sequences)}
    sequence = plan_routes(orders, [], states, dist, v).sequences[4]
    assert 44 in sequence
    ex = TaskExecutor(RobotBody(world, 4), AStarReplanPathfinder(world.width, world.height), targets, v,
                      RobotConfig())
    ex.assign(sequence, 1)
    failed: dict[int, int] = {}
    for _ in range(100_000):
        if not ex.busy:
            break
        task, returns = (ex.queue[0] if ex.queue else None), ex.safe_returns
        ex.step()
        if ex.safe_returns != returns:
            failed[task] = failed.get(task, 0) + 1
    assert not ex.busy and not ex.out_of_energy
    assert sorted(ex.rescued) == sorted(t for t in sequence if t < v)
    assert failed.get(44, 0) <= 2, f"attempts at victim 44 failed {failed.get(44)} times"


def test_a_hop_for_room_does_not_ping_pong_between_stations():
    """City seed 54, robot 0 of 4 (4 stations): victim 4 fits from the station the robot charges at only at the bare
    estimate, and the station it fits from with room is two hops away. A two-hop chain for room once sent the robot to
    the station between, where the ordinary rule sent it back: 8 round trips and a `charge_bound` refusal. One hop,
    once per task: it rescues every victim of its route."""
    world = place_pois(generate_map("city", 48, 54), 16, 4, 4, 54)
    v, targets = len(world.victims), world.targets()
    problem = AllocationProblem(world.robot_starts.astype(float), np.full(4, 100.0), world.victims, world.stations,
                                np.zeros(v, bool))
    states = [RobotPlanState(r, tuple(map(int, world.robot_starts[r])), 100.0) for r in range(4)]
    dist = knowledge_distances(np.zeros_like(world.grid), targets, states)
    orders = {r: list(s) for r, s in enumerate(make_allocator("greedy").allocate(problem).sequences)}
    sequence = plan_routes(orders, [], states, dist, v).sequences[0]
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(world.width, world.height), targets, v,
                      RobotConfig())
    ex.assign(sequence, 1)
    events = []
    for _ in range(100_000):
        if not ex.busy:
            break
        events += ex.step()
    assert not ex.busy and not ex.out_of_energy
    assert [e for e in events if e.kind == "unreachable" and e.target_id < v] == []
    assert sorted(ex.rescued) == sorted(t for t in sequence if t < v)
    assert ex.charges <= 10, f"{ex.charges} charges"


def test_the_known_map_checks_a_diagonal_by_the_move_rule():
    """KnownMap.allows / .blocks: a diagonal with a side sensed blocked is refused and blocks a planned path only
    without corner cutting; a cell sensed blocked blocks it under both rules; an unknown side refuses the move."""
    from robot.executor import KnownMap

    known = KnownMap(4, 4)
    known.cells[:] = 0
    known.cells[0, 1] = 1  # the side (1, 0) of the diagonal (0, 0) -> (1, 1)
    path = [(0, 0), (1, 1), (2, 2)]
    assert known.blocks(path, corner_cutting=False) and not known.blocks(path, corner_cutting=True)
    known.cells[2, 2] = 1
    assert known.blocks(path, corner_cutting=True)
    known.cells[0, 1] = -1  # unknown: not seen free
    down_right = next(a for a, (dx, dy) in enumerate(MOVES) if (dx, dy) == (1, 1))
    assert not known.allows((0, 0), down_right, corner_cutting=False)
    assert known.allows((0, 0), down_right, corner_cutting=True)


def test_no_way_home_counts_before_the_first_charge():
    """KnownDistances.safe_distance: before its first charge a robot has no way home (inf), even with its station
    seen free beside it; after it, the way over cells seen free."""
    grid = np.zeros((8, 8), dtype=np.uint8)
    world = World(grid, np.array([[6, 6]]), np.array([[1, 1]]), np.array([[1, 2]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(8, 8), world.targets(), 1, RobotConfig())
    assert ex.distances.safe_distance(ex.body.position, fresh=True) == float("inf")
    ex.tethered = True  # what a charge sets
    assert ex.distances.safe_distance(ex.body.position, fresh=True) == pytest.approx(1.0)
