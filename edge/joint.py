"""Joint training on the AP (paper Algorithm 1, lines 16-18): the robots' CCQ models, rolled out on
the AP's knowledge map, give path costs; the allocator is trained further with them (no b_re).

Pure logic (no Zenoh): the AP process and the fig4c experiment both use it.

- `KnowledgeMap`: the obstacle cells robots reported; unknown cells are free (the AP never gets the map).
- `fleet_model`: the mean of the received models' weights. Every robot fine-tunes the same shipped
  checkpoint, so their weights stay close and the mean is a fair "fleet" policy for costs *(choice)*.
- `ccq_cost_matrix`: CCQ rollouts between every robot/target point and its `k` nearest targets; a
  rollout that does not arrive costs the A* length on the knowledge map (what a replanning robot
  would walk) times a penalty; farther pairs cost Euclidean × the median ratio the rollouts showed.
- `evaluate_allocation`: a plan's travel, energy and success under a cost model (the energy rules
  without b_re), so the pre-trained and the further-trained plans compare side by side.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.pathfinding import astar
from common.world import FULL_ENERGY, euclidean
from edge.allocation import Allocation, AllocationProblem, MatrixCost, check_feasible, sequence_cost

#: rollout(weights, grid, start, goal, battery, max_steps) -> (cells, length, reached)
Rollout = Callable[[Mapping[str, np.ndarray], np.ndarray, tuple[int, int], tuple[int, int], float, int],
                   tuple[list[tuple[int, int]], float, bool]]

UNREACHED_PENALTY = 1.25


@dataclass
class KnowledgeMap:
    """The AP's map: obstacles robots reported, everything else taken as free."""

    width: int
    height: int
    grid: np.ndarray = field(init=False)
    reports: int = field(default=0, init=False)
    #: cells robots reported seen free (a way over them is known: relocations, `edge/relocation.py`)
    seen_free: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.grid = np.zeros((self.height, self.width), dtype=np.uint8)
        self.seen_free = np.zeros((self.height, self.width), dtype=bool)

    def add_free(self, free: np.ndarray) -> int:
        """Mark cells (x, y) robots reported seen free; returns how many were new. Off-map cells are ignored."""
        cells = np.asarray(free, dtype=np.int64).reshape(-1, 2)
        ok = (cells[:, 0] < self.width) & (cells[:, 1] < self.height) & (cells >= 0).all(axis=1)
        cells = cells[ok]
        before = int(self.seen_free.sum())
        self.seen_free[cells[:, 1], cells[:, 0]] = True
        return int(self.seen_free.sum()) - before

    def known_blocked(self) -> np.ndarray:
        """1 where no robot has reported the cell seen free (or one reported it blocked): ways on the rest are known."""
        return ((~self.seen_free) | (self.grid == 1)).astype(np.uint8)

    def add(self, obstacles: np.ndarray) -> int:
        """Mark reported obstacle cells (x, y); returns how many were new."""
        cells = np.asarray(obstacles, dtype=np.int64).reshape(-1, 2)
        ok = (cells[:, 0] < self.width) & (cells[:, 1] < self.height) & (cells >= 0).all(axis=1)
        cells = cells[ok]
        before = int(self.grid.sum())
        self.grid[cells[:, 1], cells[:, 0]] = 1
        self.reports += 1
        return int(self.grid.sum()) - before

    @property
    def known_obstacles(self) -> int:
        return int(self.grid.sum())


def fleet_model(models: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Element-wise mean of models with the same tensors."""
    if not models:
        raise ValueError("fleet_model needs at least one model")
    names = list(models[0])
    return {n: np.mean([np.asarray(m[n], dtype=np.float32) for m in models], axis=0) for n in names}


@dataclass
class CostMatrixResult:
    points: np.ndarray
    matrix: np.ndarray
    rollouts: int
    reached: int
    ratio_median: float
    seconds: float = 0.0
    estimates: dict[tuple[tuple[int, int], tuple[int, int]], float] = field(default_factory=dict)

    def cost_model(self) -> MatrixCost:
        return MatrixCost(self.points, self.matrix, fallback_factor=self.ratio_median)


def ccq_cost_matrix(weights: Mapping[str, np.ndarray], grid: np.ndarray, points: np.ndarray, n_targets_from: int,
                    rollout: Rollout, k_nearest: int = 10, max_steps: int | None = None, *,
                    corner_cutting: bool = False, clock: Callable[[], float] | None = None) -> CostMatrixResult:
    """Path costs between `points` by CCQ rollouts on `grid`.

    `rollout` must roll out under the move rule `corner_cutting` (e.g. `functools.partial(rollout_path,
    corner_cutting=...)`); the A* length of a rollout that does not arrive is taken under it too.

    Rows are every point; columns that get rollouts are the points from index `n_targets_from` on
    (the targets); each row rolls out to its `k_nearest` targets by Euclidean distance.
    """
    import time

    clock = clock or time.monotonic  # the AP passes its own (how long the rollouts took, for the report)
    t0 = clock()
    pts = np.asarray(points, dtype=np.int64).reshape(-1, 2)
    n = len(pts)
    h, w = grid.shape
    budget = max_steps or 4 * (w + h)
    matrix = np.full((n, n), np.nan)
    np.fill_diagonal(matrix, 0.0)
    ratios: list[float] = []
    rollouts = reached = 0
    estimates = {}
    targets = np.arange(n_targets_from, n)
    for i in range(n):
        d = np.hypot(*(pts[targets] - pts[i]).T)
        for j in targets[np.argsort(d)][: k_nearest + 1]:
            if i == j or not np.isnan(matrix[i, j]):
                continue
            a, b = (int(pts[i][0]), int(pts[i][1])), (int(pts[j][0]), int(pts[j][1]))
            _, length, ok = rollout(weights, grid, a, b, FULL_ENERGY, budget)
            rollouts += 1
            if ok:
                reached += 1
            else:
                length = astar(grid, a, b, corner_cutting=corner_cutting).length * UNREACHED_PENALTY
            if math.isfinite(length):
                matrix[i, j] = length
                estimates[(a, b)] = length
                straight = euclidean(a, b)
                if straight > 0 and ok:
                    ratios.append(length / straight)
    ratio = statistics.median(ratios) if ratios else 1.0
    return CostMatrixResult(pts.astype(np.float64), matrix, rollouts, reached, ratio,
                            seconds=clock() - t0, estimates=estimates)


def evaluate_allocation(problem: AllocationProblem, allocation: Allocation) -> dict[str, Any]:
    """Travel, energy and success of a plan under `problem.cost` (battery must never go below zero)."""
    travel = [sequence_cost(problem, r, s) for r, s in enumerate(allocation.sequences)]
    n_v = problem.n_victims
    rescues = sum(problem.rescue_of(t) for s in allocation.sequences for t in s if t < n_v)
    assigned = set(allocation.assigned_victims(n_v))
    wanted = [v for v in range(n_v) if not problem.visited[v]]
    violations = check_feasible(problem, allocation, rules=False)
    return {
        "algorithm": allocation.algorithm,
        "total_travel": round(float(sum(travel)), 3),
        "energy": round(float(sum(travel) + rescues), 3),
        "victims_assigned": len(assigned & set(wanted)),
        "success_rate": len(assigned & set(wanted)) / max(1, len(wanted)),
        "feasible": not violations,
        "violations": violations[:5],
        "tasks_per_robot": allocation.tasks_per_robot(n_v),
    }
