"""Where a mission's first plan puts its robots' first charges, and what that leaves in reach: an offline measure of
the first plan (`edge/planning.py`, the station groups of `_seed_station_groups`), no Zenoh.

For each mission world (`--maps`, `--seeds`, small size; with every robot, then with robot 0 gone before the first
plan, as `kill_robot_early`), the AP's first plan is made as a mission makes it (nn2opt on the blank map, then
`plan_routes`), and each robot, alone and knowing only what it senses, walks its route with the robot's own rules
(A* on its sensed map) until its first charge or until it strands. Then, on the true map:

- `optimum`: victims that fit from the tether closure (true distances) of every station some robot can walk to
  from its start on its battery;
- `covered`: victims that fit from the tether closure of the stations the robots charged at first. A victim outside
  it needs a one-way hop later (an expedition or a relocation), the fleet's least sure way in;
- `stranded`: robots that stopped before a first charge.

`--rule NAME=VALUE` sets a first-plan constant of edge/planning.py for a variant; each world is planned and walked
with the code's values and with the variant's, in the same process, and the summary sets them side by side.

    python benchmarks/first_charges.py --maps room-64-64-8,Boston_0_256@128:0:128:128 --seeds 1,2,42
    python benchmarks/first_charges.py --maps public:room --seeds 4 --rule SEED_GROUP_SLACK=1.2
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

import edge.planning as planning  # noqa: E402
from benchmarks.lost_victims import lone_blind_robot  # noqa: E402
from benchmarks.mission_matrix import MapChoice, mission_config, parse_maps, parse_seeds  # noqa: E402
from common.config import MissionConfig  # noqa: E402
from common.energy import reachable_at_start  # noqa: E402
from common.errors import MapError  # noqa: E402
from common.world import FULL_ENERGY, World, build_world, distance_fields  # noqa: E402
from edge.allocation.base import AllocationProblem  # noqa: E402
from edge.allocation.nn2opt import NN2OptAllocator  # noqa: E402
from edge.planning import FleetPlan, RobotPlanState, knowledge_distances, plan_routes  # noqa: E402

#: The constants a variant may set (`--rule`).
RULES = ("SEED_GROUP_SLACK", "SEED_WALK_FACTOR", "SPARE_SEED_WALK_FACTOR")
#: The first plan's allocator time (the AP's anytime plan uses `FAST_PLAN_SECONDS`; nn2opt's local search on 16
#: victims settles well within it).
PLAN_SECONDS = 0.5


def _start(world: World, robot: int) -> tuple[int, int]:
    return int(world.robot_starts[robot][0]), int(world.robot_starts[robot][1])


def first_plan(world: World, cfg: MissionConfig, alive: list[int]) -> FleetPlan:
    """The first plan of the robots `alive`, from their starts, on the blank map (what the AP knows at first)."""
    n_v = len(world.victims)
    robots = [RobotPlanState(i, _start(world, i), FULL_ENERGY) for i in alive]
    dist = knowledge_distances(np.zeros_like(world.grid), world.targets(), robots,
                               corner_cutting=world.corner_cutting)
    problem = AllocationProblem(robot_positions=np.array([r.position for r in robots], dtype=np.float64),
                                robot_energy=np.full(len(robots), FULL_ENERGY), victims=world.victims.astype(float),
                                stations=world.stations.astype(float), visited=np.zeros(n_v, dtype=bool),
                                robot_ids=list(alive), b_re=cfg.allocation.b_re)
    allocation = NN2OptAllocator(time_limit_s=PLAN_SECONDS).allocate(problem, seed=cfg.seed)
    orders = {r: [int(t) for t in seq if int(t) < n_v] for r, seq in zip(alive, allocation.sequences, strict=True)}
    placed = {v for order in orders.values() for v in order}
    return plan_routes(orders, [v for v in range(n_v) if v not in placed], robots, dist, n_v)


def first_charge(world: World, start: tuple[int, int], route: list[int]) -> tuple[int | None, int | None]:
    """The station (index) a robot alone and blind at `start` was sent to first on `route`, and the one it charged at
    first (None: it stranded, or ran out of steps)."""
    n_v = len(world.victims)
    sent = next((t - n_v for t in route if t >= n_v), None)
    if sent is None:
        return None, None
    ex, _ = lone_blind_robot(world, start)
    ex.assign(list(route), 1)
    for _ in range(20_000):
        if not ex.busy or ex.stranded or ex.out_of_energy:
            break
        for event in ex.step():
            if event.kind == "charged":
                return sent, int(event.target_id) - n_v
    return sent, None


@dataclass(frozen=True)
class TrueMap:
    """A world's true distances: station to station, and from each station to each robot start and each victim."""

    station_dist: np.ndarray  # (stations, stations)
    start_to_station: np.ndarray  # (robots, stations)
    station_to_victim: np.ndarray  # (victims, stations)

    def in_reach(self, start_to_station: np.ndarray) -> np.ndarray:
        """Per victim, whether robots at these distances from the stations (full) can rescue it on the true map
        (`reachable_at_start`: a first walk, then tethered hops)."""
        return reachable_at_start(self.station_dist, start_to_station, self.station_to_victim,
                                  [FULL_ENERGY] * len(start_to_station))


def measure(world: World, cfg: MissionConfig, alive: list[int], truth: TrueMap, optimum: np.ndarray
            ) -> dict[str, Any]:
    """One first plan on `world` with the constants as they are now, walked: see the module docstring."""
    plan = first_plan(world, cfg, alive)
    firsts = {i: first_charge(world, _start(world, i), plan.sequences.get(i, [])) for i in alive}
    charged = sorted({at for _, at in firsts.values() if at is not None})
    # A robot charged at a station stands on it: distance 0 there, and no first walk anywhere else.
    on_station = np.where(np.eye(len(truth.station_dist), dtype=bool)[charged], 0.0, np.inf)
    n_v = len(world.victims)
    return {"covered": int((optimum & truth.in_reach(on_station)).sum()),
            "stranded": sum(1 for sent, at in firsts.values() if sent is not None and at is None),
            "first_charges": {str(i): {"sent": s, "charged": a} for i, (s, a) in firsts.items()},
            "seeded": {str(r): [t - n_v for t in st] for r, st in sorted(plan.seeded.items())}}


def world_rows(choice: MapChoice, seed: int, variant: dict[str, float]) -> list[dict[str, Any]]:
    """Both fleets (every robot; robot 0 gone) of one world, with the code's constants and, if any, the variant's."""
    cfg = mission_config("small", "default", seed, [], 300.0, map_choice=choice)
    world = build_world(cfg)
    fields = distance_fields(world.grid, [(int(x), int(y)) for x, y in world.stations],
                             corner_cutting=world.corner_cutting)

    def to_stations(cells: np.ndarray) -> np.ndarray:
        return np.array([[field[int(y), int(x)] for field in fields] for x, y in cells]).reshape(-1, len(fields))

    truth = TrueMap(to_stations(world.stations), to_stations(world.robot_starts), to_stations(world.victims))
    rows = []
    for killed in (False, True):
        alive = [i for i in range(len(world.robot_starts)) if not (killed and i == 0)]
        optimum = truth.in_reach(truth.start_to_station[alive])
        row: dict[str, Any] = {"map": choice.name, "seed": seed, "robot_0_killed": killed,
                               "optimum": int(optimum.sum()), "code": measure(world, cfg, alive, truth, optimum)}
        if variant:
            saved = {name: getattr(planning, name) for name in variant}
            try:
                for name, value in variant.items():
                    setattr(planning, name, value)
                row["variant"] = measure(world, cfg, alive, truth, optimum)
            finally:
                for name, value in saved.items():
                    setattr(planning, name, value)
        rows.append(row)
    return rows


def parse_rule(assignment: str) -> tuple[str, float]:
    """`NAME=VALUE` for one of `RULES`; ValueError naming what was wrong."""
    name, sep, text = assignment.partition("=")
    name = name.strip()
    if not sep or name not in RULES:
        raise ValueError(f"--rule {assignment!r}: NAME=VALUE with NAME one of {', '.join(RULES)}")
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"--rule {assignment!r}: {text!r} is not a number") from None
    if not value > 0:
        raise ValueError(f"--rule {assignment!r}: must be positive")
    return name, value


def summary(rows: list[dict[str, Any]], key: str) -> dict[str, int]:
    ok = [r for r in rows if key in r]
    return {"worlds": len(ok), "optimum": sum(r["optimum"] for r in ok),
            "covered": sum(r[key]["covered"] for r in ok),
            "worlds_fully_covered": sum(1 for r in ok if r[key]["covered"] == r["optimum"]),
            "stranded": sum(r[key]["stranded"] for r in ok)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps", required=True, help="as benchmarks/mission_matrix.py --maps (names, paths, crops)")
    parser.add_argument("--seeds", default="1,2", help="comma-separated seeds ('41,' for one), or N for 1..N")
    parser.add_argument("--rule", action="append", default=[], metavar="NAME=VALUE",
                        help=f"a variant of a first-plan constant ({', '.join(RULES)}), set beside the code's")
    parser.add_argument("--json", type=Path, help="also write every row and the summary here")
    args = parser.parse_args(argv)
    try:
        variant = dict(parse_rule(a) for a in args.rule)
        seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        print(f"first_charges: {exc}", file=sys.stderr)
        return 2
    rows: list[dict[str, Any]] = []
    failed = 0
    for choice in parse_maps(args.maps):  # an unknown map ends the run here, with one line
        for seed in seeds:
            try:
                new = world_rows(choice, seed, variant)
            except MapError as exc:
                print(f"first_charges: {choice.name} seed {seed}: skipped: {exc}", file=sys.stderr)
                failed += 1
                continue
            for row in new:
                print(json.dumps(row), flush=True)
            rows.extend(new)
    result: dict[str, Any] = {"code": summary(rows, "code")}
    if variant:
        result["variant"] = {"rules": variant, **summary(rows, "variant")}
        result["changed"] = [{"map": r["map"], "seed": r["seed"], "robot_0_killed": r["robot_0_killed"],
                              "optimum": r["optimum"], "covered": [r["code"]["covered"], r["variant"]["covered"]],
                              "stranded": [r["code"]["stranded"], r["variant"]["stranded"]]}
                             for r in rows if r["code"]["first_charges"] != r["variant"]["first_charges"]]
    print(json.dumps({"summary": result}, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "summary": result}, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
