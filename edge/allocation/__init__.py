"""Task allocation on the APs: the interface, the allocators and the registry.

`make_allocator(name, **options)` builds one of `ALLOCATORS`; MHDQN is the paper's allocator,
the others are baselines (see docs/allocation.md).
"""

from __future__ import annotations

from typing import Any

from edge.allocation.base import (
    Allocation,
    AllocationProblem,
    Allocator,
    CallbackCost,
    CostModel,
    EuclideanCost,
    MatrixCost,
    check_feasible,
    pairwise_costs,
    problem_from_world,
    sequence_cost,
    unreachable_victims,
)

#: Registry names. "mhdqn" is the default in the AP process.
ALLOCATORS: tuple[str, ...] = ("mhdqn", "dqn", "greedy", "auction", "behavior", "nn2opt", "ortools")
DEFAULT_ALLOCATOR = "mhdqn"


def make_allocator(name: str, **options: Any) -> Allocator:
    """Build an allocator by registry name; `options` go to its constructor. Raises ValueError if unknown."""
    key = name.lower().replace("-", "").replace("_", "")
    if key == "greedy":
        from edge.allocation.greedy import GreedyAllocator

        return GreedyAllocator(**options)
    if key in ("mhdqn", "dqn"):
        from edge.allocation.mhdqn import DQNAllocator

        return DQNAllocator(multi_head=(key == "mhdqn"), **options)
    if key == "auction":
        from edge.allocation.auction import AuctionAllocator

        return AuctionAllocator(**options)
    if key == "behavior":
        from edge.allocation.behavior import BehaviorAllocator

        return BehaviorAllocator(**options)
    if key == "nn2opt":
        from edge.allocation.nn2opt import NN2OptAllocator

        return NN2OptAllocator(**options)
    if key == "ortools":
        from edge.allocation.ortools_ref import ORToolsAllocator

        return ORToolsAllocator(**options)
    raise ValueError(f"unknown allocator {name!r}; expected one of {', '.join(ALLOCATORS)}")


__all__ = [
    "ALLOCATORS",
    "DEFAULT_ALLOCATOR",
    "Allocation",
    "AllocationProblem",
    "Allocator",
    "CallbackCost",
    "CostModel",
    "EuclideanCost",
    "MatrixCost",
    "check_feasible",
    "make_allocator",
    "pairwise_costs",
    "problem_from_world",
    "sequence_cost",
    "unreachable_victims",
]
