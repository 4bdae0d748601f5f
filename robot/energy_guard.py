"""The hard rule (why no robot ever runs dry) and the way home.

After its first charge a robot always keeps enough energy to walk home over cells it has *seen* free. Before every
move and every rescue the executor asks `EnergyGuard`; when the unknown turns out blocked and the rule bites, the
guard starts a safe return (a failed attempt, tried again from a station) and walks it, over cells seen free."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from common.energy import HOP_SLACK, RESCUE_BUDGET, RESERVE, full_battery_need, reachable_from_full
from common.pathfinding import action_between
from common.world import MOVE_COSTS, MOVES
from robot.body import OutOfEnergy
from robot.records import Leg, RobotEvent

if TYPE_CHECKING:
    from robot.executor import TaskExecutor

#: Failed attempts at one station for one task before the robot gives that station up for the task.
MAX_STATION_ATTEMPTS = 2
#: Before it has seen a station a robot knows no way home; only then does it budget on an estimate, this factor.
BLIND_HOME_FACTOR = 2.0


class EnergyGuard:
    """The hard rule's checks (a move, a rescue), the safe return, and the walks over cells seen free."""

    def __init__(self, ex: TaskExecutor) -> None:
        self.ex = ex
        self._walk_reason = "safe return"  # what the charge at the end of a walk over seen cells is reported as

    def move_is_safe(self, action: int, goal_id: int) -> bool:
        """After this move, is there still energy to walk home over cells seen free (plus the reserve)? Before the
        first charge (no way home is known yet): is the station it heads for still within the battery, on the
        sensed map's optimistic distance (a lower bound: what it learns on the way can only make it longer)?"""
        pos = self.ex.body.position
        dx, dy = MOVES[action]
        nxt = (pos[0] + dx, pos[1] + dy)
        after = self.ex.body.battery - float(MOVE_COSTS[action])
        if self.ex.expedition and goal_id >= self.ex.n_victims:
            return self.ex.expedition_rules.move_is_safe(pos, nxt, after, goal_id)
        here = self.ex.distances.safe_distance(pos, fresh=False)
        if not math.isfinite(here):
            here = self.ex.distances.safe_distance(pos, fresh=True)
        if not math.isfinite(here):
            if goal_id >= self.ex.n_victims:
                return after >= float(self.ex.distances.target_field(goal_id)[nxt[1], nxt[0]]) + \
                    self.ex.first_walk_reserve - 1e-9
            return after >= BLIND_HOME_FACTOR * self.ex.distances.opt_home(nxt) + RESERVE
        # Both bounds only overestimate the way home from `nxt`: a stale field, and the way back through `pos`.
        bound = min(self.ex.distances.safe_distance(nxt, fresh=False), here + float(MOVE_COSTS[action]))
        if after >= bound + RESERVE:
            return True
        bound = min(self.ex.distances.safe_distance(nxt, fresh=True),
                    self.ex.distances.safe_distance(pos, fresh=False) + float(MOVE_COSTS[action]))
        return after >= bound + RESERVE

    def rescue_is_safe(self, victim: int) -> bool:
        pos = self.ex.body.position
        home = self.ex.distances.safe_distance(pos, fresh=True)
        if not math.isfinite(home):
            home = BLIND_HOME_FACTOR * self.ex.distances.opt_home(pos)
        return self.ex.body.battery - RESCUE_BUDGET >= home + RESERVE - 1e-9

    def start_return(self, task: int) -> list[RobotEvent]:
        """A failed attempt: walk home over cells seen free; the next attempt starts from the victim's station."""
        self.ex.safe_returns += 1
        self.ex.task_failures += 1
        heading = self.ex.leg_target(task)
        if self.ex.leg is not None:
            self.ex.legs.append(self.ex.leg)
            self.ex.leg = None
        self.ex.stop = self.ex.via = None  # the next attempt is decided afresh at the station it comes home to
        if heading < self.ex.n_victims:
            self.ex.starts.drop_if_repeat(heading)
        if heading >= self.ex.n_victims and heading == self.ex.starts.optional_via:
            # A hop for room that the tether did not allow: not a failure at that station, nor a charging trip of
            # the ordinary rule's; not tried again for this task.
            self.ex.starts.optional_via = None
            self.ex.starts.optional_failed.add(heading)
            return self.walk_home([])
        if heading >= self.ex.n_victims:
            self.ex.task_station_failures[heading] = self.ex.task_station_failures.get(heading, 0) + 1
            if self._retry_would_repeat(heading, leg_was_astar=self.ex.task_failures > 1):
                # A station out of the tether's reach, and another attempt would not do better: another way, or
                # refuse. (An attempt that found obstacles is retried on the richer map: there are finitely many,
                # and `MAX_STATION_ATTEMPTS` and `max_charges_per_task` bound the retries on top.)
                self.ex.task_bad_stations.add(heading)
                if heading == task:
                    refusal = self.ex.refuse(task, "no_path", "station beyond the tether from here")
                    return refusal + self.walk_home(refusal)
        if self.ex.count_charge(task):
            refusal = self.ex.refuse(task, "charge_bound", f"{self.ex.task_charges - 1} charging trips spent",
                                   need=full_battery_need(self.ex.distances.opt_home(self.ex.distances.xy(task))),
                                   home=self.ex.distances.safe_distance(self.ex.body.position, fresh=True))
        else:
            refusal = []
        return refusal + self.walk_home(refusal, toward=task if not refusal and task < self.ex.n_victims else None)

    def _retry_would_repeat(self, station: int, leg_was_astar: bool) -> bool:
        """Whether a failed attempt at a station is not worth another: it walked the optimistic shortest path (A*)
        and found no obstacle on the way (it would fail the same way), or it failed `MAX_STATION_ATTEMPTS` times
        (each walk out and back costs up to a battery; the victim goes back to the AP with the refusal)."""
        return (self.ex.task_station_failures.get(station, 0) >= MAX_STATION_ATTEMPTS
                or (leg_was_astar and self.ex.known.version == self.ex.leg_map_version))

    def knows_way_home(self) -> bool:
        """Whether a way home over cells seen free is known (from its first charge on, always)."""
        return math.isfinite(self.ex.distances.safe_distance(self.ex.body.position, fresh=True))

    def walk_home(self, refusal: list[RobotEvent], toward: int | None = None) -> list[RobotEvent]:
        """Start walking home over cells seen free: the shortest way or, after a failed attempt at victim `toward`,
        the way to the station that the battery covers (with the reserve) with the shortest way home plus the
        optimistic way on from there to the victim, among those the victim fits a full battery from: the next attempt
        sets out from where it charges (mission seed 201: a robot walked home to the nearest station, 30 cells from
        the victim, failed from there at the victim by 0.4, and rescued it from the station 23 away)."""
        blocked = self.ex.known.not_known_free()
        best = None
        best_cost = math.inf
        to_victim = self.ex.distances.target_field(toward) if toward is not None else None
        for s in self.ex.distances.station_ids():
            r = self.ex.distances.astar(blocked, self.ex.body.position, self.ex.distances.xy(s))
            if not r.found:
                continue
            cost = r.length
            if to_victim is not None:  # the battery first, then the victim fitting from there, then the sum
                x, y = self.ex.distances.xy(s)
                on = float(to_victim[y, x])
                cost += on if reachable_from_full(on) else 1e6
                if r.length + RESERVE > self.ex.body.battery + 1e-9:
                    cost += 2e6
            if best is None or cost < best_cost:
                best, best_cost = r, cost
        if best is None:
            # No way home over seen cells (only before the first station): head for the nearest one by estimate.
            if self.ex.queue and not refusal:
                self.ex.stop = self.ex.distances.nearest_station_by_estimate()
            return []
        self.ex.return_path = best.path[1:]
        if not self.ex.return_path:  # standing on a station already
            return [self.ex.charge(self.ex.distances.at_station() or 0, 0.0, reason="safe return")]
        return self.follow_return_path()

    def follow_return_path(self) -> list[RobotEvent]:
        nxt = self.ex.return_path.pop(0)
        try:
            self.ex.body.move(action_between(self.ex.body.position, nxt))
        except OutOfEnergy as e:
            self.ex.out_of_energy = True
            self.ex.state = "out_of_energy"
            return [self.ex.event("stuck", -1, reason=str(e))]
        self.ex.state = "moving"
        self.ex.task_steps += 1
        self.ex.sense()
        if self.ex.return_path:
            return []
        station = self.ex.distances.at_station()
        assert station is not None
        if station == self.ex.stop:
            self.ex.stop = None
        elif station == self.ex.via:
            self.ex.via = None
        elif self.ex.queue and self.ex.queue[0] == station:
            self.ex.pop_task()
        reason, self._walk_reason = self._walk_reason, "safe return"
        return [self.ex.charge(station, 0.0, reason=reason)]

    def walk_known_way(self, station: int) -> bool:
        """For a station the tether over unknown cells does not fit: walk there over cells seen free, if the
        battery covers that way (the plan's 'back the way it came'). True when such a walk was started."""
        pos = self.ex.body.position
        back = self.ex.distances.safe_distance(pos, fresh=True)
        opt = float(self.ex.distances.target_field(station)[pos[1], pos[0]])
        if not math.isfinite(back) or back + 2.0 * HOP_SLACK * opt + RESERVE <= self.ex.body.battery:
            return False  # no known way yet, or the optimistic way fits: the pathfinder walks it
        known = self.ex.distances.astar(self.ex.known.not_known_free(), pos, self.ex.distances.xy(station))
        if not known.found or known.length + RESERVE > self.ex.body.battery + 1e-9:
            return False
        self.ex.return_path = known.path[1:]
        self._walk_reason = "known way"
        # A leg like any other (over seen cells and paid for before it starts, it is walked to the end).
        self.ex.legs.append(Leg(station, pos, self.ex.distances.xy(station), len(self.ex.return_path), known.length,
                                True, station != (self.ex.queue[0] if self.ex.queue else -1)))
        return True
