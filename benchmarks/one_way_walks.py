"""One-way walks alone and blind, on mission worlds: every robot start (first walks) or station (expeditions) paired
with a station that only a long one-way walk reaches (true path `--min`..96 cells: a battery of 100 less the
reserve), walked by one robot that knows nothing but what it senses, with the robot's own rules (A* on its sensed
map, `robot/executor.py`). A cheap offline measure of the walk rules, no Zenoh: reached, stranded, dry (must be 0),
energy walked over the true path.

    python benchmarks/one_way_walks.py --maps warehouse-10-20-10-2-2,room-64-64-16 --seeds 3,4
    python benchmarks/one_way_walks.py --maps generated --seeds 20 --unknown-cost 1.2   # a variant, same worlds
    python benchmarks/one_way_walks.py --expeditions --rule MAX_TRIES_PER_STATION=6 --rule RETRY_COMMIT=1.8

`--rule NAME=VALUE` sets one of the walk rules' constants (robot/expedition.py, robot/first_walk.py) for this run:
a variant of the rules on the same worlds, to set beside a run without it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

import robot.executor as executor_module  # noqa: E402
import robot.expedition as expedition_module  # noqa: E402
import robot.first_walk as first_walk_module  # noqa: E402
from benchmarks.lost_victims import lone_blind_robot  # noqa: E402
from benchmarks.mission_matrix import mission_config, parse_maps, parse_seeds  # noqa: E402
from common.energy import FIRST_CHOICE_DETOUR, RESERVE, first_walk_keeps, fits_from_full  # noqa: E402
from common.world import FULL_ENERGY, World, build_world, distance_fields, octile  # noqa: E402


def walk(world: World, start: tuple[int, int], station: int, victim: int | None, first_walk: bool) -> dict[str, Any]:
    """One robot alone and blind from `start` sent to `station` (a first walk) or, charged on the station at `start`,
    for `victim` (its own rules choose the expedition). What came of it."""
    n_v = len(world.victims)
    ex, here = lone_blind_robot(world, start)
    tasks = [n_v + station] if first_walk else [n_v + int(here)]
    ex.assign(tasks + ([] if victim is None else [victim]), 1)
    charged: list[int] = []
    for _ in range(100_000):
        if not ex.busy or ex.stranded or ex.out_of_energy:
            break
        charged += [e.target_id - n_v for e in ex.step() if e.kind == "charged"]
    return {"reached": station in charged if first_walk else bool(set(charged) - {here}),
            "rescued": victim is not None and victim in ex.rescued, "stranded": bool(ex.stranded),
            "dry": bool(ex.out_of_energy), "used": float(ex.body.energy_used), "charged": charged,
            "first_charge": charged[0] if charged else None}


def cases(world: World, lo: float, expeditions: bool,
          near: bool = False) -> list[tuple[tuple[int, int], int, int | None, float]]:
    """(start, station, victim, true length): long one-way walks of this world. A first walk's victim is one that
    fits only from that station (the mission sent it there for it), when there is one. `near`: only first walks to
    a station the AP's first choice could give the robot (on the blank map within `FIRST_CHOICE_DETOUR` times, plus
    `FIRST_WALK_SLACK`, the way to the nearest)."""
    st_xy = [tuple(map(int, s)) for s in world.stations]
    fields = distance_fields(world.grid, st_xy, corner_cutting=world.corner_cutting)
    at = lambda pts: fields[:, pts[:, 1], pts[:, 0]].T  # noqa: E731
    fits = fits_from_full(at(np.asarray(world.victims, dtype=np.int64).reshape(-1, 2)))
    only = {s: next((int(v) for v in np.flatnonzero(fits[:, s]) if fits[v].sum() == 1), None)
            for s in range(len(st_xy))}
    out = []
    if expeditions:
        d = at(np.asarray(world.stations, dtype=np.int64))
        for a in range(len(st_xy)):
            for b in range(len(st_xy)):
                if a != b and lo <= d[a, b] <= FULL_ENERGY - RESERVE and only[b] is not None \
                        and not fits[only[b], a]:
                    out.append((st_xy[a], b, only[b], float(d[a, b])))
        return out
    d = at(np.asarray(world.robot_starts, dtype=np.int64))
    for r, xy in enumerate(world.robot_starts):
        # On the blank map (the first plan's) every way is the octile distance, under either move rule.
        blank = [octile(tuple(map(int, xy)), st) for st in st_xy] if near else []
        for s in range(len(st_xy)):
            if near and not first_walk_keeps(blank[s], min(blank), FIRST_CHOICE_DETOUR):
                continue
            if lo <= d[r, s] and (near or d[r, s] <= FULL_ENERGY - RESERVE):  # a plan may send it beyond reach
                out.append(((int(xy[0]), int(xy[1])), s, only[s], float(d[r, s])))
    return out


#: The walk rules' constants `--rule` may set, and the modules that read them (imported names such as `RESERVE` are
#: left out: setting a module's copy of one would change only part of the rule).
RULES = {name: expedition_module for name in ("EXPEDITION_COMMIT", "RETRY_COMMIT", "STRANDED_COMMIT",
                                              "RELOCATION_COMMIT", "MAX_TRIES_PER_STATION",
                                              "MAX_EXPEDITIONS_PER_VICTIM", "MAX_WAIT_STEPS")}
RULES.update({name: first_walk_module for name in ("FIRST_WALK_BUDGET", "FIRST_WALK_BUDGET_SLACK",
                                                   "FIRST_WALK_FALLBACK", "FIRST_WALK_KEEP_FALLBACK",
                                                   "LAST_DITCH_RESERVE")})


def set_rule(assignment: str) -> str:
    """Set one walk-rule constant (`RULES`) from `NAME=VALUE`, the value cast to the constant's type; returns the
    assignment as applied. ValueError naming what was wrong."""
    name, sep, text = assignment.partition("=")
    module = RULES.get(name.strip())
    if not sep or module is None:
        raise ValueError(f"--rule {assignment!r}: NAME=VALUE with NAME one of {', '.join(sorted(RULES))}")
    name = name.strip()
    old = getattr(module, name)
    try:
        value = type(old)(text) if isinstance(old, int) else float(text)
    except ValueError:
        raise ValueError(f"--rule {assignment!r}: {text!r} is not of type {type(old).__name__}") from None
    if not value >= 0:
        raise ValueError(f"--rule {assignment!r}: must not be negative")
    setattr(module, name, value)
    return f"{name}={value}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--maps", default="generated", help="as mission_matrix.py --maps")
    p.add_argument("--seeds", default="1,2", help="as mission_matrix.py --seeds")
    p.add_argument("--size", default="small")
    p.add_argument("--min", type=float, default=60.0, help="shortest true path of a walk kept (cells)")
    p.add_argument("--expeditions", action="store_true", help="station-to-station expeditions, not first walks")
    p.add_argument("--near", action="store_true",
                   help="first walks only to the stations a plan's first choice could give (within the slack of the "
                        "nearest on the blank map), any length from --min")
    p.add_argument("--unknown-cost", type=float, default=1.0, help="executor.ONE_WAY_UNKNOWN_COST for this run")
    p.add_argument("--rule", action="append", default=[], metavar="NAME=VALUE",
                   help="set a walk-rule constant of robot/expedition.py or robot/first_walk.py (repeatable)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    if args.unknown_cost < 1.0:
        print("one_way_walks: --unknown-cost must be at least 1", file=sys.stderr)
        return 2
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError:
        print(f"one_way_walks: --seeds {args.seeds!r}: a count N (1..N) or a comma list", file=sys.stderr)
        return 2
    executor_module.ONE_WAY_UNKNOWN_COST = args.unknown_cost
    try:
        rules = [set_rule(a) for a in args.rule]
    except ValueError as e:
        print(f"one_way_walks: {e}", file=sys.stderr)
        return 2
    rows = []
    for m in parse_maps(args.maps):
        for seed in seeds:
            world = build_world(mission_config(args.size, "default", seed, [], 300.0, map_choice=m))
            for start, station, victim, true in cases(world, args.min, args.expeditions, args.near):
                r = walk(world, start, station, victim, not args.expeditions)
                rows.append({"map": m.name, "seed": seed, "start": list(start), "station": station,
                             "victim": victim, "true": round(true, 2), **r})
    n = len(rows)
    if not n:
        print("no walks")
        return 0
    reached = [r for r in rows if r["reached"]]
    ratio = [r["used"] / r["true"] for r in reached]
    direct = sum(r["first_charge"] == r["station"] for r in rows) if not args.expeditions else len(reached)
    variant = "".join(", " + r for r in rules)
    print(f"unknown cost {args.unknown_cost}{variant}: {n} walks, reached {len(reached)} ({len(reached) / n:.1%}; "
          f"as the first charge {direct}; charged somewhere {sum(bool(r['charged']) for r in rows)}), "
          f"rescued {sum(r['rescued'] for r in rows)}, stranded {sum(r['stranded'] for r in rows)}, "
          f"dry {sum(r['dry'] for r in rows)}, walked/true median "
          f"{statistics.median(ratio) if ratio else float('nan'):.3f}")
    if args.json:
        args.json.write_text(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
