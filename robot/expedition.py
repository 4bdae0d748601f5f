"""Expeditions: one-way hops to a station beyond the tether, for a victim no chain of tethered hops reaches.

On its way the robot follows the first walk's rule once it is past the point where it could still come back the way
it came (`committed`); before that point the hard rule's way back holds.

One committed expedition per station at a time, across the fleet (`FleetExpeditions`): each robot tells the others
(its knowledge messages' `expedition` field) where its expedition goes and whether it is committed or stranded. A robot
that reaches its point of no return while another robot is committed to the same station waits there (it can still
come back) for that outcome, which the fleet's map then shows; and to a station an expedition stranded on the way to,
a robot commits again only on the known part of its optimistic rest plus `STRANDED_COMMIT` times the unknown part."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from common.energy import RESERVE, fits_from_full, hop_fits, station_hops
from common.world import FULL_ENERGY
from robot.records import RobotEvent

if TYPE_CHECKING:
    from robot.executor import TaskExecutor

#: An expedition goes on past the point where it could still come back only while its optimistic way fits the battery
#: this many times over (or the rest of the way is over cells seen free).
EXPEDITION_COMMIT = 1.8
#: Stations (left from or set out for) a robot's expeditions for one victim may touch in a mission (a ping-pong
#: between two stations the victim does not fit from cost one robot 381 expeditions on a warehouse map).
MAX_EXPEDITIONS_PER_VICTIM = 3
#: Expeditions to one station for one victim: one that turned back at its point of no return has mapped the way up to
#: there, so the next sets out on a richer map (its estimate is the known way plus the unknown rest, and the commit
#: rule then weighs only what is still unknown): scouting, bounded.
MAX_TRIES_PER_STATION = 3
#: A retry's commit factor: the way up to the last turning point is mapped, so only the rest is unknown. At 1.4,
#: alone and blind on 184 expeditions of 24 public maps, 88 victims were rescued and 29 robots stranded; at 1.2, 104
#: and 36 (0 dry either way; docs/energy.md, "Retried on the map it made").
RETRY_COMMIT = 1.2
#: An expedition's states as the fleet sees them (KnowledgeMessage.expedition: [station target id, state]).
OUT, COMMITTED, STRANDED = 0, 1, 2
#: A receiver forgets another robot's commitment not heard again for this long (it is repeated with every status,
#: 0.5 s): a robot killed on its way holds no station for ever.
COMMIT_CLAIM_TTL_S = 3.0
#: A robot waits at its points of no return for other robots' commitments to one station this many of its steps at
#: most, over the whole mission (a bound on top of the claims' own bound below: whoever claims, and however often).
MAX_WAIT_STEPS = 5000
#: A committed expedition ends within one battery's moves: past its point of no return it charges or strands, and
#: every move costs at least 1 of the battery's `FULL_ENERGY`.
COMMIT_MOVES = int(FULL_ENERGY)
#: A move's own time on a slow, loaded machine (the pathfinder's), on top of the mission's pacing (`step_delay_s`).
SLOW_MOVE_S = 0.05
#: How many times over its plausible length a robot's commitments to one station may be believed, in all, in a mission
#: (room for a slow machine, and for a robot committing to the same station again).
COMMIT_MARGIN = 3.0
#: After an expedition of the fleet's stranded on its way to a station, one to it commits only while the known part of
#: its optimistic rest plus this many times the unknown part (times the inflation so far) fits the battery.
STRANDED_COMMIT = 2.5


def plausible_commit_s(step_delay_s: float) -> float:
    """How long one committed expedition can last, at most, on a mission paced at `step_delay_s` a move, on a slow
    machine: `COMMIT_MOVES` moves of `step_delay_s` + `SLOW_MOVE_S` each."""
    return COMMIT_MOVES * (max(0.0, step_delay_s) + SLOW_MOVE_S)


@dataclass
class FleetExpeditions:
    """What a robot knows of the other robots' expeditions, from their knowledge messages: which robot is committed to
    which station now (`committed`, forgotten when not heard for `COMMIT_CLAIM_TTL_S`) and which stations an
    expedition stranded on the way to (`stranded`: final, a stranded robot never moves again). Pure: the caller passes
    the time.

    A claim is believed only as long as it is physically possible (issue 24: a robot's own key could claim a
    commitment for ever, re-sending it within its time to live, and keep every other robot waiting at every point of
    no return): the time each robot's commitments to each station were believed adds up (`held`, each stretch at
    most the time to live), and once one passes `max_held` (`COMMIT_MARGIN` times a committed expedition's plausible
    length, on the caller's clock) that robot's commitments are not believed again, to any station (`disbelieved`:
    a robot whose claim outlived its battery lies, or is broken; the waiting rule is an optimisation, never safety)."""

    committed: dict[int, int] = field(default_factory=dict)  # robot -> station target id it is committed to
    stranded: dict[int, int] = field(default_factory=dict)  # robot -> station its expedition stranded on the way to
    heard: dict[int, float] = field(default_factory=dict)  # robot -> when its commitment was last heard
    #: the most time one robot's commitments to one station are believed in a mission (the caller's clock's unit)
    max_held: float = COMMIT_MARGIN * plausible_commit_s(0.005)
    held: dict[tuple[int, int], float] = field(default_factory=dict)  # (robot, station) -> time believed so far
    disbelieved: set[int] = field(default_factory=set)  # robots whose commitments are not believed any more

    def note(self, robot: int, claim: tuple[int, int] | None, now: float) -> None:
        """Robot `robot`'s expedition as its latest knowledge message says: (station, state), or None (on none)."""
        self._close(robot, now)
        if claim is not None and claim[1] == STRANDED:
            self.stranded[robot] = int(claim[0])
        if claim is not None and claim[1] == COMMITTED and robot not in self.disbelieved:
            self.committed[robot] = int(claim[0])
            self.heard[robot] = now

    def expire(self, now: float, ttl: float = COMMIT_CLAIM_TTL_S) -> None:
        """Forget the commitments not heard for `ttl` seconds (the robot was killed, or its messages are lost)."""
        for robot in [r for r, t in self.heard.items() if now - t > ttl]:
            self._close(robot, now, ttl)

    def _close(self, robot: int, now: float, ttl: float = COMMIT_CLAIM_TTL_S) -> None:
        """The stretch robot `robot`'s commitment was believed since it was last heard ends at `now` (at most `ttl`
        of it): added to `held`; past `max_held`, the robot is disbelieved."""
        station, since = self.committed.pop(robot, None), self.heard.pop(robot, None)
        if station is None or since is None:
            return
        key = (robot, station)
        self.held[key] = self.held.get(key, 0.0) + min(max(0.0, now - since), ttl)
        if self.held[key] > self.max_held:
            self.disbelieved.add(robot)

    def committed_to(self, station: int) -> bool:
        """Whether another robot is committed to station `station` (a target id) now."""
        return station in self.committed.values()

    def stranded_toward(self, station: int) -> bool:
        """Whether an expedition of another robot stranded on its way to station `station`."""
        return station in self.stranded.values()
#: A relocation's commit factor (a station the AP put in the plan beyond the tether, `relocate`): the AP asks it only
#: of a robot with nothing else to do, so past its point of no return it goes on under the first-walk rule itself (the
#: optimistic rest, times the way's inflation so far, fits the battery with the reserve): never dry, it may strand.
RELOCATION_COMMIT = 1.0


class Expeditions:
    """Where an expedition goes, whether each of its moves may be made, and how it ends when its station does not
    fit any more. The counts (`expeditions`, `expedition_turns`) and the flag (`expedition`) stay on the executor."""

    def __init__(self, ex: TaskExecutor) -> None:
        self.ex = ex
        self._log: dict[int, set[int]] = {}  # victim -> stations expeditions for it left from or went to
        self._left: dict[int, set[int]] = {}  # victim -> stations expeditions for it left from (never targets again)
        self._tries: dict[tuple[int, int], tuple[int, int]] = {}  # (victim, station) -> (tries, known map version)
        # What this expedition's setting out added to the records above, so that a re-plan that ends it before its
        # point of no return can take it back: (try key, its record before, logged stations added, left added).
        self._undo: tuple[tuple[int, int], tuple[int, int] | None, set[int], set[int]] | None = None
        self.committed = False  # past the point where it could come back: the first walk's rule
        self._from_energy = 0.0  # energy used when the expedition set out
        self._from_estimate = 1.0  # its optimistic way then
        self._commit_factor = EXPEDITION_COMMIT  # this expedition's commit rule (`RETRY_COMMIT` on a retry)
        self.station: int | None = None  # the station (a target id) this expedition set out for
        # the other robots' expeditions (the robot process keeps it up to date, on its clock: seconds)
        self.fleet = FleetExpeditions(max_held=COMMIT_MARGIN * plausible_commit_s(ex.cfg.step_delay_s))
        self._waited: dict[int, int] = {}  # station -> steps waited at points of no return for it (whole mission)
        self._has_waited = False  # this expedition waited already (counted in `waits`)
        self.waits = 0  # expeditions that waited there (a metric: `expedition_waits`)
        # (victim, station, plan version) put off once already: a robot that strands past its point of no return loses
        # what it would still have done, so its own station's victims go first (room-64-64-8 seed 6: a robot stranded
        # on its third try for one station's victim while the six victims of its own station waited)
        self._deferred: set[tuple[int, int, int]] = set()
        self.deferrals = 0  # victims put off to the end of the queue (a metric: `expedition_deferrals`)

    def defer(self, task: int, here: int) -> bool:
        """For a victim that needs an expedition from station `here` (a target id): while a victim queued after it fits
        a full battery from here (its own station's work, no hop), put it at the end of the queue, those first (once
        per victim, station and plan: a plan that puts it first again is obeyed after that). Whether it did."""
        ex = self.ex
        key = (task, here, ex.allocation_version)
        if key in self._deferred or not self._fits_here(here):
            return False
        self._deferred.add(key)
        self.deferrals += 1
        ex.pop_task(put_off=True)
        return True

    def replanned(self, old_task: int) -> int | None:
        """A new plan with another first task than `old_task` came while the robot is out on an expedition. Not yet
        committed (it can still come back the way it came), the expedition ends where it stands, and the hard rule
        takes the robot on to its new task or home: None. Committed (no way back any more), it walks on, under the
        first walk's rule, to the station it heads for, which the caller puts at the head of the new queue: returned."""
        ex = self.ex
        if self.committed and self.station is not None:
            heading = ex.leg_target(old_task)
            return heading if heading >= ex.n_victims else self.station
        ex.expedition = False
        self.committed = False
        self._take_back_the_try()
        return None

    def _take_back_the_try(self) -> None:
        """An expedition a re-plan ended before its point of no return neither turned back there nor stranded: it
        was no try. Its records go back to what they were before it set out, so that the station stays a target for
        the victim. Without this, on a map where the walk learnt no obstacle (`_may_retry` asks for a grown map), the
        robot refused the victim from then on, however near its station."""
        if self._undo is None:
            return
        (task, station), before, logged, left = self._undo
        self._undo = None
        if before is None:
            self._tries.pop((task, station), None)
        else:
            self._tries[(task, station)] = before
        self._log.get(task, set()).difference_update(logged)
        self._left.get(task, set()).difference_update(left)

    def set_out(self, task: int, here: int, st_to_v: np.ndarray) -> bool:
        """For a victim no chain of tethered hops reaches from station `here` (a target id): set out on an
        expedition to the station `_target` picks (the executor's `stop`). False when there is none."""
        ex = self.ex
        target = self._target(task, here - ex.n_victims, st_to_v)
        if target is None:
            return False
        ex.stop = ex.n_victims + target
        key = (task, ex.n_victims + target)
        logged, left = self._log.setdefault(task, set()), self._left.setdefault(task, set())
        tries_before = self._count_try(key, {here, key[1]} - logged, {here} - left)
        logged.update({here, key[1]})
        left.add(here)
        # A retry commits on `RETRY_COMMIT` only when nothing else in its queue can be done from here: a robot that
        # strands past its point of no return loses what it would still have done, so only one with nothing else to do
        # where it stands risks it.
        retry = tries_before and self._nothing_else_here(here)
        self._begin(key[1], float(ex.distances.station_matrix()[here - ex.n_victims, target]),
                    RETRY_COMMIT if retry else EXPEDITION_COMMIT)
        return True

    def _begin(self, station: int, estimate: float, commit_factor: float) -> None:
        """The expedition to station `station` (a target id) starts here: its optimistic way `estimate`, committing
        on `commit_factor`; the fleet sees it (`claim`)."""
        ex = self.ex
        ex.expedition = True
        ex.expeditions += 1
        self.station = station
        self._has_waited = False
        self._from_energy = ex.body.energy_used
        self._from_estimate = estimate
        self._commit_factor = commit_factor

    def _count_try(self, key: tuple[int, int], logged: set[int], left: set[int]) -> int:
        """One more try at `key` (victim or relocated station, station), on the known map as it is now, with what a
        re-plan that ends it before its point of no return takes back (`_take_back_the_try`: the try's record before,
        and the stations it added to the logs). Returns the tries before it."""
        before = self._tries.get(key)
        self._undo = (key, before, logged, left)
        tries = (before or (0, -1))[0]
        self._tries[key] = (tries + 1, self.ex.known.version)
        return tries

    def claim(self) -> tuple[int, int] | None:
        """This robot's expedition for the fleet (KnowledgeMessage.expedition): (station, state), or None."""
        if not self.ex.expedition or self.station is None:
            return None
        return self.station, STRANDED if self.ex.stranded else COMMITTED if self.committed else OUT

    def waits_for_the_fleet(self) -> bool:
        """At its point of no return (one more move may leave the way back), not yet committed, while another robot
        is committed to the same station: wait here, where it can still come back, for that outcome (the fleet's map
        then shows it: the way there seen free, or the walls that stranded it). At most `MAX_WAIT_STEPS` steps per
        station over the mission (and each claim only as long as the fleet's record believes it: `FleetExpeditions`)."""
        ex = self.ex
        if (not ex.expedition or self.committed or self.station is None or ex.leg_target(ex.queue[0]) != self.station
                or not self.fleet.committed_to(self.station) or self.waited(self.station) >= MAX_WAIT_STEPS):
            return False
        back = ex.distances.safe_distance(ex.body.position, fresh=True, raw=True)
        # A move costs at most √2 and adds at most √2 to the way back: while this holds the next move is still free.
        if ex.body.battery - 2.0 * math.sqrt(2.0) >= back + RESERVE - 1e-9:
            return False
        if not self._has_waited:
            self.waits += 1
            self._has_waited = True
        self._waited[self.station] = self.waited(self.station) + 1
        return True

    def waited(self, station: int | None = None) -> int:
        """Steps waited at points of no return for station `station` (a target id), or for all, in this mission."""
        return sum(self._waited.values()) if station is None else self._waited.get(station, 0)

    def relocate(self, station: int) -> bool:
        """A station task (target id) the AP planned beyond the tether (a relocation, edge/relocation.py): when the
        robot stands full on another station, no way over cells seen free fits (`EnergyGuard.walk_known_way` walks
        that one) and the optimistic way fits the battery one way, it sets out on an expedition to it, committing on
        `RELOCATION_COMMIT`, unless a victim queued after it can be done from here by tethered hops (a first plan's
        station, which the robot's first walk turned from, is no relocation). At most `MAX_TRIES_PER_STATION` times
        per station (and only on a grown map: `_may_retry`);
        True when it set out."""
        ex = self.ex
        here = ex.distances.at_station()
        if ex.expedition or here is None or here == station or ex.body.battery < FULL_ENERGY - 1e-9:
            return False
        opt = float(ex.distances.station_matrix()[here - ex.n_victims, station - ex.n_victims])
        if hop_fits(opt) or not opt + RESERVE <= ex.body.battery + 1e-9:
            return False  # within the tether (the hard rule walks it), or not even one way
        known = float(ex.distances.known_station_matrix()[here - ex.n_victims, station - ex.n_victims])
        if known + RESERVE <= ex.body.battery + 1e-9 or not self._may_retry(station, station):
            return False
        if not self._nothing_else_here(here):
            return False  # victims queued after it can be done from here: not a robot with nothing else to do
        self._begin(station, opt, RELOCATION_COMMIT)
        self._count_try((station, station), set(), set())
        return True

    def move_is_safe(self, pos: tuple[int, int], nxt: tuple[int, int], after: float, goal: int) -> bool:
        """On an expedition: free to go on while it can still come back the way it came (the hard rule's bound);
        past that point only where the rest of the way is over cells seen free, or the optimistic way fits the
        battery `EXPEDITION_COMMIT` times over, times how much longer than expected the way has proved so far (room
        for what the map hides: a map that hid long detours hides more)."""
        back = min(self.ex.distances.safe_distance(nxt, fresh=True, raw=True),
                   self.ex.distances.safe_distance(pos, fresh=False, raw=True) + self.ex.body.battery - after)
        if after >= back + RESERVE - 1e-9:
            return True
        opt = float(self.ex.distances.target_field(goal)[nxt[1], nxt[0]])
        if self.committed:  # past the point of no return: the first walk's rule
            return after >= opt + self.ex.first_walk_reserve - 1e-9
        # How far the map has already proved the estimate wrong on this expedition: what it walked plus what is left,
        # over what it expected at the start. A map that hides long detours (rooms) will hide more.
        walked = self.ex.body.energy_used - self._from_energy
        inflation = max(1.0, (walked + opt) / max(self._from_estimate, 1.0))
        if self.station is not None and self.fleet.stranded_toward(self.station):
            # An expedition of the fleet's stranded on its way to this station: the unknown there hid more than its
            # commit factor allowed for. The cells it saw are known now; what is still unknown gets `STRANDED_COMMIT`.
            known_part, unknown_part = self._split_rest(nxt, goal)
            commit = after >= known_part + STRANDED_COMMIT * inflation * unknown_part + RESERVE - 1e-9
        else:
            commit = after >= self._commit_factor * inflation * opt + RESERVE - 1e-9
        if not commit:
            known = self.ex.distances.astar(self.ex.known.not_known_free(), nxt, self.ex.distances.xy(goal))
            commit = known.found and after >= known.length + RESERVE - 1e-9
        self.committed = commit
        return commit

    def _split_rest(self, nxt: tuple[int, int], goal: int) -> tuple[float, float]:
        """The optimistic shortest way from `nxt` to station `goal`, split into what it walks over cells seen free
        and over unknown cells (each move counted in the cell it enters)."""
        ex = self.ex
        way = ex.distances.astar(ex.known.obstacles(), nxt, ex.distances.xy(goal))
        if not way.found:
            return math.inf, math.inf
        known = unknown = 0.0
        for a, b in zip(way.path, way.path[1:], strict=False):
            step = math.sqrt(2.0) if a[0] != b[0] and a[1] != b[1] else 1.0
            if ex.known.cells[b[1], b[0]] == 0:
                known += step
            else:
                unknown += step
        return known, unknown

    def end(self, task: int) -> list[RobotEvent]:
        """The expedition's station no longer fits (or has no path): drop it for this task and come back the way it
        came while that fits (a failed attempt, decided again at home); past that point, the first-walk rule."""
        heading = self.ex.leg_target(task)
        back = self.ex.distances.safe_distance(self.ex.body.position, fresh=True, raw=True)
        if back + RESERVE <= self.ex.body.battery + 1e-9:
            retry = heading >= self.ex.n_victims and self._may_retry(task, heading)
            if heading >= self.ex.n_victims and not retry:
                self.ex.task_bad_stations.add(heading)
            self.ex.expedition_turns += 1
            self.ex.expedition = False
            events = self.ex.guard.start_return(task)
            if retry:
                # The safe return counts it as a failed attempt at that station, and after `MAX_STATION_ATTEMPTS`
                # drops it; an expedition's retries are bounded by `MAX_TRIES_PER_STATION` instead.
                self.ex.task_bad_stations.discard(heading)
            return events
        self.committed = True  # no way back any more: on under the first walk's rule
        events = self.ex.first_walk.retarget(task)
        if heading >= self.ex.n_victims and self.ex.leg_target(task) != heading:
            self.ex.task_bad_stations.add(heading)
        return events

    def _later_victims(self) -> Iterator[np.ndarray]:
        """For each victim queued after the one in hand, in turn: its distance from every station, on what the robot
        knows."""
        ex = self.ex
        rows = ex.distances.station_rows()
        return (ex.distances.target_field(v)[rows] for v in ex.queue[1:] if v < ex.n_victims)

    def _fits_here(self, here: int) -> bool:
        """Whether a victim queued after the one in hand fits a full battery from station `here` (a target id)."""
        return any(bool(fits_from_full(st_to_v)[here - self.ex.n_victims]) for st_to_v in self._later_victims())

    def _nothing_else_here(self, here: int) -> bool:
        """Whether no victim queued after the one in hand can be done from station `here` (a target id) by tethered
        hops on what the robot knows: each of them needs an expedition too, or there is none."""
        ex = self.ex
        matrix, known = ex.distances.station_matrix(), ex.distances.known_station_matrix()
        here_row = here - ex.n_victims
        return all(station_hops(matrix, ex.distances.without_bad(st_to_v), here_row, known_dist=known) is None
                   for st_to_v in self._later_victims())

    def _may_retry(self, task: int, station: int) -> bool:
        """Whether an expedition for `task` may set out for `station` again: it never left from there, it tried it
        fewer than `MAX_TRIES_PER_STATION` times, and the known map has grown since the last try (else it would
        walk the same way and turn at the same point)."""
        if station in self._left.get(task, set()):
            return False
        tries, version = self._tries.get((task, station), (0, -1))
        return tries < MAX_TRIES_PER_STATION and self.ex.known.version != version

    def _target(self, task: int, here: int, st_to_v: np.ndarray) -> int | None:
        """A one-way hop (an expedition), for a victim no chain of tethered hops reaches from this station: a station
        over unknown cells whose optimistic way fits the full battery one way (not there and back), and from which
        the victim fits, or a tethered chain reaches a station it fits from. The nearest such station, or None.

        The walk there follows the first-walk rule (nothing behind it to fall back on but what fits the battery):
        it keeps to that station while it fits, else turns to the nearest one that does (most often the one it
        left, the station then dropped for this task), else stops stranded; it never runs dry. A station it set out
        from or for, for this victim, is never an expedition's target for it again in this mission (however often
        the AP offers it), and after `MAX_EXPEDITIONS_PER_VICTIM` stations it refuses."""
        went = self._log.get(task, set())
        if len(went) > MAX_EXPEDITIONS_PER_VICTIM:  # it set out (from, to) this often for this victim: refuse
            return None
        matrix = self.ex.distances.station_matrix()
        to = matrix[here]
        candidates = [int(t) for t in np.flatnonzero(to + RESERVE <= self.ex.body.battery + 1e-9)
                      if int(t) != here and (self.ex.n_victims + int(t) not in went
                                             or self._may_retry(task, self.ex.n_victims + int(t)))]
        if not candidates:
            return None
        fits = fits_from_full(self.ex.distances.without_bad(st_to_v))
        direct = [t for t in candidates if fits[t]]
        if direct:
            return min(direct, key=lambda t: float(to[t]))
        chained = [t for t in candidates
                   if station_hops(matrix, self.ex.distances.without_bad(st_to_v), t,
                                   known_dist=self.ex.distances.known_station_matrix()) is not None]
        return min(chained, key=lambda t: float(to[t])) if chained else None
