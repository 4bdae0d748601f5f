"""Energy rule under stress: many robot tours on generated maps, no Zenoh; prints JSON.

Each tour: a greedy allocation over the victims, turned into routes by the AP's own planning
(`edge.planning.plan_routes`, the shared energy rule, charging stops included) on a *blind*
knowledge map (no obstacle known, as at a mission's first plan) or, with `--ap-map world`, on the
true map; then every robot walks its route with the chosen pathfinder, sensing only its 8 cells.
Counts robots out of energy (the rule says: never), refusals by reason, victims rescued, safe
returns, legs reached, and walked travel against the plan's estimate (per robot; median and total).

`walk_breakdown` splits the walked travel (totals, as shares of the blind plan's estimate, so that they add up to
walked / planned): `plan_on_true_map` (the same routes costed on the true map: how optimistic the blind estimate is),
`extra_stops` (the legs that ended at their target, at their true shortest length, less those routes: charging
stops, hops and retries the plan did not have), `execution` (those legs as walked, less their true shortest length:
the pathfinder's detours through what it had not seen) and `failed_attempts` (legs that did not end at their
target, and the walks home after them).

    python benchmarks/energy_stress.py --seeds 6 [--pathfinder astar-replan|ccq|ccq-memory] [--ap-map world]
        [--corner-cutting] [--share]

`--corner-cutting`: the paper's move rule (a diagonal may pass between two obstacles) instead of the default.
`--share`: the robots of a map walk together and share what they sense, as in a mission (each robot's known map
takes the others' cells after every round of moves); without it each robot walks alone.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

from common.config import RobotConfig  # noqa: E402
from common.world import FULL_ENERGY, MAP_KINDS, distance_field, generate_map, place_pois  # noqa: E402
from edge.allocation import AllocationProblem, make_allocator  # noqa: E402
from edge.planning import RobotPlanState, knowledge_distances, plan_routes  # noqa: E402
from robot.body import RobotBody  # noqa: E402
from robot.executor import TaskExecutor  # noqa: E402
from robot.process import make_robot_pathfinder  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--pathfinder", default="astar-replan")
    ap.add_argument("--robots", type=int, default=6)
    ap.add_argument("--victims", type=int, default=48)
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--ap-map", choices=("blind", "world"), default="blind")
    ap.add_argument("--corner-cutting", action="store_true", help="the paper's move rule")
    ap.add_argument("--share", action="store_true",
                    help="the robots of a map walk together, one move each in turn, and share what they sense "
                         "(as the knowledge messages of a mission do)")
    args = ap.parse_args()
    t0 = time.monotonic()
    n = Counter()
    codes: Counter[str] = Counter()
    ratios = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for kind in MAP_KINDS:
            world = place_pois(generate_map(kind, args.size, seed), args.victims, args.robots, args.robots, seed,
                               corner_cutting=args.corner_cutting)
            v = args.victims
            problem = AllocationProblem(world.robot_starts.astype(float), np.full(args.robots, FULL_ENERGY),
                                        world.victims, world.stations, np.zeros(v, bool))
            allocation = make_allocator("greedy").allocate(problem)
            states = [RobotPlanState(r, tuple(map(int, world.robot_starts[r])), FULL_ENERGY)
                      for r in range(args.robots)]
            known = world.grid if args.ap_map == "world" else np.zeros_like(world.grid)
            dist = knowledge_distances(known, world.targets(), states, corner_cutting=world.corner_cutting)
            orders = {r: list(s) for r, s in enumerate(allocation.sequences)}
            missing = sorted(set(range(v)) - {t for s in orders.values() for t in s})  # as the AP: insert them
            plan = plan_routes(orders, missing, states, dist, v)
            true_dist = knowledge_distances(world.grid, world.targets(), states, corner_cutting=world.corner_cutting)
            true_fields = [distance_field(world.grid, [(int(x), int(y))], corner_cutting=world.corner_cutting)
                           for x, y in world.targets()]
            n["given_up_by_plan"] += len(plan.beyond_reach)
            n["unplaced"] += len(plan.unplaced)
            executors = []
            for r in range(args.robots):
                pf = make_robot_pathfinder(args.pathfinder, args.size, args.size, seed * 100 + r,
                                           corner_cutting=world.corner_cutting)
                ex = TaskExecutor(RobotBody(world, r), pf, world.targets(), v, RobotConfig(),
                                  corner_cutting=world.corner_cutting)
                ex.assign(plan.sequences[r], 1)
                executors.append(ex)
            _walk(executors, v, codes, share=args.share)
            for r, ex in enumerate(executors):
                n["tours"] += 1
                n["planned"] += sum(1 for t in plan.sequences[r] if t < v)
                n["rescued"] += len(ex.rescued)
                n["out_of_energy"] += int(ex.out_of_energy)
                n["safe_returns"] += ex.safe_returns
                n["charges"] += ex.charges
                n["legs"] += len(ex.legs)
                n["legs_reached"] += sum(g.reached for g in ex.legs)
                n["walked"] += ex.body.distance
                n["estimated"] += plan.travel[r]
                row = len(world.targets()) + r  # the routes as planned, costed on the true map
                for t in plan.sequences[r]:
                    n["true_cost"] += float(true_dist[row, t])
                    row = t
                reached = [g for g in ex.legs if g.reached]
                n["reached_walked"] += sum(g.length for g in reached)
                n["reached_optimal"] += sum(float(true_fields[g.target_id][g.start[1], g.start[0]]) for g in reached)
                n["unfinished"] += int(ex.busy)
                if plan.travel[r]:
                    ratios.append(ex.body.distance / plan.travel[r])
    print(json.dumps({
        "pathfinder": args.pathfinder, "ap_map": args.ap_map, "share": args.share,
        "corner_cutting": args.corner_cutting,
        "tours": n["tours"],
        "robots_out_of_energy": n["out_of_energy"], "victims_planned": n["planned"],
        "victims_rescued": n["rescued"], "given_up_by_plan": n["given_up_by_plan"], "unplaced": n["unplaced"],
        "refusals": dict(codes), "unfinished": n["unfinished"],
        "safe_returns": n["safe_returns"], "charges": n["charges"],
        "legs_reached": round(n["legs_reached"] / max(1, n["legs"]), 4),
        "walked_over_planned_median": round(statistics.median(ratios), 4) if ratios else None,
        "walked_over_planned_total": round(n["walked"] / max(1e-9, n["estimated"]), 4),
        "walk_breakdown": _breakdown(n), "wall_s": round(time.monotonic() - t0, 1)}, indent=2))


def _walk(executors: list[TaskExecutor], n_victims: int, codes: Counter[str], *, share: bool) -> None:
    """Walk every robot to the end of its route: one after the other, or (`share`) together, one step each in turn,
    each robot's newly sensed cells merged into every other robot's known map after every round."""
    if not share:
        for ex in executors:
            for _ in range(200_000):
                if not ex.busy:
                    break
                _count_refusals(ex.step(), n_victims, codes)
        return
    for _ in range(200_000):
        busy = [ex for ex in executors if ex.busy]
        if not busy:
            return
        for ex in busy:
            _count_refusals(ex.step(), n_victims, codes)
        news = [(ex, np.array(ex.take_new_obstacles(), dtype=np.int64).reshape(-1, 2),
                 np.array(ex.take_new_free(), dtype=np.int64).reshape(-1, 2)) for ex in executors]
        for ex, obstacles, free in news:
            if len(obstacles) or len(free):
                for other in executors:
                    if other is not ex:
                        other.merge_knowledge(obstacles, free)


def _count_refusals(events: list, n_victims: int, codes: Counter[str]) -> None:
    for event in events:
        if event.kind == "unreachable" and event.target_id < n_victims:
            codes[event.code] += 1


def _breakdown(n: Counter) -> dict[str, float]:
    """Walked travel as shares of the plan's estimate (they add up to walked / planned, totals)."""
    planned = max(1e-9, n["estimated"])
    failed = n["walked"] - n["reached_walked"]
    return {"plan_on_true_map": round(n["true_cost"] / planned, 4),
            "extra_stops": round((n["reached_optimal"] - n["true_cost"]) / planned, 4),
            "execution": round((n["reached_walked"] - n["reached_optimal"]) / planned, 4),
            "failed_attempts": round(failed / planned, 4)}


if __name__ == "__main__":
    main()
