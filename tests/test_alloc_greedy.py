"""The allocation interface and the greedy allocator: energy rules, station insertion, infeasible inputs."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import InfeasibleError
from common.world import FULL_ENERGY, generate_map, place_pois
from edge.allocation import (
    Allocation,
    AllocationProblem,
    CallbackCost,
    EuclideanCost,
    MatrixCost,
    check_feasible,
    make_allocator,
    problem_from_world,
    sequence_cost,
    unreachable_victims,
)
from edge.allocation.greedy import GreedyAllocator


def line_problem(victims: list[float], stations: list[float], energy: float = FULL_ENERGY, **kw) -> AllocationProblem:
    return AllocationProblem(
        robot_positions=np.array([[0.0, 0.0]]),
        robot_energy=np.array([energy]),
        victims=np.array([[x, 0.0] for x in victims]).reshape(-1, 2),
        stations=np.array([[x, 0.0] for x in stations]).reshape(-1, 2),
        visited=np.zeros(len(victims), dtype=bool),
        **kw,
    )


def test_greedy_nearest_first_and_feasible() -> None:
    p = line_problem([5, 10, 15], [0])
    a = GreedyAllocator().allocate(p)
    assert a.sequences == [[0, 1, 2]] or a.sequences[0][:1] == [0]
    assert check_feasible(p, a) == []
    assert a.unassigned == []
    assert a.estimated_cost[0] == pytest.approx(sequence_cost(p, 0, a.sequences[0]))


def test_greedy_inserts_a_station_when_battery_runs_low() -> None:
    # Each rescue budgets 20: after 3 rescues around x=10 the battery is 100 - 10 - 60 = 30 < reserve + rescue.
    p = line_problem([10, 11, 12, 13, 14], [0])
    a = GreedyAllocator().allocate(p)
    seq = a.sequences[0]
    assert 5 in seq, "a station (id V=5) must be inserted"
    assert sorted(t for t in seq if t < 5) == [0, 1, 2, 3, 4]
    assert check_feasible(p, a) == []


def test_b_re_is_a_fraction_and_is_respected() -> None:
    p = line_problem([30], [0], b_re=0.5)  # 100 - 30 - 20 = 50 >= 50 reserve, but + 30 back to station fails
    a = GreedyAllocator().allocate(p)
    assert a.unassigned == [0] and "too far" in a.reasons[0]
    p2 = line_problem([30], [0], b_re=0.2)  # 50 - 20 = 30 >= 30 to the station
    assert GreedyAllocator().allocate(p2).sequences == [[0]]
    with pytest.raises(ValueError):
        line_problem([1], [0], b_re=20.0)


def test_victim_beyond_one_battery_is_unassigned_with_reason() -> None:
    p = line_problem([5, 200], [0])
    a = GreedyAllocator().allocate(p)
    assert a.sequences == [[0]]
    assert a.unassigned == [1] and "victim 1" in a.reasons[1]
    assert check_feasible(p, a) == []


def test_zero_stations_assigns_within_one_battery_and_reports_the_rest() -> None:
    p = line_problem([10, 20, 30, 40, 50], [])
    a = GreedyAllocator().allocate(p)
    assert check_feasible(p, a) == []
    assert len(a.sequences[0]) >= 1
    assert set(a.unassigned) | set(a.sequences[0]) == {0, 1, 2, 3, 4}
    assert all("no charging station" in a.reasons[i] or "no robot" in a.reasons[i] for i in a.unassigned)


def test_robot_too_low_to_reach_a_station_reports_unassigned() -> None:
    p = line_problem([50], [40], energy=25.0)  # cannot reach the station with the 20 reserve
    a = GreedyAllocator().allocate(p)
    assert a.sequences == [[]] and a.unassigned == [0]


def test_visited_victims_are_not_assigned() -> None:
    p = line_problem([5, 6, 7], [0])
    p.visited[:] = [True, False, True]
    a = GreedyAllocator().allocate(p)
    assert a.sequences == [[1]]
    assert check_feasible(p, a) == []


def test_check_feasible_reports_violations() -> None:
    p = line_problem([10, 60], [0])
    bad = Allocation("x", [[1, 0, 0]], [0.0])
    msgs = check_feasible(p, bad)
    assert any("energy rules" in m for m in msgs)
    assert any("twice" in m for m in msgs)
    missing = Allocation("x", [[]], [0.0])
    assert any("neither assigned" in m for m in check_feasible(p, missing))
    assert check_feasible(p, Allocation("x", [[], []], [0, 0]))  # wrong robot count


def test_greedy_on_a_generated_world_is_deterministic_and_complete() -> None:
    world = place_pois(generate_map("rubble", 48, seed=3), 48, 6, 6, seed=3)
    p = problem_from_world(world)
    a1 = GreedyAllocator().allocate(p)
    a2 = make_allocator("greedy").allocate(problem_from_world(world))
    assert a1.sequences == a2.sequences
    assert a1.unassigned == []
    assert check_feasible(p, a1) == []
    assert sorted(a1.assigned_victims(48)) == list(range(48))
    rr = GreedyAllocator(order="round_robin").allocate(p)
    assert check_feasible(p, rr) == [] and rr.unassigned == []


def test_greedy_with_path_length_matrix() -> None:
    world = place_pois(generate_map("rubble", 32, seed=1), 20, 4, 4, seed=1)
    pts = np.concatenate([world.victims, world.stations, world.robot_starts])
    cost = MatrixCost.from_grid(world.grid, pts)
    p = problem_from_world(world, cost=cost)
    a = GreedyAllocator().allocate(p)
    assert check_feasible(p, a) == []
    eu = problem_from_world(world)
    assert a.total_cost >= GreedyAllocator().allocate(eu).total_cost * 0.8


def test_cost_models() -> None:
    pts = np.array([[0, 0], [3, 4]])
    m = MatrixCost(pts, np.array([[0, 7.0], [7.0, 0]]), fallback_factor=2.0)
    assert m.cost(pts[0], pts[1]) == 7.0
    assert m.cost(np.array([0, 0]), np.array([0, 1])) == 2.0  # fallback
    assert np.allclose(m.pairwise(pts, np.array([[3, 4], [6, 8]])), [[7.0, 20.0], [0.0, 10.0]])
    calls = []
    cb = CallbackCost(lambda a, b: calls.append(1) or 1.5)
    assert cb.cost(pts[0], pts[1]) == 1.5 and cb.cost(pts[0], pts[1]) == 1.5 and len(calls) == 1
    assert EuclideanCost().cost(pts[0], pts[1]) == 5.0
    p = line_problem([1, 2], [0], cost=cb)
    assert GreedyAllocator().allocate(p).sequences[0]


def test_unreachable_with_no_path() -> None:
    grid = np.zeros((8, 8), dtype=np.uint8)
    grid[:, 4] = 1
    pts = np.array([[0, 0], [6, 6], [1, 1]])
    cost = MatrixCost.from_grid(grid, pts)
    p = AllocationProblem(np.array([[1.0, 1.0]]), np.array([100.0]), np.array([[6, 6]]), np.array([[0, 0]]),
                          np.zeros(1, bool), cost=cost)
    reasons = unreachable_victims(p)
    assert 0 in reasons and "no path" in reasons[0]


def test_registry_rejects_unknown() -> None:
    with pytest.raises(ValueError):
        make_allocator("nope")
    assert issubclass(InfeasibleError, ValueError)
