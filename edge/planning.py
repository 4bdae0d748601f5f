"""From victim orders to the routes robots will walk: the AP's side of the shared energy rule.

An allocator (MHDQN or a baseline) decides which robot takes which victims, in which order. This
module turns that into the sequences the AP dispatches: the charging stops the shared rule
(`common.energy`) makes each robot take are written in, victims no full battery can reach are set
apart with their proof, and victims a robot cannot take (it refused them, or no chain of station
hops gets it there) go, by cheapest insertion, to a robot that can. The estimate of each route
includes its station visits, so a plan's estimate is what the robots will walk when the map holds
no surprise.

Pure logic, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.energy import (
    HOP_LAST_MOVE,
    RESERVE,
    expand_route,
    insert_cheapest,
    reach_proof,
    reachable_from_full,
    tether_proof,
)
from edge.allocation.base import MatrixCost


@dataclass(frozen=True)
class RobotPlanState:
    """What the AP knows of a robot when it plans: where it is and how far its known way home may be."""

    robot_id: int
    position: tuple[int, int]
    battery: float
    back: float = math.inf  # an upper bound of its known way home (inf: it has not charged yet)
    last_station: int | None = None  # target id of the station it last charged at


@dataclass
class FleetPlan:
    """Routes per robot id, with their estimates and what could not be placed."""

    sequences: dict[int, list[int]] = field(default_factory=dict)
    travel: dict[int, float] = field(default_factory=dict)
    charges: int = 0
    beyond_reach: dict[int, dict] = field(default_factory=dict)  # victim -> proof
    beyond_tether: dict[int, dict] = field(default_factory=dict)  # victim -> proof (every robot refused it)
    unplaced: list[int] = field(default_factory=list)  # victims no allowed robot may take now
    offered_unproven: list[int] = field(default_factory=list)  # offered without a route the AP can prove

    @property
    def total_travel(self) -> float:
        return float(sum(self.travel.values()))

    @property
    def makespan(self) -> float:
        """The longest route: when the last of the plan's victims is reached (cells of travel)."""
        return float(max(self.travel.values(), default=0.0))

    def tasks_per_robot(self, n_victims: int) -> dict[int, int]:
        return {r: sum(1 for t in s if t < n_victims) for r, s in self.sequences.items()}


def knowledge_distances(grid: np.ndarray, targets: np.ndarray, robots: list[RobotPlanState]) -> np.ndarray:
    """Path lengths on a knowledge map (1 = known obstacle, the rest taken as free): one row per target id,
    then one per robot in `robots` order; one column per target id."""
    points = np.concatenate([np.asarray(targets, dtype=np.int64).reshape(-1, 2),
                             np.array([r.position for r in robots], dtype=np.int64).reshape(-1, 2)])
    return MatrixCost.from_grid(grid, points).matrix[:, : len(targets)]


def plan_routes(orders: dict[int, list[int]], extra: list[int], robots: list[RobotPlanState], dist: np.ndarray,
                n_victims: int, forbidden: dict[int, set[int]] | None = None,
                knowledge: str = "AP knowledge map", reached_stations: set[int] | None = None,
                refused: dict[int, set[int]] | None = None) -> FleetPlan:
    """Expand every robot's victim order into its route and place the victims that need a new robot.

    `orders` maps robot id to its victims in order (stations are ignored: the rule places them);
    `extra` are victims to insert where they cost least; `forbidden` maps a victim to the robots that
    may not take it; `refused` (default: `forbidden`) those of them that refused it with a reason where they
    stand. `dist` comes from `knowledge_distances` with the same `robots` order. `reached_stations` (target
    ids) are the stations robots have charged at: with the robots' own positions they are where the tether
    closure of `tether_proof` starts, for a victim every robot refused.
    """
    forbidden = forbidden or {}
    refused_by = forbidden if refused is None else refused
    n_targets = dist.shape[1]
    work: list[list[int]] = []
    pending = [v for v in dict.fromkeys(extra) if v < n_victims]
    seen = set(pending)
    for r in robots:
        order = []
        for v in orders.get(r.robot_id, []):
            if v >= n_victims or v in seen:
                continue
            seen.add(v)
            (pending if r.robot_id in forbidden.get(v, set()) else order).append(v)
        work.append(order)
    plan = FleetPlan()
    home = dist[:n_targets, n_victims:].min(axis=1) if n_targets > n_victims else np.full(n_targets, np.inf)
    for v in list(pending):
        if not reachable_from_full(float(home[v])):
            pending.remove(v)
            plan.beyond_reach[v] = _proof(v, dist, n_victims, knowledge)
    rows = [n_targets + k for k in range(len(robots))]
    batteries = [r.battery for r in robots]
    backs = [r.back for r in robots]
    lasts = [r.last_station for r in robots]
    # Expand once to find what each robot cannot do (no chain of station hops), then place those elsewhere.
    for k, order in enumerate(work):
        route = expand_route(order, dist, rows[k], batteries[k], n_victims, backs[k], lasts[k])
        for v in route.beyond_reach:
            order.remove(v)
            plan.beyond_reach[v] = _proof(v, dist, n_victims, knowledge)
        for v in route.out_of_hops:
            order.remove(v)
            pending.append(v)
            forbidden = {**forbidden, v: forbidden.get(v, set()) | {robots[k].robot_id}}
    last_resort: dict[int, list[int]] = {}
    for v in pending:
        allowed = [robots[k].robot_id not in forbidden.get(v, set()) for k in range(len(robots))]
        if insert_cheapest(work, v, dist, rows, batteries, n_victims, backs, lasts, allowed) is not None:
            continue
        # No route the AP can prove (it knows the robots' obstacles, not the ways they have seen free): offer it
        # to the allowed robot nearest to it, at the end of its route. The robot knows its own ways, and takes it
        # or refuses it with a reason; a victim nobody may take stays unplaced, never dropped.
        candidates = [k for k in range(len(robots)) if allowed[k]]
        if not candidates:
            proof = _tether_proof(v, robots, refused_by, dist, n_victims, rows, reached_stations or set(), knowledge)
            if proof is not None:
                plan.beyond_tether[v] = proof
            else:
                plan.unplaced.append(v)
            continue
        k = min(candidates, key=lambda k: float(dist[rows[k], v]))
        last_resort.setdefault(k, []).append(v)
    for k, r in enumerate(robots):
        route = expand_route(work[k], dist, rows[k], batteries[k], n_victims, backs[k], lasts[k])
        plan.unplaced.extend(route.out_of_hops)  # never dropped in silence
        plan.sequences[r.robot_id] = route.sequence + last_resort.get(k, [])
        plan.offered_unproven.extend(last_resort.get(k, []))
        plan.travel[r.robot_id] = route.travel
        plan.charges += route.charges
    return plan


def _tether_proof(victim: int, robots: list[RobotPlanState], refused_by: dict[int, set[int]], dist: np.ndarray,
                  n_victims: int, rows: list[int], reached_stations: set[int], knowledge: str) -> dict | None:
    """A victim every robot has refused, out of the tether closure of every station a robot can get to: where
    any robot charged, and from where each robot stands: a robot that has not charged yet may walk anywhere its
    battery goes; one that has, only while it can still walk home (at least its optimistic way to the nearest
    station), so to a station `d` away when `2 * (d - 1) + home + reserve <= battery`. Optimistic distances
    make both sets at least as large as the true ones."""
    if not robots or not all(r.robot_id in refused_by.get(victim, set()) for r in robots):
        return None
    n_targets = dist.shape[1]
    entry = {s - n_victims for s in reached_stations if n_victims <= s < n_targets}
    for k, r in enumerate(robots):
        to_station = dist[rows[k], n_victims:n_targets]
        if r.last_station is None:
            within = to_station + RESERVE <= r.battery
        else:
            entry.add(r.last_station - n_victims)
            within = 2.0 * np.maximum(to_station - HOP_LAST_MOVE, 0.0) + float(to_station.min()) + RESERVE <= r.battery
        entry.update(int(s) for s in np.flatnonzero(within))
    return tether_proof(victim, dist[n_victims:n_targets, n_victims:n_targets], dist[victim, n_victims:n_targets],
                        entry, f"{knowledge} (unknown cells free: a lower bound of the true distances)")


def _proof(victim: int, dist: np.ndarray, n_victims: int, knowledge: str) -> dict:
    n_targets = dist.shape[1]
    st = dist[victim, n_victims:n_targets]
    nearest = n_victims + int(np.argmin(st)) if len(st) else None
    return reach_proof(victim, float(st.min()) if len(st) else math.inf, nearest,
                       f"{knowledge} (unknown cells free: a lower bound of the true distances)")
