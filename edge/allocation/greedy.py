"""Greedy nearest-neighbour allocation with charging-station insertion (the first real allocator).

The robot with the least accumulated travel (or each robot in turn, ``order="round_robin"``)
takes the nearest unclaimed victim that the energy rules allow from its current state. If none
is allowed it inserts a station first: the reachable station ``s`` and victim ``v`` (allowed
from ``s`` with a full battery) that minimise ``travel(here, s) + travel(s, v)``. A robot with
neither option is done. Deterministic: ties go to the lower robot index / target id.

Victims that no robot can take from any state are reported in `Allocation.unassigned` with a
reason, never looped on. Every step reduces the unclaimed set or retires a robot, so the loop
ends after at most V + N iterations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.allocation.base import ENERGY_EPS, Allocation, AllocationProblem, sequence_cost, unreachable_victims


def victims_allowed(problem: AllocationProblem, energy: float, row: int, candidates: np.ndarray) -> np.ndarray:
    """Boolean mask over `candidates` (victim ids): allowed from (energy, row) under the energy rules."""
    if candidates.size == 0:
        return np.zeros(0, dtype=bool)
    dist, sdist = problem.distances(), problem.station_distance()
    left = energy - dist[row, candidates] - problem.rescue_vector()[candidates]
    return np.isfinite(left) & (left - problem.reserve >= sdist[candidates] - ENERGY_EPS)


def stations_allowed(problem: AllocationProblem, energy: float, row: int) -> np.ndarray:
    """Station target ids reachable from (energy, row) with the battery staying above the reserve."""
    v = problem.n_victims
    ids = np.arange(v, problem.n_targets)
    if ids.size == 0:
        return ids
    d = problem.distances()[row, ids]
    return ids[np.isfinite(d) & (energy - d >= problem.reserve - ENERGY_EPS)]


@dataclass
class GreedyAllocator:
    """Nearest-neighbour with station insertion; `order` is 'least_cost' or 'round_robin'."""

    order: str = "least_cost"
    name: str = "greedy"

    def __post_init__(self) -> None:
        if self.order not in ("least_cost", "round_robin"):
            raise ValueError(f"unknown greedy order {self.order!r} (least_cost or round_robin)")

    def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
        n, v = problem.n_robots, problem.n_victims
        dist = problem.distances()
        reasons = unreachable_victims(problem)
        unclaimed = np.array([i for i in range(v) if not problem.visited[i] and i not in reasons], dtype=np.int64)
        seqs: list[list[int]] = [[] for _ in range(n)]
        energy = problem.robot_energy.astype(np.float64).copy()
        row = np.array([problem.robot_row(r) for r in range(n)], dtype=np.int64)
        acc = np.zeros(n)
        active = np.ones(n, dtype=bool)
        turn = 0
        while unclaimed.size and active.any():
            if self.order == "least_cost":
                r = int(np.flatnonzero(active)[np.argmin(acc[active])])
            else:
                while not active[turn % n]:
                    turn += 1
                r = turn % n
                turn += 1
            here = int(row[r])
            ok = victims_allowed(problem, float(energy[r]), here, unclaimed)
            if ok.any():
                cands = unclaimed[ok]
                target = int(cands[np.argmin(dist[here, cands])])
                path = [target]
            else:
                best: tuple[float, int, int] | None = None
                for s in stations_allowed(problem, float(energy[r]), here):
                    okv = victims_allowed(problem, problem.full_energy, int(s), unclaimed)
                    if not okv.any():
                        continue
                    cands = unclaimed[okv]
                    total = dist[here, s] + dist[s, cands]
                    k = int(np.argmin(total))
                    key = (float(total[k]), int(s), int(cands[k]))
                    if best is None or key < best:
                        best = key
                if best is None:
                    active[r] = False
                    continue
                path = [best[1], best[2]]
                target = best[2]
            for t in path:
                acc[r] += dist[here, t]
                energy[r] = problem.full_energy if problem.is_station(t) else (
                    energy[r] - dist[here, t] - problem.rescue_of(t))
                here = t
                seqs[r].append(int(t))
            row[r] = here
            unclaimed = unclaimed[unclaimed != target]
        for i in unclaimed.tolist():
            reasons[int(i)] = (
                f"victim {i}: no robot can reach it under the energy rules from its current battery "
                f"(none can reach a station from which it is allowed)"
            )
        return Allocation(
            algorithm=self.name,
            sequences=seqs,
            estimated_cost=[sequence_cost(problem, r, s) for r, s in enumerate(seqs)],
            unassigned=sorted(reasons),
            reasons=reasons,
        )
