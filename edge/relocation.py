"""Relocation: robots that have charged moved to another station component, for victims no robot serving can do.

A robot's first charge puts it in one tether component (stations joined by hops that fit there and back), and the
tether keeps it there. When the fleet's first charges leave a component with victims and no robot, those victims are
lost unless a robot *moves*: a one-way hop to a station of another component, charged there, then on. A move is a
chain of such hops (through the stations of other components, charging at each), so a robot two components away gets
there through the one between (the robot at that one may stay, or move on itself).

What a hop may be, on what the fleet knows (`station_known`: ways over cells robots have seen free, `station_opt`:
the knowledge map's optimistic ways, unknown cells free, lower bounds of the true ones):

- **known**: `known + RESERVE <= FULL_ENERGY`. The robot walks it over cells seen free (`EnergyGuard.walk_known_way`),
  paid before it starts: provably safe, it can neither run dry nor strand.
- **unknown**: `opt + RESERVE <= FULL_ENERGY` (the optimistic way fits one battery, as an expedition's target must).
  The robot sets out on an expedition to that station (`robot/expedition.py`): the hard rule's way back while it still
  fits, past that point the first-walk rule (never dry; it may turn back, or strand).

Only robots with nothing else to do are moved (idle, at a station they charged at), so a move costs nothing planned.
The search is a max coverage over assignments of those robots to components with victims nobody can do: each robot to
at most one component its chain reaches, each component at most one robot; most victims covered, then fewest unknown
hops, then the shortest walk. Exhaustive up to `MAX_ASSIGNMENTS` assignments tried, greedy beyond.

Pure logic, no I/O.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from common.energy import RESERVE, fits_from_full, tether_components
from common.world import FULL_ENERGY

#: A move is at most this many one-way hops (each a battery's walk): a bound on the search and on the walk.
MAX_MOVE_HOPS = 3
#: Exhaustive assignment search up to this many (robot, component) assignments tried; greedy (most victims per move)
#: beyond.
MAX_ASSIGNMENTS = 50_000
_EPS = 1e-9


@dataclass(frozen=True)
class Mover:
    """A robot the AP may move: in service, charged, nothing else to do, standing at station `station` (an index
    into the station arrays) with `battery` (full, as after a charge, unless its status says less)."""

    robot_id: int
    station: int
    battery: float = FULL_ENERGY


@dataclass(frozen=True)
class Hop:
    """One station-to-station walk of a move: to station `to` (index), `length` long, over cells seen free (`known`)
    or over unknown cells (its optimistic length)."""

    to: int
    length: float
    known: bool


@dataclass(frozen=True)
class Move:
    """A robot's move: its hops in order (the last one's station is where it serves), and the victims it then covers."""

    robot_id: int
    start: int
    hops: tuple[Hop, ...]
    victims: tuple[int, ...]

    @property
    def station(self) -> int:
        return self.hops[-1].to

    @property
    def length(self) -> float:
        return float(sum(h.length for h in self.hops))

    @property
    def unknown_hops(self) -> int:
        return sum(not h.known for h in self.hops)

    @property
    def safe(self) -> bool:
        """Every hop over cells seen free: provably safe (it neither runs dry nor strands)."""
        return all(h.known for h in self.hops)


@dataclass
class Relocation:
    """The moves chosen, the victims they bring in reach, and those still out of every robot's reach."""

    moves: list[Move] = field(default_factory=list)
    covered: list[int] = field(default_factory=list)
    uncovered: list[int] = field(default_factory=list)


def hop_kind(opt: float, known: float, battery: float = FULL_ENERGY) -> bool | None:
    """Whether a one-way hop may be asked of a robot with `battery` at a station: True over cells seen free (`known`
    fits with the reserve), False over unknown cells (the optimistic way `opt` fits with the reserve, an expedition),
    None when neither fits."""
    if math.isfinite(known) and known + RESERVE <= battery + _EPS:
        return True
    if math.isfinite(opt) and opt + RESERVE <= battery + _EPS:
        return False
    return None


def _validate(station_opt: np.ndarray, station_known: np.ndarray, station_to_victim: np.ndarray) -> None:
    n = station_opt.shape[0] if station_opt.ndim == 2 else -1
    if station_opt.shape != (n, n) or station_known.shape != (n, n):
        raise ValueError(f"station matrices must be square and alike: {station_opt.shape}, {station_known.shape}")
    if station_to_victim.ndim != 2 or station_to_victim.shape[1] != n:
        raise ValueError(f"station_to_victim must be (victims, {n}): {station_to_victim.shape}")
    if np.isnan(station_opt).any() or np.isnan(station_known).any() or np.isnan(station_to_victim).any():
        raise ValueError("distances must not be NaN (inf where there is no way)")
    if (station_opt < -_EPS).any() or (station_known < -_EPS).any():
        raise ValueError("distances must not be negative")


def _chains(start: int, battery: float, station_opt: np.ndarray, station_known: np.ndarray,
            max_hops: int, banned_hops: set[tuple[int, int]]) -> dict[int, tuple[Hop, ...]]:
    """The best chain of one-way hops from station `start` to every station it reaches in at most `max_hops` hops:
    fewest unknown hops, then shortest. The first hop is made on `battery`, the next ones full (after a charge)."""
    n = len(station_opt)
    best: dict[int, tuple[int, float, tuple[Hop, ...]]] = {}
    heap: list[tuple[int, float, int, tuple[Hop, ...]]] = [(0, 0.0, start, ())]
    while heap:
        unknown, length, at, hops = heapq.heappop(heap)
        if at in best and best[at][:2] <= (unknown, length):
            continue
        best[at] = (unknown, length, hops)
        if len(hops) >= max_hops:
            continue
        power = battery if not hops else FULL_ENERGY
        for to in range(n):
            if to == at or any(h.to == to for h in hops) or to == start or (at, to) in banned_hops:
                continue
            kind = hop_kind(float(station_opt[at, to]), float(station_known[at, to]), power)
            if kind is None:
                continue
            length_to = float(station_known[at, to] if kind else station_opt[at, to])
            heapq.heappush(heap, (unknown + (not kind), length + length_to, to, (*hops, Hop(to, length_to, kind))))
    return {s: h for s, (_, _, h) in best.items() if h}


def plan_relocation(station_opt: np.ndarray, station_known: np.ndarray, station_to_victim: np.ndarray,
                    victims: list[int], movers: list[Mover], served: list[int] | None = None,
                    max_hops: int = MAX_MOVE_HOPS, max_assignments: int = MAX_ASSIGNMENTS,
                    banned: set[tuple[int, int]] | None = None,
                    banned_hops: set[tuple[int, int]] | None = None,
                    max_unknown_moves: int | None = None) -> Relocation:
    """Which idle robots to move where, so that the most of `victims` (ids: rows of `station_to_victim`, victims no
    robot can do where the robots stand) get a robot.

    `station_opt` and `station_known` are station-to-station ways (optimistic on the knowledge map; over cells seen
    free, inf where none), `station_to_victim` (victims, stations) the optimistic ways to every victim. A victim is
    covered by a robot standing in the tether component (`tether_components` on `station_opt`) of a station it fits a
    full battery from. `served` are stations where robots that stay stand: their components need no one. `banned`
    holds (robot id, station index) moves not to ask again (tried, and it did not get there); `banned_hops` (station,
    station) hops no robot is asked again (one did not get across: it turned back or stranded there, both ways
    banned). `max_unknown_moves` keeps at most that many moves with an unknown hop (the best: most victims, fewest
    unknown hops, shortest); the AP asks one at a time, so that what one finds on the way (or where it strands) is on
    the map before the next sets out. Raises ValueError on malformed input."""
    station_opt = np.asarray(station_opt, dtype=np.float64)
    station_known = np.asarray(station_known, dtype=np.float64)
    station_to_victim = np.asarray(station_to_victim, dtype=np.float64)
    _validate(station_opt, station_known, station_to_victim)
    n = len(station_opt)
    if max_hops < 1 or max_assignments < 1:
        raise ValueError(f"max_hops and max_assignments must be positive: {max_hops}, {max_assignments}")
    for m in movers:
        if not 0 <= m.station < n:
            raise ValueError(f"robot {m.robot_id} stands at station {m.station}, not one of the {n}")
    if len({m.robot_id for m in movers}) != len(movers):
        raise ValueError("a robot listed twice among the movers")
    banned = banned or set()
    hops_out = {(int(a), int(b)) for a, b in (banned_hops or set())}
    hops_out |= {(b, a) for a, b in hops_out}
    comps = tether_components(station_opt)
    comp_of = {s: i for i, c in enumerate(comps) for s in c}
    fits = fits_from_full(station_to_victim)
    wanted = [int(v) for v in dict.fromkeys(victims)]
    for v in wanted:
        if not 0 <= v < len(station_to_victim):
            raise ValueError(f"victim {v} has no row in station_to_victim")
    staying = {comp_of[int(s)] for s in (served or []) if 0 <= int(s) < n}
    # Victims per component no robot that stays stands in.
    need: dict[int, frozenset[int]] = {}
    for i, c in enumerate(comps):
        if i in staying:
            continue
        got = frozenset(v for v in wanted if fits[v, c].any())
        if got:
            need[i] = got
    covered_anyway = {v for v in wanted if any(fits[v, comps[i]].any() for i in staying)}
    # Per mover, per component with needs (not its own), the best chain into it.
    options: list[dict[int, tuple[Hop, ...]]] = []
    for m in movers:
        own = comp_of[m.station]
        chains = _chains(m.station, m.battery, station_opt, station_known, max_hops, hops_out)
        per_comp: dict[int, tuple[Hop, ...]] = {}
        for s, hops in chains.items():
            c = comp_of[s]
            if c == own or c not in need or (m.robot_id, s) in banned:
                continue
            # Only the victims it is moved for count: the chain must end at a station one of them fits from, or in
            # the component (hops on from there are tethered, the robot's own).
            key = (sum(not h.known for h in hops), sum(h.length for h in hops))
            old = per_comp.get(c)
            if old is None or key < (sum(not h.known for h in old), sum(h.length for h in old)):
                per_comp[c] = hops
        options.append(per_comp)
    best = _assign(options, need, max_assignments)
    if max_unknown_moves is not None:
        risky = sorted((k for k, c in best.items() if any(not h.known for h in options[k][c])),
                       key=lambda k: (-len(need[best[k]]), sum(not h.known for h in options[k][best[k]]),
                                      sum(h.length for h in options[k][best[k]]), k))
        for k in risky[max(0, max_unknown_moves):]:
            del best[k]
    moves: list[Move] = []
    got: set[int] = set(covered_anyway)
    for k, c in sorted(best.items()):
        hops = options[k][c]
        vs = sorted(need[c] - got, key=lambda v: float(station_to_victim[v, comps[c]].min()))
        got |= need[c]
        if vs:
            moves.append(Move(movers[k].robot_id, movers[k].station, hops, tuple(vs)))
    covered = sorted(v for v in wanted if v in got and v not in covered_anyway)
    return Relocation(moves, covered, sorted(v for v in wanted if v not in got))


def _assign(options: list[dict[int, tuple[Hop, ...]]], need: dict[int, frozenset[int]],
            max_assignments: int) -> dict[int, int]:
    """Mover index -> component: the most victims covered, then fewest unknown hops, then shortest; exhaustive over
    assignments (each mover one component or none, each component one mover) up to `max_assignments`, else greedy."""

    def cost(k: int, c: int) -> tuple[int, float]:
        hops = options[k][c]
        return sum(not h.known for h in hops), float(sum(h.length for h in hops))

    choices = [sorted(o) for o in options]
    best_key: tuple[int, int, float] = (0, 0, 0.0)  # (victims, -unknown hops, -length): the largest wins
    best: dict[int, int] = {}
    tried = 0
    exhausted = False

    def search(k: int, taken: dict[int, int], victims: frozenset[int], unknown: int, length: float) -> None:
        nonlocal best, best_key, tried, exhausted
        if exhausted:
            return
        if k == len(options):
            tried += 1
            if tried > max_assignments:
                exhausted = True
                return
            key = (len(victims), -unknown, -length)
            if key > best_key:
                best_key, best = key, dict(taken)
            return
        search(k + 1, taken, victims, unknown, length)
        for c in choices[k]:
            if c in taken.values():
                continue
            u, d = cost(k, c)
            taken[k] = c
            search(k + 1, taken, victims | need[c], unknown + u, length + d)
            del taken[k]

    search(0, {}, frozenset(), 0, 0.0)
    if not exhausted:
        return best
    # Greedy: the assignment adding the most new victims, then the cheapest, until nothing adds.
    taken: dict[int, int] = {}
    got: set[int] = set()
    while True:
        pick = None
        for k in range(len(options)):
            if k in taken:
                continue
            for c in choices[k]:
                if c in taken.values():
                    continue
                gain = len(need[c] - got)
                if gain == 0:
                    continue
                u, d = cost(k, c)
                key = (-gain, u, d)
                if pick is None or key < pick[0]:
                    pick = (key, k, c)
        if pick is None:
            return taken
        _, k, c = pick
        taken[k] = c
        got |= need[c]
