"""The names a mission config can choose from, each defined once: the config validates against these
Literals, the CLI offers them as choices, and the registries (allocators, pathfinders, map generators,
recovery methods) are keyed by them."""

from __future__ import annotations

from typing import Literal, get_args

__all__ = [
    "ALLOCATORS",
    "MAP_KINDS",
    "PATHFINDERS",
    "RECOVERY_METHODS",
    "AllocatorName",
    "MapKind",
    "PathfinderName",
    "RecoveryMethod",
]

AllocatorName = Literal["mhdqn", "mhdqn-travel", "dqn", "greedy", "auction", "behavior", "nn2opt", "ortools"]
"""MHDQN is the paper's allocator (the default); the others are baselines (docs/allocation.md)."""
PathfinderName = Literal["ccq", "ccq-memory", "astar-replan"]
"""A robot's pathfinder: CCQ (the paper's), CCQ with a memory of visits, or A* replanned on the sensed map."""
MapKind = Literal["rubble", "city", "random"]
"""The map generators of common.world."""
RecoveryMethod = Literal["retransmit", "fec", "peer_mean", "fallback"]
"""Ways to fill a model's lost chunks, tried in the configured order (common.chunks.recover)."""

ALLOCATORS: tuple[AllocatorName, ...] = get_args(AllocatorName)
PATHFINDERS: tuple[PathfinderName, ...] = get_args(PathfinderName)
MAP_KINDS: tuple[MapKind, ...] = get_args(MapKind)
RECOVERY_METHODS: tuple[RecoveryMethod, ...] = get_args(RecoveryMethod)
