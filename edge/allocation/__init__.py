"""Task allocation on the APs: the interface, the allocators and the registry.

`make_allocator(name, **options)` builds one of `ALLOCATORS`; MHDQN is the paper's allocator,
the others are baselines (see docs/allocation.md). `allocator_options(cfg.allocation, cfg.seed)`
gives the options a mission's config asks for.
"""

from __future__ import annotations

from typing import Any

from common.config import AllocationConfig
from common.names import ALLOCATORS
from edge.allocation.auction import AuctionAllocator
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
from edge.allocation.behavior import BehaviorAllocator
from edge.allocation.greedy import GreedyAllocator
from edge.allocation.nn2opt import NN2OptAllocator
from edge.allocation.ortools_ref import ORToolsAllocator  # OR-Tools itself is imported only when it solves

#: Registry names (common.names). "mhdqn" is the default in the AP process.
DEFAULT_ALLOCATOR = "mhdqn"
#: "mhdqn-travel": the paper's MHDQN made to see travel (reward shaping, travel as an input, and the policy's plan
#: as the start of a local search). Measured beside the paper's in docs/allocation.md.
TRAVEL_VARIANT: dict[str, Any] = {"travel_weight": 1.0, "observe_travel": True, "local_search": True}


def _key(name: str) -> str:
    return name.lower().replace("-", "").replace("_", "")


def allocator_options(allocation: AllocationConfig, seed: int) -> dict[str, Any]:
    """The `make_allocator(allocation.algorithm, **options)` options for a mission's `allocation` section.

    MHDQN/DQN: budgets in robot decisions (`pretrain_steps`, `further_steps`), so the same seed gives the
    same plan on any machine; `pretrain_seconds` becomes a wall-clock cap on each training (reported in
    `Allocation.info["training"]` when it acts). The other allocators take no options from the config.
    """
    if _key(allocation.algorithm) in ("mhdqn", "dqn", "mhdqntravel"):
        return {"seed": seed, "pretrain_steps": allocation.pretrain_steps,
                "fine_tune_steps": allocation.further_steps, "train_seconds": allocation.pretrain_seconds}
    return {}


def make_allocator(name: str, **options: Any) -> Allocator:
    """Build an allocator by registry name; `options` go to its constructor. Raises ValueError if unknown."""
    key = _key(name)
    if key == "greedy":
        return GreedyAllocator(**options)
    if key in ("mhdqn", "dqn", "mhdqntravel"):
        # torch-only: a greedy or auction AP never loads torch (and starts in a fraction of the time)
        from edge.allocation.mhdqn import DQNAllocator

        if key == "mhdqntravel":  # beyond the paper: see docs/allocation.md, "mhdqn-travel"
            options = {**TRAVEL_VARIANT, **options}
        return DQNAllocator(multi_head=(key != "dqn"), **options)
    if key == "auction":
        return AuctionAllocator(**options)
    if key == "behavior":
        return BehaviorAllocator(**options)
    if key == "nn2opt":
        return NN2OptAllocator(**options)
    if key == "ortools":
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
    "allocator_options",
    "check_feasible",
    "make_allocator",
    "pairwise_costs",
    "problem_from_world",
    "sequence_cost",
    "unreachable_victims",
]
