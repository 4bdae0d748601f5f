"""Classical heuristic: nearest-neighbour construction + 2-opt and relocate, with station insertion.

1. Construction: the greedy allocator (nearest neighbour with station insertion) splits the
   victims among the robots.
2. Improvement, until no move helps or `time_limit_s` passes: per robot, 2-opt reversals of its
   victim order; between robots, moving one victim to the best position of another route, and
   swapping two victims of two routes. Every
   candidate is costed with stations re-inserted (`RouteContext.with_stations`), so each accepted
   route stays feasible under the energy rules. Open routes: a robot ends at its last victim.
Deterministic.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from edge.allocation.base import Allocation, AllocationProblem
from edge.allocation.greedy import GreedyAllocator
from edge.allocation.routes import RouteContext


@dataclass
class NN2OptAllocator:
    time_limit_s: float = 10.0
    relocate: bool = True
    name: str = "nn2opt"

    def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
        start = time.perf_counter()
        ctx = RouteContext(problem)
        base = GreedyAllocator().allocate(problem)
        seqs, est, passes = search_from(ctx, base.sequences, deadline=start + self.time_limit_s,
                                        relocate=self.relocate)
        return Allocation(self.name, seqs, est, list(base.unassigned), dict(base.reasons),
                          info={"passes": passes, "greedy_cost": base.total_cost,
                                "wall_s": time.perf_counter() - start})


def search_from(ctx: RouteContext, sequences: list[list[int]], deadline: float, relocate: bool = True
                ) -> tuple[list[list[int]], list[float], int]:
    """`local_search` on the victim orders of `sequences` (stations dropped, then re-inserted): the improved
    sequences, their costs and the passes made. Every start must be feasible (finite route costs)."""
    orders = [[t for t in seq if t < ctx.v] for seq in sequences]
    costs = [ctx.route_cost(r, o) for r, o in enumerate(orders)]
    passes = local_search(ctx, orders, costs, deadline=deadline, relocate=relocate)
    seqs, est = [], []
    for r, o in enumerate(orders):
        out = ctx.with_stations(r, o)
        assert out is not None  # every accepted move kept the route feasible
        seqs.append(out[0])
        est.append(out[1])
    return seqs, est, passes


def local_search(ctx: RouteContext, orders: list[list[int]], costs: list[float], deadline: float,
                 relocate: bool = True) -> int:
    """Improve victim orders in place (2-opt per robot, then relocations between robots) until no move helps or
    `deadline` (time.perf_counter) passes; `costs` are kept in step. Returns the passes made."""

    def timed_out() -> bool:
        return time.perf_counter() > deadline

    improved, passes = True, 0
    while improved and not timed_out():
        improved = False
        passes += 1
        for r in range(len(orders)):
            improved |= two_opt(ctx, r, orders, costs, timed_out)
        if relocate:
            improved |= relocate_between(ctx, orders, costs, timed_out)
            improved |= exchange_between(ctx, orders, costs, timed_out)
    return passes


def exchange_between(ctx: RouteContext, orders: list[list[int]], costs: list[float],
                     timed_out: Callable[[], bool]) -> bool:
    """Swap one victim of a robot with one of another (each keeps the other's place) while that saves travel:
    the move relocation cannot make when both routes are full of energy."""
    n, improved = len(orders), False
    for a in range(n):
        for b in range(a + 1, n):
            i = 0
            while i < len(orders[a]) and not timed_out():
                swapped = False
                for j in range(len(orders[b])):
                    ra, rb = list(orders[a]), list(orders[b])
                    ra[i], rb[j] = orders[b][j], orders[a][i]
                    ca, cb = ctx.route_cost(a, ra), ctx.route_cost(b, rb)
                    if ca + cb < costs[a] + costs[b] - 1e-9:
                        orders[a], orders[b], costs[a], costs[b] = ra, rb, ca, cb
                        improved = swapped = True
                        break
                if not swapped:
                    i += 1
    return improved


def two_opt(ctx: RouteContext, r: int, orders: list[list[int]], costs: list[float],
            timed_out: Callable[[], bool]) -> bool:
    """Reverse segments of robot `r`'s order while that shortens it (stations re-inserted); True if it did."""
    order, best, improved = orders[r], costs[r], False
    k = len(order)
    changed = True
    while changed and not timed_out():
        changed = False
        for i in range(k - 1):
            for j in range(i + 1, k):
                cand = order[:i] + order[i : j + 1][::-1] + order[j + 1 :]
                c = ctx.route_cost(r, cand)
                if c < best - 1e-9:
                    order, best, changed, improved = cand, c, True, True
    orders[r], costs[r] = order, best
    return improved


def relocate_between(ctx: RouteContext, orders: list[list[int]], costs: list[float],
                     timed_out: Callable[[], bool]) -> bool:
    """Move single victims to the best position of another robot's order while that saves travel."""
    n, improved = len(orders), False
    for a in range(n):
        i = 0
        while i < len(orders[a]) and not timed_out():
            victim = orders[a][i]
            without = orders[a][:i] + orders[a][i + 1 :]
            ca = ctx.route_cost(a, without)
            best = (0.0, -1, -1, math.inf)
            for b in range(n):
                if b == a:
                    continue
                for pos in range(len(orders[b]) + 1):
                    cand = orders[b][:pos] + [victim] + orders[b][pos:]
                    cb = ctx.route_cost(b, cand)
                    gain = costs[a] + costs[b] - ca - cb
                    if gain > best[0] + 1e-9:
                        best = (gain, b, pos, cb)
            if best[1] >= 0:
                _, b, pos, cb = best
                orders[a], costs[a] = without, ca
                orders[b] = orders[b][:pos] + [victim] + orders[b][pos:]
                costs[b] = cb
                improved = True
            else:
                i += 1
    return improved
