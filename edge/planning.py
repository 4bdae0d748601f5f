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
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.energy import (
    HOP_LAST_MOVE,
    HOP_SLACK,
    RESERVE,
    expand_route,
    fits_from_full,
    insert_cheapest,
    reach_proof,
    reachable_from_full,
    tether_closure,
    tether_proof,
)
from common.world import FULL_ENERGY
from edge.allocation.base import MatrixCost
from edge.relocation import Move, Mover, plan_relocation

#: A robot is sent first to a station group no robot would be in only when its battery covers the optimistic way there
#: with `HOP_SLACK` on it (plus the reserve): the walk is through unknown cells with no way home behind it, and one at
#: the battery's edge strands (warehouse-10-20-10-2-1 seed 2: sent 93.8 cells by estimate, 100.8 by path, stranded;
#: at 1.5 times the same map lost the seed that worked, 73.2 cells by estimate and by path).
SEED_WALK_FACTOR = HOP_SLACK
#: ... but when no robot's battery covers that, a robot its own group can spare (another robot's route starts there
#: too) is still sent while the optimistic way alone fits (plus the reserve): the group's victims are given up
#: otherwise, and what the try risks is one spare robot stranded with energy left (the first walk's rule keeps it from
#: running dry), whose victims the others of its group take. NewYork_0_256 crop seed 21: three robots in station 0's
#: group, station 2's two victims reachable by robot 3 at 81.4 cells by estimate (88.5 by path), over 1.2 times.
#: Measured and left off (= SEED_WALK_FACTOR, so the stretch finds nobody): over the 18 held-out missions where 1.0
#: changes a first plan it kept the promise in 3 more and 4 fewer, 4 victims fewer in all; a stranded spare robot is
#: not free, the hops and expeditions it would have made later are lost too (docs/energy.md, "The spare robot's
#: stretch").
SPARE_SEED_WALK_FACTOR = SEED_WALK_FACTOR
#: Stations form one group for a first plan only where hops with this slack on their estimate join them: a blind hop
#: of d cells on the blank map may cost much more on the true one (Boston_0_256, its 128x128 crop at 128,0, seed 42
#: with robot 0 killed: two stations 38 cells apart by estimate, 237 by path, one group at `HOP_SLACK`; both robots
#: that had not charged went for the one, and the other's five victims were lost). Each robot's first walk is free,
#: and the only chance to put a robot at a station the tether never reaches from the others.
SEED_GROUP_SLACK = 2.0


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
    seeded: dict[int, list[int]] = field(default_factory=dict)  # robot id -> the station group it was sent to
    moves: list[Move] = field(default_factory=list)  # relocations asked in this plan (`edge/relocation.py`)
    kept_for_moves: list[int] = field(default_factory=list)  # victims not given up: a robot's move can reach them
    #: victim -> proof (`kind: "exhausted"`): with `exhaust` (the fleet settled), a victim every robot in service
    #: refused where it stands (or has no chain of station hops to), no move planned or under way, and no reach or
    #: tether proof: unplaced, nothing would ever change a robot's answer (the mission would stall). Not a claim that
    #: no robot can reach it: the report judges it by the joint optimum (`app/report.py`).
    exhausted: dict[int, dict] = field(default_factory=dict)

    @property
    def total_travel(self) -> float:
        return float(sum(self.travel.values()))

    @property
    def makespan(self) -> float:
        """The longest route: when the last of the plan's victims is reached (cells of travel)."""
        return float(max(self.travel.values(), default=0.0))

    def tasks_per_robot(self, n_victims: int) -> dict[int, int]:
        return {r: sum(1 for t in s if t < n_victims) for r, s in self.sequences.items()}


def knowledge_distances(grid: np.ndarray, targets: np.ndarray, robots: list[RobotPlanState], *,
                        corner_cutting: bool = False) -> np.ndarray:
    """Path lengths on a knowledge map (1 = known obstacle, the rest taken as free) under the robots' move rule
    (`corner_cutting`, the world's): one row per target id, then one per robot in `robots` order; one column per
    target id. Unknown cells taken as free keep them lower bounds of the true lengths under either rule."""
    points = np.concatenate([np.asarray(targets, dtype=np.int64).reshape(-1, 2),
                             np.array([r.position for r in robots], dtype=np.int64).reshape(-1, 2)])
    return MatrixCost.from_grid(grid, points, corner_cutting=corner_cutting).matrix[:, : len(targets)]


def plan_routes(orders: dict[int, list[int]], extra: list[int], robots: list[RobotPlanState], dist: np.ndarray,
                n_victims: int, forbidden: dict[int, set[int]] | None = None,
                knowledge: str = "AP knowledge map", reached_stations: set[int] | None = None,
                refused: dict[int, set[int]] | None = None, tried: dict[int, set[int]] | None = None,
                station_known: np.ndarray | Callable[[], np.ndarray] | None = None,
                moving: dict[int, list[int]] | None = None,
                banned_moves: set[tuple[int, int]] | None = None, banned_hops: set[tuple[int, int]] | None = None,
                unknown_in_flight: bool = False, wait_for_moves: bool = True, exhaust: bool = False) -> FleetPlan:
    """Expand every robot's victim order into its route and place the victims that need a new robot.

    `orders` maps robot id to its victims in order (stations are ignored: the rule places them);
    `extra` are victims to insert where they cost least; `forbidden` maps a victim to the robots that
    may not take it; `refused` (default: `forbidden`) those of them that refused it with a reason where they
    stand. `dist` comes from `knowledge_distances` with the same `robots` order. `reached_stations` (target
    ids) are the stations robots have charged at: with the robots' own positions they are where the tether
    closure of `tether_proof` starts, for a victim every robot refused. `tried` (victim -> robots that refused
    it anywhere): a victim offered without a proven route goes first to a robot that has not tried it.

    Relocations (`edge/relocation.py`): with `station_known` (station-to-station ways over cells seen free, inf where
    none), victims no robot has a proven route to are first brought in reach by moving idle charged robots to
    another station component (`FleetPlan.moves`; the move's stations, then its victims, end the robot's sequence),
    and a victim a move of any charged robot could reach is not given up (`kept_for_moves`, unplaced until a robot is
    idle). `moving` (robot id -> the targets ahead of a move in progress) keeps such a move as it is; `banned_moves`
    (robot id, station index) are moves not to ask again, `banned_hops` (station, station) hops no robot is asked again;
    with `unknown_in_flight` (a move with an unknown hop is under way) no other such move is asked; without
    `wait_for_moves` (every robot is done) no victim is kept for a later move. `station_known`
    may be a function (computed only when needed).

    `exhaust` (the caller's word that the fleet has settled: every robot of the mission in service is done with the
    plan in force or out of it for good): with no move under way and none asked now, a victim no robot may be offered
    and no proof covers is given up as `exhausted` (`FleetPlan.exhausted`) instead of left unplaced for ever.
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
    firsts: list[int | None] = [None] * len(robots)  # a first station the AP chose on purpose (a seeded group)
    plan.seeded = _seed_station_groups(work, pending, robots, dist, n_victims, rows, forbidden, firsts)
    batteries = [r.battery for r in robots]
    backs = [r.back for r in robots]
    lasts = [r.last_station for r in robots]
    # Expand once to find what each robot cannot do (no chain of station hops), then place those elsewhere.
    for k, order in enumerate(work):
        route = expand_route(order, dist, rows[k], batteries[k], n_victims, backs[k], lasts[k], firsts[k])
        for v in route.beyond_reach:
            order.remove(v)
            plan.beyond_reach[v] = _proof(v, dist, n_victims, knowledge)
        for v in route.out_of_hops:
            order.remove(v)
            pending.append(v)
            forbidden = {**forbidden, v: forbidden.get(v, set()) | {robots[k].robot_id}}
    moving = {r: list(t) for r, t in (moving or {}).items() if any(x.robot_id == r for x in robots)}
    in_move = {int(t) for ts in moving.values() for t in ts if t < n_victims}
    for k, r in enumerate(robots):
        if r.robot_id in moving:  # on its way: its move stays as it is, its victims with it
            work[k] = []
    pending = [v for v in pending if v not in in_move]
    for order in work:
        order[:] = [v for v in order if v not in in_move]
    last_resort: dict[int, list[int]] = {}
    unproven: list[int] = []
    for v in pending:
        allowed = [robots[k].robot_id not in forbidden.get(v, set()) and robots[k].robot_id not in moving
                   for k in range(len(robots))]
        if insert_cheapest(work, v, dist, rows, batteries, n_victims, backs, lasts, allowed, firsts) is not None:
            continue
        unproven.append(v)
    movers_now: set[int] = set()
    if station_known is not None and unproven:
        known = station_known() if callable(station_known) else station_known
        plan.moves, plan.kept_for_moves = _relocations(unproven, work, robots, dist, n_victims, rows, known,
                                                       set(moving), banned_moves or set(), banned_hops or set(),
                                                       0 if unknown_in_flight else 1, wait_for_moves)
        movers_now = {m.robot_id for m in plan.moves}
    moved = {v for m in plan.moves for v in m.victims}
    for v in unproven:
        if v in moved:
            continue
        allowed = [robots[k].robot_id not in forbidden.get(v, set()) and robots[k].robot_id not in moving
                   and robots[k].robot_id not in movers_now for k in range(len(robots))]
        # No route the AP can prove (it knows the robots' obstacles, not the ways they have seen free): offer it
        # to the allowed robot nearest to it, at the end of its route. The robot knows its own ways, and takes it
        # or refuses it with a reason; a victim nobody may take stays unplaced, never dropped.
        candidates = [k for k in range(len(robots)) if allowed[k]]
        if not candidates:
            proof = _tether_proof(v, robots, refused_by, dist, n_victims, rows, reached_stations or set(), knowledge)
            if proof is not None and v not in plan.kept_for_moves:
                plan.beyond_tether[v] = proof
            elif exhaust and not moving and not plan.moves and v not in plan.kept_for_moves:
                # Nothing left that could change a robot's answer: every robot done, none on a move, none asked one.
                plan.exhausted[v] = _exhausted_proof(v, robots, refused_by, forbidden, dist, n_victims, rows,
                                                     reached_stations or set(), banned_moves or set(),
                                                     banned_hops or set(), knowledge)
            else:
                plan.unplaced.append(v)
            continue
        tried_v = (tried or {}).get(v, set())
        k = min(candidates, key=lambda k: (robots[k].robot_id in tried_v, float(dist[rows[k], v])))
        last_resort.setdefault(k, []).append(v)
    move_of = {m.robot_id: m for m in plan.moves}
    for k, r in enumerate(robots):
        if r.robot_id in moving:
            plan.sequences[r.robot_id] = moving[r.robot_id]
            plan.travel[r.robot_id] = 0.0
            continue
        route = expand_route(work[k], dist, rows[k], batteries[k], n_victims, backs[k], lasts[k], firsts[k])
        plan.unplaced.extend(route.out_of_hops)  # never dropped in silence
        plan.sequences[r.robot_id] = route.sequence + last_resort.get(k, [])
        if r.robot_id in move_of:  # idle: its move's stations, then the victims it is moved for
            m = move_of[r.robot_id]
            home = n_victims + m.start
            # Back to its station first, to charge (a robot standing on it with less than a full battery charges
            # there at once: the station is its first target).
            first = [home] if float(dist[rows[k], home]) >= 0.5 or r.battery < FULL_ENERGY - 1e-6 else []
            plan.sequences[r.robot_id] += first + [n_victims + h.to for h in m.hops] + list(m.victims)
            route.travel += float(dist[rows[k], home]) + m.length + sum(
                float(dist[n_victims + m.station, v]) for v in m.victims[:1])
        plan.offered_unproven.extend(last_resort.get(k, []))
        plan.travel[r.robot_id] = route.travel
        plan.charges += route.charges
    if plan.exhausted and any(plan.sequences.values()):
        # A robot given work may yet change what the others can do (a charge at a station new to it): not settled.
        plan.unplaced.extend(plan.exhausted)
        plan.exhausted = {}
    return plan


def _relocations(unproven: list[int], work: list[list[int]], robots: list[RobotPlanState], dist: np.ndarray,
                 n_victims: int, rows: list[int], station_known: np.ndarray, moving: set[int],
                 banned: set[tuple[int, int]], banned_hops: set[tuple[int, int]],
                 max_unknown_moves: int, wait: bool = True) -> tuple[list[Move], list[int]]:
    """The moves of idle robots that bring victims no robot has a proven route to in reach, and the victims that a
    move of any charged robot in service could reach (not to be given up yet: unplaced until a robot is idle).

    A robot is idle when its route is empty; one that does not stand, full, on the station it last charged at walks
    back there first and charges (`plan_routes` puts that station first). A robot moving already is left as it is.
    The other charged robots count as movers from their last station, full, for the second answer only, and only
    while some robot is busy or moving (else no later plan has a mover this one lacks). Robots that have not charged
    yet choose their first station freely (`_seed_station_groups`)."""
    n_targets = dist.shape[1]
    st = slice(n_victims, n_targets)
    station_opt = dist[st, st]
    station_to_victim = dist[:n_victims, st]
    idle, others, served = [], [], []
    for k, r in enumerate(robots):
        if r.last_station is None or r.robot_id in moving:
            continue
        s = r.last_station - n_victims
        if work[k]:
            served.append(s)
        else:  # idle: it sets out full from its station (`plan_routes` sends it there first to charge)
            idle.append(Mover(r.robot_id, s, FULL_ENERGY))
        others.append(Mover(r.robot_id, s, FULL_ENERGY))
    now = plan_relocation(station_opt, station_known, station_to_victim, unproven, idle, served, banned=banned,
                          banned_hops=banned_hops, max_unknown_moves=max_unknown_moves)
    if not wait or (not served and not moving):
        # Nobody busy and nothing under way: no later plan will have a mover this one has not (a victim kept for
        # one would stay unplaced until the mission stalls).
        return now.moves, list(now.covered)
    later = plan_relocation(station_opt, station_known, station_to_victim, unproven, others, [], banned=banned,
                            banned_hops=banned_hops)
    return now.moves, sorted(set(now.covered) | set(later.covered))


def station_groups(station_dist: np.ndarray, slack: float) -> list[int]:
    """A group label per station: stations linked by hops that fit the tether with `slack` on their estimate.
    A charged robot reliably moves only within its group (a hop between groups may fit its bare estimate, and
    fail on the true map)."""
    label = [-1] * len(station_dist)
    for s0 in range(len(station_dist)):
        if label[s0] < 0:
            for s in tether_closure(station_dist, [s0], slack):
                label[s] = s0
    return label


def _seed_station_groups(work: list[list[int]], pending: list[int], robots: list[RobotPlanState], dist: np.ndarray,
                         n_victims: int, rows: list[int], forbidden: dict[int, set[int]],
                         firsts: list[int | None]) -> dict[int, list[int]]:
    """Send a robot that has not charged yet to every station group with victims that no robot will be in.

    A robot's first station is its free choice (it walks there over unknown cells, as far as its battery goes);
    after it, the tether keeps it near the stations its hops reach. So victims that fit only from a group of
    stations no charged robot stands in, and no robot's route starts in, are lost unless a robot starts its
    route there. The nearest such robot that can reach the group gets that group's victims first, one its own group
    can spare before one that is the only robot there; the only one moves only where the group it goes to holds
    more victims than fit only from its own (those are lost instead: the joint optimum's trade). Its other victims
    go back to be placed elsewhere. Returns robot id -> group stations."""
    n_targets = dist.shape[1]
    if n_targets <= n_victims or all(r.last_station is not None for r in robots):
        return {}  # every robot has charged: nobody's first station is left to choose
    group = station_groups(dist[n_victims:n_targets, n_victims:n_targets], SEED_GROUP_SLACK)
    fits = fits_from_full(dist[:n_victims, n_victims:n_targets])
    groups_of = {v: {group[s] for s in np.flatnonzero(fits[v])} for v in range(n_victims)}

    def natural_group(k: int) -> int | None:
        r = robots[k]
        if r.last_station is not None:
            return group[r.last_station - n_victims]
        route = expand_route(work[k], dist, rows[k], r.battery, n_victims, r.back, r.last_station)
        first = next((t for t in route.sequence if t >= n_victims), None)
        return None if first is None else group[first - n_victims]

    natural = {k: natural_group(k) for k in range(len(robots))}  # the group each robot's route starts in
    in_group: dict[int, list[int]] = {}
    for k, g in natural.items():
        if g is not None:
            in_group.setdefault(g, []).append(k)
    planned = [v for order in work for v in order] + list(pending)
    stranded: dict[int, list[int]] = {}
    for v in planned:
        if groups_of[v] and not groups_of[v] & set(in_group):
            g = min(groups_of[v], key=lambda g: -sum(1 for u in planned if g in groups_of[u]))
            stranded.setdefault(g, []).append(v)
    seeded: dict[int, list[int]] = {}

    def only_from(g: int | None) -> int:
        """How many planned victims fit only from group `g`'s stations (lost if its one robot leaves)."""
        return sum(1 for u in planned if groups_of[u] == {g})

    def alone(k: int) -> bool:
        """Whether robot `k` is the only one whose route starts in its group."""
        return len(in_group.get(natural[k], [])) == 1

    for g, victims in sorted(stranded.items(), key=lambda kv: -len(kv[1])):
        stations = [n_victims + s for s in range(n_targets - n_victims) if group[s] == g]
        # The only robot of its own group moves too where the group it goes to holds more victims than its own
        # would lose (the joint optimum's trade: warehouse-10-20-10-2-2 seed 10, robot 0 killed before the first
        # plan: the one robot able to reach station 1's six victims stayed with station 3's three).
        free = [k for k, r in enumerate(robots)
                if r.last_station is None and r.robot_id not in seeded
                and (not alone(k) or only_from(natural[k]) < len(victims))
                and not any(r.robot_id in forbidden.get(v, set()) for v in victims)]
        nearest = {k: min(float(dist[rows[k], s]) for s in stations) for k in free}
        factor = SEED_WALK_FACTOR
        movable = [k for k in free if factor * nearest[k] + RESERVE <= robots[k].battery]
        if not movable:  # the stretch: only a robot its group can spare, on the optimistic way alone
            factor = SPARE_SEED_WALK_FACTOR
            movable = [k for k in free if not alone(k) and factor * nearest[k] + RESERVE <= robots[k].battery]
        if not movable:
            continue
        # A robot its own group can spare first (nothing lost there), then the nearest.
        k = min(movable, key=lambda k: (alone(k), nearest[k]))
        old = natural[k]
        for order in work:
            order[:] = [v for v in order if v not in victims]
        pending[:] = [v for v in pending if v not in victims]
        keep = [v for v in work[k] if g in groups_of[v]]
        pending.extend(v for v in work[k] if g not in groups_of[v])
        entry = min((s for s in stations if factor * dist[rows[k], s] + RESERVE <= robots[k].battery),
                    key=lambda s: float(dist[rows[k], s]))
        work[k] = sorted(victims, key=lambda v: float(dist[entry, v])) + keep
        if old is not None:
            in_group[old].remove(k)
        in_group.setdefault(g, []).append(k)
        natural[k] = g
        seeded[robots[k].robot_id] = stations
        firsts[k] = entry
    return seeded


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


def _exhausted_proof(victim: int, robots: list[RobotPlanState], refused_by: dict[int, set[int]],
                     forbidden: dict[int, set[int]], dist: np.ndarray, n_victims: int, rows: list[int],
                     reached_stations: set[int], banned_moves: set[tuple[int, int]],
                     banned_hops: set[tuple[int, int]], knowledge: str) -> dict:
    """Why the AP gives up a victim no reach or tether proof covers: the fleet, on what it knows, has no way left.
    Every robot in service refused it where it stands (or for good) or has no chain of station hops to it on the
    AP's map (`no_chain`), every one is done, and no relocation the AP may ask brings a robot to it (moves and hops
    robots failed at are not asked again). Each fact is the AP's own record. It claims nothing about the map
    (`reach_claim: false`): the report judges such a give-up by the joint optimum, not by a reach re-check."""
    n_targets = dist.shape[1]
    entry = {s - n_victims for s in reached_stations if n_victims <= s < n_targets}
    entry |= {r.last_station - n_victims for r in robots if r.last_station is not None}
    refused = refused_by.get(victim, set())
    return {
        "victim": int(victim),
        "kind": "exhausted",
        "reach_claim": False,
        "rule": "every robot in service refused it where it stands, or has no chain of station hops to it, and is "
                "done; no move is planned or under way, and none the AP may ask reaches a station it fits from",
        "refused_by": sorted(r.robot_id for r in robots if r.robot_id in refused),
        "no_chain": sorted(r.robot_id for r in robots if r.robot_id in forbidden.get(victim, set())
                           and r.robot_id not in refused),
        "positions": {str(r.robot_id): [int(r.position[0]), int(r.position[1])] for r in robots},
        "last_stations": {str(r.robot_id): None if r.last_station is None else int(r.last_station - n_victims)
                          for r in robots},
        "fits_from": [int(s) for s in np.flatnonzero(fits_from_full(dist[victim, n_victims:n_targets]))],
        "stations_reachable": sorted(int(s) for s in tether_closure(dist[n_victims:n_targets, n_victims:n_targets],
                                                                    entry)),
        "banned_moves": sorted([int(r), int(s)] for r, s in banned_moves),
        "banned_hops": sorted([int(a), int(b)] for a, b in banned_hops),
        "full_energy": FULL_ENERGY,
        "on": f"the AP's records: refusals, charges, moves, and {knowledge}",
    }


def out_of_service_proofs(victims: list[int], grid: np.ndarray, targets: np.ndarray, n_victims: int, *,
                          corner_cutting: bool = False, knowledge: str = "AP knowledge map") -> dict[int, dict]:
    """Proofs for the victims left when every robot is out of service (run dry, or stranded: a stranded robot stops
    where it stands and never moves again): no robot can stand on any station any more, so the tether closure of the
    stations robots can get to is empty (`tether_proof` with no entry), or the victim is beyond reach even from full
    (`reach_proof`). The report checks the same closure on the true map. Without these, such a mission stalls."""
    n_targets = len(targets)
    dist = knowledge_distances(grid, targets, [], corner_cutting=corner_cutting)
    note = f"{knowledge} (unknown cells free: a lower bound of the true distances); every robot out of service"
    proofs: dict[int, dict] = {}
    for v in victims:
        proof = tether_proof(v, dist[n_victims:n_targets, n_victims:n_targets], dist[v, n_victims:n_targets], [], note)
        proofs[v] = proof if proof is not None else _proof(v, dist, n_victims, knowledge)
    return proofs


def _proof(victim: int, dist: np.ndarray, n_victims: int, knowledge: str) -> dict:
    n_targets = dist.shape[1]
    st = dist[victim, n_victims:n_targets]
    nearest = n_victims + int(np.argmin(st)) if len(st) else None
    return reach_proof(victim, float(st.min()) if len(st) else math.inf, nearest,
                       f"{knowledge} (unknown cells free: a lower bound of the true distances)")
