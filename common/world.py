"""The disaster area: grid maps, points of interest, the move rule, energy rules and the sensor.

Pure logic only: no I/O except `load_map` (its readers are common.maps'). The conventions used everywhere in bjot
(grids, positions, the 8 moves and sensor bits, the move rule, costs): docs/contract.md §8, "Conventions".
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from common import wire
from common.errors import InfeasibleError, MapError
from common.maps import crop_grid, downsample_grid, read_map
from common.names import MAP_KINDS

if TYPE_CHECKING:
    from common.config import MissionConfig

FULL_ENERGY = 100.0
RESCUE_COST_MIN = 10.0
RESCUE_COST_MAX = 20.0
SQRT2 = math.sqrt(2.0)

#: (dx, dy) of the 8 moves, in action order: N, NE, E, SE, S, SW, W, NW.
MOVES: tuple[tuple[int, int], ...] = ((0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1))
MOVES_ARRAY = np.array(MOVES, dtype=np.int64)
MOVE_COSTS = np.array([SQRT2 if dx and dy else 1.0 for dx, dy in MOVES], dtype=np.float64)
#: For each move, the two moves whose cells it passes: a diagonal k (odd) passes its orthogonal neighbours k - 1
#: and k + 1 (NE passes N and E); a straight move passes only its own destination (both entries k).
_SIDE_A = np.array([k - 1 if k % 2 else k for k in range(8)], dtype=np.int64)
_SIDE_B = np.array([(k + 1) % 8 if k % 2 else k for k in range(8)], dtype=np.int64)

# --------------------------------------------------------------------------- sensing and moves


def sense(grid: np.ndarray, pos: tuple[int, int]) -> np.ndarray:
    """The 8-neighbour sensor: one uint8 per move, 1 where the neighbour is an obstacle or off the map."""
    h, w = grid.shape
    x, y = pos
    bits = np.ones(8, dtype=np.uint8)
    for k, (dx, dy) in enumerate(MOVES):
        nx, ny = x + dx, y + dy
        if 0 <= nx < w and 0 <= ny < h:
            bits[k] = grid[ny, nx]
    return bits


def move_allowed(grid: np.ndarray, x: int, y: int, action: int, corner_cutting: bool = False) -> bool:
    """Whether move `action` from cell (x, y) is allowed on `grid` (nonzero = obstacle): its destination free and
    inside the map and, for a diagonal without `corner_cutting`, both orthogonal cells it passes too."""
    if not 0 <= int(action) < 8:
        raise ValueError(f"action must be in 0..7, got {action!r}")
    h, w = grid.shape
    dx, dy = MOVES[action]
    nx, ny = int(x) + dx, int(y) + dy
    if not (0 <= nx < w and 0 <= ny < h) or grid[ny, nx]:
        return False
    if dx and dy and not corner_cutting:
        # Both sides lie inside the map when the start and the destination do.
        return not grid[int(y), nx] and not grid[ny, int(x)]
    return True


def allowed_actions(bits: np.ndarray, corner_cutting: bool = False) -> np.ndarray:
    """The moves the rule allows from the 8 sensor bits (1 = obstacle or off the map): bool (..., 8), batched
    over leading axes. The bits of a diagonal's two orthogonal neighbours are bits of the same reading, so the
    mask needs nothing beyond the sensor."""
    free = np.asarray(bits) == 0
    if free.shape[-1:] != (8,):
        raise ValueError(f"sensor bits must have 8 entries on the last axis, got shape {free.shape}")
    if corner_cutting:
        return free
    return free & free[..., _SIDE_A] & free[..., _SIDE_B]


def move_cost(action: int) -> float:
    """Energy (and path length) of one move."""
    return float(MOVE_COSTS[action])


def octile(a: tuple[int, int] | np.ndarray, b: tuple[int, int] | np.ndarray) -> float:
    """Octile distance: the shortest 8-connected path length with no obstacles."""
    dx, dy = abs(int(a[0]) - int(b[0])), abs(int(a[1]) - int(b[1]))
    return (SQRT2 - 1.0) * min(dx, dy) + max(dx, dy)


def euclidean(a: tuple[int, int] | np.ndarray, b: tuple[int, int] | np.ndarray) -> float:
    return math.hypot(float(a[0]) - float(b[0]), float(a[1]) - float(b[1]))


def rescue_cost(seed: int, victim_id: int) -> float:
    """The energy one rescue of `victim_id` costs, U[10, 20], the same in every process for a seed."""
    rng = np.random.default_rng([int(seed), 0x5E5C, int(victim_id)])
    return float(rng.uniform(RESCUE_COST_MIN, RESCUE_COST_MAX))


# --------------------------------------------------------------------------- distances


def distance_field(grid: np.ndarray, sources: Iterable[tuple[int, int]], *, corner_cutting: bool = False
                   ) -> np.ndarray:
    """Shortest path length (octile costs, the move rule) from the nearest source to every cell; inf if unreachable.

    The rule is symmetric (a diagonal passes the same two cells both ways), so this is also the length from every
    cell to its nearest source."""
    h, w = grid.shape
    # Plain Python lists, not numpy indexing, in the loop: the same Dijkstra and the same sums, several times faster
    # (the robot's executor asks for fields at most steps).
    free = (np.asarray(grid) == 0).tolist()
    dist: list[list[float]] = np.full((h, w), np.inf).tolist()
    heap: list[tuple[float, int, int]] = []
    for x, y in sources:
        if free[y][x]:
            dist[y][x] = 0.0
            heap.append((0.0, int(x), int(y)))
    heapq.heapify(heap)
    moves = [(int(dx), int(dy), float(MOVE_COSTS[k]), bool(dx and dy)) for k, (dx, dy) in enumerate(MOVES)]
    pop, push = heapq.heappop, heapq.heappush
    while heap:
        d, x, y = pop(heap)
        if d > dist[y][x]:
            continue
        row = free[y]
        for dx, dy, cost, diagonal in moves:
            nx, ny = x + dx, y + dy
            if 0 <= nx < w and 0 <= ny < h and free[ny][nx] and (
                    corner_cutting or not diagonal or (row[nx] and free[ny][x])):
                nd = d + cost
                if nd < dist[ny][nx]:
                    dist[ny][nx] = nd
                    push(heap, (nd, nx, ny))
    return np.array(dist, dtype=np.float64).reshape(h, w)


def distance_fields(grid: np.ndarray, points: Sequence[tuple[int, int]], *, corner_cutting: bool = False
                    ) -> np.ndarray:
    """`distance_field(grid, [p], corner_cutting=...)` for every point p at once, shape (len(points), H, W).

    Instead of one Python Dijkstra per point (the AP re-plans with ~60 fields), sweeps vectorised over the points:
    rows top to bottom (each cell takes its three upper neighbours plus the move cost and, without corner
    cutting, then one straight step along its row), bottom to top, then columns left to right and right to left,
    until a whole round changes nothing (a line that nothing new reaches is skipped). Each relaxation follows an
    allowed move (a diagonal whose sides are blocked costs inf, unless `corner_cutting`) and adds its cost to the
    value it comes from, and the sweep stops only when no allowed move improves any cell: Bellman's condition,
    so the fields equal `distance_field`'s (same sums along a shortest path, in path order)."""
    free = np.asarray(grid) == 0
    h, w = free.shape
    d = np.full((len(points), h, w), np.inf)
    for i, (x, y) in enumerate(points):
        if free[y, x]:
            d[i, y, x] = 0.0
    diag = float(MOVE_COSTS[1])
    along = not corner_cutting

    def line_costs(line_free: np.ndarray, prev_free: np.ndarray) -> tuple:
        """Costs of the moves into each cell of a line: the diagonal from the previous line's cell before (into
        cells 1..) and after (into cells ..-2), whose two sides are the previous line's cell in the same column and
        the cell of this line the move comes from the side of; the straight move from the previous line; a straight
        move along this line. inf where the rule forbids the move (an obstacle cell, a blocked side)."""
        into = np.where(line_free, 1.0, np.inf)
        if corner_cutting:
            before = np.where(line_free[1:], diag, np.inf)
            after = np.where(line_free[:-1], diag, np.inf)
        else:
            before = np.where(line_free[1:] & prev_free[1:] & line_free[:-1], diag, np.inf)
            after = np.where(line_free[:-1] & prev_free[:-1] & line_free[1:], diag, np.inf)
        return before, after, into, into

    def relax_from(line: np.ndarray, prev: np.ndarray, costs: tuple) -> np.ndarray | None:
        """One row (or column) from the one before it: straight (+1) and both diagonals (+sqrt 2 where allowed),
        then, without corner cutting, one straight move along the line itself each way (a path that turns round
        a corner it may not cut takes one such step per line: without it, each would cost a round; with corner
        cutting such turns are rare and the step costs more than it saves). Returns which of its cells (any
        field) improved, or None."""
        cand = prev + costs[2]  # the straight move: +1 into free cells, inf into obstacles
        np.minimum(cand[:, 1:], prev[:, :-1] + costs[0], out=cand[:, 1:])
        np.minimum(cand[:, :-1], prev[:, 1:] + costs[1], out=cand[:, :-1])
        if along:
            np.minimum(cand, line, out=cand)
            along_fwd = cand[:, :-1] + costs[3][1:]
            along_back = cand[:, 1:] + costs[3][:-1]
            np.minimum(cand[:, 1:], along_fwd, out=cand[:, 1:])
            np.minimum(cand[:, :-1], along_back, out=cand[:, :-1])
        better = cand < line
        if better.any():
            line[better] = cand[better]
            return better.any(axis=0)
        return None

    # The diagonal costs depend only on the map: computed once per line and direction, not once per round.
    down = [line_costs(free[y], free[y - 1]) if y > 0 else () for y in range(h)]
    up = [line_costs(free[y], free[y + 1]) if y < h - 1 else () for y in range(h)]
    right = [line_costs(free[:, x], free[:, x - 1]) if x > 0 else () for x in range(w)]
    left = [line_costs(free[:, x], free[:, x + 1]) if x < w - 1 else () for x in range(w)]
    # A line relaxed from a neighbour line that has not changed since the last time cannot improve (its own values
    # only fell since), so each line keeps a version, bumped when any of its cells improves, and each (line,
    # direction) the neighbour's version it last used: later rounds skip the lines nothing new reaches. The
    # relaxations that run are the same as without the skip, in the same order: the same fields, bit for bit.
    row_version = [0] * h
    col_version = [0] * w
    used = {name: [-1] * n for name, n in (("down", h), ("up", h), ("right", w), ("left", w))}

    def rows(order: range, step: int, name: str, costs: list) -> bool:
        seen, changed = used[name], False
        for y in order:
            v = row_version[y - step]
            if seen[y] == v:
                continue
            seen[y] = v
            cols = relax_from(d[:, y], d[:, y - step], costs[y])
            if cols is not None:
                changed = True
                row_version[y] += 1
                for x in np.flatnonzero(cols).tolist():
                    col_version[x] += 1
        return changed

    def cols(order: range, step: int, name: str, costs: list) -> bool:
        seen, changed = used[name], False
        for x in order:
            v = col_version[x - step]
            if seen[x] == v:
                continue
            seen[x] = v
            rows_hit = relax_from(d[:, :, x], d[:, :, x - step], costs[x])
            if rows_hit is not None:
                changed = True
                col_version[x] += 1
                for y in np.flatnonzero(rows_hit).tolist():
                    row_version[y] += 1
        return changed

    changed = True
    while changed:
        changed = rows(range(1, h), 1, "down", down)
        changed |= rows(range(h - 2, -1, -1), -1, "up", up)
        changed |= cols(range(1, w), 1, "right", right)
        changed |= cols(range(w - 2, -1, -1), -1, "left", left)
    return d


def largest_free_component(grid: np.ndarray, *, corner_cutting: bool = False) -> np.ndarray:
    """Boolean mask of the largest set of free cells connected under the move rule (ties: the first found in
    row-major order). Without corner cutting two free cells touching only at a corner, between two obstacles,
    are not connected."""
    h, w = grid.shape
    label = np.full((h, w), -1, dtype=np.int64)
    best_label, best_size, current = -1, 0, 0
    for y0 in range(h):
        for x0 in range(w):
            if grid[y0, x0] or label[y0, x0] >= 0:
                continue
            stack = [(x0, y0)]
            label[y0, x0] = current
            size = 0
            while stack:
                x, y = stack.pop()
                size += 1
                for dx, dy in MOVES:
                    nx, ny = x + dx, y + dy
                    if 0 <= nx < w and 0 <= ny < h and not grid[ny, nx] and label[ny, nx] < 0 and (
                            corner_cutting or not (dx and dy) or not (grid[y, nx] or grid[ny, x])):
                        label[ny, nx] = current
                        stack.append((nx, ny))
            if size > best_size:
                best_label, best_size = current, size
            current += 1
    return label == best_label


# --------------------------------------------------------------------------- generators


def generate_map(kind: str, size: int | tuple[int, int], seed: int, density: float = 0.2) -> np.ndarray:
    """A seeded map: 'rubble' (collapsed blocks and debris), 'city' (streets, blocked segments) or 'random'.

    `size` is the side of a square map or (width, height); `density` is the target obstacle fraction.
    """
    width, height = (size, size) if isinstance(size, int) else size
    if kind not in MAP_KINDS:
        raise MapError(f"unknown map kind {kind!r}; expected one of {', '.join(MAP_KINDS)}")
    if width < 4 or height < 4:
        raise MapError(f"map size {width}x{height} is too small (at least 4x4)")
    if not 0.0 <= density < 0.6:
        raise MapError(f"map density {density} outside [0, 0.6)")
    rng = np.random.default_rng([int(seed), 0x3A9])
    grid = np.zeros((height, width), dtype=np.uint8)
    if kind == "random":
        grid[:] = rng.random((height, width)) < density
    elif kind == "rubble":
        _rubble(grid, rng, density)
    else:
        _city(grid, rng, density)
    return grid


def _rubble(grid: np.ndarray, rng: np.random.Generator, density: float) -> None:
    """Collapsed buildings (rectangles, some L-shaped and hollow) plus scattered debris."""
    h, w = grid.shape
    target = density * h * w
    debris_share = 0.3
    attempts = 0
    while grid.sum() < target * (1 - debris_share) and attempts < 10_000:
        attempts += 1
        bw, bh = int(rng.integers(2, max(3, w // 8) + 1)), int(rng.integers(2, max(3, h // 8) + 1))
        x, y = int(rng.integers(0, w - bw + 1)), int(rng.integers(0, h - bh + 1))
        shape = rng.random()
        if shape < 0.6:
            grid[y : y + bh, x : x + bw] = 1
        elif shape < 0.85:  # an L: two walls of a collapsed room (a concave trap)
            grid[y : y + bh, x] = 1
            grid[y + bh - 1, x : x + bw] = 1
        else:  # a U
            grid[y : y + bh, x] = 1
            grid[y : y + bh, x + bw - 1] = 1
            grid[y + bh - 1, x : x + bw] = 1
    free = np.argwhere(grid == 0)
    n_debris = max(0, int(target - grid.sum()))
    if n_debris and len(free):
        pick = free[rng.choice(len(free), size=min(n_debris, len(free)), replace=False)]
        grid[pick[:, 0], pick[:, 1]] = 1


def _city(grid: np.ndarray, rng: np.random.Generator, density: float) -> None:
    """City blocks separated by streets; some street segments blocked by rubble."""
    h, w = grid.shape
    block, street = max(3, min(w, h) // 8), 2
    period = block + street
    for by in range(0, h, period):
        for bx in range(0, w, period):
            if rng.random() < 0.85:
                grid[by : by + block, bx : bx + block] = 1
    # Block some street segments, and knock some gaps into blocks.
    n_blocked = int(density * (w + h) / 2)
    for _ in range(n_blocked):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        grid[y : y + 1 + int(rng.integers(0, 2)), x : x + 1 + int(rng.integers(0, 2))] = 1
    for _ in range(int(0.02 * w * h)):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        grid[y, x] = 0


# --------------------------------------------------------------------------- loading


#: The largest map side bjot accepts, and the most cells a mission runs on: the generator's largest map
#: (world.size <= 1024). Beyond that a mission's distance fields take minutes; world.crop and
#: world.downsample cut a bigger map down (docs/maps.md).
MAX_MAP_SIDE = 4096
MAX_MAP_CELLS = 1024 * 1024
_SHRINK_HINT = ("cut it with world.crop = [x, y, width, height] or scale it with world.downsample = N "
                "(e.g. --set world.downsample=2; docs/maps.md)")


def load_map(path: str | Path, crop: Sequence[int] | None = None, downsample: int = 1) -> np.ndarray:
    """Load a map file (Moving AI .map, ROS .yaml/.pgm, .npy, .png: common.maps), then crop it to
    (x, y, width, height) and downsample it by an integer factor, in that order; raises MapError."""
    return prepare_grid(read_map(path).grid, crop=crop, downsample=downsample, source=str(path))


def prepare_grid(grid: np.ndarray, crop: Sequence[int] | None = None, downsample: int = 1,
                 source: str = "map") -> np.ndarray:
    """`grid` cut to `crop`, then each `downsample` x `downsample` block made one cell (blocked if any of its
    cells is), then checked by `validate_grid`."""
    arr = np.asarray(grid)
    if crop is not None:
        if len(crop) != 4:
            raise MapError(f"{source}: world.crop {list(crop)} must be [x, y, width, height]")
        arr = crop_grid(arr, (int(crop[0]), int(crop[1]), int(crop[2]), int(crop[3])), source=source)
    if downsample != 1:
        arr = downsample_grid(arr, int(downsample))
    return validate_grid(arr, source=source)


def validate_grid(arr: np.ndarray, source: str = "map") -> np.ndarray:
    """Check a grid array and return it as uint8 0/1; raises MapError naming the problem (an over-large map
    with the options that shrink it; a map with no free cell as such, before any PoI is placed)."""
    if not isinstance(arr, np.ndarray) or arr.ndim != 2:
        raise MapError(f"{source}: a map must be a 2-D array, got shape {getattr(arr, 'shape', None)}")
    h, w = arr.shape
    if h < 4 or w < 4:
        raise MapError(f"{source}: map size {w}x{h} is smaller than 4x4")
    if h > MAX_MAP_SIDE or w > MAX_MAP_SIDE:
        raise MapError(f"{source}: map size {w}x{h} is larger than {MAX_MAP_SIDE} a side: {_SHRINK_HINT}")
    if h * w > MAX_MAP_CELLS:
        raise MapError(f"{source}: map size {w}x{h} has {h * w} cells, more than a mission runs on "
                       f"({MAX_MAP_CELLS}): {_SHRINK_HINT}")
    if arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.number):
            raise MapError(f"{source}: map dtype {arr.dtype} is not numeric")
        values = np.unique(arr)
        if not set(values.tolist()) <= {0, 1}:
            raise MapError(f"{source}: map cells must be 0 (free) or 1 (obstacle), found {values[:5].tolist()}")
    grid = arr.astype(np.uint8)
    if not (grid == 0).any():
        raise MapError(f"{source}: the map has no free cell (every cell is an obstacle)")
    return grid


def save_map_png(grid: np.ndarray, path: str | Path) -> None:
    """Write a grid as a black (obstacle) / white (free) PNG that `load_map` reads back."""
    from PIL import Image

    Image.fromarray(np.where(grid > 0, 0, 255).astype(np.uint8), mode="L").save(path)


# --------------------------------------------------------------------------- PoIs and worlds


@dataclass(frozen=True)
class World:
    """A mission's ground truth: the grid, victims, charging stations and robot start cells."""

    grid: np.ndarray
    victims: np.ndarray  # (V, 2) int64 (x, y)
    stations: np.ndarray  # (S, 2) int64 (x, y)
    robot_starts: np.ndarray  # (R, 2) int64 (x, y)
    seed: int
    #: The move rule of this world (see the module docstring): everything that has the World takes it from here.
    corner_cutting: bool = False

    @property
    def width(self) -> int:
        return int(self.grid.shape[1])

    @property
    def height(self) -> int:
        return int(self.grid.shape[0])

    def targets(self) -> np.ndarray:
        """Positions of every target id: victims first (ids 0..V-1), then stations (V..V+S-1)."""
        return np.concatenate([self.victims, self.stations]).astype(np.int64)

    def rescue_cost(self, victim_id: int) -> float:
        return rescue_cost(self.seed, victim_id)


#: A victim must lie within this path length of a station so that station → victim → rescue → station
#: fits in one full battery with a margin: 2 * 32 + 20 = 84 < 100.
MAX_VICTIM_STATION_DISTANCE = 32.0


def place_pois(
    grid: np.ndarray, n_victims: int, n_stations: int, n_robots: int, seed: int, *, corner_cutting: bool = False
) -> World:
    """Place stations (spread out), victims (each within reach of a station) and robot starts.

    All lie in the largest connected free component, distances under the move rule `corner_cutting` (which the
    World keeps). Raises InfeasibleError if they cannot.
    """
    for name, n, lo in (("victims", n_victims, 0), ("stations", n_stations, 1), ("robots", n_robots, 1)):
        if n < lo:
            raise InfeasibleError(f"number of {name} is {n}; at least {lo} needed")
    rng = np.random.default_rng([int(seed), 0x901])
    component = largest_free_component(grid, corner_cutting=corner_cutting)
    cells = np.argwhere(component)[:, ::-1]  # (x, y)
    needed = n_victims + n_stations + n_robots
    if len(cells) < needed:
        raise InfeasibleError(f"the largest free area has {len(cells)} cells, fewer than the {needed} PoIs and robots")
    # Stations: farthest-point sampling over the component's path distances, from a random start.
    stations = [tuple(cells[rng.integers(len(cells))])]
    field = distance_field(grid, stations, corner_cutting=corner_cutting)
    for _ in range(n_stations - 1):
        masked = np.where(component, field, -1.0)
        y, x = np.unravel_index(int(np.argmax(masked)), masked.shape)
        stations.append((int(x), int(y)))
        field = np.minimum(field, distance_field(grid, [(int(x), int(y))], corner_cutting=corner_cutting))
    station_set = set(stations)
    reachable = component & (field <= MAX_VICTIM_STATION_DISTANCE)
    candidates = [tuple(c) for c in np.argwhere(reachable)[:, ::-1] if tuple(c) not in station_set]
    if len(candidates) < n_victims + n_robots:
        raise InfeasibleError(
            f"only {len(candidates)} free cells lie within {MAX_VICTIM_STATION_DISTANCE} of a station; "
            f"{n_victims} victims and {n_robots} robots need more (add stations or lower the density)"
        )
    order = rng.permutation(len(candidates))
    victims = [candidates[i] for i in order[:n_victims]]
    robots = [candidates[i] for i in order[n_victims : n_victims + n_robots]]
    as_array = lambda pts: np.array(pts, dtype=np.int64).reshape(-1, 2)  # noqa: E731
    return World(grid=grid, victims=as_array(victims), stations=as_array(stations),
                 robot_starts=as_array(robots), seed=int(seed), corner_cutting=bool(corner_cutting))


def scan_pois(world: World, version: int = 1) -> wire.PoiMessage:
    """The PoI message of a world (what the scanner publishes): victims then stations, as uint16 (x, y)."""
    return wire.PoiMessage(version=version, width=world.width, height=world.height,
                           victims=world.victims.astype(np.uint16), stations=world.stations.astype(np.uint16))


def build_world(cfg: MissionConfig) -> World:
    """The mission's world, rebuilt identically in every process from the config (no map crosses the network)."""
    w = cfg.world
    # crop and downsample apply to a map file before anything else: every process gets the same grid
    grid = (load_map(w.map, crop=w.crop, downsample=w.downsample) if w.map
            else prepare_grid(generate_map(w.kind, w.size, cfg.seed, w.density), crop=w.crop,
                              downsample=w.downsample, source=f"generated {w.kind} map"))
    return place_pois(grid, cfg.victims, cfg.n_stations, cfg.robots, cfg.seed, corner_cutting=w.corner_cutting)
