"""OR-Tools routing as the near-optimal reference (optional extra ``bjot[ortools]``).

Open multi-vehicle routing: each robot starts at its position and ends anywhere (a free dummy
end), every reachable victim is mandatory (a large drop penalty only so that the solver reports
what it cannot place instead of failing), stations are optional nodes with `station_copies` copies
each (a robot may recharge several times). An energy dimension holds the battery: each arc costs
travel + the rescue at its victim, a station's slack refills up to full, and the cumulative
battery must satisfy the paper's rules (≥ reserve + nearest-station travel after a victim, ≥
reserve on reaching a station). Guided local search within `time_limit_s`. Costs are integers
(× `scale`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.errors import BjotError
from edge.allocation.base import Allocation, AllocationProblem, sequence_cost, unreachable_victims
from edge.allocation.nn2opt import NN2OptAllocator


@dataclass
class ORToolsAllocator:
    time_limit_s: float = 10.0
    station_copies: int | None = None  # default: ceil(V / (2 S)) + 2
    scale: int = 100
    warm_start: bool = True  # start the search from the NN + 2-opt routes
    name: str = "ortools"

    def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
        try:
            from ortools.constraint_solver import pywrapcp, routing_enums_pb2
        except ImportError as e:  # pragma: no cover - optional extra
            raise BjotError("the OR-Tools reference needs the optional extra: pip install 'bjot[ortools]'") from e
        n, v, s = problem.n_robots, problem.n_victims, problem.n_stations
        reasons = unreachable_victims(problem)
        tasks = [i for i in range(v) if not problem.visited[i] and i not in reasons]
        warm = None
        if self.warm_start:  # a feasible first solution: NN + 2-opt with station insertion
            warm = NN2OptAllocator(time_limit_s=min(2.0, self.time_limit_s / 4)).allocate(problem)
        need = max([sum(1 for t in sq if t == v + j) for sq in warm.sequences for j in range(s)] or [0]) if warm else 0
        copies = self.station_copies if self.station_copies is not None else (
            math.ceil(max(1, len(tasks)) / (2 * max(1, s))) + 2)
        copies = max(copies, need * n)
        # Node list: robot starts, tasks, station copies, one shared dummy end.
        targets = [problem.robot_row(r) for r in range(n)] + tasks + [v + j for j in range(s) for _ in range(copies)]
        kinds = ["start"] * n + ["victim"] * len(tasks) + ["station"] * (s * copies)
        end = len(targets)
        dist = problem.distances()
        sdist = problem.station_distance()
        sc = self.scale
        big = 10**9

        def arc(i: int, j: int) -> float:
            if j == end or i == end:
                return 0.0
            tj = targets[j]
            if kinds[j] == "start":
                return math.inf
            return float(dist[targets[i], tj])

        size = end + 1
        travel = np.zeros((size, size), dtype=np.int64)
        energy_use = np.zeros((size, size), dtype=np.int64)
        for i in range(size):
            for j in range(size):
                d = arc(i, j)
                travel[i, j] = big if not math.isfinite(d) else int(round(d * sc))
                use = d + (problem.rescue_of(targets[j]) if j < end and kinds[j] == "victim" else 0.0)
                energy_use[i, j] = big if not math.isfinite(use) else int(math.ceil(use * sc))
        manager = pywrapcp.RoutingIndexManager(size, n, list(range(n)), [end] * n)
        routing = pywrapcp.RoutingModel(manager)
        t_cb = routing.RegisterTransitCallback(
            lambda a, b: int(travel[manager.IndexToNode(a), manager.IndexToNode(b)]))
        routing.SetArcCostEvaluatorOfAllVehicles(t_cb)
        full = int(round(problem.full_energy * sc))
        e_cb = routing.RegisterTransitCallback(
            lambda a, b: -int(min(energy_use[manager.IndexToNode(a), manager.IndexToNode(b)], 4 * full)))
        routing.AddDimension(e_cb, full, full, False, "energy")
        dim = routing.GetDimensionOrDie("energy")
        solver = routing.solver()
        reserve = int(math.ceil(problem.reserve * sc))
        for node in range(size):
            if node < n:
                continue
            idx = manager.NodeToIndex(node)
            if node == end:
                continue
            if kinds[node] == "victim":
                lo = reserve + int(math.ceil(float(sdist[targets[node]]) * sc))
                dim.CumulVar(idx).SetMin(min(lo, full))
                dim.SlackVar(idx).SetValue(0)
                routing.AddDisjunction([idx], 10**7)
            else:
                dim.CumulVar(idx).SetMin(reserve)
                solver.Add(dim.CumulVar(idx) + dim.SlackVar(idx) <= full)
                routing.AddDisjunction([idx], 0)
        for r in range(n):
            start = routing.Start(r)
            e0 = int(math.floor(float(problem.robot_energy[r]) * sc))
            dim.CumulVar(start).SetRange(min(e0, full), min(e0, full))
            dim.SlackVar(start).SetValue(0)
        params = pywrapcp.DefaultRoutingSearchParameters()
        params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PARALLEL_CHEAPEST_INSERTION
        params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
        limit = self.time_limit_s if len(tasks) > 10 else min(self.time_limit_s, 1.0)  # tiny: no need to search long
        params.time_limit.FromMilliseconds(int(limit * 1000))
        solution = None
        if warm is not None:
            routes, used = [], {j: 0 for j in range(s)}
            first_copy = n + len(tasks)
            node_of_task = {t: n + k for k, t in enumerate(tasks)}
            for sq in warm.sequences:
                route = []
                for t in sq:
                    if t < v:
                        if t in node_of_task:
                            route.append(node_of_task[t])
                    else:
                        j = t - v
                        route.append(first_copy + j * copies + used[j])
                        used[j] += 1
                routes.append(route)
            routing.CloseModelWithParameters(params)
            initial = routing.ReadAssignmentFromRoutes(routes, True)
            if initial is not None:
                solution = routing.SolveFromAssignmentWithParameters(initial, params)
        if solution is None:
            solution = routing.SolveWithParameters(params)
        seqs: list[list[int]] = [[] for _ in range(n)]
        if solution is None:
            for i in tasks:
                reasons[i] = f"victim {i}: OR-Tools found no feasible routing within {self.time_limit_s} s"
            return Allocation(self.name, seqs, [0.0] * n, sorted(reasons), reasons, info={"status": "no solution"})
        for r in range(n):
            idx = solution.Value(routing.NextVar(routing.Start(r)))
            while not routing.IsEnd(idx):
                seqs[r].append(int(targets[manager.IndexToNode(idx)]))
                idx = solution.Value(routing.NextVar(idx))
            while seqs[r] and seqs[r][-1] >= v:
                seqs[r].pop()
        placed = {t for sq in seqs for t in sq if t < v}
        for i in tasks:
            if i not in placed:
                reasons[i] = f"victim {i}: OR-Tools dropped it (no feasible place under the energy rules)"
        return Allocation(self.name, seqs, [sequence_cost(problem, r, sq) for r, sq in enumerate(seqs)],
                          sorted(reasons), reasons, info={"objective": solution.ObjectiveValue() / sc})
