"""Executes a robot's task sequence: pathfinding leg by leg, exact energy accounting, charging.

Pure logic over a `RobotBody` and a `Pathfinder`; no Zenoh. The robot knows no map: it builds
its own *known map* from the sensor (unknown cells taken as free) to estimate distances for its
energy safety rule, and reports newly sensed obstacles so the AP can build a knowledge map.

Energy rule (why the robot never reaches zero): before a victim leg it checks that the estimated
path to the victim, the worst-case rescue and the way from the victim to the nearest station fit
in its battery; at every step it checks that the nearest station stays reachable with a reserve.
Estimates on the known map are lower bounds, so a reserve factor covers unseen obstacles.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.config import RobotConfig
from common.world import FULL_ENERGY, MOVES, RESCUE_COST_MAX, SQRT2, distance_field, octile
from robot.body import OutOfEnergy, RobotBody
from robot.pathfinding import Pathfinder, PathResult, astar

ENERGY_MARGIN = 4.0
#: Safe returns forced while heading to one target before the robot reports it unreachable.
MAX_RETURNS_PER_TARGET = 3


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

    def __post_init__(self) -> None:
        self.cells = np.full((self.height, self.width), -1, dtype=np.int8)

    def observe(self, pos: tuple[int, int], bits: np.ndarray) -> list[tuple[int, int]]:
        """Record a sensor reading; returns obstacle cells not known before."""
        x, y = pos
        self.cells[y, x] = 0
        new = []
        for k, (dx, dy) in enumerate(MOVES):
            nx, ny = x + dx, y + dy
            if 0 <= nx < self.width and 0 <= ny < self.height:
                if bits[k] and self.cells[ny, nx] != 1:
                    new.append((nx, ny))
                self.cells[ny, nx] = int(bits[k])
        return new

    def obstacles(self) -> np.ndarray:
        return (self.cells == 1).astype(np.uint8)


class TaskExecutor:
    """Walks a robot through its target sequence, one `step()` per move or action."""

    def __init__(self, body: RobotBody, pathfinder: Pathfinder, targets_xy: np.ndarray, n_victims: int,
                 cfg: RobotConfig) -> None:
        self.body = body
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
        self.detour_station: int | None = None
        self.new_obstacles: list[tuple[int, int]] = []
        self.out_of_energy = False
        self.charge_before_rescue: set[int] = set()
        self.return_path: list[tuple[int, int]] = []
        self.returns_for: dict[int, int] = {}
        self.probed: set[tuple[int, int]] = set()
        self.safe_returns = 0
        self._safe_field: np.ndarray | None = None
        self._safe_dirty = True
        self._safe_checked_at = -100
        self._safe_upper = float("inf")  # an upper bound of the way home from the current cell
        self._station_field: np.ndarray | None = None
        self._field_dirty = True
        self._field_at = -100
        self._sequence_reported = True
        self.new_obstacles.extend(self.known.observe(body.position, body.sense()))

    # ----------------------------------------------------------------- assignment

    def assign(self, targets: list[int], allocation_version: int) -> bool:
        """Take a new task sequence (ignored if not newer than the current one)."""
        if allocation_version <= self.allocation_version:
            return False
        self.allocation_version = allocation_version
        self.queue = [t for t in targets if 0 <= t < len(self.targets_xy)]
        self.task_index = 0
        self.leg = None
        self.detour_station = None
        self._sequence_reported = False
        if self.state in ("idle", "done"):
            self.state = "moving"
        return True

    def restore(self, state: dict) -> None:
        """Take back what a previous incarnation of this robot's software had done (rescues, legs)."""
        self.rescued = [int(v) for v in state.get("rescued", [])]
        self.charges = int(state.get("charges", 0))
        self.legs = [Leg(int(g["target_id"]), tuple(g["start"]), tuple(g["goal"]), int(g["steps"]),
                         float(g["length"]), bool(g["reached"]), bool(g["detour"])) for g in state.get("legs", [])]

    @property
    def busy(self) -> bool:
        return not self.out_of_energy and (bool(self.queue) or not self._sequence_reported)

    # ----------------------------------------------------------------- stepping

    def step(self) -> list[RobotEvent]:
        if self.out_of_energy:
            return []
        if not self.queue:
            self.state = "done"
            if not self._sequence_reported:
                self._sequence_reported = True
                return [self._event("sequence_done", -1)]
            return []
        if self.return_path:
            return self._follow_return_path()
        target = self.detour_station if self.detour_station is not None else self.queue[0]
        goal = self._xy(target)
        if self.leg is None or self.leg.target_id != target:
            events = self._start_leg(target)
            if events:
                return events
            target = self.detour_station if self.detour_station is not None else self.queue[0]
            goal = self._xy(target)
        if self.body.position == goal:
            if target < self.n_victims and self._must_return(extra=RESCUE_COST_MAX):
                # The rescue would cut off the known way home. A nearer station the robot has not walked to
                # yet may still be within reach: try it first (the per-step rule keeps guarding the way home).
                station = self._nearest_station(self.body.position)
                if station is not None and (target, station) not in self.probed and self.detour_station is None:
                    self.probed.add((target, station))
                    self.detour_station = station
                    return self.step()
                return self._start_return()
            if target < self.n_victims and self.detour_station is None and not self._rescue_leaves_reserve(target):
                station = self._nearest_station(self.body.position)
                if station is not None:  # charge first, come back, then rescue
                    self.charge_before_rescue.add(target)
                    self.detour_station = station
                    return self.step()
            return self._arrive(target)
        if self.detour_station is None and self._needs_charge(target):
            station = self._nearest_station(self.body.position)
            if station is not None and station != target:
                self.detour_station = station
                return self.step()
        if self._must_return():
            station = self._nearest_station(self.body.position)
            if station is not None and station != target and (target, station) not in self.probed:
                self.probed.add((target, station))  # as at a rescue: try the nearest station by estimate once
                self.detour_station = station
                return self.step()
            return self._start_return()
        return self._move_toward(target, goal)

    def _start_leg(self, target: int) -> list[RobotEvent]:
        pos = self.body.position
        if target < self.n_victims and self.detour_station is None and not self._victim_leg_fits(target):
            station = self._nearest_station(pos)
            at_station = station is not None and self._xy(station) == pos
            if station is None or (at_station and self.body.battery >= FULL_ENERGY - 1e-9):
                self.queue.pop(0)
                self.task_index += 1
                return [self._event("unreachable", target, reason="not enough energy even when full")]
            if not at_station:
                self.detour_station = station
                target = station
            else:
                self._charged()
                self.charges += 1
                return [self._event("charged", station)]
        self.leg = Leg(target, pos, self._xy(target), detour=self.detour_station is not None)
        self.pathfinder.set_goal(pos, self._xy(target), self.body.battery)
        return []

    def _move_toward(self, target: int, goal: tuple[int, int]) -> list[RobotEvent]:
        assert self.leg is not None
        pos = self.body.position
        bits = self.body.sense()
        action = None if self.leg.steps >= self.cfg.max_steps_per_target else \
            self.pathfinder.next_action(pos, bits, self.body.battery)
        if action is None:
            return self._give_up(target, "step budget spent" if self.leg.steps >= self.cfg.max_steps_per_target
                                 else "no path on the sensed map")
        try:
            cost = self.body.move(action)
        except OutOfEnergy as e:
            self.out_of_energy = True
            self.state = "out_of_energy"
            return [self._event("stuck", target, reason=str(e))]
        except ValueError:
            # The pathfinder chose a blocked move (it may only know the 8 bits): count it as stuck.
            return self._give_up(target, "pathfinder chose a blocked move")
        self.state = "moving"
        self._safe_upper += cost
        self.leg.steps += 1
        self.leg.length += cost
        new_bits = self.body.sense()
        new = self.known.observe(self.body.position, new_bits)
        self._safe_dirty = True
        if new:
            self.new_obstacles.extend(new)
            self._field_dirty = True
        arrived = self.body.position == goal
        self.pathfinder.record_step(pos, action, self.body.position, new_bits, self.body.battery, arrived)
        return []

    def _arrive(self, target: int) -> list[RobotEvent]:
        assert self.leg is not None
        self.leg.reached = True
        self.legs.append(self.leg)
        length = self.leg.length
        self.leg = None
        if target == self.detour_station:
            self.detour_station = None
            self._charged()
            self.charges += 1
            self.state = "charging"
            return [self._event("charged", target, path_length=length)]
        self.queue.pop(0)
        self.task_index += 1
        if target < self.n_victims:
            try:
                self.body.rescue(target)
            except OutOfEnergy as e:
                self.out_of_energy = True
                self.state = "out_of_energy"
                return [self._event("stuck", target, reason=str(e))]
            self.rescued.append(target)
            self.state = "rescuing"
            return [self._event("rescued", target, path_length=length)]
        self._charged()
        self.charges += 1
        self.state = "charging"
        return [self._event("charged", target, path_length=length)]

    def _give_up(self, target: int, reason: str) -> list[RobotEvent]:
        assert self.leg is not None
        self.legs.append(self.leg)
        self.leg = None
        if target == self.detour_station:
            self.detour_station = None
        else:
            self.queue.pop(0)
            self.task_index += 1
        return [self._event("unreachable", target, reason=reason)]

    # ----------------------------------------------------------------- energy rule

    def _victim_leg_fits(self, victim: int) -> bool:
        pos, goal = self.body.position, self._xy(victim)
        to_victim = astar(self.known.obstacles(), pos, goal).length
        back = self._station_distance(goal)
        if not np.isfinite(to_victim) or not np.isfinite(back):
            return False
        slack = (self.cfg.reserve_factor - 1.0) * (to_victim + back)
        need = to_victim + back + RESCUE_COST_MAX + ENERGY_MARGIN
        if self.body.battery >= FULL_ENERGY - 1e-9:
            return need <= self.body.battery  # full already: the reserve cannot be had anyway
        return need + slack <= self.body.battery

    # The hard rule. Cells the robot has seen free are certainly free, so a path over them to a station
    # is a guaranteed way home. Before every move (and before a rescue) the robot keeps enough energy to
    # walk that path after the move; if not, it walks it now. Until it knows such a path (before it first
    # reaches a station) only the estimates above apply.

    def _safe_distance(self, pos: tuple[int, int], refresh: bool = True) -> float:
        if self._safe_field is None or (refresh and self._safe_dirty):
            unknown_or_blocked = (self.known.cells != 0).astype(np.uint8)
            stations = [self._xy(s) for s in range(self.n_victims, len(self.targets_xy))]
            self._safe_field = distance_field(unknown_or_blocked, stations)
            self._safe_dirty = False
        return float(self._safe_field[pos[1], pos[0]])

    def _must_return(self, extra: float = 0.0) -> bool:
        """Whether the next move (or a rescue costing `extra`) would leave too little to walk home safely."""
        pos = self.body.position
        # Before a move: that move, the move back, a margin. Before a rescue (no move): the rescue, a margin.
        need_beyond = (extra if extra else 2 * SQRT2) + ENERGY_MARGIN
        # Both bounds only overestimate the way home: a stale field (cells only ever become known free), and
        # the way back through the cell the robot came from.
        stale = min(self._safe_distance(pos, refresh=False), self._safe_upper)
        if np.isfinite(stale) and self.body.battery >= stale + need_beyond:
            return False
        if not np.isfinite(stale):
            # No known way home yet: look again now and then, not at every step (the search is not free).
            if self.body.steps - self._safe_checked_at < 8 and not extra:
                return False
            self._safe_checked_at = self.body.steps
        s = self._safe_distance(pos)
        self._safe_upper = min(self._safe_upper, s)
        return bool(np.isfinite(s) and s > 0 and self.body.battery < s + need_beyond)

    def _start_return(self) -> list[RobotEvent]:
        target = self.queue[0] if self.queue else -1
        self.returns_for[target] = self.returns_for.get(target, 0) + 1
        if target >= 0 and self.returns_for[target] > MAX_RETURNS_PER_TARGET:
            # Out and back the same way again and again: the target lies beyond what the known ways home
            # allow. Say so; the AP gives it to another robot (or gives it up, with this reason).
            self.queue.pop(0)
            self.task_index += 1
            if self.leg is not None:
                self.legs.append(self.leg)
                self.leg = None
            return [self._event("unreachable", target, reason="beyond the safe range of the stations it knows")]
        unknown_or_blocked = (self.known.cells != 0).astype(np.uint8)
        best: PathResult | None = None
        for st in range(self.n_victims, len(self.targets_xy)):
            r = astar(unknown_or_blocked, self.body.position, self._xy(st))
            if r.found and (best is None or r.length < best.length):
                best = r
        if best is None:  # cannot happen while the safe field is finite; keep going on the estimates
            return []
        self.safe_returns += 1
        self.return_path = best.path[1:]
        if self.leg is not None:
            self.legs.append(self.leg)
            self.leg = None
        self.detour_station = None
        return self._follow_return_path()

    def _follow_return_path(self) -> list[RobotEvent]:
        if not self.return_path:
            return []
        nxt = self.return_path.pop(0)
        pos = self.body.position
        try:
            self._safe_upper += self.body.move(MOVES.index((nxt[0] - pos[0], nxt[1] - pos[1])))
        except OutOfEnergy as e:
            self.out_of_energy = True
            self.state = "out_of_energy"
            return [self._event("stuck", -1, reason=str(e))]
        self.state = "moving"
        self.known.observe(self.body.position, self.body.sense())
        if self.return_path:
            return []
        self._charged()
        self.charges += 1
        self.state = "charging"
        station = next(s for s in range(self.n_victims, len(self.targets_xy)) if self._xy(s) == self.body.position)
        return [self._event("charged", station, reason="safe return")]

    def _charged(self) -> None:
        self.body.charge()
        self._safe_upper = 0.0  # standing on a station

    def _rescue_leaves_reserve(self, victim: int) -> bool:
        """Whether, after a worst-case rescue here, the nearest station stays reachable with the reserve.

        After one charge for this victim the reserve factor is dropped: the victim is as close to a
        station as it will ever be, and refusing again would only loop.
        """
        d = self._station_distance(self.body.position)
        factor = 1.0 if victim in self.charge_before_rescue else self.cfg.reserve_factor
        return self.body.battery - RESCUE_COST_MAX >= d * factor + ENERGY_MARGIN

    def _needs_charge(self, target: int) -> bool:
        """Per-step rule: keep the nearest station reachable, and, on the way to a victim, keep the rescue and
        the way from the victim to a station affordable (octile distance: a lower bound, cheap each step)."""
        pos = self.body.position
        still_to_pay = 0.0
        if target < self.n_victims:
            goal = self._xy(target)
            still_to_pay = octile(pos, goal) + RESCUE_COST_MAX + self._station_distance(goal, refresh=False)
        stale = self._station_distance(pos, refresh=False)
        # Until the robot has charged once it knows no certain way to a station: budget twice the estimate.
        factor = self.cfg.reserve_factor if self.charges else max(2.0, self.cfg.reserve_factor)
        need = max(stale * factor, still_to_pay) + ENERGY_MARGIN
        if self.body.battery >= 1.3 * need:
            return False
        d = self._station_distance(pos)
        if d == 0.0:
            return False
        if target < self.n_victims:
            goal = self._xy(target)
            still_to_pay = octile(pos, goal) + RESCUE_COST_MAX + self._station_distance(goal)
            if self.body.battery < still_to_pay + ENERGY_MARGIN and self.body.battery < FULL_ENERGY - d - 1e-9:
                return True
        return self.body.battery < d * factor + ENERGY_MARGIN

    def _station_distance(self, pos: tuple[int, int], refresh: bool = True) -> float:
        # The estimate rules are advisory (the safe-return rule is the guarantee): refresh them now and then.
        stale_ok = self.body.steps - self._field_at < 15
        if self._station_field is None or (refresh and self._field_dirty and not stale_ok):
            self._field_at = self.body.steps
            stations = [self._xy(s) for s in range(self.n_victims, len(self.targets_xy))]
            self._station_field = distance_field(self.known.obstacles(), stations)
            self._field_dirty = False
        return float(self._station_field[pos[1], pos[0]])

    def _nearest_station(self, pos: tuple[int, int]) -> int | None:
        best, best_d = None, float("inf")
        obstacles = self.known.obstacles()
        for s in sorted(range(self.n_victims, len(self.targets_xy)), key=lambda s: octile(pos, self._xy(s)))[:4]:
            d = astar(obstacles, pos, self._xy(s)).length
            if d < best_d:
                best, best_d = s, d
        return best

    # ----------------------------------------------------------------- helpers

    def _xy(self, target: int) -> tuple[int, int]:
        x, y = self.targets_xy[target]
        return int(x), int(y)

    def _event(self, kind: str, target: int, path_length: float = 0.0, reason: str = "") -> RobotEvent:
        return RobotEvent(kind, target, self.body.position, self.body.battery, self.body.steps, path_length, reason)

    def take_new_obstacles(self) -> list[tuple[int, int]]:
        out, self.new_obstacles = self.new_obstacles, []
        return out
