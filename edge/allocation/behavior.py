"""Behavior-based allocation, ALLIANCE-like (the paper's behavior-based baseline, ref [12]).

Each robot knows the victims' positions but decides alone, with local information only: it
hears which victims other robots have claimed or rescued only from robots within `comm_range`
(at its decision times, from their last reached point). Motivation: it takes the cheapest victim
(a station inserted when needed) that it does not know to be rescued and that no robot it heard
from is doing; impatience: a claim it heard more than `impatience` travel units ago no longer
holds it back (ALLIANCE's impatience to take over a stalled task). Robots that have not heard of
each other duplicate work: a robot that reaches a victim someone else rescued has wasted the trip
(counted in `info["duplicates"]`, and the victim id appears in two sequences).

Simulated in travel-time order (speed 1). Deterministic.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from edge.allocation.base import Allocation, AllocationProblem, sequence_cost, unreachable_victims
from edge.allocation.routes import RouteContext


@dataclass
class BehaviorAllocator:
    comm_range: float = 10.0  # cells
    impatience: float = 60.0  # travel units after which a heard claim no longer holds a robot back
    wait: float = 5.0  # how long a robot with only claimed tasks waits before deciding again
    name: str = "behavior"

    def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
        ctx = RouteContext(problem)
        n, v = problem.n_robots, problem.n_victims
        reasons = unreachable_victims(problem)
        targets = problem.targets()
        truth = problem.visited.copy()
        for i in reasons:
            truth[i] = True  # nobody can take it: treat as not a task
        known = np.tile(truth, (n, 1))  # known[r, i]: robot r knows victim i is rescued
        claims: list[dict[int, tuple[int, float]]] = [{} for _ in range(n)]
        energy = problem.robot_energy.astype(np.float64).copy()
        row = [problem.robot_row(r) for r in range(n)]
        pos = problem.robot_positions.copy()
        heading: list[int | None] = [None] * n
        seqs: list[list[int]] = [[] for _ in range(n)]
        duplicates = 0
        events = [(0.0, r) for r in range(n)]
        heapq.heapify(events)
        finished = np.zeros(n, dtype=bool)
        guard = 50 * (v + n) + 1000
        while events and guard > 0:
            guard -= 1
            t, r = heapq.heappop(events)
            target = heading[r]
            if target is not None:  # arrival
                if truth[target]:
                    duplicates += 1
                truth[target] = True
                known[r, target] = True
                claims[r].pop(target, None)
                pos[r] = targets[target]
                heading[r] = None
            # Local communication: robots within range share what they know.
            for j in range(n):
                if j != r and math.dist(pos[r], pos[j]) <= self.comm_range:
                    known[r] |= known[j]
                    known[j] |= known[r]
                    for k, c in claims[j].items():
                        if c[0] != r and (k not in claims[r] or claims[r][k][1] < c[1]):
                            claims[r][k] = c
            open_tasks = [i for i in range(v) if not known[r, i]]
            if not open_tasks:
                finished[r] = True
                continue
            free = [i for i in open_tasks
                    if i not in claims[r] or claims[r][i][0] == r or t - claims[r][i][1] > self.impatience]
            best = None
            for i in free:
                leg = ctx.leg(float(energy[r]), row[r], i)
                if leg is not None and (best is None or (leg.cost, i) < (best[0].cost, best[1])):
                    best = (leg, i)
            if best is None:
                if len(free) < len(open_tasks):  # only tasks others claimed: wait, then decide again
                    heapq.heappush(events, (t + self.wait, r))
                else:
                    finished[r] = True
                continue
            leg, victim = best
            claims[r][victim] = (r, t)
            for j in range(n):  # announce the claim to robots in range
                if j != r and math.dist(pos[r], pos[j]) <= self.comm_range:
                    claims[j][victim] = (r, t)
            seqs[r].extend(leg.path)
            energy[r], row[r] = leg.energy, victim
            heading[r] = victim
            heapq.heappush(events, (t + leg.cost, r))
        for i in range(v):
            if not truth[i] and i not in reasons:
                reasons[i] = f"victim {i}: no robot took it (local information only)"
        return Allocation(self.name, seqs, [sequence_cost(problem, r, s) for r, s in enumerate(seqs)],
                          sorted(reasons), reasons, info={"duplicates": duplicates, "allow_duplicates": True})
