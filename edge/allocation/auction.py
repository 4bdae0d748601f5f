"""Sequential single-item auction (the paper's auction-based baseline, refs [10], [12]).

The auctioneer announces the unassigned victims one at a time in a random order (the source of
the randomness the paper notes); every robot bids its own marginal travel cost of appending the
victim to its route, a station inserted first when its battery needs one; the lowest bid wins.
Each robot optimises its own gain, not the team's. Seeded, so repeatable per seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.allocation.base import Allocation, AllocationProblem, sequence_cost, unreachable_victims
from edge.allocation.routes import RouteContext


@dataclass
class AuctionAllocator:
    name: str = "auction"

    def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
        ctx = RouteContext(problem)
        n, v = problem.n_robots, problem.n_victims
        reasons = unreachable_victims(problem)
        rng = np.random.default_rng([seed, 0xA0C])
        tasks = [i for i in range(v) if not problem.visited[i] and i not in reasons]
        order = [tasks[k] for k in rng.permutation(len(tasks))]
        seqs: list[list[int]] = [[] for _ in range(n)]
        energy = problem.robot_energy.astype(np.float64).copy()
        row = [problem.robot_row(r) for r in range(n)]
        for victim in order:
            bids = [ctx.leg(float(energy[r]), row[r], victim) for r in range(n)]
            costs = [b.cost if b is not None else np.inf for b in bids]
            winner = int(np.argmin(costs))
            bid = bids[winner]
            if bid is None:
                reasons[victim] = f"victim {victim}: no robot could bid for it under the energy rules"
                continue
            seqs[winner].extend(bid.path)
            energy[winner], row[winner] = bid.energy, victim
        return Allocation(self.name, seqs, [sequence_cost(problem, r, s) for r, s in enumerate(seqs)],
                          sorted(reasons), reasons, info={"order": order})
