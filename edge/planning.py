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
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from common.energy import (
    HOP_LAST_MOVE,
    HOP_SLACK,
    RESERVE,
    expand_route,
    fits_from_full,
    hop_fits,
    insert_cheapest,
    reach_proof,
    reachable_from_full,
    tether_proof,
)
from edge.allocation.base import MatrixCost

#: First stations are chosen on station groups (`seed_groups`): stations whose hop fits the tether at this factor
#: over the estimate. 2.0 (pessimistic: within 24.5 cells on a blind map) was tried; docs/energy.md says why not.
SEED_GROUP_SLACK = HOP_SLACK
#: Victims count for the groups of the stations they fit from at this factor over the estimate, and of their
#: nearest station (`_seed_victim_groups`).
SEED_VICTIM_SLACK = 1.0
#: The exact search over first-station assignments (`_best_cover`) tries at most this many; beyond, greedy.
SEED_SEARCH_LIMIT = 200_000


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
                linked: Iterable[tuple[int, int]] = ()) -> FleetPlan:
    """Expand every robot's victim order into its route and place the victims that need a new robot.

    `orders` maps robot id to its victims in order (stations are ignored: the rule places them);
    `extra` are victims to insert where they cost least; `forbidden` maps a victim to the robots that
    may not take it; `refused` (default: `forbidden`) those of them that refused it with a reason where they
    stand. `dist` comes from `knowledge_distances` with the same `robots` order. `reached_stations` (target
    ids) are the stations robots have charged at: with the robots' own positions they are where the tether
    closure of `tether_proof` starts, for a victim every robot refused. `tried` (victim -> robots that refused
    it anywhere): a victim offered without a proven route goes first to a robot that has not tried it.
    `linked` (pairs of station indices, 0-based among the stations) are stations a robot has walked between: they
    share a group for the first-station assignment (`_seed_station_groups`).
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
    plan.seeded = _seed_station_groups(work, pending, robots, dist, n_victims, rows, forbidden, firsts, linked)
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
    last_resort: dict[int, list[int]] = {}
    for v in pending:
        allowed = [robots[k].robot_id not in forbidden.get(v, set()) for k in range(len(robots))]
        if insert_cheapest(work, v, dist, rows, batteries, n_victims, backs, lasts, allowed, firsts) is not None:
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
        tried_v = (tried or {}).get(v, set())
        k = min(candidates, key=lambda k: (robots[k].robot_id in tried_v, float(dist[rows[k], v])))
        last_resort.setdefault(k, []).append(v)
    for k, r in enumerate(robots):
        route = expand_route(work[k], dist, rows[k], batteries[k], n_victims, backs[k], lasts[k], firsts[k])
        plan.unplaced.extend(route.out_of_hops)  # never dropped in silence
        plan.sequences[r.robot_id] = route.sequence + last_resort.get(k, [])
        plan.offered_unproven.extend(last_resort.get(k, []))
        plan.travel[r.robot_id] = route.travel
        plan.charges += route.charges
    return plan


def seed_groups(station_dist: np.ndarray, linked: Iterable[tuple[int, int]] = ()) -> list[int]:
    """A group label per station for choosing first stations: two stations share a group when the hop between
    them fits the tether with `SEED_GROUP_SLACK` on the estimate (a charged robot reliably moves only within its
    group), or when a robot has walked from one to the other (`linked`, station indices: the way is shown)."""
    n = len(station_dist)
    label = list(range(n))

    def root(s: int) -> int:
        while label[s] != s:
            label[s] = label[label[s]]
            s = label[s]
        return s

    pairs = [(a, b) for a in range(n) for b in range(a + 1, n) if hop_fits(float(station_dist[a, b]), SEED_GROUP_SLACK)]
    for a, b in [*pairs, *((int(a), int(b)) for a, b in linked if 0 <= a < n and 0 <= b < n)]:
        ra, rb = root(a), root(b)
        if ra != rb:
            label[max(ra, rb)] = min(ra, rb)
    return [root(s) for s in range(n)]


def _seed_station_groups(work: list[list[int]], pending: list[int], robots: list[RobotPlanState], dist: np.ndarray,
                         n_victims: int, rows: list[int], forbidden: dict[int, set[int]],
                         firsts: list[int | None], linked: Iterable[tuple[int, int]] = ()) -> dict[int, list[int]]:
    """First charges as an assignment: spread the robots that have not charged yet over the station groups with
    victims, so that as many victims as possible fit from a group some robot will be in.

    A robot's first station is its free choice (it walks there over unknown cells, as far as its battery goes);
    after it, the tether keeps it near the stations its hops reach. So the fleet must put a robot in every group
    of stations with victims that fit only from it, and first charges are irreversible. Groups: `seed_groups`
    (hops with `SEED_GROUP_SLACK`, and the ways robots walked). A charged robot covers its own group; each
    uncharged robot either keeps the group its route starts in (its natural one) or is sent to another whose
    entry its battery covers. The choice: most victims covered (each once), then fewest robots moved, then the
    shortest ways to the entries (`_best_cover`). A moved robot gets the victims that fit only from its new group
    first (its own that fit from there kept after them), and its first station is that group's entry nearest to
    it; its other victims go back to be placed elsewhere. Returns robot id -> the stations (target ids) of the
    group it was sent to."""
    n_targets = dist.shape[1]
    if n_targets <= n_victims or all(r.last_station is not None for r in robots):
        return {}  # every robot has charged: nobody's first station is left to choose
    group = seed_groups(dist[n_victims:n_targets, n_victims:n_targets], linked)
    groups_of = _seed_victim_groups(dist[:n_victims, n_victims:n_targets], group)
    planned = [v for order in work for v in order] + list(pending)
    labels = sorted(set(group))
    masks = {g: sum(1 << i for i, v in enumerate(planned) if g in groups_of[v]) for g in labels}
    members = {g: [n_victims + s for s in range(n_targets - n_victims) if group[s] == g] for g in labels}

    def natural_group(k: int) -> int | None:
        r = robots[k]
        if r.last_station is not None:
            return group[r.last_station - n_victims]
        route = expand_route(work[k], dist, rows[k], r.battery, n_victims, r.back, r.last_station)
        first = next((t for t in route.sequence if t >= n_victims), None)
        return None if first is None else group[first - n_victims]

    natural = [natural_group(k) for k in range(len(robots))]
    fixed = 0
    for k, r in enumerate(robots):
        if r.last_station is not None and natural[k] is not None:
            fixed |= masks[natural[k]]
    free = [k for k, r in enumerate(robots) if r.last_station is None]
    # Per uncharged robot: its natural group (cost 0) first, then every other group with victims whose entry its
    # battery covers (cost: the way to that entry), none holding a victim that refused this robot.
    options: list[list[tuple[int | None, float, int | None]]] = []
    for k in free:
        r = robots[k]
        opts: list[tuple[int | None, float, int | None]] = [(natural[k], 0.0, None)]
        for g in labels:
            if g == natural[k] or not masks[g] & ~fixed:
                continue
            entries = [s for s in members[g] if dist[rows[k], s] + RESERVE <= r.battery]
            if not entries or any(r.robot_id in forbidden.get(v, set()) for v in planned if g in groups_of[v]):
                continue
            entry = min(entries, key=lambda s: float(dist[rows[k], s]))
            opts.append((g, float(dist[rows[k], entry]), entry))
        options.append(opts)
    choice = _best_cover(options, masks, fixed)
    seeded: dict[int, list[int]] = {}
    for i, k in enumerate(free):
        g, _, entry = options[i][choice[i]]
        if entry is None or g is None:
            continue  # keeps its natural group
        others = 0
        for j, kk in enumerate(free):
            gg = options[j][choice[j]][0]
            if kk != k and gg is not None:
                others |= masks[gg]
        for k2, r2 in enumerate(robots):
            if r2.last_station is not None and natural[k2] is not None:
                others |= masks[natural[k2]]
        only_here = [v for n, v in enumerate(planned) if masks[g] >> n & 1 and not others >> n & 1]
        for order in work:
            order[:] = [v for v in order if v not in only_here]
        pending[:] = [v for v in pending if v not in only_here]
        keep = [v for v in work[k] if g in groups_of[v]]
        pending.extend(v for v in work[k] if g not in groups_of[v])
        work[k] = sorted(only_here, key=lambda v: float(dist[entry, v])) + keep
        seeded[robots[k].robot_id] = members[g]
        firsts[k] = entry
    return seeded


def _seed_victim_groups(station_to_victim: np.ndarray, group: list[int]) -> dict[int, set[int]]:
    """Per victim, the groups it is counted as fitting from when first stations are assigned: the stations it
    fits a full battery from at `SEED_VICTIM_SLACK` times the estimate (1.0: every station it fits from on the
    estimate), and its nearest station where it fits from that one at all. A slack above 1 counts a victim only
    for the stations it surely fits from (a victim 30 cells from two stations on the blind map may be 100 from one
    of them); docs/energy.md says why that is not the default."""
    sure = fits_from_full(SEED_VICTIM_SLACK * station_to_victim)
    fits = fits_from_full(station_to_victim)
    out: dict[int, set[int]] = {}
    for v in range(len(station_to_victim)):
        stations = set(np.flatnonzero(sure[v]).tolist())
        if len(station_to_victim[v]):
            nearest = int(np.argmin(station_to_victim[v]))
            if fits[v, nearest]:
                stations.add(nearest)
        out[v] = {group[s] for s in stations}
    return out


def _best_cover(options: list[list[tuple[int | None, float, int | None]]], masks: dict[int, int],
                fixed: int) -> list[int]:
    """Per robot the index of its option: most victims covered (bitmasks, `fixed` already covered), then fewest
    robots moved off option 0, then the shortest total way. Exact by depth-first search while the product of the
    options stays under `SEED_SEARCH_LIMIT`; else greedy (the move that covers most, repeated while it gains)."""
    def bits(m: int) -> int:
        return bin(m).count("1")

    size = 1
    for opts in options:
        size *= len(opts)
    if size <= SEED_SEARCH_LIMIT:
        best: list[tuple[tuple[int, int, float], list[int]]] = []
        # What the robots from i on could add at most: a bound that prunes (moves and cost only grow).
        rest = [0] * (len(options) + 1)
        for i in range(len(options) - 1, -1, -1):
            rest[i] = rest[i + 1]
            for g, _, _ in options[i]:
                rest[i] |= masks[g] if g is not None else 0

        def walk(i: int, covered: int, moved: int, cost: float, picked: list[int]) -> None:
            if best and (-bits(covered | rest[i]), moved, cost) >= best[0][0]:
                return
            if i == len(options):
                key = (-bits(covered), moved, cost)
                if not best or key < best[0][0]:
                    best[:] = [(key, list(picked))]
                return
            for c, (g, d, _) in enumerate(options[i]):
                picked.append(c)
                walk(i + 1, covered | (masks[g] if g is not None else 0), moved + (c > 0), cost + d, picked)
                picked.pop()

        walk(0, fixed, 0, 0.0, [])
        return best[0][1]
    choice = [0] * len(options)

    def total(ch: list[int]) -> int:
        m = fixed
        for i, c in enumerate(ch):
            g = options[i][c][0]
            m |= masks[g] if g is not None else 0
        return bits(m)

    now = total(choice)
    while True:
        moves = [(total(choice[:i] + [c] + choice[i + 1:]), -options[i][c][1], i, c)
                 for i, opts in enumerate(options) if choice[i] == 0 for c in range(1, len(opts))]
        if not moves:
            return choice
        gain, _, i, c = max(moves)
        if gain <= now:
            return choice
        choice[i], now = c, gain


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
