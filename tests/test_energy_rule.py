"""The shared energy rule (common.energy), the AP's route planning with it (edge.planning), and the robot's
side of it (robot.executor): every reachable victim rescued, never dry, refusals only with reasons, bounded."""

import math

import numpy as np
import pytest

from common.config import RobotConfig
from common.energy import (
    HOP_SLACK,
    RESCUE_BUDGET,
    RESERVE,
    charge_stop,
    expand_route,
    full_battery_need,
    hop_fits,
    reachable_from_full,
    station_hops,
    victim_leg_need,
)
from common.world import FULL_ENERGY, MAP_KINDS, World, generate_map, place_pois
from edge.allocation import AllocationProblem, make_allocator
from edge.planning import FleetPlan, RobotPlanState, knowledge_distances, plan_routes
from policy.pathfinding import AStarReplanPathfinder
from robot.body import RobotBody
from robot.executor import TaskExecutor


def test_the_tether_rule_in_numbers():
    assert victim_leg_need(10.0, 5.0) == 5.0 + 20.0 + RESCUE_BUDGET + RESERVE
    assert math.isinf(victim_leg_need(10.0, math.inf)), "no known way home: go to a station first"
    assert reachable_from_full(38.0) and not reachable_from_full(38.1)  # 2 * 38 + 20 + 4 = 100
    assert full_battery_need(30.0) == 84.0
    assert hop_fits(49.0) and not hop_fits(49.1)  # 2 * (49 - 1) + 4 = 100: the station is seen one move ahead
    assert hop_fits(40.0, HOP_SLACK) and not hop_fits(41.0, HOP_SLACK)


def test_charge_stop_prefers_a_reachable_station_the_victim_fits_from():
    # Three stations: 0 unreachable now, 1 reachable but the victim is too far from it, 2 reachable and fits.
    to_station = np.array([10.0, 12.0, 15.0])
    known = np.full(3, np.inf)
    to_victim = np.array([5.0, 45.0, 20.0])
    s = charge_stop(battery=60.0, back=5.0, to_station=np.array([30.0, 12.0, 15.0]), known_to_station=known,
                    station_to_victim=to_victim)
    assert s == 2
    # Nothing within the tether over unknown cells: the known way home.
    s = charge_stop(battery=30.0, back=25.0, to_station=to_station, known_to_station=np.array([np.inf, 25.0, np.inf]),
                    station_to_victim=to_victim)
    assert s == 1


def test_station_hops_chain_to_a_station_the_victim_fits_from():
    d = np.array([[0, 35, 70], [35, 0, 35], [70, 35, 0]], dtype=float)
    assert station_hops(d, np.array([60.0, 50.0, 10.0]), 0) == [1, 2]
    assert station_hops(d, np.array([10.0, 50.0, 60.0]), 0) == []
    far = np.array([[0, 60], [60, 0]], dtype=float)
    assert station_hops(far, np.array([60.0, 10.0]), 0) is None


def _world(kind: str, seed: int, size: int = 40, victims: int = 24, robots: int = 4,
           corner_cutting: bool = False) -> World:
    return place_pois(generate_map(kind, size, seed), victims, robots, robots, seed, corner_cutting=corner_cutting)




def test_expand_route_starts_at_a_station_and_keeps_every_leg_within_the_tether():
    world = _world("rubble", 3)
    targets = world.targets()
    states = [RobotPlanState(r, tuple(map(int, world.robot_starts[r])), FULL_ENERGY) for r in range(4)]
    dist = knowledge_distances(np.zeros_like(world.grid), targets, states)
    v = len(world.victims)
    route = expand_route(list(range(v)), dist, len(targets), FULL_ENERGY, v)
    assert route.sequence[0] >= v, "a robot that never charged goes to a station first"
    assert sorted(t for t in route.sequence if t < v) == list(range(v))
    # Replay the route: the battery never falls below the tether back to the last station, and the estimate is
    # the legs' lengths (a charging stop the tether over unknown cells does not fit is the known way back).
    b, back, row, travel = FULL_ENERGY, math.inf, len(targets), 0.0
    for t in route.sequence:
        if t >= v:
            opt = dist[row, t]
            walks_back = math.isfinite(back) and back + 2.0 * HOP_SLACK * opt + RESERVE > b + 1e-9
            travel += max(opt, back) if walks_back and row < v else opt
            b, back, row = FULL_ENERGY, 0.0, t
            continue
        assert b + 1e-9 >= victim_leg_need(dist[row, t], back)
        b -= dist[row, t] + RESCUE_BUDGET
        back += dist[row, t]
        travel += dist[row, t]
        row = t
    assert route.travel == pytest.approx(travel)


def test_plan_routes_gives_up_only_with_a_proof_and_never_offers_a_refuser():
    grid = np.zeros((60, 60), dtype=np.uint8)
    world = World(grid, victims=np.array([[5, 5], [8, 8], [58, 58]]), stations=np.array([[2, 2], [12, 2]]),
                  robot_starts=np.array([[3, 3], [10, 3]]), seed=0)
    states = [RobotPlanState(0, (3, 3), 100.0, back=1.0, last_station=3),
              RobotPlanState(1, (10, 3), 100.0, back=2.0, last_station=4)]
    dist = knowledge_distances(grid, world.targets(), states)
    plan = plan_routes({0: [0, 1, 2]}, [], states, dist, 3, forbidden={1: {0}})
    assert set(plan.beyond_reach) == {2}, "victim 2 lies ~79 cells from every station: beyond a full battery"
    proof = plan.beyond_reach[2]
    assert not proof["reachable"] and proof["need_from_full"] > FULL_ENERGY
    assert 1 in plan.sequences[1] and 1 not in plan.sequences[0], "robot 0 refused victim 1: robot 1 takes it"
    assert 0 in plan.sequences[0]
    plan = plan_routes({0: [0, 1]}, [], states, dist, 3, forbidden={1: {0, 1}})
    assert plan.unplaced == [1], "nobody may take it: unplaced, not dropped"


def _walk(ex: TaskExecutor, limit: int = 200_000) -> list:
    events = []
    for _ in range(limit):
        if not ex.busy:
            return events
        events += ex.step()
    raise AssertionError("executor did not finish")


@pytest.mark.parametrize(("seed", "kind", "corner_cutting"), [
    pytest.param(seed, kind, cc) for cc in (False, True) for seed in (11, 12, 13) for kind in MAP_KINDS])
def test_every_planned_victim_is_rescued_and_no_robot_runs_dry(seed, kind, corner_cutting):
    """The property, over map kinds, seeds and both move rules: a blind AP plan (no obstacle known), walked by
    robots that sense only their 8 cells, rescues every victim, never runs a battery dry, and refuses nothing."""
    world = _world(kind, seed, corner_cutting=corner_cutting)
    v = len(world.victims)
    problem = AllocationProblem(world.robot_starts.astype(float), np.full(4, 100.0), world.victims, world.stations,
                                np.zeros(v, bool))
    allocation = make_allocator("greedy").allocate(problem)
    states = [RobotPlanState(r, tuple(map(int, world.robot_starts[r])), FULL_ENERGY) for r in range(4)]
    dist = knowledge_distances(np.zeros_like(world.grid), world.targets(), states, corner_cutting=corner_cutting)
    plan = plan_routes({r: list(s) for r, s in enumerate(allocation.sequences)}, [], states, dist, v)
    assert not plan.beyond_reach and not plan.unplaced
    rescued = []
    for r in range(4):
        body = RobotBody(world, r)
        ex = TaskExecutor(body, AStarReplanPathfinder(world.width, world.height, corner_cutting=corner_cutting),
                          world.targets(), v, RobotConfig(), corner_cutting=corner_cutting)
        ex.assign(plan.sequences[r], 1)
        events = _walk(ex)
        assert not ex.out_of_energy
        assert [e for e in events if e.kind == "unreachable" and e.target_id < v] == []
        assert all(e.battery >= 0 for e in events)
        rescued += ex.rescued
    assert sorted(rescued) == list(range(v))


def test_a_victim_beyond_reach_is_refused_with_its_proof():
    grid = np.zeros((70, 70), dtype=np.uint8)
    world = World(grid, victims=np.array([[4, 4], [66, 66]]), stations=np.array([[2, 2]]),
                  robot_starts=np.array([[3, 2]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(70, 70), world.targets(), 2, RobotConfig())
    ex.assign([2, 0, 1], 1)
    events = _walk(ex)
    refusal = next(e for e in events if e.kind == "unreachable")
    assert refusal.target_id == 1 and refusal.code == "beyond_reach"
    assert refusal.need > FULL_ENERGY and refusal.home == pytest.approx(64 * math.sqrt(2), abs=1e-2)
    assert ex.rescued == [0] and not ex.out_of_energy


def test_a_walled_in_victim_is_refused_within_the_bounds():
    grid = np.zeros((20, 20), dtype=np.uint8)
    grid[6:11, 6] = grid[6:11, 10] = grid[6, 6:11] = grid[10, 6:11] = 1  # a closed box around (8, 8)
    world = World(grid, victims=np.array([[8, 8], [2, 5]]), stations=np.array([[2, 2]]),
                  robot_starts=np.array([[3, 3]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(20, 20), world.targets(), 2,
                      RobotConfig(max_charges_per_task=3))
    ex.assign([2, 0, 1], 1)
    events = _walk(ex, limit=20_000)
    refusal = next(e for e in events if e.kind == "unreachable")
    assert refusal.target_id == 0 and refusal.code in ("no_path", "charge_bound", "step_bound")
    assert ex.rescued == [1] and not ex.out_of_energy


def test_a_new_plan_with_the_same_first_task_keeps_the_walk_going():
    world = _world("random", 2, size=24, victims=4, robots=1)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(24, 24), world.targets(), 4, RobotConfig())
    station = 4
    ex.assign([station, 0, 1], 1)
    for _ in range(3):
        ex.step()
    leg = ex.leg
    assert ex.assign([station, 1, 0], 2)
    assert ex.leg is leg and ex.queue == [station, 1, 0]


def test_a_station_47_cells_away_is_hopped_to_at_its_bare_estimate():
    """Seed 71's shape: the victim fits only from a station 47 cells from the robot's (too far with HOP_SLACK,
    within the tether at the bare estimate, since the far station is seen one move before it)."""
    grid = np.zeros((12, 60), dtype=np.uint8)
    world = World(grid, victims=np.array([[55, 5]]), stations=np.array([[2, 5], [49, 5]]),
                  robot_starts=np.array([[3, 5]]), seed=0)
    assert not hop_fits(47.0, HOP_SLACK) and hop_fits(47.0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(60, 12), world.targets(), 1, RobotConfig())
    ex.assign([1, 0], 1)  # charge at station (2, 5) first: then victim 0, 53 cells on
    events = _walk(ex)
    assert ex.rescued == [0] and not ex.out_of_energy, [e.kind for e in events]
    assert not [e for e in events if e.kind == "unreachable"]


def test_a_hop_the_true_map_makes_too_long_is_retried_then_made_one_way():
    """The same stations, but a wall makes the true way ~70 cells: beyond the tether (there and back), within one
    battery one way. Failed attempts find the wall; then the robot goes on an expedition (a one-way hop) and
    rescues the victim from the far station, never dry."""
    grid = np.zeros((40, 60), dtype=np.uint8)
    grid[0:30, 25] = 1  # a wall from the top, open only below row 30
    world = World(grid, victims=np.array([[55, 5]]), stations=np.array([[2, 5], [49, 5]]),
                  robot_starts=np.array([[3, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(60, 40), world.targets(), 1, RobotConfig())
    ex.assign([1, 0], 1)
    events = _walk(ex, limit=50_000)
    assert ex.rescued == [0] and not ex.out_of_energy and ex.expeditions >= 1, [(e.kind, e.code) for e in events]


def _behind_a_wall(height: int, open_below: int) -> TaskExecutor:
    """A robot at (3, 5), by station 0 (2, 5), sent to station 1 (49, 5) for the victim at (55, 5), a wall at x = 25
    open only from row `open_below` down: the true way grows with it while the blind estimate stays ~47 cells."""
    grid = np.zeros((height, 60), dtype=np.uint8)
    grid[0:open_below, 25] = 1
    world = World(grid, victims=np.array([[55, 5]]), stations=np.array([[2, 5], [49, 5]]),
                  robot_starts=np.array([[3, 5]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(60, height), world.targets(), 1, RobotConfig())
    ex.assign([1, 0], 1)
    return ex


def test_an_expedition_that_turned_back_is_retried_on_the_map_it_made():
    """A wall makes the true way ~79 cells: one way within a battery, but the first expedition meets the wall late,
    its estimate proves 1.3 times too short, and it turns back at its point of no return. The way there is then
    mapped; the retry (its victim the last one queued) commits on what is still unknown and rescues, never dry."""
    from robot.expedition import MAX_TRIES_PER_STATION

    ex = _behind_a_wall(height=50, open_below=34)
    events = _walk(ex, limit=50_000)
    assert ex.rescued == [0] and not ex.out_of_energy and not ex.stranded, [(e.kind, e.code) for e in events]
    assert ex.expedition_turns >= 1 and 2 <= ex.expeditions <= MAX_TRIES_PER_STATION


def test_a_hop_beyond_one_battery_is_retried_then_refused_without_running_dry():
    """A wall that makes the true way ~115 cells: not even one way fits a battery. Each failed attempt finds
    obstacles and is retried on the richer map, until the estimate no longer fits; the robot refuses, never dry."""
    ex = _behind_a_wall(height=46, open_below=43)
    events = _walk(ex, limit=50_000)
    refusal = [e for e in events if e.kind == "unreachable"]
    assert len(refusal) == 1 and refusal[0].code in ("no_path", "charge_bound"), [(e.kind, e.code) for e in events]
    assert ex.rescued == [] and not ex.out_of_energy and min(e.battery for e in events) > 0


def _island_world() -> World:
    """Stations 0 and 1 side by side; station 2 on an island 60 cells on (out of every tether: 2 * 59 + 4 > 100);
    victim 0 next to station 0, victim 1 next to station 2 (it fits from there, from nowhere else)."""
    grid = np.zeros((10, 80), dtype=np.uint8)
    return World(grid, victims=np.array([[4, 5], [72, 5]]), stations=np.array([[2, 5], [10, 5], [70, 5]]),
                 robot_starts=np.array([[3, 5], [9, 5]]), seed=0)


def test_the_tether_proof_names_the_stations_a_robot_can_reach_and_the_gap():
    from common.energy import tether_proof

    stations = np.array([[0, 8, 68], [8, 0, 60], [68, 60, 0]], dtype=float)
    proof = tether_proof(1, stations, np.array([70.0, 62.0, 2.0]), {0}, "test map")
    assert proof is not None and proof["kind"] == "tether" and not proof["reachable"]
    assert proof["stations_reachable"] == [0, 1] and proof["fits_from"] == [2]
    assert proof["shortest_hop_needed"] == 60.0 and proof["hop_limit"] == 49.0
    assert tether_proof(1, stations, np.array([70.0, 62.0, 2.0]), {2}, "test map") is None, "a robot stands there"
    stations[1, 2] = stations[2, 1] = 48.0
    assert tether_proof(1, stations, np.array([70.0, 62.0, 2.0]), {0}, "test map") is None, "48 cells: hoppable"
    assert tether_proof(1, stations, np.array([70.0, 62.0, 45.0]), {0}, "test map") is None, "no station fits"


def test_plan_routes_gives_up_beyond_the_tether_only_once_every_robot_refused():
    world = _island_world()
    states = [RobotPlanState(0, (3, 5), 100.0, back=1.0, last_station=2),
              RobotPlanState(1, (9, 5), 100.0, back=1.0, last_station=3)]
    dist = knowledge_distances(world.grid, world.targets(), states)
    plan = plan_routes({0: [0, 1]}, [], states, dist, 2, forbidden={1: {0}}, reached_stations={2, 3})
    assert not plan.beyond_tether and 1 in plan.offered_unproven, "robot 1 has not refused it: offer it"
    plan = plan_routes({0: [0, 1]}, [], states, dist, 2, forbidden={1: {0, 1}}, reached_stations={2, 3})
    assert set(plan.beyond_tether) == {1} and not plan.unplaced and 0 in plan.sequences[0]
    assert plan.beyond_tether[1]["stations_reachable"] == [0, 1]
    # A robot that has not charged yet and stands within a battery of the island station: no proof.
    near = [*states, RobotPlanState(2, (40, 5), 100.0)]
    dist3 = knowledge_distances(world.grid, world.targets(), near)
    plan = plan_routes({0: [0, 1]}, [], near, dist3, 2, forbidden={1: {0, 1, 2}}, reached_stations={2, 3})
    assert not plan.beyond_tether and plan.unplaced == [1]
    # Forbidden by the watchdog only (no refusal with a reason): unplaced, not given up.
    plan = plan_routes({0: [0, 1]}, [], states, dist, 2, forbidden={1: {0, 1}}, reached_stations={2, 3},
                       refused={1: {0}})
    assert not plan.beyond_tether and plan.unplaced == [1]


def test_the_report_checks_a_tether_proof_on_the_true_map():
    from app.report import mission_outcome

    world = _island_world()
    states = [RobotPlanState(0, (3, 5), 100.0, back=1.0, last_station=2),
              RobotPlanState(1, (9, 5), 100.0, back=1.0, last_station=3)]
    dist = knowledge_distances(world.grid, world.targets(), states)
    proof = plan_routes({0: [0, 1]}, [], states, dist, 2, forbidden={1: {0, 1}}, reached_stations={2, 3}
                        ).beyond_tether[1]
    lead = {"given_up": {"1": "beyond the tether"}, "given_up_proofs": {"1": proof}}
    out = mission_outcome(world, lead, [], [0], {})
    assert out["given_up"]["1"]["refuted"] is False and out["victims_lost"] == []
    # A proof whose closure the true map contradicts (a station it left out is 20 cells away): refuted, lost.
    wrong = {**proof, "stations_reachable": [0, 1]}
    bridged = World(world.grid, victims=world.victims, stations=np.array([[2, 5], [10, 5], [30, 5]]),
                    robot_starts=world.robot_starts, seed=0)
    bridged.victims[1] = [32, 5]
    out = mission_outcome(bridged, {"given_up": {"1": "x"}, "given_up_proofs": {"1": wrong}}, [], [0], {})
    assert out["given_up"]["1"]["refuted"] is True and out["victims_lost"] == [1]


def test_with_every_robot_out_of_service_the_victims_left_are_given_up_with_a_proof_the_report_keeps():
    """Every robot stranded (it never moves again) or dry: no robot can stand on a station any more, so the victims
    left get a tether proof with no station reachable (not a stall), and the report's re-check on the true map keeps
    it (given up, not lost; the joint optimum still counts them against the fleet)."""
    from app.report import mission_outcome
    from edge.planning import out_of_service_proofs

    world = _island_world()
    proofs = out_of_service_proofs([0, 1], world.grid, world.targets(), 2)
    assert all(p["kind"] == "tether" and p["stations_reachable"] == [] and not p["reachable"]
               for p in proofs.values())
    assert proofs[1]["fits_from"] == [2] and proofs[0]["fits_from"] == [0, 1]
    lead = {"given_up": {"0": "no robot in service", "1": "no robot in service"},
            "given_up_proofs": {str(v): p for v, p in proofs.items()}}
    out = mission_outcome(world, lead, [], [], {})
    assert out["victims_lost"] == [] and not any(e["refuted"] for e in out["given_up"].values())


def _rescued_by_the_fleet(world: World, plan: FleetPlan) -> list[int]:
    """Every robot of `world` walks its route of `plan` with the robot's own rules, blind; what they rescued, sorted.
    None may run dry."""
    rescued = []
    for r in range(len(world.robot_starts)):
        ex = TaskExecutor(RobotBody(world, r), AStarReplanPathfinder(world.width, world.height), world.targets(),
                          len(world.victims), RobotConfig())
        ex.assign(plan.sequences[r], 1)
        _walk(ex)
        assert not ex.out_of_energy
        rescued += ex.rescued
    return sorted(rescued)


def test_a_robot_that_has_not_charged_is_sent_to_a_station_group_no_robot_would_be_in():
    """Both robots would start at the stations on the left (robot 1 is nearer station (10, 5) than the island's);
    the island station is 60 cells from them, out of every hop. Robot 1, the nearer one that can reach it on its
    first battery, takes the island victims first; everything is placed, and walked, nobody dry."""
    world = World(np.zeros((10, 80), dtype=np.uint8), victims=np.array([[4, 5], [12, 6], [72, 5], [68, 4]]),
                  stations=np.array([[2, 5], [10, 5], [70, 5]]), robot_starts=np.array([[3, 5], [36, 5]]), seed=0)
    states = [RobotPlanState(r, tuple(map(int, world.robot_starts[r])), FULL_ENERGY) for r in range(2)]
    dist = knowledge_distances(world.grid, world.targets(), states)
    plan = plan_routes({0: [0, 2, 3], 1: [1]}, [], states, dist, 4)
    assert plan.seeded == {1: [6]} and not plan.unplaced and not plan.beyond_tether
    assert plan.sequences[1][0] == 6 and {2, 3} <= set(plan.sequences[1]), plan.sequences
    assert {0, 1} <= set(plan.sequences[0]), plan.sequences
    assert _rescued_by_the_fleet(world, plan) == [0, 1, 2, 3]
    # Once every robot has charged, nobody is moved (the tether keeps them where they are).
    charged = [RobotPlanState(0, (3, 5), 100.0, back=1.0, last_station=4),
               RobotPlanState(1, (9, 5), 100.0, back=1.0, last_station=5)]
    assert plan_routes({0: [0, 2, 3], 1: [1]}, [], charged, knowledge_distances(world.grid, world.targets(), charged),
                       4).seeded == {}


def test_a_stranded_robots_stations_are_no_way_in_for_a_tether_proof():
    """A station only a now-stranded robot charged at is no entry for the robots still in service: without this, a
    victim every working robot refused stayed unplaced (re-dispatched each round) until the mission timed out
    (room-64-64-8 seed 3, the other three robots stranded)."""
    from common import wire
    from common.config import load_config
    from edge.joint import KnowledgeMap
    from edge.membership import Membership
    from edge.view import APView

    world = _island_world()
    cfg = load_config(overrides=["robots=2", "victims=2"])
    view = APView(cfg, 0, Membership(cfg, 0, 0.0, alive_robots={0, 1}))
    h, w = world.grid.shape
    view.poi = wire.PoiMessage(version=1, width=w, height=h, victims=world.victims.astype(np.uint16),
                               stations=world.stations.astype(np.uint16))
    view.knowledge = KnowledgeMap(w, h)

    def status(rid: int, x: int, state: str) -> wire.StatusMessage:
        return wire.StatusMessage(robot_id=rid, seq=1, x=x, y=5, battery=100.0, state=state, task_index=0,
                                  allocation_version=1, steps=10, energy_used=1.0, rescued=np.array([], np.uint16))

    view.status = {0: status(0, 3, "idle"), 1: status(1, 66, "stuck")}
    view.last_charge = {0: 2, 1: 4}
    view.stations_charged = {0: {2}, 1: {4}}  # robot 1 charged on the island, then stranded on its way back
    view.state.refused = {1: {0: (3, 5)}}  # robot 0 refused victim 1 from where it stands
    view.banned_moves = {(0, 2)}  # and its move to the island (a relocation, 60 cells one way) did not get there
    plan = view.route_planner([0])({0: [0, 1]}, [])
    assert set(plan.beyond_tether) == {1} and not plan.unplaced, "robot 1 is out of service: its station is no way in"
    view.status[1] = status(1, 66, "moving")  # in service again: the island is a way in, no proof
    plan = view.route_planner([0])({0: [0, 1]}, [])
    assert not plan.beyond_tether and plan.unplaced == [1]


def _lone_robot_world(far_victims: int) -> World:
    """Stations A (2, 5), B (50, 5) and C (110, 5) on an open 120x10 floor, each out of the others' tether. Robot 1
    starts by A, robot 0 by B, 55 cells from C: the only robot that can reach C, and the only one in B's group. One
    victim fits only from A, one only from B, `far_victims` only from C."""
    victims = [[4, 6], [52, 5]] + [[112, 5], [108, 4], [111, 6]][:far_victims]
    return World(np.zeros((10, 120), dtype=np.uint8), victims=np.array(victims),
                 stations=np.array([[2, 5], [50, 5], [110, 5]]), robot_starts=np.array([[55, 5], [5, 5]]), seed=0)


def _first_plan(world: World, orders: dict[int, list[int]]) -> FleetPlan:
    states = [RobotPlanState(r, tuple(map(int, world.robot_starts[r])), FULL_ENERGY)
              for r in range(len(world.robot_starts))]
    return plan_routes(orders, [], states, knowledge_distances(world.grid, world.targets(), states),
                       len(world.victims))


def test_the_only_robot_of_a_group_goes_where_more_victims_need_it():
    """Station C's two victims have no robot but robot 0, which is also station B's only robot (one victim): the
    first plan sends it to C (two victims kept, one given up, the joint optimum's trade), and it rescues both there;
    nobody runs dry. With one victim at C the trade gains nothing, and robot 0 stays with B."""
    world = _lone_robot_world(2)
    station_c = 4 + 2
    plan = _first_plan(world, {0: [1, 2, 3], 1: [0]})
    assert plan.seeded == {0: [station_c]}, plan.seeded
    assert plan.sequences[0][0] == station_c and {2, 3} <= set(plan.sequences[0]), plan.sequences
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(world.width, 10), world.targets(), 4, RobotConfig())
    ex.assign(plan.sequences[0], 1)
    _walk(ex)
    assert not ex.out_of_energy and sorted(ex.rescued) == [2, 3], ex.rescued
    assert _first_plan(_lone_robot_world(1), {0: [1, 2], 1: [0]}).seeded == {}


def test_stations_a_blind_hop_may_not_join_are_separate_groups_for_a_first_plan(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Stations A (2, 5) and B (40, 5), 38 cells apart: a tethered hop on the estimate (2 x (1.2 x 38 - 1) + 4 <= 100),
    but not with `SEED_GROUP_SLACK` (2) on it. Both robots start by A, B's three victims fit only from B, and the
    allocator gives them to robot 0 after A's: the first plan sends robot 1, the nearer spare, to B first, so that a
    wall between the two (a city block: Boston_0_256, its crop at 128,0, seed 42 with robot 0 killed, 38 cells by
    estimate and 237 by path) does not leave B without a robot. With the hop slack as the group rule, nobody is
    sent."""
    import edge.planning as planning

    world = World(np.zeros((10, 60), dtype=np.uint8), victims=np.array([[4, 6], [48, 5], [49, 4], [50, 6]]),
                  stations=np.array([[2, 5], [40, 5]]), robot_starts=np.array([[5, 5], [8, 6]]), seed=0)
    station_b = 4 + 1
    plan = _first_plan(world, {0: [0, 1, 2, 3], 1: []})
    assert plan.seeded == {1: [station_b]}, plan.seeded
    assert plan.sequences[1][0] == station_b and {1, 2, 3} <= set(plan.sequences[1]), plan.sequences
    assert _rescued_by_the_fleet(world, plan) == [0, 1, 2, 3]
    monkeypatch.setattr(planning, "SEED_GROUP_SLACK", planning.HOP_SLACK)
    assert _first_plan(world, {0: [0, 1, 2, 3], 1: []}).seeded == {}


def _spare_robot_world(robots_at_a: int, far: int) -> World:
    """Station A (2, 5) with `robots_at_a` robots beside it and one victim, station C `far` cells east with two
    victims that fit only from C, on an open floor (no wall: the optimistic way is the true one)."""
    cx = 4 + far
    victims = [[4, 6], [cx + 2, 5], [cx - 2, 4]]
    starts = [[5, 5], [6, 6]][:robots_at_a]
    return World(np.zeros((10, cx + 10), dtype=np.uint8), victims=np.array(victims),
                 stations=np.array([[2, 5], [cx, 5]]), robot_starts=np.array(starts), seed=0)


def test_a_spare_robot_is_sent_to_a_group_only_the_optimistic_way_alone_reaches(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Station C is 86-87 cells from the robots: over `SEED_WALK_FACTOR` (1.2 x 86 + 4 > 100), within the battery on
    the optimistic way alone. As the mission runs (the stretch measured and left off) C's victims get no robot. With
    the stretch on (1.0), one of the two robots that start by A is spared: it is sent to C, reaches it and rescues
    both victims there, and nobody runs dry; a robot alone at A is never stretched."""
    import edge.planning as planning

    world = _spare_robot_world(2, 90)
    states = [RobotPlanState(r, tuple(map(int, world.robot_starts[r])), FULL_ENERGY) for r in range(2)]
    dist = knowledge_distances(world.grid, world.targets(), states)
    n_victims, station_c = 3, 3 + 1
    assert planning.SEED_WALK_FACTOR * dist[n_victims + 0, station_c] + 4.0 > FULL_ENERGY  # the case: past 1.2
    assert plan_routes({0: [0, 1, 2], 1: []}, [], states, dist, n_victims).seeded == {}  # as the mission runs
    monkeypatch.setattr(planning, "SPARE_SEED_WALK_FACTOR", 1.0)
    plan = plan_routes({0: [0, 1, 2], 1: []}, [], states, dist, n_victims)
    assert plan.seeded == {1: [station_c]}, plan.seeded  # robot 1, the nearer of the two
    assert plan.sequences[1][0] == station_c and {1, 2} <= set(plan.sequences[1]), plan.sequences
    ex = TaskExecutor(RobotBody(world, 1), AStarReplanPathfinder(world.grid.shape[1], 10), world.targets(),
                      n_victims, RobotConfig())
    ex.assign(plan.sequences[1], 1)
    _walk(ex)
    assert not ex.out_of_energy and sorted(ex.rescued) == [1, 2], ex.rescued
    alone = _spare_robot_world(1, 90)
    states = [RobotPlanState(0, tuple(map(int, alone.robot_starts[0])), FULL_ENERGY)]
    assert plan_routes({0: [0, 1, 2]}, [], states, knowledge_distances(alone.grid, alone.targets(), states),
                       n_victims).seeded == {}


def _interrupted_expedition() -> tuple[TaskExecutor, list]:
    """On the island map (no obstacle anywhere), a robot full at station 0 sets out for the island station for victim
    1; a re-plan sends it to victim 0 next door, before its point of no return, and a later plan gives victim 1
    back. The executor when that is done, and its events since the first re-plan."""
    world = _island_world()
    ex = TaskExecutor(RobotBody(World(world.grid, victims=world.victims, stations=world.stations,
                                      robot_starts=np.array([[2, 5]]), seed=0), 0),
                      AStarReplanPathfinder(80, 10), world.targets(), 2, RobotConfig())
    ex.assign([2, 1], 1)
    for _ in range(8):
        ex.step()
    assert ex.expedition and not ex.expedition_rules.committed, ex.body.position
    ex.assign([0], 2)
    events = _walk(ex)
    assert ex.rescued == [0] and not ex.expedition
    ex.assign([2, 1], 3)
    return ex, events + _walk(ex)


def test_an_expedition_a_replan_ends_before_its_point_of_no_return_is_no_try(monkeypatch):
    """The interrupted walk of `_interrupted_expedition` learnt no obstacle: counted as a try, the island station
    would not be tried again for victim 1 (`_may_retry` asks for a grown map) and the victim was refused, as with the
    take-back patched out. It is not a try: the robot goes there and rescues it."""
    from robot.expedition import Expeditions

    ex, events = _interrupted_expedition()
    assert ex.rescued == [0, 1] and not ex.stranded and not ex.out_of_energy, [(e.kind, e.code) for e in events]
    assert not any(e.kind == "unreachable" for e in events)
    monkeypatch.setattr(Expeditions, "_take_back_the_try", lambda self: None)
    ex, events = _interrupted_expedition()
    assert ex.rescued == [0] and [e.target_id for e in events if e.kind == "unreachable"] == [1]
