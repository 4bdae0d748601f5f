"""One committed expedition per station at a time, across the fleet (robot/expedition.py, `FleetExpeditions`).

Pure logic: several executors walk one world together, one step each in turn; after each step the robot's sensed cells
and its expedition (what its knowledge message carries) reach the others at once, as a mission's knowledge messages
do a few milliseconds later."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import RobotConfig
from common.world import World, distance_fields
from policy.pathfinding import AStarReplanPathfinder
from robot.body import RobotBody
from robot.executor import TaskExecutor
from robot.expedition import (
    COMMIT_CLAIM_TTL_S,
    COMMIT_MARGIN,
    COMMIT_MOVES,
    COMMITTED,
    MAX_WAIT_STEPS,
    OUT,
    STRANDED,
    FleetExpeditions,
)


def test_the_fleet_record_of_commitments_and_strandings() -> None:
    fleet = FleetExpeditions()
    fleet.note(1, (20, OUT), 0.0)
    assert not fleet.committed_to(20), "set out is no commitment"
    fleet.note(1, (20, COMMITTED), 1.0)
    assert fleet.committed_to(20) and not fleet.committed_to(21)
    fleet.expire(1.0 + COMMIT_CLAIM_TTL_S)
    assert fleet.committed_to(20), "heard within its time to live"
    fleet.expire(1.1 + COMMIT_CLAIM_TTL_S)
    assert not fleet.committed_to(20), "a robot killed on its way holds no station"
    fleet.note(2, (21, COMMITTED), 5.0)
    fleet.note(2, None, 5.5)
    assert not fleet.committed_to(21), "its expedition ended (charged, or turned back)"
    fleet.note(3, (22, STRANDED), 6.0)
    fleet.note(3, None, 7.0)
    assert fleet.stranded_toward(22) and not fleet.committed_to(22), "a stranding is final"


def _fleet_walk(world: World, queues: list[list[int]], delays: list[int], share: bool = True,
                limit: int = 60_000) -> tuple[list[TaskExecutor], int]:
    """Walk the robots together; returns them and the most robots committed to one station at any time."""
    n_v = len(world.victims)
    robots = []
    for r, queue in enumerate(queues):
        ex = TaskExecutor(RobotBody(world, r), AStarReplanPathfinder(world.width, world.height), world.targets(), n_v,
                          RobotConfig())
        ex.assign(queue, 1)
        # the walk's clock is its turn, one move of every robot: a commitment is believed for as many moves
        ex.expedition_rules.fleet.max_held = COMMIT_MARGIN * COMMIT_MOVES
        robots.append(ex)
    most = 0
    for t in range(limit):
        if not any(ex.busy and not ex.stranded for ex in robots):
            return robots, most
        for i, ex in enumerate(robots):
            if not ex.busy or t < delays[i]:
                continue
            ex.step()
            assert ex.body.battery >= 0 and not ex.out_of_energy
            # What its next knowledge message would carry: the cells sensed since the last one.
            obstacles = np.array(ex.take_new_obstacles(), dtype=np.int64).reshape(-1, 2)
            free = np.array(ex.take_new_free(), dtype=np.int64).reshape(-1, 2)
            for j, other in enumerate(robots):
                if j != i:
                    other.merge_knowledge(obstacles, free)
                    if share:
                        other.expedition_rules.fleet.note(i, ex.expedition_rules.claim(), float(t))
            per_station: dict[int, int] = {}
            for other in robots:
                claim = other.expedition_rules.claim()
                if claim is not None and claim[1] == COMMITTED:
                    per_station[claim[0]] = per_station.get(claim[0], 0) + 1
            most = max([most, *per_station.values()])
    raise AssertionError("the fleet did not finish")


def _rooms(seed: int, size: int = 64, room: int = 8) -> np.ndarray:
    """Rooms of `room` cells with walls between them, each wall with a one-cell door more often than not."""
    rng = np.random.default_rng(seed)
    grid = np.zeros((size, size), np.uint8)
    grid[::room, :] = 1
    grid[:, ::room] = 1
    for ry in range(0, size, room):
        for rx in range(0, size, room):
            if rng.random() < 0.55 and rx > 0:
                grid[min(ry + int(rng.integers(1, room)), size - 1), rx] = 0
            if rng.random() < 0.55 and ry > 0:
                grid[ry, min(rx + int(rng.integers(1, room)), size - 1)] = 0
    return grid


def _far_station_world(seed: int, robots: int = 3) -> World | None:
    """Two stations 60-96 cells apart by the true path (beyond every tether, within one battery one way) on a rooms
    map, the robots on the first, one victim 3-20 cells from the second: only an expedition reaches it."""
    grid = _rooms(seed)
    free = np.argwhere(grid == 0)[:, ::-1]
    cells = free[np.random.default_rng(1000 + seed).permutation(len(free))[:40]]
    fields = distance_fields(grid, [tuple(map(int, p)) for p in cells])
    pair = next(((a, b) for a in range(len(cells)) for b in range(len(cells))
                 if 60 <= fields[a][cells[b][1], cells[b][0]] <= 96), None)
    if pair is None:
        return None
    home, far = cells[pair[0]], cells[pair[1]]
    to_far = distance_fields(grid, [tuple(map(int, far))])[0]
    near = [p for p in free if 3 <= to_far[p[1], p[0]] <= 20]
    if not near:
        return None
    return World(grid, victims=np.array([near[0]]), stations=np.array([home, far]),
                 robot_starts=np.array([home] * robots), seed=0)


@pytest.mark.slow  # three robots' blind walks on a 64x64 rooms map, ~25 s
def test_a_robot_at_its_point_of_no_return_waits_for_the_one_committed_and_never_runs_dry() -> None:
    """Three robots set out a few steps apart for the same far station (rooms map seed 1: 91 cells by path, the first
    expedition strands by the station's walls). Without the fleet's record all three commit and strand; with it one
    is committed at a time, the others wait at their point of no return, see where the first stranded, and turn back."""
    world = _far_station_world(1)
    assert world is not None
    alone, most_alone = _fleet_walk(world, [[1, 0]] * 3, [0, 7, 15], share=False)
    together, most = _fleet_walk(world, [[1, 0]] * 3, [0, 7, 15])
    assert most_alone >= 2 and sum(ex.stranded for ex in alone) == 3
    assert most == 1, "never two robots committed to one station at a time"
    assert sum(ex.stranded for ex in together) == 1
    assert sum(ex.expedition_rules.waits for ex in together) >= 1
    assert not any(ex.out_of_energy for ex in alone + together)


@pytest.mark.parametrize("seed", [2, 3, 6, 9])
def test_over_rooms_maps_one_commitment_per_station_and_never_dry(seed: int) -> None:
    """The property over rooms maps: with the fleet's record never two robots committed to one station at once, no
    robot ever runs dry, and no more robots strand than without it."""
    world = _far_station_world(seed)
    assert world is not None
    alone, _ = _fleet_walk(world, [[1, 0]] * 3, [0, 7, 15], share=False)
    together, most = _fleet_walk(world, [[1, 0]] * 3, [0, 7, 15])
    assert most <= 1
    assert not any(ex.expedition_rules.fleet.disbelieved for ex in together), "an honest claim is always believed"
    assert not any(ex.out_of_energy for ex in alone + together)
    assert sum(ex.stranded for ex in together) <= sum(ex.stranded for ex in alone)


def test_the_claim_follows_the_expedition_out_committed_and_ended_at_the_charge() -> None:
    """What the knowledge message carries: set out, committed past its point of no return, none once it charged."""
    grid = np.zeros((12, 60), dtype=np.uint8)
    world = World(grid, victims=np.array([[57, 5]]), stations=np.array([[2, 5], [55, 5]]),
                  robot_starts=np.array([[2, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(60, 12), world.targets(), 1, RobotConfig())
    ex.assign([1, 0], 1)
    seen = []
    for _ in range(2_000):
        if not ex.busy:
            break
        ex.step()
        claim = ex.expedition_rules.claim()
        if not seen or seen[-1] != claim:
            seen.append(claim)
    assert ex.rescued == [0] and ex.expeditions == 1
    assert seen[0] is None and (2, OUT) in seen and (2, COMMITTED) in seen and seen[-1] is None
    assert seen.index((2, OUT)) < seen.index((2, COMMITTED))


def test_a_waiting_robot_goes_on_once_the_commitment_is_gone() -> None:
    """A robot at its point of no return does not move while another robot is committed to its station, and goes on
    (on its own commit rule) once that commitment ends: waiting costs no energy."""
    grid = np.zeros((12, 60), dtype=np.uint8)
    world = World(grid, victims=np.array([[57, 5]]), stations=np.array([[2, 5], [55, 5]]),
                  robot_starts=np.array([[2, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(60, 12), world.targets(), 1, RobotConfig())
    ex.assign([1, 0], 1)
    ex.expedition_rules.fleet.note(7, (2, COMMITTED), 0.0)
    for _ in range(2_000):
        ex.step()
        if ex.expedition_rules.waits:
            break
    position, battery = ex.body.position, ex.body.battery
    for _ in range(50):
        assert ex.step() == []
    assert ex.body.position == position and ex.body.battery == battery and not ex.expedition_rules.committed
    ex.expedition_rules.fleet.note(7, None, 1.0)
    for _ in range(2_000):
        if not ex.busy:
            break
        ex.step()
    assert ex.rescued == [0] and not ex.out_of_energy


def test_the_robot_process_hears_the_fleets_expeditions_and_tells_its_own() -> None:
    """Over the (fake) bus: another robot's knowledge message with an expedition reaches this robot's fleet record (a
    commitment forgotten once not heard for its time to live), and this robot's own expedition goes out in its
    knowledge messages: with every one while it lasts, once more empty when it ends."""
    from common import wire
    from common.config import load_config
    from common.testing.fakebus import FakeNetwork
    from common.world import build_world, scan_pois
    from robot.process import RobotProcess

    sets = {"robots": "3", "aps": "1", "victims": "8", "world.size": "16", "seed": "2", "mission": "t1",
            "allocation.algorithm": '"greedy"', "robot.pathfinder": '"astar-replan"', "model.upload": "false"}
    cfg = load_config(overrides=[f"{k}={v}" for k, v in sets.items()])
    net = FakeNetwork()
    scanner = net.bus(cfg, "scanner", 0)
    poi = scan_pois(build_world(cfg))
    scanner.serve(scanner.keys.poi(), lambda key, payload: [(key, poi)])
    net.bus(cfg, "ap", 0).declare_alive()
    robot = RobotProcess(cfg, 0, net.bus(cfg, "robot", 0))
    robot.setup()
    robot._drain(0.0)
    robot.tick()
    assert robot.executor is not None
    other = net.bus(cfg, "robot", 1)
    heard: list[wire.KnowledgeMessage] = []
    other.subscribe(other.keys.knowledge())
    station = 8 + 1
    other.publish(other.keys.knowledge(1), wire.KnowledgeMessage(1, 0, 16, 16, np.zeros((0, 2), np.int64),
                                                                 expedition=[station, COMMITTED]))
    robot._drain(0.0)
    fleet = robot.executor.expedition_rules.fleet
    assert fleet.committed_to(station)
    fleet.expire(robot.clock() + COMMIT_CLAIM_TTL_S + 1.0)
    assert not fleet.committed_to(station)
    # Its own: on an expedition to station 10, committed; then charged (none).
    robot.executor.expedition = True
    robot.executor.expedition_rules.station = 10
    robot.executor.expedition_rules.committed = True
    robot._publish_knowledge()
    robot.executor.expedition = False
    robot._publish_knowledge()
    robot._publish_knowledge()  # nothing new, no expedition: nothing sent
    while not other.inbox.empty():
        item = other.inbox.get_nowait()
        if isinstance(item.message, wire.KnowledgeMessage) and item.message.robot_id == 0:
            heard.append(item.message)
    assert [m.expedition.tolist() for m in heard][-2:] == [[10, COMMITTED], []]


def test_a_commitment_is_believed_only_as_long_as_a_battery_allows() -> None:
    """Issue 24: a robot's own key could claim a commitment for ever, re-sending it within its time to live. The
    record believes a robot's commitments to a station `max_held` in all (however the claim comes and goes), then
    none of that robot's again, to any station; an honest commitment (one battery of moves at most) stays believed."""
    fleet = FleetExpeditions(max_held=10.0)
    fleet.note(1, (20, COMMITTED), 0.0)
    fleet.note(1, None, 4.0)  # honest: committed, then charged
    fleet.note(1, (20, COMMITTED), 5.0)
    assert fleet.committed_to(20) and not fleet.disbelieved
    t = 5.0
    while fleet.committed_to(20):  # a liar, re-sending its claim every half second (an off-and-on claim adds up too)
        t += 0.5
        fleet.note(1, None if t % 2 == 0 else (20, COMMITTED), t)
        fleet.note(1, (20, COMMITTED), t)
        assert t < 20.0, "believed past its bound"
    assert fleet.disbelieved == {1} and sum(fleet.held.values()) == pytest.approx(10.0, abs=0.6)
    fleet.note(1, (21, COMMITTED), t + 1.0)
    assert not fleet.committed_to(21), "not believed again, to any station"
    fleet.note(1, (22, STRANDED), t + 2.0)
    assert fleet.stranded_toward(22), "a stranding still counts (it only makes others more careful)"
    fleet.note(2, (21, COMMITTED), t + 3.0)
    assert fleet.committed_to(21), "another robot's commitment is its own"
    fleet.expire(t + 3.0 + COMMIT_CLAIM_TTL_S + 1.0)  # a claim that expires counts its time to live, no more
    assert fleet.held[(2, 21)] == pytest.approx(COMMIT_CLAIM_TTL_S) and 2 not in fleet.disbelieved


def _waiter_on_a_corridor() -> TaskExecutor:
    """A robot on an expedition along an open corridor (station 1 at x 2, station 2 at x 55, the victim at x 57)."""
    grid = np.zeros((12, 60), dtype=np.uint8)
    world = World(grid, victims=np.array([[57, 5]]), stations=np.array([[2, 5], [55, 5]]),
                  robot_starts=np.array([[2, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(60, 12), world.targets(), 1, RobotConfig())
    ex.assign([1, 0], 1)
    return ex


def test_a_robot_that_keeps_claiming_makes_another_wait_at_most_the_bound_once() -> None:
    """Robot 7 claims a commitment to the waiter's station for ever (re-sent at every step; the clock is the
    waiter's steps). The waiter waits at its point of no return at most `max_held` steps, once, then goes on on its
    own commit rule and rescues the victim; robot 7's claim is not believed again."""
    ex = _waiter_on_a_corridor()
    fleet = ex.expedition_rules.fleet
    fleet.max_held = 200.0
    steps = 0
    while ex.busy and steps < 5_000:
        if ex.expedition:  # from the moment it sets out (its knowledge message says so), as an insider would
            fleet.note(7, (2, COMMITTED), float(steps))
        ex.step()
        steps += 1
    assert ex.rescued == [0] and not ex.out_of_energy
    assert ex.expedition_rules.waits == 1 and 1 <= ex.expedition_rules.waited(2) <= 201
    assert fleet.disbelieved == {7} and not fleet.committed_to(2)


def test_a_waiters_waiting_per_station_is_bounded_whoever_claims() -> None:
    """However many robots claim the station in turn (each believed its own bound), the waiter waits at most
    `MAX_WAIT_STEPS` of its steps for that station in the mission."""
    ex = _waiter_on_a_corridor()
    fleet = ex.expedition_rules.fleet
    fleet.max_held = 40.0
    steps = 0
    while ex.busy and steps < 3 * MAX_WAIT_STEPS:
        liar = 10 + steps // 40  # a new claimer every 40 steps: none of them passes its own bound
        fleet.note(liar, (2, COMMITTED), float(steps))
        ex.step()
        steps += 1
    assert ex.rescued == [0] and not ex.out_of_energy
    assert ex.expedition_rules.waited(2) == MAX_WAIT_STEPS and not fleet.disbelieved
