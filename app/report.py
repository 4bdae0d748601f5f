"""Build report.json from every process's final counters, write the run's CSVs and plots, print tables."""

from __future__ import annotations

import csv
import json
import statistics
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from app.completion import body_rescues
from app.netns import format_netns_table
from common.config import MissionConfig
from common.energy import achievable_at_start, reach_proof, reachable_at_start, tether_proof
from common.errors import BjotError
from common.meter import check_balance, merge, totals
from common.pathfinding import astar
from common.run_folder import robot_state_path
from common.state import RobotState
from common.trust import merge_refusals
from common.world import FULL_ENERGY, World, distance_field, distance_fields


def path_quality(world: World, robot_metrics: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate of the legs robots walked, and walked length / A* optimal length on the true map (under the
    world's move rule, the one the robots obeyed)."""
    ratios, reached, total = [], 0, 0
    cache: dict[tuple[tuple[int, int], tuple[int, int]], float] = {}
    for m in robot_metrics:
        for leg in m.get("counters", {}).get("legs", []):
            total += 1
            if not leg["reached"]:
                continue
            reached += 1
            start, goal = tuple(leg["start"]), tuple(leg["goal"])
            if start == goal:
                continue
            key = (start, goal)
            if key not in cache:
                cache[key] = astar(world.grid, start, goal, corner_cutting=world.corner_cutting).length
            optimal = cache[key]
            if np.isfinite(optimal) and optimal > 0:
                ratios.append(leg["length"] / optimal)
    names = sorted({m.get("counters", {}).get("pathfinder", "?") for m in robot_metrics})
    return {
        "algorithm": ",".join(names),
        "legs": total,
        "success_rate": reached / total if total else 1.0,
        "ratio_to_astar": statistics.median(ratios) if ratios else 1.0,
        "ratio_p90": float(np.percentile(ratios, 90)) if ratios else 1.0,
        "ratio_mean": statistics.fmean(ratios) if ratios else 1.0,
    }


def _unreported_robots(cfg: MissionConfig, metrics: dict[tuple[str, int], dict[str, Any]]) -> list[dict[str, Any]]:
    """Robots that sent no metrics (killed, never restarted): their body's last saved state stands in."""
    out = []
    for rid in range(cfg.robots):
        if ("robot", rid) in metrics or not cfg.output_dir:
            continue
        try:
            state = RobotState.load(robot_state_path(cfg.output_dir, rid))
        except (OSError, ValueError):
            continue
        legs = [{"target": g.target_id, "start": list(g.start), "goal": list(g.goal), "steps": g.steps,
                 "length": g.length, "reached": g.reached, "detour": g.detour} for g in state.legs]
        out.append({"id": rid, "counters": {"rescued": state.rescued, "distance": state.distance,
                                             "energy_used": state.energy_used, "steps": state.steps,
                                             "battery": state.battery, "charges": state.charges,
                                             "legs": legs, "from_state_file": True}})
    return out


def build_report(cfg: MissionConfig, world: World, metrics: dict[tuple[str, int], dict[str, Any]],
                 launched: list[dict[str, Any]], wall_s: float, extra: dict[str, Any] | None = None,
                 started_mono: float | None = None) -> dict[str, Any]:
    """report.json (docs/contract.md §10) from the launcher's view and every process's metrics message."""
    robots = [m for (role, _), m in sorted(metrics.items()) if role == "robot"]
    robots += _unreported_robots(cfg, metrics)
    aps = [m for (role, _), m in sorted(metrics.items()) if role == "ap"]
    lead = next((m for m in aps if m["counters"].get("lead")), aps[0] if aps else None)
    lead_c = lead["counters"] if lead else {}
    rescued_truth, anomalies = rescue_truth(cfg, robots, aps)
    out_of_energy = sorted(int(m["id"]) for m in robots if m["counters"].get("out_of_energy"))
    processes = []
    for p in launched:
        m = metrics.get((p["role"], p["id"]))
        processes.append({"role": p["role"], "id": p["id"], "pid": m["pid"] if m else p["pid"],
                          "host": m["host"] if m else p.get("host", "localhost"), "reported": m is not None,
                          "exit_code": p.get("exit_code"), "cpu_s": m.get("cpu_s") if m else None,
                          "max_rss_mb": m.get("max_rss_mb") if m else None,
                          "private_mb": m.get("private_mb") if m else None,
                          # the main loop's longest stall (common/loop_timing.py; vetted by app/collector_checks.py)
                          **({"loop": m["loop"]} if m and isinstance(m.get("loop"), dict) else {}),
                          **({"app_bytes": totals(m.get("bytes", {}))} if m else {})})
    bytes_section = merge([m["bytes"] for m in metrics.values()])
    _since_launch(aps, started_mono)
    plans = merged_plans(aps)
    first_plan = plans[0] if plans else {}
    tasks_per_robot = [0] * cfg.robots
    for m in robots:
        tasks_per_robot[int(m["id"])] = len(m["counters"].get("rescued", []))
    allocation = {
        "algorithm": first_plan.get("algorithm", cfg.allocation.algorithm),
        "total_travel": round(sum(m["counters"].get("distance", 0.0) for m in robots), 3),
        "estimated_travel": first_plan.get("total_travel"),
        "tasks_per_robot": tasks_per_robot,
        "planned_tasks_per_robot": first_plan.get("tasks_per_robot"),
        "plans": plans,
    }
    missing = [v for v in range(len(world.victims)) if v not in set(rescued_truth)]
    if missing and str((extra or {}).get("stop_reason", "")).startswith("mission complete"):
        # the lead AP declared the mission complete, the robots' own counters say otherwise: an AP was lied to
        anomalies.append({"kind": "mission_complete_declared_with_victims_missing", "victims": missing,
                          "ap_victims_rescued": lead_c.get("victims_rescued")})
    report = {
        "mission": {
            "id": cfg.mission, "seed": cfg.seed, "robots": cfg.robots, "aps": cfg.aps,
            "victims_total": len(world.victims), "victims_rescued": len(rescued_truth),
            "robots_unreported": sorted(i for i in range(cfg.robots) if ("robot", i) not in metrics),
            "stations": len(world.stations), "completed": not missing and not anomalies,
            "anomalies": anomalies,
            "robots_out_of_energy": len(out_of_energy), "robots_out_of_energy_ids": out_of_energy,
            "wall_s": round(wall_s, 3),
            "energy_used": round(sum(m["counters"].get("energy_used", 0.0) for m in robots), 3),
            "steps": sum(m["counters"].get("steps", 0) for m in robots),
            "victims_missed": {int(v): lead_c.get("given_up", {}).get(str(v), lead_c.get("given_up", {}).get(v,
                               "not rescued when the mission stopped")) for v in missing},
            "ap_victims_rescued": lead_c.get("victims_rescued"),
            "rescues": rescue_ledger(rescued_truth, aps),
            "duplicate_rescues": lead_c.get("duplicate_rescues", 0),
            "map": {"width": world.width, "height": world.height, "kind": cfg.world.map or cfg.world.kind,
                    "corner_cutting": world.corner_cutting},
        },
        "processes": processes,
        "bytes": bytes_section,
        "bytes_balance_problems": check_balance(bytes_section),
        "models": [m for ap in aps for m in ap["counters"].get("models", [])],
        # models not rebuilt, the quarantined ones (edge/model_checks.py) among them, as the lead AP saw them
        "models_failed": [f for ap in aps if ap is lead for f in ap["counters"].get("model_failures", []) or []],
        "allocation": allocation,
        "paths": path_quality(world, robots),
        "robots": [{"id": int(m["id"]), **{k: v for k, v in m["counters"].items() if k != "legs"}} for m in robots],
        "refused": refused_section(metrics, extra),
    }
    report["timing"] = dispatch_timing(aps, robots)
    report["joint"] = joint_summary(lead_c.get("joint"), robots)
    report["mission"].update(mission_outcome(world, lead_c, robots, rescued_truth, allocation))
    report["mission"].update(mission_timing(robots, started_mono, lead_c, plans))
    allocation["learned_candidates"] = lead_c.get("learned_candidates", [])
    if extra:
        report.update(extra)
    return report


def _since_launch(aps: list[dict[str, Any]], started_mono: float | None) -> None:
    """Give each AP's plan records `made_since_launch_s`: their `made_at_s` is on the AP's own clock (seconds
    since that process started), the page's and the log's on the launcher's (seconds since launch)."""
    for ap in aps:
        own = ap.get("started_mono")
        if own is None or started_mono is None:
            continue
        c = ap["counters"]
        for rec in [*c.get("plans", []), *c.get("adopted_plans", []), *c.get("learned_candidates", [])]:
            if rec.get("made_at_s") is not None:
                rec["made_since_launch_s"] = round(float(rec["made_at_s"]) + float(own) - started_mono, 2)


def model_rounds(models: list[dict[str, Any]]) -> dict[tuple[int, int], int]:
    """(robot, version) -> the upload round of that robot, 1, 2, ... in version order: a model version is a
    robot's Unix timestamp, unreadable in a table."""
    rounds: dict[tuple[int, int], int] = {}
    for robot in {int(m["robot"]) for m in models}:
        versions = sorted({int(m["version"]) for m in models if int(m["robot"]) == robot})
        rounds.update({(robot, v): i for i, v in enumerate(versions, 1)})
    return rounds


def report_console() -> Any:
    """The console of the report's tables: the terminal's width, or wide enough for every column when piped
    (rich would cut a pipe to 80 columns: "rescu…")."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=220)


def rescue_truth(cfg: MissionConfig, robots: list[dict[str, Any]],
                 aps: list[dict[str, Any]]) -> tuple[list[int], list[dict[str, Any]]]:
    """The victims rescued, from each robot's own counters (its final report, or its body's state file), cross-
    checked with the rescues the APs accepted. A robot that left no counters at all is taken at what the APs
    heard from it. Every disagreement is an anomaly: a mission with one is never `completed`."""
    own = {int(m["id"]): {int(v) for v in m["counters"].get("rescued", [])} for m in robots}
    anomalies: list[dict[str, Any]] = []
    for r, done in list(own.items()):
        # The body's state file (written before any rescue is reported) is the robot's own record on its own
        # machine: a final report that claims more than it is a forgery on the robot's key, not the robot.
        body = body_rescues(cfg, r)
        if body is not None and done - body:
            anomalies.append({"kind": "robot_report_claims_rescues_its_state_file_lacks", "robot": r,
                              "victims": sorted(done - body)})
            own[r] = done & body
    heard: dict[int, set[int]] = {}  # robot -> victims an AP credited to it
    for a in aps:
        for v, r in (a["counters"].get("rescued_by") or {}).items():
            heard.setdefault(int(r), set()).add(int(v))
    truth = set().union(*own.values()) if own else set()
    for r in range(cfg.robots):
        if r not in own:
            truth |= heard.get(r, set())  # no counters of its own: only the APs' word
            continue
        claimed_not_done = sorted(heard.get(r, set()) - own[r])
        if claimed_not_done:
            anomalies.append({"kind": "ap_credited_rescues_the_robot_did_not_make", "robot": r,
                              "victims": claimed_not_done})
        done_not_heard = sorted(own[r] - set().union(*heard.values()) if heard else own[r])
        if done_not_heard and aps:
            anomalies.append({"kind": "robot_rescues_no_ap_accepted", "robot": r, "victims": done_not_heard})
    return sorted(v for v in truth if 0 <= v < cfg.victims), anomalies


def rescue_ledger(confirmed: list[int], aps: list[dict[str, Any]]) -> dict[str, Any]:
    """Claimed, confirmed and refused rescues, apart: `claimed` what the APs credited (a robot's word, checked),
    `confirmed` what the robots' own counters and state files hold (the report's truth: `completed` needs every
    victim confirmed), `refused` the (robot, victim) claims an AP turned down, `unverified` the claims an AP took
    unchecked (the first status it heard of a robot)."""
    claimed = sorted({int(v) for a in aps for v in (a["counters"].get("rescued_by") or {})})
    refused = sorted({(int(c["robot"]), int(c["victim"])) for a in aps
                      for c in a["counters"].get("refused_claims") or []})
    unverified = sorted({(int(c["robot"]), int(c["victim"])) for a in aps
                         for c in a["counters"].get("unverified_claims") or []})
    return {"claimed": claimed, "confirmed": list(confirmed),
            "claimed_not_confirmed": sorted(set(claimed) - set(confirmed)),
            "refused": [{"robot": r, "victim": v} for r, v in refused],
            "unverified": [{"robot": r, "victim": v} for r, v in unverified]}


def refused_section(metrics: dict[tuple[str, int], dict[str, Any]], extra: dict[str, Any] | None) -> dict[str, Any]:
    """Every well-formed message a process refused, by message type and reason, in total and per process."""
    by_process = {f"{role}/{pid}": m.get("refused") or {} for (role, pid), m in sorted(metrics.items())}
    if extra and extra.get("launcher_refused"):
        by_process["launcher/0"] = extra["launcher_refused"]
    by_process = {k: v for k, v in by_process.items() if v}
    merged = merge_refusals(list(by_process.values()))
    return {"total": sum(n for reasons in merged.values() for n in reasons.values()), "by_type": merged,
            "by_process": by_process}


def mission_timing(robots: list[dict[str, Any]], started_mono: float | None, lead: dict[str, Any],
                   plans: list[dict[str, Any]]) -> dict[str, Any]:
    """When robots first moved and when the last victim was rescued (seconds from the launch; time.monotonic(),
    one clock for every process of a host), the walked makespan (the longest robot's walk, in cells), and how
    many plan versions there were."""
    moves = [float(m["counters"]["first_move_mono"]) for m in robots if m["counters"].get("first_move_mono")]
    rescues = [float(t) for m in robots for t in m["counters"].get("rescue_mono", [])]
    out: dict[str, Any] = {
        "time_to_first_move_s": round(min(moves) - started_mono, 2) if moves and started_mono else None,
        "time_to_last_rescue_s": round(max(rescues) - started_mono, 2) if rescues and started_mono else None,
        "walked_makespan": round(max((float(m["counters"].get("distance", 0.0)) for m in robots), default=0.0), 3),
        "plan_versions": len(plans),
    }
    first = (lead.get("plans") or [{}])[0]
    if lead.get("poi_received_s") is not None and first.get("made_at_s") is not None:
        # What the lead AP itself adds: from holding the PoIs to the first plan out (robots' reports included).
        out["first_plan_after_poi_s"] = round(float(first["made_at_s"]) - float(lead["poi_received_s"]), 2)
    return out


def dispatch_timing(aps: list[Mapping[str, Any]], robots: list[Mapping[str, Any]]) -> dict[str, Any]:
    """Per robot, seconds from the first tasks message any AP sent it to its first move (both on
    time.monotonic(), one clock for every process of a host); their median and max."""
    dispatched: dict[str, float] = {}
    for ap in aps:
        for rid, t in ap["counters"].get("first_dispatch_mono", {}).items():
            dispatched[rid] = min(float(t), dispatched.get(rid, float("inf")))
    per_robot = {}
    for m in robots:
        moved, rid = m["counters"].get("first_move_mono"), str(m["id"])
        if moved is not None and rid in dispatched:
            per_robot[rid] = round(float(moved) - dispatched[rid], 4)
    values = sorted(per_robot.values())
    return {"dispatch_to_first_move_s": per_robot,
            "median_dispatch_to_first_move_s": statistics.median(values) if values else None,
            "max_dispatch_to_first_move_s": values[-1] if values else None,
            "first_dispatch_mono": min(dispatched.values()) if dispatched else None}


def merged_plans(aps: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every plan version any AP made or adopted, by version: the maker's own record wins (it has the estimate),
    so the report keeps a plan even when its maker died or another AP leads at the end."""
    by_version: dict[int, dict[str, Any]] = {}
    for ap in aps:
        c = ap["counters"]
        for p in [*c.get("plans", []), *c.get("adopted_plans", [])]:
            old = by_version.get(int(p["version"]))
            if old is None or (old.get("adopted") and not p.get("adopted")):
                by_version[int(p["version"])] = p
    return [by_version[v] for v in sorted(by_version)]


def mission_outcome(world: World, lead: dict[str, Any], robots: list[dict[str, Any]], rescued: list[int],
                    allocation: dict[str, Any]) -> dict[str, Any]:
    """What the mission promised, checked on the true map: every victim within reach rescued, every give-up
    with a proof the true map confirms (an `exhausted` give-up claims nothing of the map: the joint optimum judges
    it), walked travel against the plan's estimate, legs reached."""
    station_xy = [tuple(map(int, s)) for s in world.stations]
    # One field per station, computed once: the nearest-station field, the tether re-checks and the start check.
    fields = distance_fields(world.grid, station_xy, corner_cutting=world.corner_cutting)
    station_field = fields.min(axis=0) if station_xy else np.full(world.grid.shape, np.inf)
    given_up = {}
    for key, reason in (lead.get("given_up") or {}).items():
        v = int(key)
        if v in rescued:
            continue
        proof = (lead.get("given_up_proofs") or {}).get(key)
        true: dict[str, Any] = reach_proof(
            v, float(station_field[int(world.victims[v][1]), int(world.victims[v][0])]), None, "true map")
        if isinstance(proof, dict) and proof.get("kind") == "tether" and true["reachable"]:
            # Within a full battery of a station: the claim is that no robot may walk to those stations. The same
            # closure from the same stations on the true map (its distances are never shorter).
            stations = np.array([[f[y, x] for x, y in station_xy] for f in fields])
            vx, vy = int(world.victims[v][0]), int(world.victims[v][1])
            true = tether_proof(v, stations, fields[:, vy, vx], [int(s) for s in proof.get("stations_reachable", [])],
                                "true map") or {"victim": v, "kind": "tether", "reachable": True, "on": "true map"}
        if isinstance(proof, dict) and proof.get("kind") == "exhausted":
            # The fleet, on what it knew, had no way left: no claim about the map, so nothing the true map could
            # refute. Judged by the joint optimum instead (`victims_lost_by_fleet`), and per victim by the start
            # (`victims_given_up_reachable`); `true_map` is the reach check, as information.
            given_up[str(v)] = {"reason": reason, "proof": proof, "true_map": true, "refuted": False,
                                "judged_by": "joint optimum"}
            continue
        given_up[str(v)] = {"reason": reason, "proof": proof, "true_map": true, "refuted": bool(true["reachable"])}
    lost = [v for v in range(len(world.victims)) if v not in set(rescued) and
            (str(v) not in given_up or given_up[str(v)]["refuted"])]
    exhausted = sorted(int(k) for k, e in given_up.items() if e.get("judged_by") == "joint optimum")
    at_start = _reachable_at_start(world, robots, fields)
    joint = _achievable_at_start(world, robots, fields)
    achievable = len(joint["victims"])
    for key, entry in given_up.items():
        entry["reachable_at_start"] = bool(at_start[int(key)])
    # A give-up proof holds for the fleet as it stood when it was made; the fleet's own choices can make it true.
    # Reachable from the start (the robots that stayed in the mission) but given up: the fleet lost it.
    given_up_reachable = sorted(int(k) for k, e in given_up.items() if e["reachable_at_start"] and not e["refuted"])
    legs = [g for m in robots for g in m["counters"].get("legs", [])]
    estimate = allocation.get("estimated_travel")
    true_cost = _first_plan_on_true_map(world, allocation.get("plans") or [])
    walked = allocation.get("total_travel", 0.0)
    charges = sum(int(m["counters"].get("charges", 0)) for m in robots)
    return {
        "given_up": given_up,
        "victims_lost": lost,  # not rescued, and no proof (or the true map refutes it): the promise broken
        "victims_given_up_reachable": given_up_reachable,  # proven for the fleet it had become, reachable at start
        # Given up with an `exhausted` proof (no robot left to ask; no reach claim): judged by the joint optimum.
        "victims_given_up_exhausted": exhausted,
        "victims_reachable_at_start": int(at_start.sum()),  # per victim: some robot alone could (information)
        # The joint optimum: the most victims the robots that stayed could rescue together under the energy rule
        # (each serves the one tether component of its first charge); rescued fewer: the fleet lost the rest.
        "victims_achievable_at_start": achievable,
        "victims_lost_by_fleet": max(0, achievable - len(set(rescued))),
        "achievable_at_start": joint,
        "robots_stranded_ids": sorted(int(m["id"]) for m in robots if m["counters"].get("stranded")),
        "walked_over_planned": round(walked / estimate, 4) if estimate else None,
        # The same routes costed on the true map: what is left is execution, not the AP's blind estimate.
        "first_plan_on_true_map": round(true_cost, 3) if true_cost else None,
        "walked_over_planned_true_map": round(walked / true_cost, 4) if true_cost else None,
        "legs_reached": round(sum(bool(g.get("reached")) for g in legs) / len(legs), 4) if legs else None,
        "charges": charges, "charges_per_rescue": round(charges / len(rescued), 3) if rescued else None,
        "refusals": lead.get("refusals", []), "taken_back": lead.get("taken_back", []),
    }


def _reachable_at_start(world: World, robots: list[dict[str, Any]], fields: np.ndarray) -> np.ndarray:
    """`reachable_at_start` on the true map (`fields`: one distance field per station), from the start cells of the
    robots that stayed in the mission (a robot killed and never back left no final report of its own: what only it
    could reach was not the fleet's to lose)."""
    stayed = [int(m["id"]) for m in robots if not m["counters"].get("from_state_file")]
    if not len(world.stations) or not stayed:
        return np.zeros(len(world.victims), dtype=bool)
    at = lambda pts: fields[:, pts[:, 1], pts[:, 0]].T  # noqa: E731  (points, stations)
    starts = np.asarray(world.robot_starts, dtype=np.int64)[stayed]
    return reachable_at_start(at(np.asarray(world.stations, dtype=np.int64)), at(starts),
                              at(np.asarray(world.victims, dtype=np.int64).reshape(-1, 2)),
                              [FULL_ENERGY] * len(stayed))


def _achievable_at_start(world: World, robots: list[dict[str, Any]], fields: np.ndarray) -> dict[str, Any]:
    """`achievable_at_start` on the true map for the robots that stayed in the mission (as `_reachable_at_start`):
    the victims of the best assignment of robots to tether components, whether it is exact, and the assignment."""
    stayed = [int(m["id"]) for m in robots if not m["counters"].get("from_state_file")]
    if not len(world.stations) or not stayed:
        return {"victims": [], "exact": True, "assignment": {}, "components": []}
    at = lambda pts: fields[:, pts[:, 1], pts[:, 0]].T  # noqa: E731  (points, stations)
    starts = np.asarray(world.robot_starts, dtype=np.int64)[stayed]
    joint = achievable_at_start(at(np.asarray(world.stations, dtype=np.int64)), at(starts),
                                at(np.asarray(world.victims, dtype=np.int64).reshape(-1, 2)),
                                [FULL_ENERGY] * len(stayed))
    return {"victims": joint.victims, "exact": joint.exact,
            # robot id -> the stations of the component it serves in the best assignment
            "assignment": {str(stayed[r]): joint.components[c] for r, c in sorted(joint.assignment.items())},
            "components": joint.components}


def _first_plan_on_true_map(world: World, plans: list[dict[str, Any]]) -> float | None:
    """The first plan's routes (charging stops included) as path lengths on the true map, from the robot starts."""
    if not plans or "sequences" not in plans[0] or plans[0].get("algorithm") == "regroup":
        return None
    targets = world.targets()
    fields: dict[int, np.ndarray] = {}
    total = 0.0
    for rid, seq in plans[0]["sequences"].items():
        pos = tuple(map(int, world.robot_starts[int(rid)]))
        for t in seq:
            if t not in fields:
                fields[t] = distance_field(world.grid, [tuple(map(int, targets[t]))],
                                           corner_cutting=world.corner_cutting)
            total += float(fields[t][pos[1], pos[0]])
            pos = tuple(map(int, targets[t]))
    return total if np.isfinite(total) else None


def joint_summary(joint: dict[str, Any] | None, robot_metrics: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The AP's further training, and how well its path-cost estimates matched the legs robots walked."""
    if not joint:
        return joint
    out = {k: v for k, v in joint.items() if k != "estimates"}
    estimates = {(e[0], e[1], e[2], e[3]): e[4] for e in joint.get("estimates", [])}
    errors = []
    for m in robot_metrics:
        for leg in m.get("counters", {}).get("legs", []):
            key = (*leg["start"], *leg["goal"])
            if leg["reached"] and key in estimates and leg["length"] > 0:
                errors.append((estimates[key] - leg["length"]) / leg["length"])
    out["cost_estimate_error"] = {
        "legs_compared": len(errors),
        "median_relative_error": statistics.median(errors) if errors else None,
        "median_abs_relative_error": statistics.median([abs(e) for e in errors]) if errors else None,
    }
    return out


def write_run_outputs(run_dir: Path, report: dict[str, Any], world: World,
                      metrics: dict[tuple[str, int], dict[str, Any]]) -> None:
    """report.json, bytes.csv, legs.csv and two PNGs (the mission map, bytes per type)."""
    (run_dir / "report.json").write_text(json.dumps(report, indent=2, default=_json_default))
    with open(run_dir / "bytes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["kind", "name", "messages", "offered", "delivered", "dropped", "retransmitted"])
        for link, c in report["bytes"]["by_link"].items():
            w.writerow(["link", link, c["messages"], c["offered"], c["delivered"], c["dropped"], c["retransmitted"]])
        for t, c in report["bytes"]["by_type"].items():
            w.writerow(["type", t, c["messages"], c["bytes"], c.get("delivered", 0), c.get("dropped", 0),
                        c.get("retransmitted", 0)])
    with open(run_dir / "legs.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["robot", "target", "start_x", "start_y", "goal_x", "goal_y", "steps", "length", "reached",
                    "detour"])
        for (role, rid), m in sorted(metrics.items()):
            if role != "robot":
                continue
            for leg in m["counters"].get("legs", []):
                w.writerow([rid, leg["target"], *leg["start"], *leg["goal"], leg["steps"], leg["length"],
                            leg["reached"], leg["detour"]])
    _plot_mission(run_dir / "mission.png", report, world, metrics)
    _plot_bytes(run_dir / "bytes.png", report)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, set):
        return sorted(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _plot_mission(path: Path, report: dict[str, Any], world: World,
                  metrics: dict[tuple[str, int], dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(world.grid, cmap="Greys", origin="upper")
    missed = {int(v) for v in report["mission"]["victims_missed"]}
    colours = plt.cm.tab10.colors
    for (role, rid), m in sorted(metrics.items()):
        if role != "robot":
            continue
        for leg in m["counters"].get("legs", []):
            ax.plot([leg["start"][0], leg["goal"][0]], [leg["start"][1], leg["goal"][1]],
                    color=colours[rid % 10], lw=0.8, alpha=0.7)
    v = world.victims
    ok = np.array([i not in missed for i in range(len(v))], dtype=bool)
    ax.scatter(v[ok, 0], v[ok, 1], c="tab:red", s=18, label="victim (rescued)")
    if (~ok).any():
        ax.scatter(v[~ok, 0], v[~ok, 1], c="black", marker="x", s=30, label="victim (missed)")
    ax.scatter(world.stations[:, 0], world.stations[:, 1], c="tab:blue", marker="s", s=40, label="station")
    ax.scatter(world.robot_starts[:, 0], world.robot_starts[:, 1], c="tab:green", marker="^", s=40,
               label="robot start")
    ms = report["mission"]
    ax.set_title(f"mission {ms['id']}: {ms['victims_rescued']}/{ms['victims_total']} rescued, "
                 f"{ms['wall_s']:.1f} s (lines: legs start→target)")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bytes(path: Path, report: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    types = report["bytes"]["by_type"]
    names = list(types)
    fig, ax = plt.subplots(figsize=(8, 4))
    delivered = [types[n].get("delivered", 0) for n in names]
    dropped = [types[n].get("dropped", 0) for n in names]
    ax.bar(names, delivered, label="delivered")
    ax.bar(names, dropped, bottom=delivered, label="dropped")
    ax.set_yscale("symlog")
    ax.set_ylabel("bytes")
    ax.set_title("bytes offered per message type")
    ax.legend()
    plt.setp(ax.get_xticklabels(), rotation=30, ha="right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def load_report(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "report.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise BjotError(f"{path} does not exist (is {run_dir} a finished run folder?)") from None
    except (OSError, ValueError) as e:
        raise BjotError(f"{path} cannot be read: {e}") from None


def _s(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def print_report(report: dict[str, Any]) -> None:
    """The run's tables: mission, allocation and paths, bytes per link and per message type."""
    from rich.table import Table

    console = report_console()
    ms = report["mission"]
    t = Table(title=f"mission {ms['id']} (seed {ms['seed']})")
    for col in ("robots", "aps", "victims", "rescued", "completed", "out of energy", "energy", "steps", "wall s"):
        t.add_column(col, justify="right")
    t.add_row(str(ms["robots"]), str(ms["aps"]), str(ms["victims_total"]), str(ms["victims_rescued"]),
              str(ms["completed"]), str(ms["robots_out_of_energy"]), f"{ms.get('energy_used', 0):.1f}",
              str(ms.get("steps", "")), f"{ms['wall_s']:.1f}")
    console.print(t)
    if ms.get("victims_missed"):
        for v, why in ms["victims_missed"].items():
            console.print(f"  victim {v} not rescued: {why}")
    for f in report.get("failover") or []:
        moved = ", ".join(f"{m['role']} {m['id']} {m['reconnected_s']:.3f}s" for m in f["failed_over"])
        console.print(f"  {f['fault']} at t={f['t']}s: failed over to another router: {moved or 'none'}")
    al, pa = report["allocation"], report["paths"]
    t = Table(title="allocation and paths")
    for col in ("allocator", "travel walked", "travel estimated", "tasks per robot", "pathfinder", "legs ok",
                "ratio to A* (median)"):
        t.add_column(col, justify="right")
    est = al.get("estimated_travel")
    t.add_row(str(al["algorithm"]), f"{al['total_travel']:.1f}", f"{est:.1f}" if est is not None else "-",
              str(al["tasks_per_robot"]), str(pa["algorithm"]), f"{pa['success_rate']:.1%}",
              f"{pa['ratio_to_astar']:.3f}")
    console.print(t)
    t = Table(title=f"plan versions (times in s since launch: first move {_s(ms.get('time_to_first_move_s'))}, "
                    f"last rescue {_s(ms.get('time_to_last_rescue_s'))}; walked makespan "
                    f"{ms.get('walked_makespan', 0):.1f})")
    for col in ("version", "algorithm", "made at (s since launch)", "took s", "estimate", "makespan", "why"):
        t.add_column(col, justify="right")

    def made(rec: dict[str, Any]) -> str:  # an older report has the AP's own clock only: say so
        if rec.get("made_since_launch_s") is not None:
            return _s(rec["made_since_launch_s"])
        return f"{_s(rec.get('made_at_s'))} (AP clock)" if rec.get("made_at_s") is not None else "-"

    for plan in al.get("plans", []):
        t.add_row(str(plan["version"]), str(plan["algorithm"]), made(plan), _s(plan.get("seconds")),
                  _s(plan.get("total_travel")), _s(plan.get("makespan")), str(plan.get("reason", ""))[:60])
    for cand in al.get("learned_candidates", []):
        if not cand.get("taken"):
            t.add_row("-", f"{cand['algorithm']} (not taken)", made(cand), "-",
                      _s(cand.get("estimate")), "-", str(cand.get("why", ""))[:60])
    console.print(t)
    t = Table(title="bytes per link")
    for col in ("link", "messages", "offered", "delivered", "dropped", "retransmitted"):
        t.add_column(col, justify="right")
    for link, c in report["bytes"]["by_link"].items():
        t.add_row(link, str(c["messages"]), str(c["offered"]), str(c["delivered"]), str(c["dropped"]),
                  str(c["retransmitted"]))
    console.print(t)
    t = Table(title="bytes per message type")
    for col in ("type", "messages", "bytes", "delivered", "dropped", "retransmitted", "received", "malformed"):
        t.add_column(col, justify="right")
    for name, c in report["bytes"]["by_type"].items():
        t.add_row(name, str(c["messages"]), str(c["bytes"]), str(c.get("delivered", 0)), str(c.get("dropped", 0)),
                  str(c.get("retransmitted", 0)), str(c.get("received_bytes", 0)),
                  str(c.get("malformed_messages", 0)))
    console.print(t)
    joint = report.get("joint")
    if joint and "pretrained" in joint:
        t = Table(title=f"joint training: allocation before and after further training on CCQ costs "
                        f"({joint['ap_map']} map, {len(joint['models_used'])} models)")
        for col in ("allocation", "travel", "energy", "victims", "feasible", "tasks per robot"):
            t.add_column(col, justify="right")
        for name in ("pretrained", "further_trained"):
            e = joint[name]
            t.add_row(name.replace("_", "-"), f"{e['total_travel']:.1f}", f"{e['energy']:.1f}",
                      f"{e['success_rate']:.0%}", str(e["feasible"]), str(e["tasks_per_robot"]))
        console.print(t)
        err = joint.get("cost_estimate_error", {})
        if err.get("legs_compared"):
            console.print(f"  AP path-cost estimates vs walked legs: median error "
                          f"{err['median_relative_error']:+.1%} (|error| {err['median_abs_relative_error']:.1%}) "
                          f"over {err['legs_compared']} legs")
    if report.get("netns"):
        console.print(format_netns_table(report["netns"]))
    if report.get("models"):
        t = Table(title="models (round: the robot's 1st, 2nd, ... upload; report.json keeps the version itself)")
        for col in ("robot", "round", "codec", "bytes", "chunks", "lost", "filled", "weight RMSE"):
            t.add_column(col, justify="right")
        rounds = model_rounds(report["models"])
        for m in report["models"]:
            rmse = m.get("weight_rmse")
            t.add_row(str(m["robot"]), str(rounds[(int(m["robot"]), int(m["version"]))]), m["codec"], str(m["bytes"]),
                      str(m["chunks"]),
                      str(m["lost"]), ", ".join(f"{k} {v}" for k, v in m["filled"].items() if v) or "-",
                      f"{rmse:.2e}" if isinstance(rmse, float) else "-")
        console.print(t)


def failover_section(metrics: Mapping[tuple[str, int], Mapping[str, Any]], faults: list[dict[str, Any]],
                     launcher_routers: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Per `kill` fault: every process whose session moved to routers it had not had before (a client of the
    killed AP's router failing over to another AP's), and how long after the kill it had one again.

    Uses each process's `routers` history (`ZenohBus.router_history`: time.monotonic(), one clock for every
    process of a host, polled every `ROUTER_POLL_S`) and the fault's `t_mono`."""
    histories = {key: list(m.get("routers", [])) for key, m in metrics.items()}
    if launcher_routers is not None:
        histories[("launcher", 0)] = list(launcher_routers)
    out = []
    for f in faults:
        if "t_mono" not in f or not str(f.get("fault", "")).startswith("kill"):
            continue
        t0 = float(f["t_mono"])
        moved = []
        for (role, rid), hist in sorted(histories.items()):
            before = [h for h in hist if h["t_mono"] <= t0]
            if not before or not before[-1]["routers"]:
                continue
            prev = set(before[-1]["routers"])
            back = next((h for h in hist if h["t_mono"] > t0 and h["routers"] and prev.isdisjoint(h["routers"])),
                        None)
            if back is not None:
                moved.append({"role": role, "id": rid, "from": sorted(prev), "to": back["routers"],
                              "reconnected_s": round(back["t_mono"] - t0, 3)})
        times = [m["reconnected_s"] for m in moved]
        out.append({"fault": f["fault"], "t": f.get("t"), "failed_over": moved,
                    "max_reconnected_s": max(times) if times else None,
                    "median_reconnected_s": sorted(times)[len(times) // 2] if times else None})
    return out

