"""The walk to a robot's first station: before its first charge no way home is known, so the station it heads for
must stay within its battery on the sensed map (an optimistic distance: a lower bound), and the walk is decided again
whenever an obstacle is learnt: on, to the nearest station that fits, or stop (`stranded`) with energy left."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from common.energy import FIRST_WALK_SLACK, RESERVE, first_walk_keeps, fits_from_full
from common.pathfinding import astar_nearest
from robot.records import RobotEvent

if TYPE_CHECKING:
    from robot.executor import TaskExecutor

#: A walk to a first station gives each station it heads for this many times its estimate then, plus a slack, of
#: energy before it turns to another, one nearer than that walk has cost (`FirstWalk.steer`). 4, not 2: in a maze's
#: corridors a walk spends twice a short estimate in one dead end, and turned for a station that looks as near and is
#: not (maze512-1-0 crop seed 4: a robot 8 cells by path from its station dropped it after 19 moves, and stranded).
#: On 488 first walks a plan can choose (18 public maps, seeds 1-6): stranded 52 -> 44, charged 453 -> 461 (3: 46,
#: 459; 6: 44, 462), 0 dry (docs/energy.md, "The first walk").
FIRST_WALK_BUDGET = 4.0
FIRST_WALK_BUDGET_SLACK = 8.0
#: ... unless that station is the only one its next victim fits from: then it keeps to it while the battery (less the
#: reserve) covers this many times the way to the nearest station, its fallback.
FIRST_WALK_FALLBACK = 1.5
#: A walk whose way to its station has grown past this factor of the estimate it set out with (what it walked plus
#: what is left, optimistic) keeps the nearest other station in reach: one more move that could leave that station
#: beyond the battery (less the reserve) turns it there instead, the station it headed for dropped for this walk. The
#: unknown between has already proved longer than it looked, and with the alternative lost the walk has no second
#: chance (Boston_0_256 crop seed 13: a robot sent to a station 28.1 cells off in a straight line, 143 by path, walked
#: its budget of 64 towards it and stranded, the station 26.4 off, 28.4 by path, left behind). Measured and left off
#: (0): on 470 first walks to the stations a first plan can choose, it charged 436 against 440 and stranded 42
#: against 37 (docs/energy.md, "The first walk"); the fallback is no surer than the station it replaces.
FIRST_WALK_KEEP_FALLBACK = 0.0
#: A robot about to stop stranded (no station within its battery less `RESERVE` on the sensed map) walks on to the
#: nearest station while its optimistic way stays within the battery less this much instead: stopped, the reserve
#: is of no use to it; walking, each move still keeps the optimistic way (a lower bound) within what is left, so
#: it can never run dry, and where the map holds no more surprise it charges (room-64-64-8 seed 6: a robot stopped
#: 6.0 cells from a station with 7.1 left). Once per walk to a station: its next charge ends it.
LAST_DITCH_RESERVE = 0.5


class FirstWalk:
    """The first-station walk's re-decisions, its walk budget per station, and the stop when none fits."""

    def __init__(self, ex: TaskExecutor) -> None:
        self.ex = ex
        self._steer_version = -1  # the known map's version when the first walk was last decided
        self._walk_heading: int | None = None  # the station the first walk's budget is for
        self._walk_from = 0.0  # energy used when it turned to that station
        self._walk_budget = math.inf
        self._walk_estimate = math.inf  # the estimate of the way to that station when it turned to it
        self._walk_inflated = False  # that way has grown past FIRST_WALK_KEEP_FALLBACK times the estimate
        self._walk_fallback: int | None = None  # the nearest other station when it turned to that one
        self._walk_dropped: set[int] = set()  # stations whose walk budget ran out
        self._other_way: tuple[float, float] | None = None  # (energy used then, way to the nearest other station)

    def steer(self, task: int, heading: int) -> list[RobotEvent] | None:
        """The walk to a first station, decided again whenever an obstacle is learnt: on to the station it heads
        for while that still fits the battery (optimistic distance + reserve), is not far worse than the nearest
        station, and has not spent its walk budget; else to the nearest one that fits; with none, stop
        (`stranded`). Events when it stops.

        The budget: an optimistic distance through unknown cells can stay short while the robot circles a closed
        room (the station behind a wall, the door far off), so each station gets `FIRST_WALK_BUDGET` times its
        estimate when the robot turned to it, plus `FIRST_WALK_BUDGET_SLACK`; spent, the station is dropped for the
        rest of this walk, and the nearest of the others taken. Spent, but with no other station nearer than what the
        walk to this one has cost, it keeps to it: in a maze every station is as much farther than it looks, and
        the one the walk has learnt its way towards is the best bet left."""
        spent = self.ex.body.energy_used - self._walk_from
        needed = self._only_station_for_next_victim(heading)
        over_budget = heading == self._walk_heading and spent > self._walk_budget and not self.ex.expedition \
            and not needed and self._another_station_nearer_than(heading, spent)
        if not over_budget and heading == self._walk_heading and self._walk_inflated and not needed \
                and not self.ex.expedition:
            switched = self._keep_fallback(task, heading)
            if switched:
                return None
        if self._steer_version == self.ex.known.version and not over_budget and heading == self._walk_heading:
            return None
        self._steer_version = self.ex.known.version
        pos = self.ex.body.position
        blocked = self.ex.known.obstacles()
        if over_budget:
            self._walk_dropped.add(heading)
        every = self.ex.distances.station_ids()
        ids = [s for s in every if s not in self._walk_dropped] or list(every)
        k, nearest = astar_nearest(blocked, pos, [self.ex.distances.xy(s) for s in ids],
                                   corner_cutting=self.ex.corner_cutting)
        if k < 0 or nearest.length + self.ex.first_walk_reserve > self.ex.body.battery + 1e-9:
            if over_budget or len(ids) < len(self.ex.distances.station_ids()):
                # Only the dropped stations are left within the battery: better one of them than stop.
                k, nearest = astar_nearest(blocked, pos, [self.ex.distances.xy(s) for s in every],
                                           corner_cutting=self.ex.corner_cutting)
                ids = list(self.ex.distances.station_ids())
            if k < 0 or nearest.length + self.ex.first_walk_reserve > self.ex.body.battery + 1e-9:
                if k >= 0 and self._last_ditch(task, heading, ids[k], nearest.length):
                    return None
                return self._strand(task, nearest.length)
        best = ids[k]
        if best == heading:
            self._begin_walk_budget(heading, nearest.length)
            self._note_inflation(heading, spent, nearest.length)
            return None
        to_heading = self.ex.distances.astar(blocked, pos, self.ex.distances.xy(heading)).length
        if heading != self._walk_heading:
            self._begin_walk_budget(heading, to_heading)
        self._note_inflation(heading, self.ex.body.energy_used - self._walk_from, to_heading)
        if self.ex.expedition:
            return None  # its moves are checked one by one (`Expeditions.move_is_safe`); the nearest is the one it left
        fits = to_heading + self.ex.first_walk_reserve <= self.ex.body.battery + 1e-9
        if fits and not over_budget and first_walk_keeps(to_heading, nearest.length):
            return None
        spare = self.ex.body.battery - self.ex.first_walk_reserve
        if fits and needed and spare >= FIRST_WALK_FALLBACK * nearest.length:
            return None  # the only station its next victim fits from: on, while the nearest stays a fallback
        self._switch_station(task, heading, best)
        self._begin_walk_budget(best, nearest.length)
        return None

    def _another_station_nearer_than(self, heading: int, spent: float) -> bool:
        """Whether some station other than `heading` (dropped ones too: a walk falls back on them) lies nearer than
        `spent` on the optimistic way from here. A move changes that way by at most √2 and costs at least 1, and it
        never shrinks as obstacles are learnt, so the last search stands for the moves after it while `spent` stays
        below what it found less √2 per move since."""
        used = self.ex.body.energy_used
        if self._other_way is not None:
            at, way = self._other_way
            if spent <= way - math.sqrt(2.0) * (used - at):
                return False
        others = [self.ex.distances.xy(s) for s in self.ex.distances.station_ids() if s != heading]
        k, nearest = astar_nearest(self.ex.known.obstacles(), self.ex.body.position, others,
                                   corner_cutting=self.ex.corner_cutting)
        way = nearest.length if k >= 0 else math.inf
        self._other_way = (used, way)
        return spent > way

    def _only_station_for_next_victim(self, station: int) -> bool:
        """Whether `station` is, on what the robot knows, the one station its next victim fits a full battery from
        (the AP sent it there for that victim: turning elsewhere would give the victim up)."""
        victim = next((t for t in self.ex.queue if t < self.ex.n_victims), None)
        if victim is None or station < self.ex.n_victims:
            return False
        fits = fits_from_full(self.ex.distances.target_field(victim)[self.ex.distances.station_rows()])
        return bool(fits[station - self.ex.n_victims]) and int(fits.sum()) == 1

    def _begin_walk_budget(self, station: int, estimate: float) -> None:
        if station != self._walk_heading:
            self._walk_heading = station
            self._walk_from = self.ex.body.energy_used
            self._walk_budget = FIRST_WALK_BUDGET * estimate + FIRST_WALK_BUDGET_SLACK
            self._other_way = None
            self._walk_estimate = estimate
            self._walk_inflated = False
            self._walk_fallback = None  # the nearest other station when it turned there (`_keep_fallback`)
            if FIRST_WALK_KEEP_FALLBACK > 0:
                others = [s for s in self.ex.distances.station_ids() if s != station and s not in self._walk_dropped]
                k, _ = astar_nearest(self.ex.known.obstacles(), self.ex.body.position,
                                     [self.ex.distances.xy(s) for s in others], corner_cutting=self.ex.corner_cutting)
                self._walk_fallback = others[k] if k >= 0 else None

    def _note_inflation(self, heading: int, spent: float, to_heading: float) -> None:
        """After a re-decision: whether the way to `heading` (walked since it turned there, plus the optimistic rest)
        has grown past `FIRST_WALK_KEEP_FALLBACK` times its estimate then (`_keep_fallback` acts from then on)."""
        if heading == self._walk_heading and FIRST_WALK_KEEP_FALLBACK > 0 and math.isfinite(self._walk_estimate):
            self._walk_inflated = spent + to_heading > FIRST_WALK_KEEP_FALLBACK * self._walk_estimate + 1e-9

    def _keep_fallback(self, task: int, heading: int) -> bool:
        """On an inflated walk to `heading`: when one more move could leave its fallback (the nearest other station
        when it turned to `heading`: the best bet then, not the one the walk happens to pass) beyond the battery less
        the reserve on what it knows, turn to it now, `heading` dropped for this walk, unless the rest of the way to
        `heading` is over cells seen free and fits. Whether it turned."""
        ex = self.ex
        fallback = self._walk_fallback
        if fallback is None or fallback in self._walk_dropped:
            return False
        pos = ex.body.position
        alt = ex.distances.astar(ex.known.obstacles(), pos, ex.distances.xy(fallback))
        spare = ex.body.battery - ex.first_walk_reserve
        # A move costs at most √2 and takes the robot at most √2 further from the other station; the way there is
        # optimistic too, so it keeps the margin the fallback of the station a victim needs keeps.
        if alt.length > spare + 1e-9 or spare - 2.0 * math.sqrt(2.0) >= FIRST_WALK_FALLBACK * alt.length:
            return False
        if ex.distances.astar(ex.known.obstacles(), pos, ex.distances.xy(heading)).length <= FIRST_WALK_SLACK:
            return False  # all but there: a station a few cells off is the better bet (a maze seed: 2.2 cells off)
        known_way = ex.distances.astar(ex.known.not_known_free(), pos, ex.distances.xy(heading)).length
        if known_way + ex.first_walk_reserve <= ex.body.battery + 1e-9:
            return False  # the rest of the way is seen free and fits: no surprise left to fear
        self._walk_dropped.add(heading)
        self._switch_station(task, heading, fallback)
        self._begin_walk_budget(fallback, alt.length)
        return True

    def _switch_station(self, task: int, heading: int, station: int) -> None:
        self.ex.first_station_changes += 1
        if self.ex.leg is not None:
            self.ex.legs.append(self.ex.leg)
            self.ex.leg = None
        self.ex.via = None
        self.ex.stop = None if station == task else station

    def _last_ditch(self, task: int, heading: int, station: int, distance: float) -> bool:
        """About to strand: on to the nearest station `station` (optimistic `distance`) under `LAST_DITCH_RESERVE`
        where that fits, once (until the next charge). Whether it goes on."""
        if self.ex.last_ditch or distance + LAST_DITCH_RESERVE > self.ex.body.battery + 1e-9:
            return False
        self.ex.last_ditch = True
        self.ex.last_ditches += 1
        if self.ex.expedition:
            self.ex.expedition_rules.committed = True  # no way back: the first walk's rule, to the nearest station
        if station != heading:
            self._switch_station(task, heading, station)
        self._begin_walk_budget(station, distance)
        return True

    def _strand(self, task: int, nearest: float) -> list[RobotEvent]:
        if self.ex.leg is not None:
            self.ex.legs.append(self.ex.leg)
            self.ex.leg = None
        self.ex.stranded = True
        self.ex.state = "stuck"
        when = "on an expedition" if self.ex.expedition else "before a first charge"
        why = (f"stranded {when}: no station within battery {self.ex.body.battery:.1f} on the sensed "
               f"map (nearest {nearest:.1f} away)" if math.isfinite(nearest)
               else f"stranded {when}: no station has a path on the sensed map")
        return [self.ex.event("stuck", task, reason=why, need=nearest + RESERVE)]

    def retarget(self, task: int) -> list[RobotEvent]:
        """On the way to its first station, the station it heads for no longer fits the battery on the sensed map
        (or has no path there). Change its mind while it still can: the nearest station that does fit (walked by
        A*, the optimistic shortest path); with none, stop here with the energy left (`stranded`), never run dry.
        No learned obstacle ever shortens an optimistic distance, so a station out of reach stays out of reach."""
        pos = self.ex.body.position
        rows = self.ex.distances.station_rows()
        opt = self.ex.distances.field(self.ex.known.obstacles(), [pos])[rows]
        heading = self.ex.leg_target(task)
        reserve = self.ex.first_walk_reserve
        if heading >= self.ex.n_victims and opt[heading - self.ex.n_victims] + reserve <= self.ex.body.battery + 1e-9:
            # The station still fits: only the learned policy's move did not. A* walks the rest of this leg.
            self.ex.leg_budget = 0
            return []
        fits = np.flatnonzero(opt + reserve <= self.ex.body.battery + 1e-9)
        if len(fits) == 0:
            nearest = int(np.argmin(opt))
            if math.isfinite(float(opt[nearest])) and self._last_ditch(task, heading, self.ex.n_victims + nearest,
                                                                       float(opt[nearest])):
                return []
            return self._strand(task, float(opt.min()))
        self._switch_station(task, heading, self.ex.n_victims + int(fits[np.argmin(opt[fits])]))
        return []
