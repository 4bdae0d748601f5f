"""Classical pathfinders, with the same move rule and costs as the rest of bjot (see common.world).

- `astar` lives in common.pathfinding: A* on the full map, the reference for path ratios.
- `AStarReplanner`: map-free A* that plans on what the robot has sensed, unknown cells taken
  as free, and replans when a sensed obstacle blocks its plan (D* Lite-like behaviour, plain
  A* per replan). It is a robot pathfinder: it sees the world only through `common.world.sense`.

Every pathfinder carries the move rule it plans with (`corner_cutting`, default False: a diagonal
needs both orthogonal cells it passes free), the rule of the world the robot drives in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from common.pathfinding import action_between, astar
from common.world import MOVES


@dataclass
class AStarReplanner:
    """A* on the sensed map (unknown = free), replanned when the plan meets a sensed obstacle.

    `known` holds -1 unknown, 0 free, 1 obstacle. The robot calls `observe` with its sensor
    bits at every cell, then `next_action`. `expanded` counts the cells every replan examined.
    """

    width: int
    height: int
    corner_cutting: bool = False
    known: np.ndarray = field(init=False)
    plan: list[tuple[int, int]] = field(default_factory=list, init=False)
    goal: tuple[int, int] | None = field(default=None, init=False)
    expanded: int = field(default=0, init=False)
    replans: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.known = np.full((self.height, self.width), -1, dtype=np.int8)

    def observe(self, pos: tuple[int, int], bits: np.ndarray) -> list[tuple[int, int]]:
        """Record the sensor reading at `pos`; returns newly seen obstacle cells (in bounds)."""
        x, y = pos
        self.known[y, x] = 0
        new_obstacles = []
        for k, (dx, dy) in enumerate(MOVES):
            nx, ny = x + dx, y + dy
            if 0 <= nx < self.width and 0 <= ny < self.height:
                value = int(bits[k])
                if value and self.known[ny, nx] != 1:
                    new_obstacles.append((nx, ny))
                self.known[ny, nx] = value
        return new_obstacles

    def set_goal(self, goal: tuple[int, int]) -> None:
        self.goal = (int(goal[0]), int(goal[1]))
        self.plan = []

    def next_action(self, pos: tuple[int, int]) -> int | None:
        """The next move toward the goal, or None if the goal is unreachable on the known map."""
        assert self.goal is not None, "set_goal first"
        pos = (int(pos[0]), int(pos[1]))
        if pos == self.goal:
            return None
        if not self.plan or self.plan[0] != pos or self._blocked(self.plan):
            result = astar((self.known == 1).astype(np.uint8), pos, self.goal, corner_cutting=self.corner_cutting)
            self.expanded += result.expanded
            self.replans += 1
            if not result.found:
                self.plan = []
                return None
            self.plan = result.path
        nxt = self.plan[1]
        self.plan = self.plan[1:]
        return action_between(pos, nxt)

    def _blocked(self, plan: list[tuple[int, int]]) -> bool:
        """A sensed obstacle on the plan: on a cell of it or, without corner cutting, beside one of its diagonals."""
        if any(self.known[y, x] == 1 for x, y in plan):
            return True
        if self.corner_cutting:
            return False
        return any(a[0] != b[0] and a[1] != b[1] and (self.known[a[1], b[0]] == 1 or self.known[b[1], a[0]] == 1)
                   for a, b in zip(plan, plan[1:], strict=False))

    def estimate(self, a: tuple[int, int], b: tuple[int, int]) -> float:
        """Path length from a to b on the known map (unknown free); inf if known to be blocked."""
        result = astar((self.known == 1).astype(np.uint8), a, b, corner_cutting=self.corner_cutting)
        return result.length


class Pathfinder(Protocol):
    """What the robot process drives: a map-free pathfinder fed only by the 8-cell sensor.

    Per target: `set_goal`, then per cell `next_action(pos, bits, battery)` until it returns
    None (arrived or given up). `record_step` is the online-learning hook (a no-op for A*).
    """

    name: str
    corner_cutting: bool  # the move rule it plans with: the world's

    def set_goal(self, pos: tuple[int, int], goal: tuple[int, int], battery: float) -> None: ...

    def next_action(self, pos: tuple[int, int], bits: np.ndarray, battery: float) -> int | None: ...

    def record_step(self, pos: tuple[int, int], action: int, next_pos: tuple[int, int],
                    next_bits: np.ndarray, battery: float, arrived: bool) -> None: ...

    def expanded_cells(self) -> int: ...

    def warm_up(self) -> None:
        """Load what the first move would otherwise wait for (called before any task arrives)."""


class AStarReplanPathfinder:
    """`AStarReplanner` behind the `Pathfinder` interface (the map-free classical baseline)."""

    name = "astar-replan"

    def __init__(self, width: int, height: int, *, corner_cutting: bool = False) -> None:
        self.corner_cutting = bool(corner_cutting)
        self.planner = AStarReplanner(width, height, self.corner_cutting)

    def set_goal(self, pos: tuple[int, int], goal: tuple[int, int], battery: float) -> None:
        self.planner.set_goal(goal)

    def next_action(self, pos: tuple[int, int], bits: np.ndarray, battery: float) -> int | None:
        self.planner.observe(pos, bits)
        return self.planner.next_action(pos)

    def record_step(self, pos: tuple[int, int], action: int, next_pos: tuple[int, int],
                    next_bits: np.ndarray, battery: float, arrived: bool) -> None:
        return None

    def expanded_cells(self) -> int:
        return self.planner.expanded

    def warm_up(self) -> None:
        return None
