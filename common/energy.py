"""One feasibility model for the whole fleet: the energy rule a robot enforces and the AP plans with.

A robot's hard rule (`robot.executor`) is that after its first charge it always keeps enough
energy to walk home over cells it has *seen* free. What it has seen is, above all, the way it came.
So the rule a plan must respect is a tether: a robot that left its last station and has a known
way home of length ``back`` may set out for a victim at path distance ``d`` only when it can go
there, rescue, and come back the way it came:

    battery >= back + 2 * d + RESCUE_BUDGET + RESERVE          (`victim_leg_need`)

Otherwise it first charges at the station `charge_stop` names. A robot that knows no way home yet
(it has not stood on a station since it started) goes to a station first. Both sides call these
functions, the robot with what it knows exactly (its sensed map, its own way home), the AP with
what it knows (its knowledge map, and an upper bound of each robot's way home), and `expand_route`
writes the charging stops into the plan, so the plan's estimate includes them.

Distances come from knowledge maps with every unknown cell taken as free, so they never exceed the
true ones: a victim that fails `reachable_from_full` on any knowledge is truly beyond reach. Every
distance given to these functions is a path length under the world's move rule (`common.world`:
no corner cutting unless `world.corner_cutting`), the rule the robots move by; this module searches
nothing itself.

    2 * victim_home + RESCUE_BUDGET + RESERVE <= FULL_ENERGY     (`reachable_from_full`)

Pure logic, no I/O.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from common.world import FULL_ENERGY, RESCUE_COST_MAX

#: Energy budgeted per rescue: the worst case of U[10, 20] (the real draw is only known afterwards).
RESCUE_BUDGET = RESCUE_COST_MAX
#: Energy kept beyond every need: the last move's cost and float slack.
RESERVE = 4.0
_EPS = 1e-9
#: Stations reached over unknown cells are planned with this slack on their estimate where a choice allows it: an
#: unknown way the true map makes longer costs a walk out and back.
HOP_SLACK = 1.2
#: A robot walking to its first station (no way home yet) keeps to one at most this factor, plus a slack in cells, as
#: far as the nearest station on what it knows; beyond, it turns to the nearest (`first_walk_keeps`).
FIRST_WALK_DETOUR = 1.5
FIRST_WALK_SLACK = 4.0
#: The first station a plan gives a robot is, unless the AP sends it to a station group on purpose, one within
#: this factor (plus the slack) of the nearest: the unknown between is the first walk's only risk.
FIRST_CHOICE_DETOUR = 1.0
#: The shortest last move onto a station: the station is sensed, and becomes a known way home, one move before it.
HOP_LAST_MOVE = 1.0


def victim_leg_need(to_victim: float, back: float) -> float:
    """Battery a robot needs to set out for a victim `to_victim` away, with a known way home `back` long:
    there, the rescue, and back the way it came (infinite while it knows no way home)."""
    if not math.isfinite(back):
        return math.inf
    return back + 2.0 * to_victim + RESCUE_BUDGET + RESERVE


def full_battery_need(victim_home: float) -> float:
    """Battery the best possible trip to a victim needs: from its nearest station and back, with the rescue."""
    return 2.0 * victim_home + RESCUE_BUDGET + RESERVE


def reachable_from_full(victim_home: float) -> bool:
    """Whether a robot starting full from the victim's nearest station can rescue it and get home under the rule."""
    return math.isfinite(victim_home) and full_battery_need(victim_home) <= FULL_ENERGY + _EPS


def fits_from_full(station_to_victim: np.ndarray) -> np.ndarray:
    """`reachable_from_full` per station: whether the victim, at these distances from each station, fits a robot
    starting full there (False where there is no path)."""
    return full_battery_need(np.asarray(station_to_victim, dtype=np.float64)) <= FULL_ENERGY + _EPS


def reach_proof(victim: int, victim_home: float, nearest_station: int | None, knowledge: str) -> dict[str, object]:
    """The numbers behind a verdict on a victim's reach (given-up victims carry it into the report)."""
    finite = math.isfinite(victim_home)
    return {
        "victim": int(victim),
        "nearest_station": None if nearest_station is None else int(nearest_station),
        "distance_to_station": round(victim_home, 3) if finite else None,
        "need_from_full": round(full_battery_need(victim_home), 3) if finite else None,
        "full_energy": FULL_ENERGY,
        "rule": f"2 * distance + rescue budget {RESCUE_BUDGET:.0f} + reserve {RESERVE:.0f} <= full",
        "reachable": reachable_from_full(victim_home),
        "on": knowledge,
    }


def charge_stop(battery: float, back: float, to_station: np.ndarray, known_to_station: np.ndarray,
                station_to_victim: np.ndarray) -> int | None:
    """Where to charge before a victim (an index into the station arrays).

    A station is within reach over a way already known (`known_to_station`, inf where none is known)
    when the battery covers that way, or over unknown cells (`to_station`, the optimistic distance)
    when it covers the tether there and back, with `HOP_SLACK`. Among those, the one with the shortest detour to the
    victim from which the victim then fits a full battery; else the shortest detour. A robot that
    knows no way home (`back` infinite) takes the shortest detour over every station (it has nothing
    better); None only when no station has a path at all.
    """
    to_station = np.asarray(to_station, dtype=np.float64)
    known = np.asarray(known_to_station, dtype=np.float64)
    station_to_victim = np.asarray(station_to_victim, dtype=np.float64)
    if to_station.size == 0:
        return None
    detour = to_station + station_to_victim
    if math.isfinite(back):
        reach_now = (known + RESERVE <= battery + _EPS) | (
            back + 2.0 * HOP_SLACK * to_station + RESERVE <= battery + _EPS)
    else:
        # No way home yet (before the first charge): the walk there has nothing to fall back on, and the unknown
        # cells can make it much longer than its estimate. A station the battery covers, not far beyond the nearest.
        nearest = float(np.min(to_station))
        reach_now = (to_station + RESERVE <= battery + _EPS) & first_walk_keeps(to_station, nearest,
                                                                                FIRST_CHOICE_DETOUR)
    fits_after = fits_from_full(station_to_victim)
    for mask in (reach_now & fits_after, reach_now):
        if mask.any():
            return int(np.argmin(np.where(mask, detour, np.inf)))
    if not math.isfinite(back):
        finite = np.isfinite(to_station)  # none within the battery: the nearest (the robot re-decides on the way)
        return int(np.argmin(np.where(finite, to_station, np.inf))) if finite.any() else None
    # Nothing within the tether (cannot happen while the robot keeps to the hard rule): the known way home.
    finite = np.isfinite(known)
    return int(np.argmin(np.where(finite, known, np.inf))) if finite.any() else None


def first_walk_keeps(to_station: float | np.ndarray, to_nearest: float,
                     detour: float = FIRST_WALK_DETOUR) -> bool | np.ndarray:
    """Whether a robot on its way to a first station (no way home known yet) keeps to a station `to_station` away
    when the nearest is `to_nearest` away (both optimistic): while it is at most `detour` times (plus
    `FIRST_WALK_SLACK`) as far. The AP picks with `FIRST_CHOICE_DETOUR`, the robot keeps with `FIRST_WALK_DETOUR`."""
    return np.asarray(to_station) <= detour * to_nearest + FIRST_WALK_SLACK + _EPS


def hop_fits(distance: float, slack: float = 1.0) -> bool:
    """Whether a robot, full at a station, may set out for another one `distance` away (optimistic) over unknown
    cells. The tether must hold until the far station is seen, which is from the cell next to it (at least one
    move short); from there it is the way home. So the way there, less that last move, twice, plus the reserve.
    `slack` scales the estimate (`station_hops` first looks for a chain with room for surprises)."""
    return math.isfinite(distance) and 2.0 * max(slack * distance - HOP_LAST_MOVE, 0.0) + RESERVE <= FULL_ENERGY + _EPS


def station_hops(station_dist: np.ndarray, station_to_victim: np.ndarray, start: int,
                 known_dist: np.ndarray | None = None) -> list[int] | None:
    """The stations (indices) a robot full at station `start` hops through to one the victim fits from, the
    last one included and `start` excluded; [] if the victim fits from `start`; None if no chain of hops
    reaches such a station. A hop is allowed when `hop_fits` its optimistic length (`station_dist`), or when a
    way over cells already seen free (`known_dist`, inf where none) fits one battery: there the tether does
    not apply. Shortest total: hops plus the final way to the victim.

    Chains whose hops fit with `HOP_SLACK` on their estimates come first (an unknown hop the true map makes
    longer costs a walk out and back); only without one are hops taken at their bare estimate. Such a hop
    either succeeds or ends in a safe return that found obstacles, and is retried on the richer map (or the
    station is dropped when the attempt found nothing), so the robot still makes progress."""
    for slack in (HOP_SLACK, 1.0):
        chain = _station_chain(station_dist, station_to_victim, start, known_dist, slack)
        if chain is not None:
            return chain
    return None


def _station_chain(station_dist: np.ndarray, station_to_victim: np.ndarray, start: int,
                   known_dist: np.ndarray | None, slack: float) -> list[int] | None:
    n = len(station_to_victim)
    fits = fits_from_full(station_to_victim)
    if fits[start]:
        return []
    best = np.full(n, np.inf)
    parent = [-1] * n
    best[start] = 0.0
    done = np.zeros(n, dtype=bool)
    for _ in range(n):
        open_ = np.where(done, np.inf, best)
        u = int(np.argmin(open_))
        if not math.isfinite(open_[u]):
            break
        done[u] = True
        for w in range(n):
            d = float(station_dist[u, w])
            k = float(known_dist[u, w]) if known_dist is not None else math.inf
            if hop_fits(d, slack):
                pass
            elif k + RESERVE <= FULL_ENERGY + _EPS:
                d = k
            else:
                continue
            if not done[w] and best[u] + d < best[w]:
                best[w], parent[w] = best[u] + d, u
    total = np.where(fits, best + station_to_victim, np.inf)
    end = int(np.argmin(total))
    if not math.isfinite(total[end]):
        return None
    chain = [end]
    while parent[chain[-1]] != -1 and parent[chain[-1]] != start:
        chain.append(parent[chain[-1]])
    return chain[::-1]


def tether_closure(station_dist: np.ndarray, entry: Iterable[int], slack: float = 1.0) -> set[int]:
    """The stations (indices) a robot can ever stand on, starting from the `entry` stations and hopping only where
    `hop_fits` the estimate (`station_dist`, optimistic lengths, so never longer than the true ones; with
    `slack`, the stations it reliably gets to)."""
    reached = {int(s) for s in entry}
    frontier = list(reached)
    while frontier:
        u = frontier.pop()
        for w in range(len(station_dist)):
            if w not in reached and hop_fits(float(station_dist[u, w]), slack):
                reached.add(w)
                frontier.append(w)
    return reached


def tether_proof(victim: int, station_dist: np.ndarray, station_to_victim: np.ndarray, entry: Iterable[int],
                 knowledge: str) -> dict[str, object] | None:
    """Why no robot can ever get to a victim that does fit a full battery from some station: none of those
    stations is within the tether closure of the stations the robots can reach (`entry`). None when one is.

    A charged robot leaves a station over unknown cells only while it can walk back; so it never sees a cell
    much more than 49 moves from the stations it can stand on, and never learns a way to a station beyond them.
    The AP asks for this proof only once every robot alive has refused the victim (each with its own known ways)."""
    fits = [int(s) for s in np.flatnonzero(fits_from_full(station_to_victim))]
    if not fits:
        return None  # beyond reach from full: `reach_proof` says so
    closure = tether_closure(station_dist, entry)
    if closure & set(fits):
        return None
    gap = min((float(station_dist[u, w]) for u in closure for w in fits), default=math.inf)
    return {
        "victim": int(victim),
        "kind": "tether",
        "rule": "no chain of station hops with 2 * (distance - 1) + reserve <= full reaches a station the victim "
                "fits from",
        "stations_reachable": sorted(closure),
        "fits_from": fits,
        "shortest_hop_needed": round(gap, 3) if math.isfinite(gap) else None,
        "hop_limit": round((FULL_ENERGY - RESERVE) / 2.0 + HOP_LAST_MOVE, 3),
        "full_energy": FULL_ENERGY,
        "reachable": False,
        "on": knowledge,
    }


def reachable_at_start(station_dist: np.ndarray, start_to_station: np.ndarray, station_to_victim: np.ndarray,
                       batteries: Iterable[float]) -> np.ndarray:
    """Per victim, whether some robot could rescue it from the start, under the fleet's energy rule, on the
    distances given (the true map's, for the report): a robot walks to a first station its battery covers
    (`distance + RESERVE <= battery`), hops on only where `hop_fits`, and the victim fits a full battery from a
    station so reached (`fits_from_full`). `start_to_station` is (robots, stations), `station_to_victim`
    (victims, stations). A victim given up that this calls reachable was lost by the fleet, not by the map."""
    start_to_station = np.asarray(start_to_station, dtype=np.float64).reshape(-1, len(station_dist))
    power = np.asarray(list(batteries), dtype=np.float64).reshape(-1, 1)
    entry = np.flatnonzero((start_to_station + RESERVE <= power + _EPS).any(axis=0)) if len(power) else []
    closure = sorted(tether_closure(station_dist, entry))
    fits = fits_from_full(np.asarray(station_to_victim, dtype=np.float64).reshape(-1, len(station_dist)))
    return fits[:, closure].any(axis=1) if closure else np.zeros(len(fits), dtype=bool)


#: Above this many candidate sets of station components, `achievable_at_start` gives the per-victim bound instead
#: of the exact joint optimum (labelled `exact: False`).
JOINT_OPTIMUM_MAX_SETS = 200_000


def tether_components(station_dist: np.ndarray) -> list[list[int]]:
    """The stations split into tether components: two stations share one when a chain of hops that `hop_fits`
    (bare estimates on `station_dist`) joins them. A robot charged in one never stands in another by tethered
    hops, so what it rescues is what fits from its own component's stations."""
    comps: list[list[int]] = []
    seen: set[int] = set()
    for s in range(len(station_dist)):
        if s not in seen:
            c = tether_closure(station_dist, [s])
            seen |= c
            comps.append(sorted(c))
    return comps


@dataclass
class JointBound:
    """The most victims the fleet as it started could rescue together (`achievable_at_start`)."""

    victims: list[int]  # the victims of the best assignment (exact), or every victim some robot reaches (bound)
    exact: bool  # False: too many component sets to try; `victims` is the per-victim (independent) upper bound
    assignment: dict[int, int]  # robot (index into the starts) -> component (index into `components`), exact only
    components: list[list[int]]  # tether components of the stations
    independent: list[int] = field(default_factory=list)  # per victim, some robot alone could (`reachable_at_start`)


def _matching_exists(options: list[set[int]], comps: tuple[int, ...]) -> dict[int, int] | None:
    """A robot for every component in `comps` (each robot at most one, from its `options`), or None (Kuhn's
    augmenting paths; a few robots and components)."""
    owner: dict[int, int] = {}  # component -> robot

    def augment(c: int, tried: set[int]) -> bool:
        for r, opts in enumerate(options):
            if c in opts and r not in tried:
                tried.add(r)
                if r not in owner.values() or augment(next(k for k, v in owner.items() if v == r), tried):
                    owner[c] = r
                    return True
        return False

    for c in comps:
        if not augment(c, set()):
            return None
    return {r: c for c, r in owner.items()}


def achievable_at_start(station_dist: np.ndarray, start_to_station: np.ndarray, station_to_victim: np.ndarray,
                        batteries: Iterable[float], max_sets: int = JOINT_OPTIMUM_MAX_SETS) -> JointBound:
    """The joint optimum of the energy rule: the most victims the robots could rescue *together*, each entering one
    tether component at its first charge (a station of it within its battery, `distance + RESERVE <= battery`) and
    covering the victims that fit a full battery from that component's stations (`fits_from_full`).

    `reachable_at_start` asks, per victim, whether some robot alone could; summed over victims that counts outcomes
    no fleet reaches at once (two components, one robot able to enter either: it serves one). So this is a max
    coverage over assignments: every set of components with victims, at most as many as robots, that a matching
    gives each a distinct robot able to enter it, the union of their victims, the largest. With more than
    `max_sets` sets to try it returns the per-victim union instead, labelled `exact=False` (an upper bound)."""
    start_to_station = np.asarray(start_to_station, dtype=np.float64).reshape(-1, len(station_dist))
    power = np.asarray(list(batteries), dtype=np.float64).reshape(-1, 1)
    fits = fits_from_full(np.asarray(station_to_victim, dtype=np.float64).reshape(-1, len(station_dist)))
    comps = tether_components(station_dist)
    comp_victims = [frozenset(int(v) for v in np.flatnonzero(fits[:, c].any(axis=1))) for c in comps]
    enter_ok = start_to_station + RESERVE <= power + _EPS if len(power) else np.zeros((0, len(station_dist)), bool)
    options = [{i for i, c in enumerate(comps) if comp_victims[i] and enter_ok[r, c].any()}
               for r in range(len(enter_ok))]
    independent = sorted(set().union(*[comp_victims[i] for o in options for i in o]))
    useful = sorted(set().union(*options)) if options else []
    robots = sum(bool(o) for o in options)
    size = min(robots, len(useful))
    n_sets = sum(math.comb(len(useful), k) for k in range(1, size + 1))
    if n_sets > max_sets:
        return JointBound(independent, False, {}, comps, independent)
    best_victims: frozenset[int] = frozenset()
    best_match: dict[int, int] = {}
    # Largest sets first: a subset of a feasible set covers no more, so once a set of size k is feasible and covers
    # everything, nothing smaller can beat it.
    for k in range(size, 0, -1):
        for chosen in itertools.combinations(useful, k):
            got = frozenset().union(*(comp_victims[i] for i in chosen))
            if len(got) <= len(best_victims):
                continue
            match = _matching_exists(options, chosen)
            if match is not None:
                best_victims, best_match = got, match
        if len(best_victims) == len(independent):
            break
    return JointBound(sorted(best_victims), True, best_match, comps, independent)


@dataclass
class ExpandedRoute:
    """A robot's route as the robot will walk it: victims in order, with the charging stops the rule needs."""

    sequence: list[int] = field(default_factory=list)  # target ids (victims 0..V-1, stations V..)
    travel: float = 0.0  # estimated path length, station visits included
    charges: int = 0
    beyond_reach: list[int] = field(default_factory=list)  # victims dropped: no full battery can do them
    out_of_hops: list[int] = field(default_factory=list)  # victims dropped: no chain of station hops gets there


def expand_route(victims_in_order: list[int], dist: np.ndarray, start_row: int, battery: float, n_victims: int,
                 back: float = math.inf, last_station: int | None = None,
                 first_station: int | None = None) -> ExpandedRoute:
    """Insert the charging stops the shared rule makes a robot take, and estimate the whole route's travel.

    `dist` has one row per target id (victims, then stations) plus extra rows for robot positions
    (`start_row` is this robot's), and one column per target id: path lengths on a knowledge map.
    `back` bounds the robot's known way home (inf: it knows none) and `last_station` is the target id
    of the station that way leads to. Stations in `victims_in_order` are ignored (the rule decides where
    to charge), but a robot with no way home yet charges first at `first_station` when one is given (the AP
    sends it to a station group on purpose). A victim beyond reach even from full is left out and listed in
    `beyond_reach`.
    """
    n_targets = dist.shape[1]
    n_stations = n_targets - n_victims
    home_dist = dist[:n_targets, n_victims:].min(axis=1) if n_stations else np.full(n_targets, np.inf)
    route = ExpandedRoute()
    row, b = start_row, float(battery)
    for v in victims_in_order:
        if v >= n_victims:
            continue
        if not reachable_from_full(float(home_dist[v])):
            route.beyond_reach.append(int(v))
            continue
        if b < victim_leg_need(float(dist[row, v]), back) - _EPS:
            known = np.full(n_stations, np.inf)
            if last_station is not None and math.isfinite(back):
                known[last_station - n_victims] = back
            if first_station is not None and not math.isfinite(back):
                s = first_station - n_victims
            else:
                s = charge_stop(b, back, dist[row, n_victims:], known, dist[n_victims:n_targets, v])
            if s is not None:
                sid = n_victims + s
                if sid != row:
                    opt = float(dist[row, sid])
                    # Where the tether over unknown cells does not fit, the robot walks back the way it came.
                    fits_unknown = back + 2.0 * HOP_SLACK * opt + RESERVE <= b + _EPS
                    route.travel += opt if fits_unknown or not math.isfinite(back) else max(opt, back)
                    route.sequence.append(sid)
                route.charges += 1
                row, b, back, last_station = sid, FULL_ENERGY, 0.0, sid
                if b < victim_leg_need(float(dist[row, v]), back) - _EPS:
                    # Not from this station: hop on, station by station, to one it fits from (as the robot does).
                    hops = station_hops(dist[n_victims:n_targets, n_victims:], dist[n_victims:n_targets, v],
                                        sid - n_victims)
                    if hops is None:
                        route.out_of_hops.append(int(v))
                        continue
                    for h in hops:
                        hid = n_victims + h
                        route.travel += float(dist[row, hid])
                        route.sequence.append(hid)
                        route.charges += 1
                        row = hid
                    b, back, last_station = FULL_ENERGY, 0.0, row
        d = float(dist[row, v])
        route.travel += d
        route.sequence.append(int(v))
        b -= d + RESCUE_BUDGET  # the plan budgets the worst-case rescue, as the robot does
        back += d  # the way it came is the way home it knows
        row = v
    return route


def insert_cheapest(orders: list[list[int]], victim: int, dist: np.ndarray, start_rows: list[int],
                    batteries: list[float], n_victims: int, backs: list[float], last_stations: list[int | None],
                    allowed: list[bool] | None = None,
                    first_stations: list[int | None] | None = None) -> int | None:
    """Insert `victim` where it adds the least estimated travel (charging stops included) without leaving any
    victim of that route out of its station hops; returns the robot index it went to, or None when no robot
    may take it there. `orders` is changed in place."""
    best: tuple[float, int, int] | None = None
    for r, order in enumerate(orders):
        if allowed is not None and not allowed[r]:
            continue
        first = first_stations[r] if first_stations is not None else None
        base = expand_route(order, dist, start_rows[r], batteries[r], n_victims, backs[r], last_stations[r], first)
        for k in range(len(order) + 1):
            trial = expand_route(order[:k] + [victim] + order[k:], dist, start_rows[r], batteries[r], n_victims,
                                 backs[r], last_stations[r], first)
            if len(trial.out_of_hops) > len(base.out_of_hops):
                continue
            added = trial.travel - base.travel
            if best is None or added < best[0] - _EPS:
                best = (added, r, k)
    if best is None:
        return None
    _, r, k = best
    orders[r].insert(k, victim)
    return r
