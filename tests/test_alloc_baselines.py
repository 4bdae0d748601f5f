"""The classical allocators: feasible plans, reported infeasibility, expected orderings of quality."""

from __future__ import annotations

import numpy as np
import pytest

from common.world import generate_map, place_pois
from edge.allocation import AllocationProblem, check_feasible, make_allocator, problem_from_world
from edge.allocation.routes import RouteContext

NAMES = ("greedy", "auction", "behavior", "nn2opt")


@pytest.fixture(scope="module")
def problem() -> AllocationProblem:
    world = place_pois(generate_map("rubble", 48, seed=2), 36, 5, 5, seed=2)
    return problem_from_world(world)


@pytest.mark.parametrize("name", NAMES)
def test_plans_are_feasible_and_complete(problem: AllocationProblem, name: str) -> None:
    a = make_allocator(name).allocate(problem, seed=0)
    assert check_feasible(problem, a) == []
    assert a.unassigned == []
    assert set(a.assigned_victims(problem.n_victims)) == set(range(problem.n_victims))
    assert len(a.estimated_cost) == problem.n_robots


def test_nn2opt_improves_on_greedy(problem: AllocationProblem) -> None:
    g = make_allocator("greedy").allocate(problem)
    n = make_allocator("nn2opt", time_limit_s=5.0).allocate(problem)
    assert n.total_cost <= g.total_cost + 1e-9


def test_auction_is_seeded(problem: AllocationProblem) -> None:
    a1 = make_allocator("auction").allocate(problem, seed=1)
    a2 = make_allocator("auction").allocate(problem, seed=1)
    a3 = make_allocator("auction").allocate(problem, seed=2)
    assert a1.sequences == a2.sequences
    assert a1.info["order"] != a3.info["order"]


def test_behavior_duplicates_work_with_short_range(problem: AllocationProblem) -> None:
    local = make_allocator("behavior", comm_range=0.0).allocate(problem)
    wide = make_allocator("behavior", comm_range=1e9).allocate(problem)
    assert local.info["duplicates"] >= wide.info["duplicates"]
    assert local.info["duplicates"] > 0
    assert check_feasible(problem, local) == []  # duplicates allowed, energy rules still hold


def test_ortools_reference_is_feasible_and_not_worse_than_greedy(problem: AllocationProblem) -> None:
    pytest.importorskip("ortools")
    o = make_allocator("ortools", time_limit_s=1.5).allocate(problem)
    n = make_allocator("greedy").allocate(problem)
    assert check_feasible(problem, o) == []
    assert o.unassigned == []
    assert o.total_cost <= n.total_cost + 1e-6


@pytest.mark.parametrize("name", NAMES + ("ortools",))
def test_infeasible_inputs_are_reported(name: str) -> None:
    if name == "ortools":
        pytest.importorskip("ortools")
    # Victim 1 lies 200 away from the only station; zero-station problem below.
    p = AllocationProblem(np.array([[0.0, 0.0]]), np.array([100.0]), np.array([[5.0, 0.0], [200.0, 0.0]]),
                          np.array([[0.0, 0.0]]), np.zeros(2, bool))
    opts = {"time_limit_s": 0.5} if name == "ortools" else {}
    a = make_allocator(name, **opts).allocate(p)
    assert a.unassigned == [1] and 1 in a.reasons
    assert check_feasible(p, a) == []
    p0 = AllocationProblem(np.array([[0.0, 0.0]]), np.array([100.0]), np.array([[5.0, 0.0], [90.0, 0.0]]),
                           np.zeros((0, 2)), np.zeros(2, bool))
    a0 = make_allocator(name, **opts).allocate(p0)
    assert 1 in a0.unassigned and "no charging station" in a0.reasons[1]
    assert check_feasible(p0, a0) == []


def test_route_context_inserts_stations() -> None:
    p = AllocationProblem(np.array([[0.0, 0.0]]), np.array([100.0]),
                          np.array([[10.0, 0.0], [12.0, 0.0], [14.0, 0.0], [16.0, 0.0]]),
                          np.array([[0.0, 0.0]]), np.zeros(4, bool))
    seq, cost = RouteContext(p).with_stations(0, [0, 1, 2, 3])
    assert 4 in seq and [t for t in seq if t < 4] == [0, 1, 2, 3]
    assert cost > 16.0
