"""The walk to a first station obeys an energy rule too: no robot runs dry, from its first move (docs/energy.md).

Maps where the straight line lies: perfect mazes (corridors of 1-3 cells), where the station nearest in a straight
line is often the farthest by path. The robot is sent to that station, the worst first choice, and must change its
mind in time."""

import math

import numpy as np
import pytest

from common.config import RobotConfig
from common.energy import RESERVE, reachable_at_start
from common.world import FULL_ENERGY, World, distance_field, octile
from policy.pathfinding import AStarReplanPathfinder
from robot.body import RobotBody
from robot.executor import TaskExecutor
from robot.first_walk import LAST_DITCH_RESERVE


def maze(cells: int, corridor: int, wall: int, seed: int) -> np.ndarray:
    """A perfect maze (one way between any two cells) carved by a seeded depth-first search."""
    rng = np.random.default_rng(seed)
    p = corridor + wall
    side = cells * p + wall
    grid = np.ones((side, side), dtype=np.uint8)
    seen = np.zeros((cells, cells), dtype=bool)

    def room(cx: int, cy: int) -> tuple[slice, slice]:
        return slice(wall + cy * p, wall + cy * p + corridor), slice(wall + cx * p, wall + cx * p + corridor)

    grid[room(0, 0)] = 0
    seen[0, 0] = True
    stack = [(0, 0)]
    while stack:
        cx, cy = stack[-1]
        nb = [(cx + dx, cy + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
              if 0 <= cx + dx < cells and 0 <= cy + dy < cells and not seen[cy + dy, cx + dx]]
        if not nb:
            stack.pop()
            continue
        nx, ny = nb[int(rng.integers(len(nb)))]
        seen[ny, nx] = True
        (y0, y1), (x0, x1) = sorted((cy, ny)), sorted((cx, nx))
        grid[wall + y0 * p: wall + y1 * p + corridor, wall + x0 * p: wall + x1 * p + corridor] = 0
        stack.append((nx, ny))
    return grid


def trap_case(seed: int) -> tuple[World, int] | None:
    """A robot start with a station within its battery on the true map, sent to the station nearest in a straight
    line; None when that station is also the nearest by path (no trap to test)."""
    rng = np.random.default_rng([seed, 7])
    grid = maze(int(rng.integers(6, 13)), int(rng.integers(1, 4)), 1, seed)
    free = np.argwhere(grid == 0)[:, ::-1]
    pts = free[rng.choice(len(free), size=5, replace=False)]
    stations, start = pts[:4], tuple(int(v) for v in pts[4])
    fields = [distance_field(grid, [tuple(map(int, s))]) for s in stations]
    by_path = [float(f[start[1], start[0]]) for f in fields]
    if min(by_path) + RESERVE > FULL_ENERGY:
        return None  # no station within the battery: the property does not promise a charge
    by_line = int(np.argmin([octile(start, s) for s in stations]))
    if by_path[by_line] <= min(by_path) + 1e-9:
        return None
    world = World(grid, np.zeros((0, 2), dtype=np.int64), stations.astype(np.int64),
                  np.array([start], dtype=np.int64), seed=seed)
    return world, by_line


def first_walk_executor(world: World, station: int) -> TaskExecutor:
    """Robot 0 of `world`, blind with A*, sent to `station` (a target id) as its first station."""
    h, w = world.grid.shape
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(w, h), world.targets(), 0, RobotConfig())
    ex.assign([station], 1)
    return ex


def walk_to_first_station(world: World, station: int) -> tuple[TaskExecutor, list, float]:
    ex = first_walk_executor(world, station)
    body = ex.body
    events, low = [], body.battery
    for _ in range(20_000):
        if not ex.busy or ex.stranded:
            break
        events += ex.step()
        low = min(low, body.battery)
    return ex, events, low


@pytest.mark.slow  # 58 walks through seeded mazes, ~30 s
def test_a_robot_with_a_station_within_its_battery_never_runs_dry():
    cases = [c for c in (trap_case(seed) for seed in range(160)) if c is not None]
    assert len(cases) >= 50, "the generator should give many traps"
    near, near_charged = 0, 0
    for world, station in cases:
        ex, events, low = walk_to_first_station(world, station)
        assert not ex.out_of_energy and low > 0, f"seed {world.seed}: ran dry on the way to a first station"
        assert ex.charges >= 1 or ex.stranded, f"seed {world.seed}: neither charged nor stopped"
        if ex.stranded:
            # it stopped with the reserve left (the last-ditch one, where it went on for the nearest), and says why
            assert ex.body.battery >= (LAST_DITCH_RESERVE if ex.last_ditches else RESERVE) - 1e-9
            assert any(e.kind == "stuck" and "stranded" in e.reason for e in events)
        start = tuple(int(v) for v in world.robot_starts[0])
        nearest = min(float(distance_field(world.grid, [tuple(map(int, s))])[start[1], start[0]])
                      for s in world.stations)
        if nearest <= 32.0:  # where a mission places robots: within 32 of a station
            near += 1
            near_charged += ex.charges >= 1
    # Not a promise (an online walk through a maze can cost more than the true path), but the rule must work: the
    # robots placed as a mission places them charge, by changing their mind in time (32 of 34 here, each sent to
    # the wrong station).
    assert near >= 30 and near_charged / near >= 0.9


def test_the_robot_changes_its_mind_when_the_way_grows_past_its_battery():
    # A wall between the robot and the station nearest in a straight line, a long way round; another station
    # within reach behind it.
    grid = np.zeros((30, 30), dtype=np.uint8)
    grid[0:29, 15] = 1  # a wall open only at the bottom row
    near_line = (17, 2)  # 3 cells in a straight line, about 55 by path
    behind = (2, 25)  # farther in a straight line, on the robot's side
    world = World(grid, np.zeros((0, 2), dtype=np.int64), np.array([near_line, behind]),
                  np.array([[13, 2]]), seed=0)
    body = RobotBody(world, 0)
    body.battery = 45.0  # the long way round does not fit; the station behind (about 23) does
    ex = TaskExecutor(body, AStarReplanPathfinder(30, 30), world.targets(), 0, RobotConfig())
    ex.assign([0], 1)
    for _ in range(2000):
        if not ex.busy or ex.stranded or ex.charges:
            break
        ex.step()
    assert ex.charges == 1 and body.position == behind and ex.first_station_changes >= 1
    assert not ex.out_of_energy


def test_no_station_within_the_battery_stops_the_robot_with_energy_left():
    grid = np.zeros((20, 20), dtype=np.uint8)
    grid[0:19, 10] = 1
    world = World(grid, np.zeros((0, 2), dtype=np.int64), np.array([[12, 1]]), np.array([[8, 1]]), seed=0)
    body = RobotBody(world, 0)
    body.battery = 20.0  # 4 cells in a straight line, about 38 round the wall
    ex = TaskExecutor(body, AStarReplanPathfinder(20, 20), world.targets(), 0, RobotConfig())
    ex.assign([0], 1)
    events = []
    for _ in range(500):
        if ex.stranded:
            break
        events += ex.step()
    assert ex.stranded and ex.state == "stuck" and not ex.out_of_energy
    assert body.battery >= RESERVE
    assert ex.step() == []  # it stays put


def test_reachable_at_start_follows_the_first_walk_and_the_tether():
    # Stations 0-1 are 40 apart (a hop), 1-2 60 (no hop); the robot starts 90 from station 0 and 200 from the rest.
    station_dist = np.array([[0, 40, 100], [40, 0, 60], [100, 60, 0]], dtype=float)
    start = np.array([[90.0, 130.0, 200.0]])
    victims = np.array([[10.0, 50, 110],  # fits from 0
                        [50.0, 10, 70],  # fits from 1 (reached by a hop)
                        [110.0, 70, 10]])  # fits only from 2: beyond the tether
    assert reachable_at_start(station_dist, start, victims, [FULL_ENERGY]).tolist() == [True, True, False]
    assert reachable_at_start(station_dist, start, victims, [80.0]).tolist() == [False, False, False]
    assert not reachable_at_start(station_dist, np.zeros((0, 3)), victims, []).any()


@pytest.mark.parametrize("battery", [30.0, 60.0, 100.0])
def test_first_station_choice_stays_within_the_battery(battery):
    from common.energy import charge_stop

    to_station = np.array([5.0, 40.0, 80.0])
    to_victim = np.array([60.0, 20.0, 5.0])  # the shortest detour is via station 2
    s = charge_stop(battery, math.inf, to_station, np.full(3, math.inf), to_victim)
    fits = [i for i in range(3) if to_station[i] + RESERVE <= battery]
    assert s in fits
    # Nothing behind a first walk: the AP picks a station near the nearest one (within 4 cells), not the one with
    # the shortest detour to the victim 75 cells farther off.
    assert s == 0


def test_the_fleets_map_does_not_stand_in_for_a_charge():
    """Other robots' cells can join an uncharged robot to a station over cells seen free, a way longer than its
    battery by the time they arrive. The hard rule's invariant (that much energy left) comes from a charge, so
    until its first one the robot keeps the first-walk rule: it changes its mind or stops, it never runs dry."""
    checked = 0
    for seed in range(60):
        case = trap_case(seed)
        if case is None:
            continue
        world, station = case
        body = RobotBody(world, 0)
        body.battery = 40.0
        h, w = world.grid.shape
        ex = TaskExecutor(body, AStarReplanPathfinder(w, h), world.targets(), 0, RobotConfig())
        ex.assign([station], 1)
        for step in range(5000):
            if not ex.busy or ex.stranded or ex.charges:
                break
            if step == 12:  # mid-walk, the fleet's map arrives: every cell
                ex.merge_knowledge(np.argwhere(world.grid == 1)[:, ::-1], np.argwhere(world.grid == 0)[:, ::-1])
            ex.step()
        assert not ex.out_of_energy and body.battery > 0, f"seed {seed}"
        assert ex.charges == 1 or ex.stranded, f"seed {seed}"
        checked += 1
    assert checked >= 15


def test_an_expedition_reaches_a_station_beyond_the_tether_one_way():
    """Station 2 lies 60 cells on: out of every tether (2 * 59 + 4 > 100), within one battery one way. The victim
    next to it fits only from there. A robot full at station 1 sets out one way, under the first-walk rule."""
    grid = np.zeros((10, 80), dtype=np.uint8)
    world = World(grid, victims=np.array([[72, 5]]), stations=np.array([[2, 5], [10, 5], [70, 5]]),
                  robot_starts=np.array([[9, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(80, 10), world.targets(), 1, RobotConfig())
    ex.assign([0], 1)
    events = []
    for _ in range(5000):
        if not ex.busy:
            break
        events += ex.step()
    assert ex.rescued == [0] and ex.expeditions == 1 and not ex.out_of_energy
    assert [e.target_id for e in events if e.kind == "charged"] == [2, 3], "charged at station 1, then at station 2"


def test_an_expedition_that_grows_past_the_battery_turns_back_while_it_can():
    """The same island, behind a wall that makes the one-way trip ~115 cells: the robot sets out on the estimate,
    learns the wall, turns to the station it left while that still fits, and refuses the victim; never dry."""
    grid = np.zeros((40, 80), dtype=np.uint8)
    grid[0:37, 40] = 1
    world = World(grid, victims=np.array([[72, 5]]), stations=np.array([[2, 5], [10, 5], [70, 5]]),
                  robot_starts=np.array([[9, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(80, 40), world.targets(), 1, RobotConfig())
    ex.assign([0], 1)
    events = []
    for _ in range(20000):
        if not ex.busy or ex.stranded:
            break
        events += ex.step()
    assert ex.rescued == [] and not ex.out_of_energy and not ex.stranded and ex.expeditions >= 1
    assert [e.code for e in events if e.kind == "unreachable"] == ["no_path"]
    assert min(e.battery for e in events) > 0


def test_a_station_in_a_closed_room_costs_the_walk_a_budget_not_the_battery():
    """The station nearest in a straight line sits just behind the wall of a big closed room whose only door is in
    the far corner: walking along the wall, the robot keeps learning one more wall cell, and the optimistic way
    stays a few cells long while the battery drains. Its walk budget for that station runs out and it turns to the
    other station, farther in a straight line but open, with most of its battery left."""
    grid = np.zeros((42, 42), dtype=np.uint8)
    grid[4:38, 20] = 1  # the room's west wall, right in front of the robot
    grid[4, 20:40] = grid[37, 20:40] = 1  # north and south walls
    grid[4:38, 39] = 1  # east wall
    grid[37, 38] = 0  # the door, in the far corner
    world = World(grid, np.zeros((0, 2), dtype=np.int64), np.array([[22, 20], [2, 20]]), np.array([[18, 20]]),
                  seed=0)
    body = RobotBody(world, 0)
    ex = TaskExecutor(body, AStarReplanPathfinder(42, 42), world.targets(), 0, RobotConfig())
    ex.assign([0], 1)
    for _ in range(3000):
        if not ex.busy or ex.stranded or ex.charges:
            break
        ex.step()
    assert ex.charges == 1 and body.position == (2, 20) and not ex.out_of_energy
    assert body.energy_used < 50.0, body.energy_used


def test_expeditions_for_one_victim_are_bounded_however_often_it_is_offered():
    """The AP may offer a victim again after each refusal (the robot stands elsewhere). Expeditions for it never
    go back to a station they left from, retry a station they turned back from only on a richer map and at most
    `MAX_TRIES_PER_STATION` times, and stop after a few: no ping-pong between two stations."""
    from robot.expedition import MAX_TRIES_PER_STATION

    grid = np.zeros((40, 80), dtype=np.uint8)
    grid[0:37, 40] = 1
    world = World(grid, victims=np.array([[72, 5]]), stations=np.array([[2, 5], [10, 5], [70, 5]]),
                  robot_starts=np.array([[9, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(80, 40), world.targets(), 1, RobotConfig())
    refusals = 0
    for version in range(1, 7):
        ex.assign([0], version)
        for _ in range(20000):
            if not ex.busy or ex.stranded:
                break
            refusals += sum(e.kind == "unreachable" for e in ex.step())
    assert refusals == 6 and not ex.out_of_energy and not ex.stranded
    assert 1 <= ex.expeditions <= MAX_TRIES_PER_STATION, ex.expeditions


def test_the_report_tells_a_victim_lost_by_the_fleet_from_one_out_of_reach():
    """Two victims given up with a tether proof that the true map confirms (no robot standing where it stood could
    hop to their station). One was reachable at the start: robot 1 began 20 cells from its station, a first walk
    its battery covers. The other sits by a station no robot could ever walk to. And when robot 1 was killed and
    never came back, what only it could reach was not the fleet's to lose."""
    from app.report import mission_outcome

    grid = np.zeros((10, 260), dtype=np.uint8)
    world = World(grid, victims=np.array([[4, 5], [112, 5], [252, 5]]),
                  stations=np.array([[2, 5], [110, 5], [250, 5]]), robot_starts=np.array([[3, 5], [130, 5]]), seed=0)
    proof = {"kind": "tether", "stations_reachable": [0], "reachable": False}
    lead = {"given_up": {"1": "beyond the tether", "2": "beyond the tether"},
            "given_up_proofs": {"1": proof, "2": proof}}
    both = [{"id": 0, "counters": {"rescued": [0]}}, {"id": 1, "counters": {"rescued": []}}]
    out = mission_outcome(world, lead, both, [0], {})
    assert out["given_up"]["1"]["refuted"] is False and out["given_up"]["2"]["refuted"] is False
    assert out["given_up"]["1"]["reachable_at_start"] and not out["given_up"]["2"]["reachable_at_start"]
    assert out["victims_given_up_reachable"] == [1] and out["victims_lost"] == []
    # The joint optimum: robot 0 serves station 0 (victim 0), robot 1 station 1 (victim 1); rescued 1 of those 2.
    assert out["victims_achievable_at_start"] == 2 and out["victims_lost_by_fleet"] == 1
    assert out["achievable_at_start"]["exact"] and out["achievable_at_start"]["assignment"] == {"0": [0], "1": [1]}
    killed = [both[0], {"id": 1, "counters": {"rescued": [], "from_state_file": True}}]
    gone = mission_outcome(world, lead, killed, [0], {})
    assert gone["victims_given_up_reachable"] == [] and gone["victims_lost_by_fleet"] == 0


@pytest.mark.parametrize("gap_row", [9, 14, 19, 24])
def test_an_expedition_past_its_point_of_no_return_keeps_moving(gap_row):
    """A wall close to the far station, found only after the point of no return: the expedition goes on under the
    first walk's rule (or turns to what fits, or stops stranded); it never stands still deciding, never runs dry."""
    grid = np.zeros((30, 80), dtype=np.uint8)
    grid[0:gap_row, 62] = 1  # open below `gap_row`
    world = World(grid, victims=np.array([[72, 5]]), stations=np.array([[2, 5], [10, 5], [70, 5]]),
                  robot_starts=np.array([[9, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(80, 30), world.targets(), 1, RobotConfig())
    ex.assign([0], 1)
    idle = 0
    for _ in range(5000):
        if not ex.busy or ex.stranded:
            break
        before = (ex.body.position, ex.body.steps)
        ex.step()
        idle = idle + 1 if (ex.body.position, ex.body.steps) == before else 0
        assert idle < 20, "the robot stood still deciding"
    assert not ex.out_of_energy and ex.expeditions >= 1
    assert ex.rescued == [0] or ex.stranded or ex.refusals


def test_a_robot_about_to_strand_walks_on_to_the_nearest_station_under_the_last_ditch_reserve():
    """Stopped, the reserve is of no use: a robot whose nearest station is within its battery but not with
    `RESERVE` to spare walks on under `LAST_DITCH_RESERVE` and charges, never below it on the way; where even that
    does not fit it stops as before."""
    grid = np.zeros((20, 20), dtype=np.uint8)
    world = World(grid, np.zeros((0, 2), dtype=np.int64), np.array([[12, 1]]), np.array([[2, 1]]), seed=0)
    for battery, charges in ((12.0, 1), (10.2, 0)):  # 10 cells away: 10 + 0.5 <= 12, 10 + 0.5 > 10.2
        body = RobotBody(world, 0)
        body.battery = battery
        ex = TaskExecutor(body, AStarReplanPathfinder(20, 20), world.targets(), 0, RobotConfig())
        ex.assign([0], 1)
        low = body.battery
        for _ in range(200):
            if ex.stranded or ex.charges:
                break
            ex.step()
            low = min(low, body.battery)
        assert ex.charges == charges and ex.stranded == (charges == 0) and not ex.out_of_energy, battery
        assert low >= LAST_DITCH_RESERVE - 1e-9
        assert ex.last_ditches == charges  # it went on only where that fitted


def test_a_robot_standing_on_its_station_charges_there_whatever_its_walk_budget():
    """The walk budget is checked before the arrival is: spent on the very move that arrives, it used to drop the
    station the robot stood on and send it to another one. Here the budget is spent as it stands on station 0: it
    charges there, and heads for no other station."""
    world = World(np.zeros((10, 60), dtype=np.uint8), np.zeros((0, 2), dtype=np.int64),
                  np.array([[5, 5], [50, 5]]), np.array([[4, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(60, 10), world.targets(), 0, RobotConfig())
    ex.assign([0], 1)
    ex.step()  # the one move onto station 0
    assert ex.body.position == (5, 5) and ex.charges == 0
    walk = ex.first_walk
    walk._walk_from, walk._steer_version = walk._walk_from - 50.0, -1  # its budget for station 0 spent meanwhile
    ex.step()
    assert ex.charges == 1 and ex.body.position == (5, 5) and ex.first_station_changes == 0


def public_mission_world(name: str, seed: int, crop: list[int]) -> World:
    """The world of a small mission (4 robots, 2 APs, 16 victims) on a committed public map's crop."""
    from common.config import MissionConfig
    from common.maps import BENCHMARK_DIR
    from common.world import build_world

    cfg = MissionConfig.model_validate({"seed": seed, "robots": 4, "aps": 2, "victims": 16,
                                        "world": {"map": str(BENCHMARK_DIR / f"{name}.map"), "crop": crop}})
    return build_world(cfg)


def lone_walk(world: World, start: np.ndarray, tasks: list[int], steps: int = 5000) -> tuple[TaskExecutor, list[int]]:
    """One robot alone and blind at cell `start` of `world`, given `tasks` (target ids), for at most `steps` steps:
    its executor when it is done, stranded or dry, and the stations it charged at in turn."""
    n_v = len(world.victims)
    lone = World(world.grid, victims=world.victims, stations=world.stations,
                 robot_starts=np.asarray(start).reshape(1, 2), seed=0)
    h, w = world.grid.shape
    ex = TaskExecutor(RobotBody(lone, 0), AStarReplanPathfinder(w, h), lone.targets(), n_v, RobotConfig())
    ex.assign(tasks, 1)
    charged = []
    for _ in range(steps):
        if not ex.busy or ex.stranded or ex.out_of_energy:
            break
        charged += [e.target_id - n_v for e in ex.step() if e.kind == "charged"]
    return ex, charged


def lone_first_walk(world: World, robot: int, tasks: list[int]) -> tuple[TaskExecutor, list[int]]:
    """Robot `robot` of `world` alone and blind from its start, given `tasks` (target ids): `lone_walk`."""
    return lone_walk(world, world.robot_starts[robot], tasks)


def lone_expedition(world: World, station: int, victim: int) -> tuple[TaskExecutor, list[int]]:
    """One robot alone and blind, standing on station `station` of `world` (charged there), sent on for `victim`:
    `lone_walk`."""
    return lone_walk(world, world.stations[station], [len(world.victims) + station, victim], steps=20_000)


def test_a_first_walk_through_a_public_maze_charges_at_the_station_it_reaches():
    """maze-128-128-2 (its 64x64 crop at 64,64), mission seed 9: robot 2 starts 17.2 cells by path from station 2.
    Walking there blind, its budget for that station ran out on the move that arrived, and it turned for station 1
    (29.9 by estimate, 203 by path) and stranded; it charges at station 2 now, and rescues the victim sent with it."""
    world = public_mission_world("maze-128-128-2", 9, [64, 64, 64, 64])
    ex, charged = lone_first_walk(world, 2, [len(world.victims) + 2, 0])
    assert charged[:1] == [2] and 0 in ex.rescued and not ex.stranded and not ex.out_of_energy, (charged, ex.rescued)


def test_an_inflated_first_walk_can_keep_its_fallback_station_in_reach(monkeypatch):
    """Boston_0_256 (its 128x128 crop at 128,0), mission seed 13: robot 3 starts 28.1 cells from station 0 in a
    straight line (143 by path) and 26.4 from station 2 (28.4 by path), the one station victim 14 fits from. Sent to
    station 0 it walks its budget there and strands (the default: a blind walk's limit). With
    `FIRST_WALK_KEEP_FALLBACK` on (measured and left off, docs/energy.md), once the way to station 0 has grown past
    1.5 times its estimate the walk keeps station 2 in reach and turns there in time: it charges there and rescues
    the victim. Never dry either way."""
    import robot.first_walk as first_walk

    world = public_mission_world("Boston_0_256", 13, [128, 0, 128, 128])
    assert tuple(int(v) for v in world.robot_starts[3]) == (61, 13)
    tasks = [len(world.victims) + 0, 14]
    ex, charged = lone_first_walk(world, 3, tasks)
    assert ex.stranded and not charged and not ex.out_of_energy
    monkeypatch.setattr(first_walk, "FIRST_WALK_KEEP_FALLBACK", 1.5)
    ex, charged = lone_first_walk(world, 3, tasks)
    assert charged[:1] == [2] and 14 in ex.rescued and not ex.stranded and not ex.out_of_energy, (charged, ex.rescued)


def test_a_spent_walk_budget_turns_only_to_a_station_nearer_than_the_walk_has_cost(monkeypatch):
    """room-64-64-8, mission seed 3: robot 0 starts 26.5 cells by path from station 0, sent there for victim 0. The
    rooms between make the walk spend a budget of 2 times its estimate, plus 8, for station 0 with station 0 still
    the nearest ahead. Turning then, to a station farther than what the walk had cost, it used to strand; now it
    keeps to station 0, charges there and rescues the victim. With the old turn, it strands. Never dry either way.
    (The default budget, `FIRST_WALK_BUDGET` 4, this walk does not spend: the test sets 2, where the turn is met.)"""
    import robot.first_walk as first_walk
    from robot.first_walk import FirstWalk

    monkeypatch.setattr(first_walk, "FIRST_WALK_BUDGET", 2.0)
    world = public_mission_world("room-64-64-8", 3, None)
    assert tuple(int(v) for v in world.robot_starts[0]) == (60, 18)
    tasks = [len(world.victims) + 0, 0]
    ex, charged = lone_first_walk(world, 0, tasks)
    assert charged[:1] == [0] and 0 in ex.rescued and not ex.stranded and not ex.out_of_energy, (charged, ex.rescued)
    monkeypatch.setattr(FirstWalk, "_another_station_nearer_than", lambda self, heading, spent: True)
    ex, charged = lone_first_walk(world, 0, tasks)
    assert ex.stranded and not charged and not ex.out_of_energy, charged


def test_a_walk_budget_of_four_times_the_estimate_lets_a_maze_walk_reach_its_station(monkeypatch):
    """maze-32-32-2, mission seed 4: robot 0 starts 16.8 cells by path from station 1, robot 1 25.2 from station 0,
    each sent there for a victim that fits from it. In the 2-cell corridors each walk spends twice its short
    estimate (plus 8) in dead ends, and at `FIRST_WALK_BUDGET` 2 it dropped its station for one as near by estimate
    and stranded. At 4 (the default) each charges at its station and rescues the victim. Never dry either way."""
    import robot.first_walk as first_walk

    world = public_mission_world("maze-32-32-2", 4, None)
    walks = [(0, 1, 2), (1, 0, 0)]  # (robot, station, victim)
    assert [tuple(int(v) for v in world.robot_starts[r]) for r, _, _ in walks] == [(11, 7), (14, 17)]
    for robot, station, victim in walks:
        ex, charged = lone_first_walk(world, robot, [len(world.victims) + station, victim])
        assert charged[:1] == [station] and victim in ex.rescued and not ex.out_of_energy, (robot, charged)
    monkeypatch.setattr(first_walk, "FIRST_WALK_BUDGET", 2.0)
    for robot, station, victim in walks:
        ex, charged = lone_first_walk(world, robot, [len(world.victims) + station, victim])
        assert ex.stranded and not charged and not ex.out_of_energy, (robot, charged)


def test_the_nearer_station_check_skips_a_search_only_where_the_search_agrees():
    """`_another_station_nearer_than` reuses its last search while the spent energy stays below what that search
    found less √2 per move since: along seeded walks through mazes, every answer equals a fresh search's."""
    checked = skipped = 0
    for seed in range(6):
        case = trap_case(seed)
        if case is None:
            continue
        world, station = case
        ex = first_walk_executor(world, station)
        walk = ex.first_walk
        for _ in range(150):
            if not ex.busy or ex.stranded:
                break
            for spent in (2.0, 8.0, 20.0, 45.0):
                before = walk._other_way
                answer = walk._another_station_nearer_than(station, spent)
                skipped += walk._other_way is before and before is not None
                walk._other_way = None
                assert answer == walk._another_station_nearer_than(station, spent), (seed, ex.body.position, spent)
                checked += 1
            ex.step()
    assert checked > 300 and skipped > 0, (checked, skipped)


def test_a_retry_with_nothing_else_to_do_commits_on_the_optimistic_rest_times_1_2(monkeypatch):
    """random-64-64-10, mission seed 8: victim 0 fits only from station 1, 85 cells by path from station 0 (one way
    within a battery, beyond the tether). Each expedition from station 0 meets the scattered obstacles late and turns
    back at its point of no return; the retries walk the mapped part and, with nothing else queued, commit at
    `RETRY_COMMIT` (1.2) times the optimistic rest: the robot charges at station 1 and rescues. At 1.4 (before) it
    turns back every time and refuses. Never dry either way."""
    import robot.expedition as expedition

    world = public_mission_world("random-64-64-10", 8, None)
    assert tuple(int(v) for v in world.stations[0]) == (59, 9)
    ex, charged = lone_expedition(world, 0, 0)
    assert charged[-1:] == [1] and 0 in ex.rescued and ex.expeditions >= 2, (charged, ex.expeditions)
    assert not ex.stranded and not ex.out_of_energy
    monkeypatch.setattr(expedition, "RETRY_COMMIT", 1.4)
    ex, charged = lone_expedition(world, 0, 0)
    assert 1 not in charged and ex.rescued == [] and not ex.stranded and not ex.out_of_energy, charged
