"""Distances on a robot's known map: optimistic ones (unknown cells taken as free), ones over cells seen free (the
hard rule's way home), and the station matrices its hops are planned on, under the robot's move rule.

Pure logic over the executor's known map; the fields are cached: `_safe_field` over cells seen free (stale values
only overestimate: cells only ever become known free), the optimistic ones per known-obstacle version (recomputed
when an obstacle is learnt)."""

from __future__ import annotations

import heapq
import math
from typing import TYPE_CHECKING

import numpy as np

from common.pathfinding import PathResult, astar
from common.world import MOVE_COSTS, MOVES, distance_field

if TYPE_CHECKING:
    from robot.executor import TaskExecutor


#: A move the learned pathfinder proposes is taken only when it starts a shortest way to the leg's target on the known
#: map (`KnownDistances.steered_move`), to within this much: the policy chooses among the equally short moves and does
#: not wander off what the robot and the fleet already know (docs/energy.md, "The robot's side"). Otherwise the robot
#: takes the known map's best move.
POLICY_DETOUR_TOLERANCE = 0.0
#: On that known map a move into a cell nobody has seen free costs this many times its length: at equal or nearly
#: equal length the robot walks where the fleet has been.
UNKNOWN_STEER_COST = 1.2
#: `KnownDistances.steer_field` is recomputed at least every this many moves (cells seen free since make it stale).
STEER_REFRESH = 4


def weighted_field(cells: np.ndarray, source: tuple[int, int], unknown_cost: float, corner_cutting: bool
                   ) -> np.ndarray:
    """Dijkstra from `source` on a known map (-1 unknown, 0 free, 1 obstacle) under the move rule (unknown cells taken
    as free; a diagonal's two sides not obstacles unless `corner_cutting`), a move into an unknown cell costing
    `unknown_cost` times its length. The value at a cell is the cost of the way from it to `source`: each move on the
    way pays for the cell it enters, the way a robot walking there pays."""
    h, w = cells.shape
    grid = cells.tolist()
    dist: list[list[float]] = np.full((h, w), np.inf).tolist()
    sx, sy = int(source[0]), int(source[1])
    if grid[sy][sx] == 1:
        return np.asarray(dist)
    dist[sy][sx] = 0.0
    heap = [(0.0, sx, sy)]
    moves = [(int(dx), int(dy), float(MOVE_COSTS[k]), bool(dx and dy)) for k, (dx, dy) in enumerate(MOVES)]
    pop, push = heapq.heappop, heapq.heappush
    while heap:
        d, x, y = pop(heap)
        if d > dist[y][x]:
            continue
        # Walking from a neighbour into (x, y): it pays for entering (x, y).
        enter = unknown_cost if grid[y][x] == -1 else 1.0
        for dx, dy, cost, diagonal in moves:
            nx, ny = x + dx, y + dy
            if 0 <= nx < w and 0 <= ny < h and grid[ny][nx] != 1 and (
                    corner_cutting or not diagonal or (grid[y][nx] != 1 and grid[ny][x] != 1)):
                nd = d + cost * enter
                if nd < dist[ny][nx]:
                    dist[ny][nx] = nd
                    push(heap, (nd, nx, ny))
    return np.asarray(dist)


def _cost_to_go(field: np.ndarray, pos: tuple[int, int], action: int) -> float:
    """A move's length plus the way on from the cell it enters, on `field`."""
    dx, dy = MOVES[action]
    return float(MOVE_COSTS[action]) + float(field[pos[1] + dy, pos[0] + dx])


class KnownDistances:
    """The executor's distance questions on what it has sensed, and their caches."""

    def __init__(self, ex: TaskExecutor) -> None:
        self.ex = ex
        self._safe_field: np.ndarray | None = None
        self.safe_dirty = True  # cells were sensed free since `_safe_field` was computed
        self._opt_field: np.ndarray | None = None
        self._opt_version = -1
        self._target_fields: dict[int, tuple[int, np.ndarray]] = {}
        self._steer: tuple[tuple, np.ndarray] | None = None

    def field(self, blocked: np.ndarray, sources: list[tuple[int, int]]) -> np.ndarray:
        """`distance_field` under this robot's move rule."""
        return distance_field(blocked, sources, corner_cutting=self.ex.corner_cutting)

    def astar(self, blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> PathResult:
        """`astar` under this robot's move rule."""
        return astar(blocked, start, goal, corner_cutting=self.ex.corner_cutting)

    def station_ids(self) -> range:
        return range(self.ex.n_victims, len(self.ex.targets_xy))

    def station_rows(self) -> tuple[np.ndarray, np.ndarray]:
        xy = self.ex.targets_xy[self.ex.n_victims:]
        return xy[:, 1], xy[:, 0]

    def target_field(self, target: int) -> np.ndarray:
        """Optimistic path lengths from every cell to `target` (cached per known-obstacle version)."""
        cached = self._target_fields.get(target)
        if cached is None or cached[0] != self.ex.known.version:
            if len(self._target_fields) > 64:
                self._target_fields.clear()
            cached = (self.ex.known.version, self.field(self.ex.known.obstacles(), [self.xy(target)]))
            self._target_fields[target] = cached
        return cached[1]

    def steer_field(self, target: int, unknown_cost: float) -> np.ndarray:
        """Path lengths to `target` on the known map where a move into a cell not yet seen free costs `unknown_cost`
        times its length (obstacles blocked): what the robot steers by, preferring ways the robot or the fleet has
        seen over the unknown at equal length. Cached per known-obstacle version and leg; refreshed every
        `STEER_REFRESH` moves for the cells seen free since."""
        key = (target, self.ex.known.version, self.ex.body.steps // STEER_REFRESH, unknown_cost)
        if self._steer is None or self._steer[0] != key:
            self._steer = (key, weighted_field(self.ex.known.cells, self.xy(target), unknown_cost,
                                               self.ex.corner_cutting))
        return self._steer[1]

    def steered_move(self, pos: tuple[int, int], target: int, proposed: int) -> int:
        """`proposed` (an allowed move) when it starts a way to `target` within `POLICY_DETOUR_TOLERANCE` of the
        shortest on the known map with cells not seen free at `UNKNOWN_STEER_COST`; else the first move of the
        shortest (`proposed` when no allowed move leads anywhere)."""
        field = self.steer_field(target, UNKNOWN_STEER_COST)
        best, best_cost = self._cheapest(pos, field)
        if best is None or _cost_to_go(field, pos, proposed) <= best_cost + POLICY_DETOUR_TOLERANCE + 1e-9:
            return proposed
        return best

    def cheapest_move(self, pos: tuple[int, int], target: int, unknown_cost: float) -> int | None:
        """The allowed move that starts the cheapest way to `target` when a move into a cell not seen free costs
        `unknown_cost` times its length (`steer_field`); None when no allowed move leads anywhere."""
        return self._cheapest(pos, self.steer_field(target, unknown_cost))[0]

    def _cheapest(self, pos: tuple[int, int], field: np.ndarray) -> tuple[int | None, float]:
        """The allowed move from `pos` that starts the cheapest way on `field`, and that way's cost; (None, inf) when
        no allowed move leads anywhere."""
        best, best_cost = None, math.inf
        for action in range(len(MOVES)):
            if self.ex.known.allows(pos, action, self.ex.corner_cutting):
                cost = _cost_to_go(field, pos, action)
                if cost < best_cost - 1e-12:
                    best, best_cost = action, cost
        return (best, best_cost) if math.isfinite(best_cost) else (None, math.inf)

    def without_bad(self, per_station: np.ndarray) -> np.ndarray:
        out = np.array(per_station, dtype=np.float64)
        for s in self.ex.task_bad_stations:
            out[s - self.ex.n_victims] = np.inf
        return out

    def known_station_matrix(self) -> np.ndarray:
        """Path lengths between stations over cells seen free (inf where no such way is known)."""
        rows = self.station_rows()
        blocked = self.ex.known.not_known_free()
        matrix = np.stack([self.field(blocked, [self.xy(s)])[rows] for s in self.station_ids()])
        for s in self.ex.task_bad_stations:
            matrix[:, s - self.ex.n_victims] = np.inf
        return matrix

    def station_matrix(self) -> np.ndarray:
        """Optimistic path lengths between every pair of stations on the known map."""
        rows = self.station_rows()
        matrix = np.stack([self.target_field(s)[rows] for s in self.station_ids()])
        for s in self.ex.task_bad_stations:  # no hop into a station the tether did not reach
            matrix[:, s - self.ex.n_victims] = np.inf
        return matrix

    def opt_home(self, pos: tuple[int, int]) -> float:
        if self._opt_field is None or self._opt_version != self.ex.known.version:
            stations = [self.xy(s) for s in self.station_ids()]
            self._opt_field = self.field(self.ex.known.obstacles(), stations)
            self._opt_version = self.ex.known.version
        return float(self._opt_field[pos[1], pos[0]])

    def nearest_station_by_estimate(self) -> int | None:
        pos = self.ex.body.position
        field_here = self.field(self.ex.known.obstacles(), [pos])[self.station_rows()]
        return self.ex.n_victims + int(np.argmin(field_here)) if np.isfinite(field_here).any() else None

    def safe_distance(self, pos: tuple[int, int], fresh: bool, raw: bool = False) -> float:
        """The way home over cells seen free (the hard rule's), from this robot's first charge on. Before it, inf
        even where other robots' cells already join it to a station: the rule's invariant (that much energy is
        left) is made by a charge, and a robot that had walked farther than that way would run dry on it."""
        if not self.ex.tethered or (self.ex.expedition and not raw):
            return math.inf  # `raw`: the way back an expedition still has, though its rules are the first walk's
        if self._safe_field is None or (fresh and self.safe_dirty):
            stations = [self.xy(s) for s in self.station_ids()]
            if not any(self.ex.known.cells[y, x] == 0 for x, y in stations):
                return math.inf  # no station seen yet: no way home over seen cells (and no search to pay for)
            self._safe_field = self.field(self.ex.known.not_known_free(), stations)
            self.safe_dirty = False
        return float(self._safe_field[pos[1], pos[0]])

    def at_station(self) -> int | None:
        pos = self.ex.body.position
        for s in self.station_ids():
            if self.xy(s) == pos:
                return s
        return None

    def xy(self, target: int) -> tuple[int, int]:
        x, y = self.ex.targets_xy[target]
        return int(x), int(y)
