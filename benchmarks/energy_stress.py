"""Energy rules under stress: many robot tours on generated maps, no Zenoh; prints JSON.

Each tour: a greedy allocation (b_re 20 %) over 64 victims for 8 robots, every robot walking its
sequence with the chosen pathfinder. Counts robots out of energy (the rule says: never), targets
given up (and why), and victims rescued.

    python benchmarks/energy_stress.py --seeds 6 [--pathfinder astar-replan|ccq|ccq-memory]
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter

import numpy as np

from common.config import RobotConfig
from common.world import MAP_KINDS, generate_map, place_pois
from edge.allocation import AllocationProblem, make_allocator
from robot.body import RobotBody
from robot.executor import TaskExecutor
from robot.process import make_robot_pathfinder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--pathfinder", default="astar-replan")
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--victims", type=int, default=64)
    args = ap.parse_args()
    t0 = time.monotonic()
    tours = out_of_energy = rescued = planned = 0
    reasons: Counter[str] = Counter()
    for seed in range(args.seeds):
        for kind in MAP_KINDS:
            size = 64 if seed % 2 else 48
            world = place_pois(generate_map(kind, size, seed), args.victims, args.robots, args.robots, seed)
            problem = AllocationProblem(world.robot_starts.astype(float), np.full(args.robots, 100.0), world.victims,
                                        world.stations, np.zeros(args.victims, bool), b_re=0.2)
            allocation = make_allocator("greedy").allocate(problem)
            for r in range(args.robots):
                pf = make_robot_pathfinder(args.pathfinder, size, size, seed * 100 + r)
                ex = TaskExecutor(RobotBody(world, r), pf, world.targets(), args.victims, RobotConfig())
                ex.assign(allocation.sequences[r], 1)
                planned += sum(1 for t in allocation.sequences[r] if t < args.victims)
                for _ in range(50_000):
                    if not ex.busy:
                        break
                    for event in ex.step():
                        if event.kind == "unreachable":
                            reasons[event.reason] += 1
                tours += 1
                rescued += len(ex.rescued)
                out_of_energy += int(ex.out_of_energy)
    print(json.dumps({"pathfinder": args.pathfinder, "tours": tours, "robots_out_of_energy": out_of_energy,
                      "victims_planned": planned, "victims_rescued": rescued, "given_up": dict(reasons),
                      "wall_s": round(time.monotonic() - t0, 1)}, indent=2))


if __name__ == "__main__":
    main()
