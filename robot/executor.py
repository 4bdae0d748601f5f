"""Executes a robot's task sequence: pathfinding leg by leg, exact energy accounting, charging.

Pure logic over a `RobotBody` and a `Pathfinder`; no Zenoh. The robot knows no map: it builds
its own *known map* from the sensor (unknown cells taken as free) and reports newly sensed
obstacles so the AP can build a knowledge map.

Two layers of energy rule:

1. **The shared plan rule** (`common.energy`, the same functions the AP plans with): before a
   victim the robot checks that the way there, the worst-case rescue and the way on to a station
   fit in its battery; if not it first charges at the station `charge_stop` names. A victim that
   no full battery can do even from its nearest station (on the known map, a lower bound of the
   true distances) is refused with that proof.
2. **The hard rule** (why no robot ever runs dry): after its first charge a robot always keeps
   enough energy to walk home over cells it has *seen* free. Before every move and every rescue it
   checks that rule; when the unknown turns out blocked and the rule bites, it walks home (a safe
   return) and tries again.

`TaskExecutor` keeps the assignment and the stepping (legs, moves, the plan rule, charges, refusals) and the state
they share; its parts read and write that state through it: `KnownDistances` (robot/known_distances.py: distances on
the known map and their caches), `EnergyGuard` (robot/energy_guard.py: the hard rule and the way home), `FirstWalk`
(robot/first_walk.py: the walk to a first station), `Expeditions` (robot/expedition.py: one-way hops beyond the
tether) and `AttemptStarts` (robot/attempt_starts.py: room at the start, no repeat).

The move rule (`corner_cutting`, the world's: `world.corner_cutting` in the mission config) is the
same in every search here (A* and distance fields on the known map) and in the check of each move
the pathfinder proposes: without corner cutting a diagonal needs both orthogonal cells it passes
seen free. They are always sensed: they neighbour the cell the robot stands on.

Guaranteed progress. After a failed attempt (a safe return, or a rescue the hard rule forbade) the
next attempt starts, full, from the victim's nearest station by the current estimate. Without a
surprise (an obstacle found on the planned path) such an attempt succeeds: out and back over the
same cells costs at most the full-battery need, which the victim passed. Every failed attempt
therefore found an obstacle, and there are finitely many, so attempts end; `max_charges_per_task`
and `max_steps_per_target` bound them anyway, and a bound that bites is reported with its numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.config import RobotConfig
from common.energy import (
    HOP_SLACK,
    RESERVE,
    charge_stop,
    fits_from_full,
    full_battery_need,
    reachable_from_full,
    station_hops,
    victim_leg_need,
)
from common.errors import ConfigError
from common.pathfinding import action_between
from common.state import RobotState
from common.world import FULL_ENERGY, MOVES, move_allowed
from policy.pathfinding import Pathfinder
from robot.attempt_starts import AttemptStarts
from robot.body import OutOfEnergy, RobotBody
from robot.energy_guard import EnergyGuard
from robot.expedition import Expeditions
from robot.first_walk import LAST_DITCH_RESERVE, FirstWalk
from robot.known_distances import KnownDistances
from robot.records import Leg, RobotEvent, finite

__all__ = ["KnownMap", "Leg", "RobotEvent", "TaskExecutor"]

#: Refusal reason codes (on the wire in EventMessage.reason).
REFUSAL_REASONS = ("none", "beyond_reach", "charge_bound", "step_bound", "no_path")
#: A leg the learned pathfinder has not finished in this many times its estimate (plus a slack) is
#: finished by A* on the known map: a bound on moves per leg.
LEG_STEP_FACTOR = 2.0
LEG_STEP_SLACK = 20
#: A planned charging stop is swapped for the robot's own choice when that is a shorter detour by this much
#: (`TaskExecutor._choose_planned_stop`).
STOP_SWITCH_MARGIN = 2.0
#: On a walk to a first station the learned policy chooses the moves only while the battery covers this many times the
#: optimistic way there (below, A* walks it).
FIRST_WALK_POLICY_FACTOR = 2.0
#: Where A* walks a one-way walk to a station (a first walk, an expedition), a move into a cell nobody has seen free
#: costs this many times its length in the choice of the way (1.0: the plain optimistic shortest path). The energy
#: checks stay on the optimistic distance either way (`EnergyGuard.move_is_safe`, `FirstWalk.steer`).
ONE_WAY_UNKNOWN_COST = 1.0


def first_pending(positions: list[int], plan_length: int) -> int:
    """The first entry of the AP's plan not done yet, from where the queue's entries stand in it (-1: the robot's own
    entry); the plan's length when every one is done."""
    return min((p for p in positions if p >= 0), default=plan_length)


@dataclass
class KnownMap:
    """What the robot has sensed: -1 unknown, 0 free, 1 obstacle."""

    width: int
    height: int
    cells: np.ndarray = field(init=False)
    version: int = field(default=0, init=False)  # bumps when an obstacle is learnt (optimistic fields go stale)
    new_free: list[tuple[int, int]] = field(default_factory=list, init=False)  # sensed free, not yet reported

    def __post_init__(self) -> None:
        self.cells = np.full((self.height, self.width), -1, dtype=np.int8)

    def observe(self, pos: tuple[int, int], bits: np.ndarray) -> list[tuple[int, int]]:
        """Record a sensor reading; returns obstacle cells not known before (free ones go to `new_free`)."""
        x, y = pos
        if self.cells[y, x] != 0:
            self.new_free.append((x, y))
        self.cells[y, x] = 0
        new = []
        for k, (dx, dy) in enumerate(MOVES):
            nx, ny = x + dx, y + dy
            if 0 <= nx < self.width and 0 <= ny < self.height:
                if bits[k] and self.cells[ny, nx] != 1:
                    new.append((nx, ny))
                elif not bits[k] and self.cells[ny, nx] == -1:
                    self.new_free.append((nx, ny))
                self.cells[ny, nx] = int(bits[k])
        if new:
            self.version += 1
        return new

    def merge(self, obstacles: np.ndarray, free: np.ndarray) -> bool:
        """Cells another robot sensed (the map does not change: what it saw holds). True if anything was new."""
        changed = False
        for x, y in np.asarray(obstacles, dtype=np.int64).reshape(-1, 2):
            if 0 <= x < self.width and 0 <= y < self.height and self.cells[y, x] == -1:
                self.cells[y, x] = 1
                self.version += 1
                changed = True
        for x, y in np.asarray(free, dtype=np.int64).reshape(-1, 2):
            if 0 <= x < self.width and 0 <= y < self.height and self.cells[y, x] == -1:
                self.cells[y, x] = 0
                changed = True
        return changed

    def obstacles(self) -> np.ndarray:
        return (self.cells == 1).astype(np.uint8)

    def not_known_free(self) -> np.ndarray:
        return (self.cells != 0).astype(np.uint8)

    def allows(self, pos: tuple[int, int], action: int, corner_cutting: bool) -> bool:
        """Whether the move rule allows the move on what the robot has seen: its destination (and, for a diagonal
        without corner cutting, both cells it passes) seen free."""
        # The one predicate, on the 3×3 window around the robot (no copy of the whole map per question; a window
        # clipped at the map's edge leaves a move off the map off the window too).
        x, y = int(pos[0]), int(pos[1])
        x0, y0 = max(0, x - 1), max(0, y - 1)
        return move_allowed(self.cells[y0:y + 2, x0:x + 2] != 0, x - x0, y - y0, action, corner_cutting)

    def blocks(self, path: list[tuple[int, int]], corner_cutting: bool) -> bool:
        """A known obstacle on the path: on one of its cells or, without corner cutting, beside one of its
        diagonals (a side sensed blocked since it was planned)."""
        cells = self.cells
        if any(cells[y, x] == 1 for x, y in path):
            return True
        return not corner_cutting and any(
            a[0] != b[0] and a[1] != b[1] and (cells[a[1], b[0]] == 1 or cells[b[1], a[0]] == 1)
            for a, b in zip(path, path[1:], strict=False))


class TaskExecutor:
    """Walks a robot through its target sequence, one `step()` per move or action."""

    def __init__(self, body: RobotBody, pathfinder: Pathfinder, targets_xy: np.ndarray, n_victims: int,
                 cfg: RobotConfig, *, corner_cutting: bool = False) -> None:
        self.body = body
        self.corner_cutting = bool(corner_cutting)  # the move rule of every search and move check here
        for part, rule in (("body's world", body.corner_cutting),
                           ("pathfinder", getattr(pathfinder, "corner_cutting", self.corner_cutting))):
            if bool(rule) != self.corner_cutting:
                raise ConfigError(f"the robot's {part} has corner_cutting={bool(rule)}, its executor "
                                  f"corner_cutting={self.corner_cutting}: one move rule for the whole robot")
        self.pathfinder = pathfinder
        self.targets_xy = np.asarray(targets_xy, dtype=np.int64)
        self.n_victims = n_victims
        self.cfg = cfg
        self.known = KnownMap(body.width, body.height)
        self.queue: list[int] = []
        #: Where each queue entry stands in the plan the AP sent (its `targets`), -1 for an entry the robot put in
        #: itself: the robot may do its plan out of order (an expedition put off, a station walked on to), and the AP
        #: reads what is still ahead from `task_index`.
        self.queue_positions: list[int] = []
        self._plan_length = 0
        self.allocation_version = -1
        self.task_index = 0  # every plan entry before this one is done (status.task_index: the AP's `ahead`)
        self._heads = 0  # a new head of the queue each time (the planned stop is chosen once per head)
        self.state = "idle"
        self.rescued: list[int] = []
        self.charges = 0
        self.legs: list[Leg] = []
        self.leg: Leg | None = None
        self.new_obstacles: list[tuple[int, int]] = []
        self.out_of_energy = False
        #: Before its first charge, no station was left within its battery on the sensed map: it stopped where it
        #: stands, with energy left, rather than walk on and run dry (distances only grow as it learns obstacles).
        self.stranded = False
        self.last_ditch = False  # on to the nearest station under LAST_DITCH_RESERVE (first_walk.py) until a charge
        self.last_ditches = 0
        self.first_station_changes = 0  # times the walk to a first station turned to another station
        self.tethered = False  # charged since this software started: from then on the hard rule holds
        #: On a one-way hop to a station beyond the tether (`Expeditions.set_out`): the first-walk rule until it charges
        #: again.
        self.expedition = False
        self.expeditions = 0
        self.expedition_turns = 0  # expeditions that turned back the way they came
        self.safe_returns = 0
        self.fallback_legs = 0  # legs finished by A* after the learned pathfinder spent its step bound
        self.refusals: list[dict] = []
        self.return_path: list[tuple[int, int]] = []
        # Per task (queue[0]); reset whenever the task changes.
        self.stop: int | None = None  # a charging stop the plan rule put before the task
        self.via: int | None = None  # the station the next attempt starts from, after a failed one
        self.task_charges = 0
        self.task_failures = 0  # failed attempts (safe returns) at this task
        self.task_bad_stations: set[int] = set()  # stations the tether did not reach for this task
        self.task_station_failures: dict[int, int] = {}  # failed attempts at each station, for this task
        self.task_steps = 0
        self.leg_budget = 0
        self.leg_map_version = -1  # the known map's version when the leg began (did the attempt learn anything?)
        self._fallback_path: list[tuple[int, int]] = []
        self._pathfinder_chose = False
        self._sequence_reported = True
        self._planned_stop_check = -1  # the task index whose planned stop `_choose_planned_stop` looked at
        self.planned_stops_changed = 0
        # The parts (each reads and writes this executor's state; see docs/architecture.md, "The robot").
        self.distances = KnownDistances(self)
        self.guard = EnergyGuard(self)
        self.first_walk = FirstWalk(self)
        self.expedition_rules = Expeditions(self)
        self.starts = AttemptStarts(self)
        self.new_obstacles.extend(self.known.observe(body.position, body.sense()))

    # ----------------------------------------------------------------- assignment

    def assign(self, targets: list[int], allocation_version: int) -> bool:
        """Take a new task sequence (ignored if not newer than the current one)."""
        if allocation_version <= self.allocation_version:
            return False
        self.allocation_version = allocation_version
        # A plan made before the AP heard of a rescue may list that victim again: never rescue it twice.
        done = set(self.rescued)
        kept = [(i, t) for i, t in enumerate(targets) if 0 <= t < len(self.targets_xy) and t not in done]
        new_queue = [t for _, t in kept]
        keep_leg = bool(self.queue) and bool(new_queue) and new_queue[0] == self.queue[0]
        old_queue, self.queue = self.queue, new_queue
        self.queue_positions = [i for i, _ in kept]
        self._plan_length = len(targets)
        self._planned_stop_check = -1
        if not keep_leg:  # the same first task: keep walking (and keep what this attempt learnt)
            returning = self.return_path
            # Out on an expedition: past its point of no return it walks on to its station first, else it ends here.
            on_to = self.expedition_rules.replanned(old_queue[0]) if self.expedition and old_queue else None
            if on_to is not None and self.queue[:1] != [on_to]:
                self.queue.insert(0, on_to)
                self.queue_positions.insert(0, -1)
            self.reset_task()
            self.return_path = returning  # a safe return in progress is finished whatever the plan says
        self.task_index = first_pending(self.queue_positions, self._plan_length)
        self._sequence_reported = False
        if self.state in ("idle", "done"):
            self.state = "moving"
        return True

    def restore(self, state: RobotState) -> None:
        """Take back what a previous incarnation of this robot's software had done (rescues, legs)."""
        self.rescued = list(state.rescued)
        self.charges = state.charges
        self.legs = [Leg(**g.model_dump()) for g in state.legs]

    @property
    def busy(self) -> bool:
        return not self.out_of_energy and (bool(self.queue) or not self._sequence_reported)

    # ----------------------------------------------------------------- stepping

    def step(self) -> list[RobotEvent]:
        if self.out_of_energy or self.stranded:
            return []
        if not self.queue:
            self.state = "done"
            if not self._sequence_reported:
                self._sequence_reported = True
                return [self.event("sequence_done", -1)]
            return []
        if self.return_path:
            return self.guard.follow_return_path()
        task = self.queue[0]
        if self.leg is None and self._planned_stop_not_needed():
            self.pop_task()  # the rescues cost less than budgeted, or the way home is shorter than the AP knew
            return []
        if self.leg is None and self._planned_stop_check != self._heads:
            self._planned_stop_check = self._heads
            self._choose_planned_stop()
            task = self.queue[0]
        goal_id = self.leg_target(task)
        if self.leg is None or self.leg.target_id != goal_id:
            events = self._begin(task)
            if events is not None:
                return events
            goal_id = self.leg_target(task)
        # Arrived, it charges whatever the walk cost: steering first let a walk budget spent on the arriving move drop
        # the station it stood on (maze-128-128-2 crop seed 9: a robot turned from its station for one 203 cells off by
        # path, and stranded).
        arrived = self.body.position == self.distances.xy(goal_id)
        if goal_id >= self.n_victims and not arrived and not self.guard.knows_way_home():
            events = self.first_walk.steer(task, goal_id)
            if events is not None:
                return events
            goal_id = self.leg_target(task)
            if self.leg is None or self.leg.target_id != goal_id:
                self._start_leg(goal_id)
        goal = self.distances.xy(goal_id)
        if self.body.position == goal:
            return self._at_goal(goal_id, task)
        if self.task_steps >= self.cfg.max_steps_per_target:
            return self.refuse(task, "step_bound", f"{self.task_steps} moves spent on this target")
        if self.expedition and self.expedition_rules.waits_for_the_fleet():
            return []  # at its point of no return while another robot is committed to that station: its outcome first
        action = self._next_action(goal)
        if action is None:
            if self.expedition:
                return self.expedition_rules.end(task)
            if not self.guard.knows_way_home():
                return self.first_walk.retarget(task)
            return self.refuse(task, "no_path", "no path on the sensed map")
        if not self.guard.move_is_safe(action, goal_id):
            if self.expedition:
                return self.expedition_rules.end(task)
            if not self.guard.knows_way_home():
                return self.first_walk.retarget(task)
            return self.guard.start_return(task)
        return self._move(action, goal)

    def _choose_planned_stop(self) -> None:
        """A station in the plan before a victim: charge at the station the robot's own plan rule (`charge_stop`, on
        what it knows, the fleet's cells included) picks instead when the planned one is out of the tether's reach
        from here, or the victim does not fit a full battery from it while it fits from the other, or the other is
        the shorter detour by `STOP_SWITCH_MARGIN`. The AP plans on an upper bound of the robot's way home and on the
        knowledge it had then (mission seed 201: a robot sent from a victim back to a station 33 cells away, from
        which the next victim needed a hop to a station 30 cells on, while that station was as near; another sent
        to a station the tether turned it back from after 5.8 cells)."""
        if len(self.queue) < 2 or self.queue[0] < self.n_victims or self.queue[1] >= self.n_victims:
            return
        if self.stop is not None or self.via is not None or self.task_failures or self.expedition:
            return
        if not self.guard.knows_way_home() or self.distances.at_station() is not None:
            return
        pos = self.body.position
        rows = self.distances.station_rows()
        back = self.distances.safe_distance(pos, fresh=True)
        opt_to = self.distances.field(self.known.obstacles(), [pos])[rows]
        known_to = self.distances.field(self.known.not_known_free(), [pos])[rows]
        st_to_v = self.distances.target_field(self.queue[1])[rows]
        pick = charge_stop(self.body.battery, back, opt_to, known_to, st_to_v)
        planned = self.queue[0] - self.n_victims
        if pick is None or pick == planned:
            return
        battery = self.body.battery + 1e-9
        reach = known_to[planned] + RESERVE <= battery or back + 2.0 * HOP_SLACK * opt_to[planned] + RESERVE <= battery
        fits = fits_from_full(st_to_v)
        detour = opt_to + st_to_v
        if not reach or (fits[pick] and not fits[planned]) or detour[pick] < detour[planned] - STOP_SWITCH_MARGIN:
            self.queue[0] = self.n_victims + pick
            self.planned_stops_changed += 1

    def _planned_stop_not_needed(self) -> bool:
        """A station in the plan before a victim that the robot can set out for from here without it."""
        if len(self.queue) < 2 or self.queue[0] < self.n_victims or self.queue[1] >= self.n_victims:
            return False
        if self.stop is not None or self.via is not None or self.task_failures:
            return False
        victim = self.queue[1]
        pos = self.body.position
        to_v = float(self.distances.target_field(victim)[pos[1], pos[0]])
        return self.body.battery >= victim_leg_need(to_v, self.distances.safe_distance(pos, fresh=True)) + 1e-9

    def leg_target(self, task: int) -> int:
        if self.stop is not None:
            return self.stop
        if self.via is not None:
            return self.via
        return task

    def _begin(self, task: int) -> list[RobotEvent] | None:
        """Decide the next leg for `task`: a charging stop, the station to start from, or the task itself.

        Returns events when the decision itself is an action (a refusal, a charge where it stands), else
        None with `self.leg` set."""
        pos = self.body.position
        if self.stop is None and self.via is None and task < self.n_victims:
            field_v = self.distances.target_field(task)
            st_to_v = field_v[self.distances.station_rows()]
            home = float(st_to_v.min()) if len(st_to_v) else math.inf
            if not reachable_from_full(home):
                return self.refuse(task, "beyond_reach", "no full battery can do it even from its nearest station",
                                    need=full_battery_need(home) if math.isfinite(home) else math.inf, home=home)
            back = self.distances.safe_distance(pos, fresh=True)
            need = victim_leg_need(float(field_v[pos[1], pos[0]]), back)
            if self.task_failures:
                self.starts.retry_from(st_to_v)
            elif self.body.battery >= need - 1e-9:
                self.starts.start_with_room(st_to_v)
            if self.stop is None and self.via is None and self.body.battery < need - 1e-9:
                here = self.distances.at_station()
                if here is not None and self.body.battery >= FULL_ENERGY - 1e-9:
                    # Not from this station: hop, station by station, to one the victim fits from.
                    hops = station_hops(self.distances.station_matrix(), self.distances.without_bad(st_to_v),
                                        here - self.n_victims, known_dist=self.distances.known_station_matrix())
                    if hops is None:
                        if self.expedition_rules.defer(task, here):
                            return []  # the victims queued after it that it can do from here go first
                        if not self.expedition_rules.set_out(task, here, st_to_v):
                            return self.refuse(task, "no_path", "no chain of station hops reaches it", need=need,
                                                home=home)
                    if hops:  # [] would mean it fits from here after all: go
                        self.via = self.n_victims + hops[0]
                else:
                    rows = self.distances.station_rows()
                    opt_to = self.distances.field(self.known.obstacles(), [pos])[rows]
                    known_to = self.distances.field(self.known.not_known_free(), [pos])[rows]
                    s = charge_stop(self.body.battery, back, self.distances.without_bad(opt_to), known_to, st_to_v)
                    if s is None:
                        return self.refuse(task, "no_path", "no station reachable on the sensed map", need=need,
                                            home=home)
                    self.stop = self.n_victims + s
                if self.count_charge(task):
                    return self.refuse(task, "charge_bound", f"{self.task_charges - 1} charging trips spent",
                                        need=need, home=home)
        if task >= self.n_victims and self.stop is None and self.via is None and self.tethered:
            self.expedition_rules.relocate(task)  # a station the AP planned beyond the tether: a relocation
        goal_id = self.leg_target(task)
        if self.body.position == self.distances.xy(goal_id):
            return self._at_goal(goal_id, task)
        if goal_id >= self.n_victims and not self.expedition and self.guard.walk_known_way(goal_id):
            return self.guard.follow_return_path()
        self._start_leg(goal_id)
        return None

    def _start_leg(self, target: int) -> None:
        pos = self.body.position
        self.leg = Leg(target, pos, self.distances.xy(target), detour=target != (self.queue[0] if self.queue else -1))
        estimate = float(self.distances.target_field(target)[pos[1], pos[0]])
        # A retry after a failed attempt walks the optimistic shortest path (A*): the progress argument needs it.
        self.leg_budget = 0 if self.task_failures else \
            int(LEG_STEP_FACTOR * (estimate if math.isfinite(estimate) else 0.0)) + LEG_STEP_SLACK
        self.leg_map_version = self.known.version
        if target < self.n_victims:
            full = self.body.battery >= FULL_ENERGY - 1e-9
            self.starts.attempt = (self.distances.at_station() if full else None, estimate, self.leg_budget == 0)
        self._fallback_path = []
        self.pathfinder.set_goal(pos, self.distances.xy(target), self.body.battery)

    def _next_action(self, goal: tuple[int, int]) -> int | None:
        assert self.leg is not None
        pos = self.body.position
        self._pathfinder_chose = False
        if self.leg.steps < self.leg_budget and self._slack_for_policy():
            action = self.pathfinder.next_action(pos, self.body.sense(), self.body.battery)
            if action is not None and self.known.allows(pos, action, self.corner_cutting):
                # Only on a shortest way on the known map (the fleet's cells first): else that way's first move.
                move = self.distances.steered_move(pos, self.leg.target_id, action)
                self._pathfinder_chose = move == action
                return move
        # The learned policy spent its bound (or gave up): A* on the known map finishes the leg.
        if ONE_WAY_UNKNOWN_COST > 1.0 and self.leg.target_id >= self.n_victims \
                and (self.expedition or not self.guard.knows_way_home()):
            move = self.distances.cheapest_move(pos, self.leg.target_id, ONE_WAY_UNKNOWN_COST)
            if move is not None:
                return move
        if (not self._fallback_path or self._fallback_path[0] != pos
                or self.known.blocks(self._fallback_path, self.corner_cutting)):
            if not self._fallback_path:
                self.fallback_legs += 1
            result = self.distances.astar(self.known.obstacles(), pos, goal)
            if not result.found:
                return None
            self._fallback_path = result.path
        nxt = self._fallback_path[1]
        self._fallback_path = self._fallback_path[1:]
        return action_between(pos, nxt)

    def _slack_for_policy(self) -> bool:
        """Whether the learned policy may still choose the next move of a victim leg: while the tether to the
        victim keeps room for one more move that leads nowhere (a move costs at most √2 and can add √2 to the way
        there and back, and to the way home: 4·√2). Below that, A* walks the optimistic shortest path, on which
        the rescue is still allowed when the map holds no surprise."""
        assert self.leg is not None
        target = self.leg.target_id
        pos = self.body.position
        if target >= self.n_victims:
            if self.guard.knows_way_home():
                return True
            # The walk to a first station, with no way home to fall back on: the policy may choose while the
            # battery covers twice the optimistic way there (room for what the map hides); below, A* walks it.
            to_s = float(self.distances.target_field(target)[pos[1], pos[0]])
            return self.body.battery - RESERVE >= FIRST_WALK_POLICY_FACTOR * to_s + 2.0 * math.sqrt(2.0)
        back = self.distances.safe_distance(pos, fresh=False)
        to_v = float(self.distances.target_field(target)[pos[1], pos[0]])
        return self.body.battery - victim_leg_need(to_v, back) >= 4.0 * math.sqrt(2.0)

    def _move(self, action: int, goal: tuple[int, int]) -> list[RobotEvent]:
        assert self.leg is not None
        pos = self.body.position
        try:
            cost = self.body.move(action)
        except OutOfEnergy as e:
            self.out_of_energy = True
            self.state = "out_of_energy"
            return [self.event("stuck", self.queue[0], reason=str(e))]
        except ValueError:
            self._fallback_path = []  # cannot happen: only moves to cells sensed free are made
            return []
        self.state = "moving"
        self.leg.steps += 1
        self.leg.length += cost
        self.task_steps += 1
        bits = self.sense()
        if self._pathfinder_chose:
            self.pathfinder.record_step(pos, action, self.body.position, bits, self.body.battery,
                                        self.body.position == goal)
        return []

    def sense(self) -> np.ndarray:
        bits = self.body.sense()
        new = self.known.observe(self.body.position, bits)
        self.distances.safe_dirty = True
        if new:
            self.new_obstacles.extend(new)
        return bits

    def _at_goal(self, goal_id: int, task: int) -> list[RobotEvent]:
        if self.leg is not None:
            self.leg.reached = True
            self.legs.append(self.leg)
            length = self.leg.length
            self.leg = None
        else:
            length = 0.0
        if goal_id >= self.n_victims:  # a station: a stop, the start of a new attempt, or a task of its own
            if goal_id == self.stop:
                self.stop = None
            elif goal_id == self.via:
                self.via = None
            else:
                self.pop_task()
            return [self.charge(goal_id, length)]
        if not self.guard.rescue_is_safe(goal_id):
            # The hard rule forbids the rescue here: a failed attempt. Go home, come back from the victim's
            # nearest station (where the out-and-back fits the full-battery need).
            return self.guard.start_return(task)
        try:
            self.body.rescue(goal_id)
        except OutOfEnergy as e:
            self.out_of_energy = True
            self.state = "out_of_energy"
            return [self.event("stuck", goal_id, reason=str(e))]
        self.pop_task()
        self.rescued.append(goal_id)
        self.state = "rescuing"
        return [self.event("rescued", goal_id, path_length=length)]

    def pop_task(self, put_off: bool = False) -> None:
        """The task in hand is done with (or, `put_off`, goes to the end of the queue: still ahead in the AP's plan)."""
        task, position = self.queue.pop(0), self.queue_positions.pop(0)
        if put_off:
            self.queue.append(task)
            self.queue_positions.append(position)
        self._heads += 1
        self.reset_task()
        self.task_index = first_pending(self.queue_positions, self._plan_length)

    def reset_task(self) -> None:
        self.stop = self.via = None
        self.task_charges = self.task_failures = self.task_steps = 0
        self.task_bad_stations = set()
        self.task_station_failures = {}
        self.starts.reset()
        self.leg = None
        self.return_path = []

    def count_charge(self, task: int) -> bool:
        """Count a charging trip for this task; True when the bound is spent."""
        self.task_charges += 1
        return self.task_charges > self.cfg.max_charges_per_task

    def refuse(self, task: int, code: str, why: str, need: float = 0.0, home: float = 0.0) -> list[RobotEvent]:
        if self.leg is not None:
            self.legs.append(self.leg)
        self.pop_task()
        self.refusals.append({"target": task, "code": code, "why": why, "battery": round(self.body.battery, 3),
                              "position": list(self.body.position), "need": finite(need), "home": finite(home)})
        return [self.event("unreachable", task, reason=why, code=code, need=need, home=home)]

    def charge(self, station: int, length: float, reason: str = "") -> RobotEvent:
        self.body.charge()
        self.charges += 1
        self.tethered = True
        self.starts.optional_via = None
        self.expedition = False
        self.expedition_rules.committed = False
        self.last_ditch = False
        self.state = "charging"
        return self.event("charged", station, path_length=length, reason=reason)

    # ----------------------------------------------------------------- the hard rule

    # ----------------------------------------------------------------- distances on the known map

    # ----------------------------------------------------------------- helpers

    @property
    def first_walk_reserve(self) -> float:
        """The energy a walk with no way home (a first walk, an expedition past its point of no return) keeps above
        the optimistic way to its station: `RESERVE`, or `LAST_DITCH_RESERVE` on a last-ditch walk."""
        return LAST_DITCH_RESERVE if self.last_ditch else RESERVE

    def event(self, kind: str, target: int, path_length: float = 0.0, reason: str = "", code: str = "none",
               need: float = 0.0, home: float = 0.0) -> RobotEvent:
        return RobotEvent(kind, target, self.body.position, self.body.battery, self.body.steps, path_length, reason,
                          code, finite(need), finite(home))

    def take_new_obstacles(self) -> list[tuple[int, int]]:
        out, self.new_obstacles = self.new_obstacles, []
        return out

    def take_new_free(self) -> list[tuple[int, int]]:
        out, self.known.new_free = self.known.new_free, []
        return out

    def merge_knowledge(self, obstacles: np.ndarray, free: np.ndarray) -> None:
        """What other robots sensed: their free cells become ways home for this robot too (the fleet's map)."""
        if self.known.merge(obstacles, free):
            self.distances.safe_dirty = True

