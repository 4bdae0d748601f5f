"""Why each victim of a mission's joint optimum was not rescued: one run folder (or a matrix's runs/) in, one line per
lost victim out, on the true map rebuilt from the run's config.

Which robot could have done it: for each robot that could (on the true map) it also tries, alone and knowing
nothing but what it senses, with the robot's own rules (A* on its sensed map): the first walk from its start to the
nearest station the victim fits from, and an expedition from each station it charged at.

For every mission it prints the station-to-station distances on the true map, the tether components, which robots
could enter which component at the start (`distance + RESERVE <= battery`), where each robot was first sent by the
first plan and where it first charged, where it charged at all, and whether it ended stranded; then, for each victim
of the joint optimum that was not rescued, the stations it fits from, the robots the optimum had there, which robots
could have got there by a one-way hop (an expedition: `d + RESERVE <= full` from a station they charged at) and every
event that names it (refusals with their code, stuck, given up).

    python benchmarks/lost_victims.py /tmp/maps-base/runs            # every run folder below
    python benchmarks/lost_victims.py RUN_DIR --json out.json        # also as JSON
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

from common.config import MissionConfig, RobotConfig  # noqa: E402
from common.energy import RESERVE, fits_from_full, hop_fits, tether_components  # noqa: E402
from common.errors import MapError  # noqa: E402
from common.maps import BENCHMARK_DIR  # noqa: E402
from common.world import FULL_ENERGY, World, build_world, distance_fields  # noqa: E402
from policy.pathfinding import AStarReplanPathfinder  # noqa: E402
from robot.body import RobotBody  # noqa: E402
from robot.executor import TaskExecutor  # noqa: E402


def lone_blind_robot(world: World, start: tuple[int, int]) -> tuple[TaskExecutor, int | None]:
    """One robot alone at `start` on `world`, knowing nothing of the map, with the robot's own rules (A* on what it
    senses); and the station `start` is on, if any (an expedition's start)."""
    w = World(world.grid, victims=world.victims, stations=world.stations, robot_starts=np.array([start]), seed=0,
              corner_cutting=world.corner_cutting)
    ex = TaskExecutor(RobotBody(w, 0), AStarReplanPathfinder(w.width, w.height, corner_cutting=w.corner_cutting),
                      w.targets(), len(world.victims), RobotConfig(), corner_cutting=w.corner_cutting)
    return ex, next((s for s, xy in enumerate(world.stations) if tuple(map(int, xy)) == start), None)


def blind_try(world: World, start: tuple[int, int], station: int, victim: int, first_walk: bool) -> str:
    """One robot alone, knowing nothing of the map, from `start` (its start cell for a first walk; a station's cell,
    charged there, for an expedition): sent to `station` for `victim`, with the robot's own rules (A* on what it has
    sensed). What came of it: 'rescued', 'stranded', 'refused' or 'other'."""
    n_v = len(world.victims)
    ex, here = lone_blind_robot(world, start)
    ex.assign(([n_v + station] if first_walk else [n_v + int(here)]) + [victim], 1)
    refused = False
    for _ in range(100_000):
        if not ex.busy or ex.stranded or ex.out_of_energy:
            break
        refused |= any(e.kind == "unreachable" and e.target_id == victim for e in ex.step())
    if victim in ex.rescued:
        return "rescued"
    return "dry" if ex.out_of_energy else "stranded" if ex.stranded else "refused" if refused else "other"


def blind_tries(world: World, robots: dict[int, dict[str, Any]], from_st: list[int], start_dist: np.ndarray,
                station_dist: np.ndarray, victim: int) -> dict[str, str]:
    """Every way one robot alone and blind could have rescued `victim` (which fits a full battery from the stations
    `from_st`): for each robot that stayed in the mission, its first walk from its start to each of those stations its
    start battery covers on the true map (nearest first), and an expedition from each station it charged at to them.
    The outcome of each (`blind_try`), by a readable name."""
    tries: dict[str, str] = {}
    for rid, info in robots.items():
        if info["from_state_file"]:
            continue
        for s in sorted((s for s in from_st if start_dist[rid, s] + RESERVE <= FULL_ENERGY),
                        key=lambda s: float(start_dist[rid, s])):
            tries[f"r{rid} first walk to {s}"] = blind_try(world, tuple(info["start"]), s, victim, True)
        for a in info["charged_at"]:
            if a not in from_st and any(station_dist[a, s] + RESERVE <= FULL_ENERGY for s in from_st):
                tries[f"r{rid} expedition from {a}"] = blind_try(world, tuple(map(int, world.stations[a])), a,
                                                                  victim, False)
    return tries


def classify(rescued: set[int], joint_victims: list[int], tries_of: dict[int, dict[str, str]]) -> dict[str, Any]:
    """The joint optimum's victims not rescued, each a fleet loss (`reachable`: some blind try of `tries_of[v]`
    rescued it, so a robot alone with its own rules would have) or `unreachable` (no robot alone and blind could)."""
    lost = sorted(set(joint_victims) - rescued)
    reach = [v for v in lost if "rescued" in tries_of.get(v, {}).values()]
    return {"lost": lost, "blind_reachable": reach, "blind_unreachable": [v for v in lost if v not in reach]}


def _events(run: Path) -> list[dict[str, Any]]:
    out = []
    with (run / "timeline.jsonl").open() as f:
        for line in f:
            e = json.loads(line)
            if e.get("k") in ("event", "plan", "tasks"):
                out.append(e)
    return out


def _map_found(cfg: MissionConfig, run: Path) -> MissionConfig:
    """A run's config whose map file is gone (a matrix run from a worktree since removed) reads the public map of the
    same name from this checkout, and says so; any other missing map is the caller's MapError."""
    name = cfg.world.map
    if name is None:
        return cfg
    here = BENCHMARK_DIR / Path(name).name
    if Path(name).exists() or not here.exists():
        return cfg
    print(f"lost_victims: {run.name}: {name} is gone; reading {here}", file=sys.stderr)
    return cfg.model_copy(update={"world": cfg.world.model_copy(update={"map": str(here)})})


def analyse(run: Path) -> dict[str, Any]:
    """The analysis of one run folder (report.json, config.json, timeline.jsonl)."""
    report = json.loads((run / "report.json").read_text())
    cfg = _map_found(MissionConfig.model_validate(json.loads((run / "config.json").read_text())), run)
    world = build_world(cfg)
    m = report["mission"]
    n_v = len(world.victims)
    st_xy = [tuple(map(int, s)) for s in world.stations]
    fields = distance_fields(world.grid, st_xy, corner_cutting=world.corner_cutting)
    at = lambda pts: fields[:, pts[:, 1], pts[:, 0]].T  # noqa: E731  (points, stations)
    station_dist = at(np.asarray(world.stations, dtype=np.int64))
    start_dist = at(np.asarray(world.robot_starts, dtype=np.int64))
    st_to_v = at(np.asarray(world.victims, dtype=np.int64).reshape(-1, 2))
    fits = fits_from_full(st_to_v)
    comps = tether_components(station_dist)
    comp_of = {s: i for i, c in enumerate(comps) for s in c}
    events = _events(run)
    rescued = {int(v) for r in report["robots"] for v in r.get("rescued", [])}
    robots: dict[int, dict[str, Any]] = {}
    for r in report["robots"]:
        rid = int(r["id"])
        enter = [i for i, c in enumerate(comps) if any(start_dist[rid, s] + RESERVE <= FULL_ENERGY for s in c)]
        charged = [int(e["target"]) - n_v for e in events
                   if e["k"] == "event" and e.get("r") == rid and e.get("kind") == "charged"]
        first_plan = next((e for e in events if e["k"] == "plan"), None)
        planned_first = None
        if first_plan is not None and rid < len(first_plan["seqs"]):
            planned_first = next((t - n_v for t in first_plan["seqs"][rid] if t >= n_v), None)
        robots[rid] = {
            "start": [int(v) for v in world.robot_starts[rid]],
            "start_to_stations": [round(float(d), 1) for d in start_dist[rid]],
            "can_enter_components": enter,
            "planned_first_station": planned_first,
            "first_charge": charged[0] if charged else None,
            "charged_at": sorted(set(charged)),
            "stranded": bool(r.get("stranded")), "out_of_energy": bool(r.get("out_of_energy")),
            "expeditions": r.get("expeditions"), "expedition_turns": r.get("expedition_turns"),
            "from_state_file": bool(r.get("from_state_file")),
            "rescued": r.get("rescued", []),
        }
    joint = m.get("achievable_at_start") or {}
    lost = []
    for v in sorted(set(joint.get("victims", [])) - rescued):
        from_st = [int(s) for s in np.flatnonzero(fits[v])]
        c = sorted({comp_of[s] for s in from_st})
        one_way = sorted(rid for rid, info in robots.items()
                         if any(station_dist[a, s] + RESERVE <= FULL_ENERGY
                                for a in info["charged_at"] for s in from_st))
        about = [f"r{e['r']} {e['kind']} {e.get('reason', '')} at ({e['x']},{e['y']}) b={e['b']:.0f} t={e['t']:.1f}"
                 for e in events if e["k"] == "event" and e.get("target") == v and e.get("kind") != "rescued"]
        gu = (m.get("given_up") or {}).get(str(v))
        # Which robot could have done it, had it known nothing more than it sensed: its first walk from its start to
        # the nearest station the victim fits from, and an expedition from each station it charged at.
        tries = blind_tries(world, robots, from_st, start_dist, station_dist, v)
        lost.append({
            "victim": v, "fits_from": from_st, "components": c,
            "station_to_victim": [round(float(st_to_v[v, s]), 1) for s in from_st],
            "optimum_robot": [int(r) for r, st in (joint.get("assignment") or {}).items() if set(st) & set(from_st)],
            "could_enter_at_start": sorted(rid for rid, info in robots.items()
                                           if set(info["can_enter_components"]) & set(c)),
            "one_way_from_a_charged_station": one_way,
            "events": about,
            "blind_tries": tries,
            # A fleet loss when some robot alone and blind rescues it; else no blind robot alone could.
            "blind": "reachable" if v in classify(rescued, [v], {v: tries})["blind_reachable"] else "unreachable",
            "given_up": None if gu is None else gu.get("reason", "")[:80],
        })
    hops = [[round(float(d), 1) for d in row] for row in station_dist]
    return {
        "run": run.name, "rescued": len(rescued), "achievable": m.get("victims_achievable_at_start"),
        "lost_by_fleet": m.get("victims_lost_by_fleet"), "stations": [list(s) for s in st_xy],
        "station_dist": hops, "components": comps,
        "tethered_hops": [[j for j in range(len(st_xy)) if j != i and hop_fits(station_dist[i, j])]
                          for i in range(len(st_xy))],
        "victims_per_station": [int(fits[:, s].sum()) for s in range(len(st_xy))],
        "robots": robots, "lost": lost,
        "lost_blind_reachable": sum(v["blind"] == "reachable" for v in lost),
        "lost_blind_unreachable": sum(v["blind"] == "unreachable" for v in lost),
    }


def _print(a: dict[str, Any]) -> None:
    print(f"== {a['run']}: rescued {a['rescued']}, joint optimum {a['achievable']}, lost by fleet {a['lost_by_fleet']}"
          f" (alone and blind: {a['lost_blind_reachable']} reachable, {a['lost_blind_unreachable']} not)")
    print(f"   stations {a['stations']} victims fitting each {a['victims_per_station']} components {a['components']}")
    for i, row in enumerate(a["station_dist"]):
        print(f"   station {i} -> {row}")
    for rid, r in a["robots"].items():
        print(f"   robot {rid} start {r['start']} to stations {r['start_to_stations']}"
              f" enters {r['can_enter_components']}"
              f" planned first {r['planned_first_station']} first charge {r['first_charge']} charged at"
              f" {r['charged_at']} exp {r['expeditions']}/{r['expedition_turns']}"
              f"{' STRANDED' if r['stranded'] else ''}{' DRY' if r['out_of_energy'] else ''}"
              f"{' (killed)' if r['from_state_file'] else ''}")
    for v in a["lost"]:
        print(f"   LOST v{v['victim']} (blind-{v['blind']}) fits from {v['fits_from']} ({v['station_to_victim']})"
              f" optimum robot"
              f" {v['optimum_robot']} could enter {v['could_enter_at_start']}"
              f" one-way {v['one_way_from_a_charged_station']}"
              f" given up: {v['given_up']}")
        print(f"        alone and blind: {v['blind_tries']}")
        for e in v["events"]:
            print(f"        {e}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders, or folders holding them (a matrix's runs/)")
    p.add_argument("--json", type=Path, help="write the analyses here too")
    p.add_argument("--all", action="store_true", help="also missions that lost nothing")
    args = p.parse_args(argv)
    folders: list[Path] = []
    for r in args.runs:
        if (r / "report.json").exists():
            folders.append(r)
        elif r.is_dir():
            folders.extend(sorted(d for d in r.iterdir() if (d / "report.json").exists()))
        else:
            print(f"lost_victims: {r}: not a run folder", file=sys.stderr)
            return 2
    out, skipped = [], 0
    for run in folders:
        try:
            a = analyse(run)
        except MapError as e:  # one line per run it cannot rebuild, the others still analysed
            print(f"lost_victims: {run}: skipped: {e}", file=sys.stderr)
            skipped += 1
            continue
        out.append(a)
        if a["lost"] or args.all or any(r["stranded"] for r in a["robots"].values()):
            _print(a)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 1 if skipped else 0


if __name__ == "__main__":
    sys.exit(main())
