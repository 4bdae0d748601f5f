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
    RESCUE_BUDGET,
    RESERVE,
    charge_stop,
    first_walk_keeps,
    fits_from_full,
    full_battery_need,
    hop_fits,
    reachable_from_full,
    station_hops,
    victim_leg_need,
)
from common.errors import ConfigError
from common.pathfinding import PathResult, action_between, astar, astar_nearest
from common.state import RobotState
from common.world import FULL_ENERGY, MOVE_COSTS, MOVES, distance_field, move_allowed
from policy.pathfinding import Pathfinder
from robot.body import OutOfEnergy, RobotBody

#: Failed attempts at one station for one task before the robot gives that station up for the task.
MAX_STATION_ATTEMPTS = 2
#: Refusal reason codes (on the wire in EventMessage.reason).
REFUSAL_REASONS = ("none", "beyond_reach", "charge_bound", "step_bound", "no_path")
#: A leg the learned pathfinder has not finished in this many times its estimate (plus a slack) is
#: finished by A* on the known map: a bound on moves per leg.
LEG_STEP_FACTOR = 2.0
LEG_STEP_SLACK = 20
#: A walk to a first station gives each station it heads for this many times its estimate then, plus a slack, of
#: energy before it turns to another (`_steer_first_walk`).
FIRST_WALK_BUDGET = 2.0
FIRST_WALK_BUDGET_SLACK = 8.0
#: ... unless that station is the only one its next victim fits from: then it keeps to it while the battery (less the
#: reserve) covers this many times the way to the nearest station, its fallback.
FIRST_WALK_FALLBACK = 1.5
#: On a walk to a first station the learned policy chooses the moves only while the battery covers this many times the
#: optimistic way there (below, A* walks it).
FIRST_WALK_POLICY_FACTOR = 2.0
#: An expedition goes on past the point where it could still come back only while its optimistic way fits the battery
#: this many times over (or the rest of the way is over cells seen free).
EXPEDITION_COMMIT = 1.8
#: Stations (left from or set out for) a robot's expeditions for one victim may touch in a mission (a ping-pong
#: between two stations the victim does not fit from cost one robot 381 expeditions on a warehouse map).
MAX_EXPEDITIONS_PER_VICTIM = 3
#: A victim attempt sets out full from a station the victim fits from with this factor on the estimate, when hops
#: (that fit with `HOP_SLACK`) reach one (`_start_with_room`).
START_ROOM = 1.35
#: Before it has seen a station a robot knows no way home; only then does it budget on an estimate, this factor.
BLIND_HOME_FACTOR = 2.0


@dataclass
class RobotEvent:
    """Something the AP should hear about (becomes an EventMessage on the wire)."""

    kind: str  # arrived, rescued, charged, stuck, unreachable, sequence_done
    target_id: int
    position: tuple[int, int]
    battery: float
    steps: int
    path_length: float = 0.0
    reason: str = ""
    #: For a refusal: its code (REFUSAL_REASONS), the energy the robot computed it needed, its way home.
    code: str = "none"
    need: float = 0.0
    home: float = 0.0


@dataclass
class Leg:
    """One walk from a start cell to a target (for path-quality metrics)."""

    target_id: int
    start: tuple[int, int]
    goal: tuple[int, int]
    steps: int = 0
    length: float = 0.0
    reached: bool = False
    detour: bool = False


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
        self.allocation_version = -1
        self.task_index = 0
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
        self.first_station_changes = 0  # times the walk to a first station turned to another station
        self.tethered = False  # charged since this software started: from then on the hard rule holds
        #: On a one-way hop to a station beyond the tether (`_expedition_target`): the first-walk rule until it charges.
        self.expedition = False
        self.expeditions = 0
        self.expedition_turns = 0  # expeditions that turned back the way they came
        self._expedition_log: dict[int, set[int]] = {}  # victim -> stations expeditions for it left from or went to
        self._expedition_committed = False  # past the point where it could come back: the first walk's rule
        self._expedition_from_energy = 0.0  # energy used when the expedition set out
        self._expedition_from_estimate = 1.0  # its optimistic way then
        self._steer_version = -1  # the known map's version when the first walk was last decided
        self._walk_heading: int | None = None  # the station the first walk's budget is for
        self._walk_from = 0.0  # energy used when it turned to that station
        self._walk_budget = math.inf
        self._walk_dropped: set[int] = set()  # stations whose walk budget ran out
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
        #: The victim attempt under way: the station it set out from (None: not from a station), its optimistic way
        #: to the victim then, and whether A* walked it (`_drop_station_if_repeat`).
        self._attempt: tuple[int | None, float, bool] | None = None
        self._retry_skip: set[int] = set()  # stations a victim attempt failed from twice alike (`_retry_from`)
        #: A hop the ordinary rule did not need (`_hop_towards`): where it heads, and the stations such hops failed to
        #: reach for this task (not counted as failures at the station: the ordinary rule then decides, as without).
        self._optional_via: int | None = None
        self._optional_failed: set[int] = set()
        self._optional_used = False
        self.task_steps = 0
        self._leg_budget = 0
        self._leg_map_version = -1  # the known map's version when the leg began (did the attempt learn anything?)
        self._fallback_path: list[tuple[int, int]] = []
        self._pathfinder_chose = False
        self._walk_reason = "safe return"
        self._sequence_reported = True
        # Distance fields: `_safe` over cells seen free (stale values only overestimate: cells only ever become
        # known free); `_opt` over known obstacles (unknown = free), recomputed when an obstacle is learnt.
        self._safe_field: np.ndarray | None = None
        self._safe_dirty = True
        self._opt_field: np.ndarray | None = None
        self._opt_version = -1
        self._target_fields: dict[int, tuple[int, np.ndarray]] = {}
        self.new_obstacles.extend(self.known.observe(body.position, body.sense()))

    # ----------------------------------------------------------------- assignment

    def assign(self, targets: list[int], allocation_version: int) -> bool:
        """Take a new task sequence (ignored if not newer than the current one)."""
        if allocation_version <= self.allocation_version:
            return False
        self.allocation_version = allocation_version
        # A plan made before the AP heard of a rescue may list that victim again: never rescue it twice.
        done = set(self.rescued)
        new_queue = [t for t in targets if 0 <= t < len(self.targets_xy) and t not in done]
        keep_leg = bool(self.queue) and bool(new_queue) and new_queue[0] == self.queue[0]
        self.queue = new_queue
        self.task_index = 0
        if not keep_leg:  # the same first task: keep walking (and keep what this attempt learnt)
            returning = self.return_path
            self._reset_task()
            self.return_path = returning  # a safe return in progress is finished whatever the plan says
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
                return [self._event("sequence_done", -1)]
            return []
        if self.return_path:
            return self._follow_return_path()
        task = self.queue[0]
        if self.leg is None and self._planned_stop_not_needed():
            self._pop_task()  # the rescues cost less than budgeted, or the way home is shorter than the AP knew
            return []
        goal_id = self._leg_target(task)
        if self.leg is None or self.leg.target_id != goal_id:
            events = self._begin(task)
            if events is not None:
                return events
            goal_id = self._leg_target(task)
        if goal_id >= self.n_victims and not self._knows_way_home():
            events = self._steer_first_walk(task, goal_id)
            if events is not None:
                return events
            goal_id = self._leg_target(task)
            if self.leg is None or self.leg.target_id != goal_id:
                self._start_leg(goal_id)
        goal = self._xy(goal_id)
        if self.body.position == goal:
            return self._at_goal(goal_id, task)
        if self.task_steps >= self.cfg.max_steps_per_target:
            return self._refuse(task, "step_bound", f"{self.task_steps} moves spent on this target")
        action = self._next_action(goal)
        if action is None:
            if self.expedition:
                return self._end_expedition(task)
            if not self._knows_way_home():
                return self._retarget_first_station(task)
            return self._refuse(task, "no_path", "no path on the sensed map")
        if not self._move_is_safe(action, goal_id):
            if self.expedition:
                return self._end_expedition(task)
            if not self._knows_way_home():
                return self._retarget_first_station(task)
            return self._start_return(task)
        return self._move(action, goal)

    def _planned_stop_not_needed(self) -> bool:
        """A station in the plan before a victim that the robot can set out for from here without it."""
        if len(self.queue) < 2 or self.queue[0] < self.n_victims or self.queue[1] >= self.n_victims:
            return False
        if self.stop is not None or self.via is not None or self.task_failures:
            return False
        victim = self.queue[1]
        pos = self.body.position
        to_v = float(self._target_field(victim)[pos[1], pos[0]])
        return self.body.battery >= victim_leg_need(to_v, self._safe_distance(pos, fresh=True)) + 1e-9

    def _leg_target(self, task: int) -> int:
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
            field_v = self._target_field(task)
            st_to_v = field_v[self._station_rows()]
            home = float(st_to_v.min()) if len(st_to_v) else math.inf
            if not reachable_from_full(home):
                return self._refuse(task, "beyond_reach", "no full battery can do it even from its nearest station",
                                    need=full_battery_need(home) if math.isfinite(home) else math.inf, home=home)
            back = self._safe_distance(pos, fresh=True)
            need = victim_leg_need(float(field_v[pos[1], pos[0]]), back)
            if self.task_failures:
                self._retry_from(st_to_v)
            elif self.body.battery >= need - 1e-9:
                self._start_with_room(st_to_v)
            if self.stop is None and self.via is None and self.body.battery < need - 1e-9:
                here = self._at_station()
                if here is not None and self.body.battery >= FULL_ENERGY - 1e-9:
                    # Not from this station: hop, station by station, to one the victim fits from.
                    hops = station_hops(self._station_matrix(), self._without_bad(st_to_v), here - self.n_victims,
                                        known_dist=self._known_station_matrix())
                    if hops is None:
                        target = self._expedition_target(task, here - self.n_victims, st_to_v)
                        if target is None:
                            return self._refuse(task, "no_path", "no chain of station hops reaches it", need=need,
                                                home=home)
                        self.stop = self.n_victims + target
                        self.expedition = True
                        self.expeditions += 1
                        self._expedition_from_energy = self.body.energy_used
                        self._expedition_from_estimate = float(self._station_matrix()[here - self.n_victims, target])
                        self._expedition_log.setdefault(task, set()).update({here, self.n_victims + target})
                    if hops:  # [] would mean it fits from here after all: go
                        self.via = self.n_victims + hops[0]
                else:
                    rows = self._station_rows()
                    opt_to = self._field(self.known.obstacles(), [pos])[rows]
                    known_to = self._field(self.known.not_known_free(), [pos])[rows]
                    s = charge_stop(self.body.battery, back, self._without_bad(opt_to), known_to, st_to_v)
                    if s is None:
                        return self._refuse(task, "no_path", "no station reachable on the sensed map", need=need,
                                            home=home)
                    self.stop = self.n_victims + s
                if self._count_charge(task):
                    return self._refuse(task, "charge_bound", f"{self.task_charges - 1} charging trips spent",
                                        need=need, home=home)
        goal_id = self._leg_target(task)
        if self.body.position == self._xy(goal_id):
            return self._at_goal(goal_id, task)
        if goal_id >= self.n_victims and self._walk_known_way(goal_id):
            return self._follow_return_path()
        self._start_leg(goal_id)
        return None

    def _retry_from(self, st_to_v: np.ndarray) -> None:
        """After failed attempts at a victim, full at a station that an A* attempt failed it from with nothing learnt
        (`_drop_station_if_repeat`: the same walk would fail the same way, since the rescue check counts the way home
        it has seen, the way it came): start the next attempt from the victim's nearest other station it fits from,
        hopping there first (`via`) when the hops fit with `HOP_SLACK` or over cells seen free. A city seed walked
        three attempts of 80 cells from a station 36 away before trying the one 22 away. Otherwise (or with no such
        hop) the ordinary rule decides."""
        here = self._at_station()
        if here is None or self.body.battery < FULL_ENERGY - 1e-9:
            return None
        candidates = self._without_bad(st_to_v)
        for s in self._retry_skip | self._optional_failed:
            candidates[s - self.n_victims] = np.inf
        fits = fits_from_full(candidates)
        if not fits.any():
            return None
        best = int(np.argmin(np.where(fits, candidates, np.inf)))
        k = here - self.n_victims
        if here not in self._retry_skip or best == k:
            return None  # the attempt from here may still learn something: the ordinary rule decides
        only = np.full_like(candidates, np.inf)
        only[best] = candidates[best]
        self._hop_towards(k, only)  # not counted as a charging trip: each failed attempt already counted one

    def _start_with_room(self, st_to_v: np.ndarray) -> None:
        """Full at a station from which the victim fits only at its bare estimate (not with `START_ROOM` on it): hop
        first to a station it fits from with that room, when the hops there fit with `HOP_SLACK` (or over cells seen
        free). The rescue check counts the way it came as the way home, so a way out a little longer than its estimate
        fails the attempt at the victim, after walking all of it: 19 of 48 failed attempts on the blind plan
        (`benchmarks/energy_stress.py --robots 6 --victims 48 --seeds 3 --first-seed 50`) set out full from a station
        31-40 cells from the victim, while its nearest station was 4-22 away (the tether had taken the robot back to
        the station it knew)."""
        here = self._at_station()
        if here is None or self.body.battery < FULL_ENERGY - 1e-9:
            return
        k = here - self.n_victims
        if fits_from_full(START_ROOM * st_to_v[k:k + 1])[0]:
            return
        roomy = self._without_bad(st_to_v)
        roomy[~fits_from_full(START_ROOM * roomy)] = np.inf
        for s in self._retry_skip | self._optional_failed:
            roomy[s - self.n_victims] = np.inf
        if not np.isfinite(roomy).any():
            return
        self._hop_towards(k, roomy)

    def _hop_towards(self, k: int, station_to_victim: np.ndarray) -> None:
        """`via` a station where `station_to_victim` is finite, one hop from station `k` that fits with `HOP_SLACK`
        or over cells seen free (a hop that fails costs a walk out and back: more than it saves); else nothing. Once
        per task, and one hop only: on a longer chain the ordinary rule, at the station between, would take the robot
        back (a city seed walked 8 such round trips)."""
        if self._optional_used:
            return
        matrix, known = self._station_matrix(), self._known_station_matrix()
        hops = station_hops(matrix, station_to_victim, k, known_dist=known)
        if hops and len(hops) == 1 and (hop_fits(float(matrix[k, hops[0]]), HOP_SLACK)
                                        or known[k, hops[0]] + RESERVE <= FULL_ENERGY + 1e-9):
            self.via = self._optional_via = self.n_victims + hops[0]
            self._optional_used = True

    def _drop_station_if_repeat(self, victim: int) -> None:
        """A failed attempt at a victim that A* walked from a station, after which the optimistic way from that
        station is no longer than before: another attempt from there would walk the same way and fail the same way
        (the rescue check counts the way home it has seen). The next attempt starts from another station the victim
        fits from, if any (`_retry_from`); the station stays open to hops."""
        attempt, self._attempt = self._attempt, None
        if attempt is None or attempt[0] is None or not attempt[2]:
            return
        station, estimate, _ = attempt
        x, y = self._xy(station)
        if self.body.position == self._xy(victim) and float(self._target_field(victim)[y, x]) <= estimate + 1e-9:
            self._retry_skip.add(station)

    def _start_leg(self, target: int) -> None:
        pos = self.body.position
        self.leg = Leg(target, pos, self._xy(target), detour=target != (self.queue[0] if self.queue else -1))
        estimate = float(self._target_field(target)[pos[1], pos[0]])
        # A retry after a failed attempt walks the optimistic shortest path (A*): the progress argument needs it.
        self._leg_budget = 0 if self.task_failures else \
            int(LEG_STEP_FACTOR * (estimate if math.isfinite(estimate) else 0.0)) + LEG_STEP_SLACK
        self._leg_map_version = self.known.version
        if target < self.n_victims:
            full = self.body.battery >= FULL_ENERGY - 1e-9
            self._attempt = (self._at_station() if full else None, estimate, self._leg_budget == 0)
        self._fallback_path = []
        self.pathfinder.set_goal(pos, self._xy(target), self.body.battery)

    def _next_action(self, goal: tuple[int, int]) -> int | None:
        assert self.leg is not None
        pos = self.body.position
        self._pathfinder_chose = False
        if self.leg.steps < self._leg_budget and self._slack_for_policy():
            action = self.pathfinder.next_action(pos, self.body.sense(), self.body.battery)
            if action is not None and self._free(pos, action):
                self._pathfinder_chose = True
                return action
        # The learned policy spent its bound (or gave up): A* on the known map finishes the leg.
        if not self._fallback_path or self._fallback_path[0] != pos or self._path_blocked(self._fallback_path):
            if not self._fallback_path:
                self.fallback_legs += 1
            result = self._astar(self.known.obstacles(), pos, goal)
            if not result.found:
                return None
            self._fallback_path = result.path
        nxt = self._fallback_path[1]
        self._fallback_path = self._fallback_path[1:]
        return action_between(pos, nxt)

    def _path_blocked(self, path: list[tuple[int, int]]) -> bool:
        """A known obstacle on the path: on one of its cells or, without corner cutting, beside one of its
        diagonals (a side sensed blocked since it was planned)."""
        cells = self.known.cells
        if any(cells[y, x] == 1 for x, y in path):
            return True
        return not self.corner_cutting and any(
            a[0] != b[0] and a[1] != b[1] and (cells[a[1], b[0]] == 1 or cells[b[1], a[0]] == 1)
            for a, b in zip(path, path[1:], strict=False))

    def _slack_for_policy(self) -> bool:
        """Whether the learned policy may still choose the next move of a victim leg: while the tether to the
        victim keeps room for one more move that leads nowhere (a move costs at most √2 and can add √2 to the way
        there and back, and to the way home: 4·√2). Below that, A* walks the optimistic shortest path, on which
        the rescue is still allowed when the map holds no surprise."""
        assert self.leg is not None
        target = self.leg.target_id
        pos = self.body.position
        if target >= self.n_victims:
            if self._knows_way_home():
                return True
            # The walk to a first station, with no way home to fall back on: the policy may choose while the
            # battery covers twice the optimistic way there (room for what the map hides); below, A* walks it.
            to_s = float(self._target_field(target)[pos[1], pos[0]])
            return self.body.battery - RESERVE >= FIRST_WALK_POLICY_FACTOR * to_s + 2.0 * math.sqrt(2.0)
        back = self._safe_distance(pos, fresh=False)
        to_v = float(self._target_field(target)[pos[1], pos[0]])
        return self.body.battery - victim_leg_need(to_v, back) >= 4.0 * math.sqrt(2.0)

    def _free(self, pos: tuple[int, int], action: int) -> bool:
        """Whether the rule allows the move on what the robot has seen: its destination (and, for a diagonal
        without corner cutting, both cells it passes) seen free."""
        return move_allowed(self.known.cells != 0, pos[0], pos[1], action, self.corner_cutting)

    def _move(self, action: int, goal: tuple[int, int]) -> list[RobotEvent]:
        assert self.leg is not None
        pos = self.body.position
        try:
            cost = self.body.move(action)
        except OutOfEnergy as e:
            self.out_of_energy = True
            self.state = "out_of_energy"
            return [self._event("stuck", self.queue[0], reason=str(e))]
        except ValueError:
            self._fallback_path = []  # cannot happen: only moves to cells sensed free are made
            return []
        self.state = "moving"
        self.leg.steps += 1
        self.leg.length += cost
        self.task_steps += 1
        bits = self._sense()
        if self._pathfinder_chose:
            self.pathfinder.record_step(pos, action, self.body.position, bits, self.body.battery,
                                        self.body.position == goal)
        return []

    def _sense(self) -> np.ndarray:
        bits = self.body.sense()
        new = self.known.observe(self.body.position, bits)
        self._safe_dirty = True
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
                self._pop_task()
            return [self._charge(goal_id, length)]
        if not self._rescue_is_safe(goal_id):
            # The hard rule forbids the rescue here: a failed attempt. Go home, come back from the victim's
            # nearest station (where the out-and-back fits the full-battery need).
            return self._start_return(task)
        try:
            self.body.rescue(goal_id)
        except OutOfEnergy as e:
            self.out_of_energy = True
            self.state = "out_of_energy"
            return [self._event("stuck", goal_id, reason=str(e))]
        self._pop_task()
        self.rescued.append(goal_id)
        self.state = "rescuing"
        return [self._event("rescued", goal_id, path_length=length)]

    def _pop_task(self) -> None:
        self.queue.pop(0)
        self.task_index += 1
        self._reset_task()

    def _reset_task(self) -> None:
        self.stop = self.via = None
        self.task_charges = self.task_failures = self.task_steps = 0
        self.task_bad_stations = set()
        self.task_station_failures = {}
        self._attempt = None
        self._retry_skip = set()
        self._optional_via = None
        self._optional_failed = set()
        self._optional_used = False
        self.leg = None
        self.return_path = []

    def _count_charge(self, task: int) -> bool:
        """Count a charging trip for this task; True when the bound is spent."""
        self.task_charges += 1
        return self.task_charges > self.cfg.max_charges_per_task

    def _refuse(self, task: int, code: str, why: str, need: float = 0.0, home: float = 0.0) -> list[RobotEvent]:
        if self.leg is not None:
            self.legs.append(self.leg)
        self._pop_task()
        self.refusals.append({"target": task, "code": code, "why": why, "battery": round(self.body.battery, 3),
                              "position": list(self.body.position), "need": _finite(need), "home": _finite(home)})
        return [self._event("unreachable", task, reason=why, code=code, need=need, home=home)]

    def _charge(self, station: int, length: float, reason: str = "") -> RobotEvent:
        self.body.charge()
        self.charges += 1
        self.tethered = True
        self._optional_via = None
        self.expedition = False
        self._expedition_committed = False
        self.state = "charging"
        return self._event("charged", station, path_length=length, reason=reason)

    # ----------------------------------------------------------------- the hard rule

    def _move_is_safe(self, action: int, goal_id: int) -> bool:
        """After this move, is there still energy to walk home over cells seen free (plus the reserve)? Before the
        first charge (no way home is known yet): is the station it heads for still within the battery, on the
        sensed map's optimistic distance (a lower bound: what it learns on the way can only make it longer)?"""
        pos = self.body.position
        dx, dy = MOVES[action]
        nxt = (pos[0] + dx, pos[1] + dy)
        after = self.body.battery - float(MOVE_COSTS[action])
        if self.expedition and goal_id >= self.n_victims:
            return self._expedition_move_is_safe(pos, nxt, after, goal_id)
        here = self._safe_distance(pos, fresh=False)
        if not math.isfinite(here):
            here = self._safe_distance(pos, fresh=True)
        if not math.isfinite(here):
            if goal_id >= self.n_victims:
                return after >= float(self._target_field(goal_id)[nxt[1], nxt[0]]) + RESERVE - 1e-9
            return after >= BLIND_HOME_FACTOR * self._opt_home(nxt) + RESERVE
        # Both bounds only overestimate the way home from `nxt`: a stale field, and the way back through `pos`.
        bound = min(self._safe_distance(nxt, fresh=False), here + float(MOVE_COSTS[action]))
        if after >= bound + RESERVE:
            return True
        bound = min(self._safe_distance(nxt, fresh=True), self._safe_distance(pos, fresh=False) +
                    float(MOVE_COSTS[action]))
        return after >= bound + RESERVE

    def _expedition_move_is_safe(self, pos: tuple[int, int], nxt: tuple[int, int], after: float, goal: int) -> bool:
        """On an expedition: free to go on while it can still come back the way it came (the hard rule's bound);
        past that point only where the rest of the way is over cells seen free, or the optimistic way fits the
        battery `EXPEDITION_COMMIT` times over, times how much longer than expected the way has proved so far (room
        for what the map hides: a map that hid long detours hides more)."""
        back = min(self._safe_distance(nxt, fresh=True, raw=True),
                   self._safe_distance(pos, fresh=False, raw=True) + self.body.battery - after)
        if after >= back + RESERVE - 1e-9:
            return True
        opt = float(self._target_field(goal)[nxt[1], nxt[0]])
        if self._expedition_committed:  # past the point of no return: the first walk's rule
            return after >= opt + RESERVE - 1e-9
        # How far the map has already proved the estimate wrong on this expedition: what it walked plus what is left,
        # over what it expected at the start. A map that hides long detours (rooms) will hide more.
        walked = self.body.energy_used - self._expedition_from_energy
        inflation = max(1.0, (walked + opt) / max(self._expedition_from_estimate, 1.0))
        commit = after >= EXPEDITION_COMMIT * inflation * opt + RESERVE - 1e-9
        if not commit:
            known = self._astar(self.known.not_known_free(), nxt, self._xy(goal))
            commit = known.found and after >= known.length + RESERVE - 1e-9
        self._expedition_committed = commit
        return commit

    def _end_expedition(self, task: int) -> list[RobotEvent]:
        """The expedition's station no longer fits (or has no path): drop it for this task and come back the way it
        came while that fits (a failed attempt, decided again at home); past that point, the first-walk rule."""
        heading = self._leg_target(task)
        back = self._safe_distance(self.body.position, fresh=True, raw=True)
        if back + RESERVE <= self.body.battery + 1e-9:
            if heading >= self.n_victims:
                self.task_bad_stations.add(heading)
            self.expedition_turns += 1
            self.expedition = False
            return self._start_return(task)
        self._expedition_committed = True  # no way back any more: on under the first walk's rule
        events = self._retarget_first_station(task)
        if heading >= self.n_victims and self._leg_target(task) != heading:
            self.task_bad_stations.add(heading)
        return events

    def _rescue_is_safe(self, victim: int) -> bool:
        pos = self.body.position
        home = self._safe_distance(pos, fresh=True)
        if not math.isfinite(home):
            home = BLIND_HOME_FACTOR * self._opt_home(pos)
        return self.body.battery - RESCUE_BUDGET >= home + RESERVE - 1e-9

    def _start_return(self, task: int) -> list[RobotEvent]:
        """A failed attempt: walk home over cells seen free; the next attempt starts from the victim's station."""
        self.safe_returns += 1
        self.task_failures += 1
        heading = self._leg_target(task)
        if self.leg is not None:
            self.legs.append(self.leg)
            self.leg = None
        self.stop = self.via = None  # the next attempt is decided afresh at the station it comes home to
        if heading < self.n_victims:
            self._drop_station_if_repeat(heading)
        if heading >= self.n_victims and heading == self._optional_via:
            # A hop for room that the tether did not allow: not a failure at that station, nor a charging trip of
            # the ordinary rule's; not tried again for this task.
            self._optional_via = None
            self._optional_failed.add(heading)
            return self._walk_home([])
        if heading >= self.n_victims:
            self.task_station_failures[heading] = self.task_station_failures.get(heading, 0) + 1
            if self._retry_would_repeat(heading, leg_was_astar=self.task_failures > 1):
                # A station out of the tether's reach, and another attempt would not do better: another way, or
                # refuse. (An attempt that found obstacles is retried on the richer map: there are finitely many,
                # and `MAX_STATION_ATTEMPTS` and `max_charges_per_task` bound the retries on top.)
                self.task_bad_stations.add(heading)
                if heading == task:
                    refusal = self._refuse(task, "no_path", "station beyond the tether from here")
                    return refusal + self._walk_home(refusal)
        if self._count_charge(task):
            refusal = self._refuse(task, "charge_bound", f"{self.task_charges - 1} charging trips spent",
                                   need=full_battery_need(self._opt_home(self._xy(task))),
                                   home=self._safe_distance(self.body.position, fresh=True))
        else:
            refusal = []
        return refusal + self._walk_home(refusal)

    def _retry_would_repeat(self, station: int, leg_was_astar: bool) -> bool:
        """Whether a failed attempt at a station is not worth another: it walked the optimistic shortest path (A*)
        and found no obstacle on the way (it would fail the same way), or it failed `MAX_STATION_ATTEMPTS` times
        (each walk out and back costs up to a battery; the victim goes back to the AP with the refusal)."""
        return (self.task_station_failures.get(station, 0) >= MAX_STATION_ATTEMPTS
                or (leg_was_astar and self.known.version == self._leg_map_version))

    def _knows_way_home(self) -> bool:
        """Whether a way home over cells seen free is known (from its first charge on, always)."""
        return math.isfinite(self._safe_distance(self.body.position, fresh=True))

    def _steer_first_walk(self, task: int, heading: int) -> list[RobotEvent] | None:
        """The walk to a first station, decided again whenever an obstacle is learnt: on to the station it heads
        for while that still fits the battery (optimistic distance + reserve), is not far worse than the nearest
        station, and has not spent its walk budget; else to the nearest one that fits; with none, stop
        (`stranded`). Events when it stops.

        The budget: an optimistic distance through unknown cells can stay short while the robot circles a closed
        room (the station behind a wall, the door far off), so each station gets `FIRST_WALK_BUDGET` times its
        estimate when the robot turned to it, plus `FIRST_WALK_BUDGET_SLACK`; spent, the station is dropped for the
        rest of this walk, and the nearest of the others taken."""
        spent = self.body.energy_used - self._walk_from
        needed = self._only_station_for_next_victim(heading)
        over_budget = heading == self._walk_heading and spent > self._walk_budget and not self.expedition \
            and not needed
        if self._steer_version == self.known.version and not over_budget and heading == self._walk_heading:
            return None
        self._steer_version = self.known.version
        pos = self.body.position
        blocked = self.known.obstacles()
        if over_budget:
            self._walk_dropped.add(heading)
        ids = [s for s in self._station_rows_ids() if s not in self._walk_dropped] or list(self._station_rows_ids())
        k, nearest = astar_nearest(blocked, pos, [self._xy(s) for s in ids], corner_cutting=self.corner_cutting)
        if k < 0 or nearest.length + RESERVE > self.body.battery + 1e-9:
            if over_budget or len(ids) < len(self._station_rows_ids()):
                # Only the dropped stations are left within the battery: better one of them than stop.
                k, nearest = astar_nearest(blocked, pos, [self._xy(s) for s in self._station_rows_ids()],
                                           corner_cutting=self.corner_cutting)
                ids = list(self._station_rows_ids())
            if k < 0 or nearest.length + RESERVE > self.body.battery + 1e-9:
                return self._strand(task, nearest.length)
        best = ids[k]
        if best == heading:
            self._begin_walk_budget(heading, nearest.length)
            return None
        to_heading = self._astar(blocked, pos, self._xy(heading)).length
        if heading != self._walk_heading:
            self._begin_walk_budget(heading, to_heading)
        if self.expedition:
            return None  # its moves are checked one by one (`_expedition_move_is_safe`); the nearest is the one it left
        fits = to_heading + RESERVE <= self.body.battery + 1e-9
        if fits and not over_budget and first_walk_keeps(to_heading, nearest.length):
            return None
        if fits and needed and self.body.battery - RESERVE >= FIRST_WALK_FALLBACK * nearest.length:
            return None  # the only station its next victim fits from: on, while the nearest stays a fallback
        self._switch_first_station(task, heading, best)
        self._begin_walk_budget(best, nearest.length)
        return None

    def _only_station_for_next_victim(self, station: int) -> bool:
        """Whether `station` is, on what the robot knows, the one station its next victim fits a full battery from
        (the AP sent it there for that victim: turning elsewhere would give the victim up)."""
        victim = next((t for t in self.queue if t < self.n_victims), None)
        if victim is None or station < self.n_victims:
            return False
        fits = fits_from_full(self._target_field(victim)[self._station_rows()])
        return bool(fits[station - self.n_victims]) and int(fits.sum()) == 1

    def _begin_walk_budget(self, station: int, estimate: float) -> None:
        if station != self._walk_heading:
            self._walk_heading = station
            self._walk_from = self.body.energy_used
            self._walk_budget = FIRST_WALK_BUDGET * estimate + FIRST_WALK_BUDGET_SLACK

    def _expedition_target(self, task: int, here: int, st_to_v: np.ndarray) -> int | None:
        """A one-way hop (an expedition), for a victim no chain of tethered hops reaches from this station: a station
        over unknown cells whose optimistic way fits the full battery one way (not there and back), and from which
        the victim fits, or a tethered chain reaches a station it fits from. The nearest such station, or None.

        The walk there follows the first-walk rule (nothing behind it to fall back on but what fits the battery):
        it keeps to that station while it fits, else turns to the nearest one that does (most often the one it
        left, the station then dropped for this task), else stops stranded; it never runs dry. A station it set out
        from or for, for this victim, is never an expedition's target for it again in this mission (however often
        the AP offers it), and after `MAX_EXPEDITIONS_PER_VICTIM` stations it refuses."""
        went = self._expedition_log.get(task, set())
        if len(went) > MAX_EXPEDITIONS_PER_VICTIM:  # it set out (from, to) this often for this victim: refuse
            return None
        matrix = self._station_matrix()
        to = matrix[here]
        candidates = [int(t) for t in np.flatnonzero(to + RESERVE <= self.body.battery + 1e-9)
                      if int(t) != here and self.n_victims + int(t) not in went]
        if not candidates:
            return None
        fits = fits_from_full(self._without_bad(st_to_v))
        direct = [t for t in candidates if fits[t]]
        if direct:
            return min(direct, key=lambda t: float(to[t]))
        chained = [t for t in candidates
                   if station_hops(matrix, self._without_bad(st_to_v), t, known_dist=self._known_station_matrix())
                   is not None]
        return min(chained, key=lambda t: float(to[t])) if chained else None

    def _switch_first_station(self, task: int, heading: int, station: int) -> None:
        self.first_station_changes += 1
        if self.leg is not None:
            self.legs.append(self.leg)
            self.leg = None
        self.via = None
        self.stop = None if station == task else station

    def _strand(self, task: int, nearest: float) -> list[RobotEvent]:
        if self.leg is not None:
            self.legs.append(self.leg)
            self.leg = None
        self.stranded = True
        self.state = "stuck"
        when = "on an expedition" if self.expedition else "before a first charge"
        why = (f"stranded {when}: no station within battery {self.body.battery:.1f} on the sensed "
               f"map (nearest {nearest:.1f} away)" if math.isfinite(nearest)
               else f"stranded {when}: no station has a path on the sensed map")
        return [self._event("stuck", task, reason=why, need=nearest + RESERVE)]

    def _retarget_first_station(self, task: int) -> list[RobotEvent]:
        """On the way to its first station, the station it heads for no longer fits the battery on the sensed map
        (or has no path there). Change its mind while it still can: the nearest station that does fit (walked by
        A*, the optimistic shortest path); with none, stop here with the energy left (`stranded`), never run dry.
        No learned obstacle ever shortens an optimistic distance, so a station out of reach stays out of reach."""
        pos = self.body.position
        rows = self._station_rows()
        opt = self._field(self.known.obstacles(), [pos])[rows]
        heading = self._leg_target(task)
        if heading >= self.n_victims and opt[heading - self.n_victims] + RESERVE <= self.body.battery + 1e-9:
            # The station still fits: only the learned policy's move did not. A* walks the rest of this leg.
            self._leg_budget = 0
            return []
        fits = np.flatnonzero(opt + RESERVE <= self.body.battery + 1e-9)
        if len(fits) == 0:
            return self._strand(task, float(opt.min()))
        self._switch_first_station(task, heading, self.n_victims + int(fits[np.argmin(opt[fits])]))
        return []

    def _walk_home(self, refusal: list[RobotEvent]) -> list[RobotEvent]:
        """Start walking the shortest way home over cells seen free."""
        blocked = self.known.not_known_free()
        best = None
        for s in self._station_rows_ids():
            r = self._astar(blocked, self.body.position, self._xy(s))
            if r.found and (best is None or r.length < best.length):
                best = r
        if best is None:
            # No way home over seen cells (only before the first station): head for the nearest one by estimate.
            if self.queue and not refusal:
                self.stop = self._nearest_station_by_estimate()
            return []
        self.return_path = best.path[1:]
        if not self.return_path:  # standing on a station already
            return [self._charge(self._at_station() or 0, 0.0, reason="safe return")]
        return self._follow_return_path()

    def _follow_return_path(self) -> list[RobotEvent]:
        nxt = self.return_path.pop(0)
        try:
            self.body.move(action_between(self.body.position, nxt))
        except OutOfEnergy as e:
            self.out_of_energy = True
            self.state = "out_of_energy"
            return [self._event("stuck", -1, reason=str(e))]
        self.state = "moving"
        self.task_steps += 1
        self._sense()
        if self.return_path:
            return []
        station = self._at_station()
        assert station is not None
        if station == self.stop:
            self.stop = None
        elif station == self.via:
            self.via = None
        elif self.queue and self.queue[0] == station:
            self._pop_task()
        reason, self._walk_reason = self._walk_reason, "safe return"
        return [self._charge(station, 0.0, reason=reason)]

    def _walk_known_way(self, station: int) -> bool:
        """For a station the tether over unknown cells does not fit: walk there over cells seen free, if the
        battery covers that way (the plan's 'back the way it came'). True when such a walk was started."""
        pos = self.body.position
        back = self._safe_distance(pos, fresh=True)
        opt = float(self._target_field(station)[pos[1], pos[0]])
        if not math.isfinite(back) or back + 2.0 * HOP_SLACK * opt + RESERVE <= self.body.battery:
            return False  # no known way yet, or the optimistic way fits: the pathfinder walks it
        known = self._astar(self.known.not_known_free(), pos, self._xy(station))
        if not known.found or known.length + RESERVE > self.body.battery + 1e-9:
            return False
        self.return_path = known.path[1:]
        self._walk_reason = "known way"
        # A leg like any other (over seen cells and paid for before it starts, it is walked to the end).
        self.legs.append(Leg(station, pos, self._xy(station), len(self.return_path), known.length, True,
                             station != (self.queue[0] if self.queue else -1)))
        return True

    # ----------------------------------------------------------------- distances on the known map

    def _field(self, blocked: np.ndarray, sources: list[tuple[int, int]]) -> np.ndarray:
        """`distance_field` under this robot's move rule."""
        return distance_field(blocked, sources, corner_cutting=self.corner_cutting)

    def _astar(self, blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> PathResult:
        """`astar` under this robot's move rule."""
        return astar(blocked, start, goal, corner_cutting=self.corner_cutting)

    def _station_rows_ids(self) -> range:
        return range(self.n_victims, len(self.targets_xy))

    def _station_rows(self) -> tuple[np.ndarray, np.ndarray]:
        xy = self.targets_xy[self.n_victims:]
        return xy[:, 1], xy[:, 0]

    def _target_field(self, target: int) -> np.ndarray:
        """Optimistic path lengths from every cell to `target` (cached per known-obstacle version)."""
        cached = self._target_fields.get(target)
        if cached is None or cached[0] != self.known.version:
            if len(self._target_fields) > 64:
                self._target_fields.clear()
            cached = (self.known.version, self._field(self.known.obstacles(), [self._xy(target)]))
            self._target_fields[target] = cached
        return cached[1]

    def _without_bad(self, per_station: np.ndarray) -> np.ndarray:
        out = np.array(per_station, dtype=np.float64)
        for s in self.task_bad_stations:
            out[s - self.n_victims] = np.inf
        return out

    def _known_station_matrix(self) -> np.ndarray:
        """Path lengths between stations over cells seen free (inf where no such way is known)."""
        rows = self._station_rows()
        blocked = self.known.not_known_free()
        matrix = np.stack([self._field(blocked, [self._xy(s)])[rows] for s in self._station_rows_ids()])
        for s in self.task_bad_stations:
            matrix[:, s - self.n_victims] = np.inf
        return matrix

    def _station_matrix(self) -> np.ndarray:
        """Optimistic path lengths between every pair of stations on the known map."""
        rows = self._station_rows()
        matrix = np.stack([self._target_field(s)[rows] for s in self._station_rows_ids()])
        for s in self.task_bad_stations:  # no hop into a station the tether did not reach
            matrix[:, s - self.n_victims] = np.inf
        return matrix

    def _opt_home(self, pos: tuple[int, int]) -> float:
        if self._opt_field is None or self._opt_version != self.known.version:
            stations = [self._xy(s) for s in self._station_rows_ids()]
            self._opt_field = self._field(self.known.obstacles(), stations)
            self._opt_version = self.known.version
        return float(self._opt_field[pos[1], pos[0]])

    def _nearest_station_by_estimate(self) -> int | None:
        pos = self.body.position
        field_here = self._field(self.known.obstacles(), [pos])[self._station_rows()]
        return self.n_victims + int(np.argmin(field_here)) if np.isfinite(field_here).any() else None

    def _safe_distance(self, pos: tuple[int, int], fresh: bool, raw: bool = False) -> float:
        """The way home over cells seen free (the hard rule's), from this robot's first charge on. Before it, inf
        even where other robots' cells already join it to a station: the rule's invariant (that much energy is
        left) is made by a charge, and a robot that had walked farther than that way would run dry on it."""
        if not self.tethered or (self.expedition and not raw):
            return math.inf  # `raw`: the way back an expedition still has, though its rules are the first walk's
        if self._safe_field is None or (fresh and self._safe_dirty):
            stations = [self._xy(s) for s in self._station_rows_ids()]
            if not any(self.known.cells[y, x] == 0 for x, y in stations):
                return math.inf  # no station seen yet: no way home over seen cells (and no search to pay for)
            self._safe_field = self._field(self.known.not_known_free(), stations)
            self._safe_dirty = False
        return float(self._safe_field[pos[1], pos[0]])

    def _at_station(self) -> int | None:
        pos = self.body.position
        for s in self._station_rows_ids():
            if self._xy(s) == pos:
                return s
        return None

    # ----------------------------------------------------------------- helpers

    def _xy(self, target: int) -> tuple[int, int]:
        x, y = self.targets_xy[target]
        return int(x), int(y)

    def _event(self, kind: str, target: int, path_length: float = 0.0, reason: str = "", code: str = "none",
               need: float = 0.0, home: float = 0.0) -> RobotEvent:
        return RobotEvent(kind, target, self.body.position, self.body.battery, self.body.steps, path_length, reason,
                          code, _finite(need), _finite(home))

    def take_new_obstacles(self) -> list[tuple[int, int]]:
        out, self.new_obstacles = self.new_obstacles, []
        return out

    def take_new_free(self) -> list[tuple[int, int]]:
        out, self.known.new_free = self.known.new_free, []
        return out

    def merge_knowledge(self, obstacles: np.ndarray, free: np.ndarray) -> None:
        """What other robots sensed: their free cells become ways home for this robot too (the fleet's map)."""
        if self.known.merge(obstacles, free):
            self._safe_dirty = True


def _finite(value: float, cap: float = 65_535.0) -> float:
    """Numbers for the wire and the report: an unknown or infinite distance travels as `cap`."""
    return cap if not math.isfinite(value) else round(float(value), 3)
