"""Relocation (edge/relocation.py): which idle robots move where, on random station graphs; every hop it asks fits the
energy rule (over cells seen free, or one way on the optimistic estimate), chains go through other components, and
the coverage equals a brute force's."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from common.energy import RESERVE, fits_from_full, tether_components
from common.world import FULL_ENERGY
from edge.planning import RobotPlanState, plan_routes
from edge.relocation import MAX_MOVE_HOPS, Mover, hop_kind, plan_relocation

INF = math.inf


def _line(n: int, gap: float) -> np.ndarray:
    """n stations on a line, `gap` apart (optimistic ways)."""
    xs = np.arange(n) * gap
    return np.abs(xs[:, None] - xs[None, :])


def _random_instance(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Mover]]:
    n = int(rng.integers(2, 7))
    pts = rng.uniform(0, 160, size=(n, 2))
    opt = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
    # Some ways known over cells seen free: never shorter than the optimistic way.
    known = np.where(rng.random((n, n)) < 0.3, opt * rng.uniform(1.0, 1.3, (n, n)), INF)
    known = np.minimum(known, known.T)
    np.fill_diagonal(known, 0.0)
    v = int(rng.integers(1, 12))
    st_to_v = rng.uniform(0, 80, size=(v, n))
    movers = [Mover(r, int(rng.integers(0, n)), float(rng.choice([FULL_ENERGY, rng.uniform(60, 100)])))
              for r in range(int(rng.integers(0, 5)))]
    return opt, known, st_to_v, movers


def _brute_force(opt: np.ndarray, known: np.ndarray, st_to_v: np.ndarray, victims: list[int], movers: list[Mover],
                 max_hops: int) -> int:
    """The most victims any assignment of movers to components (each reached by a chain of at most `max_hops`
    hops, each fitting one battery, the first on the mover's own) covers."""
    comps = tether_components(opt)
    comp_of = {s: i for i, c in enumerate(comps) for s in c}
    fits = fits_from_full(st_to_v)
    need = {i: {v for v in victims if fits[v, c].any()} for i, c in enumerate(comps)}
    n = len(opt)
    reach: list[set[int]] = []
    for m in movers:
        frontier, seen = {m.station}, {m.station}
        for depth in range(max_hops):
            power = m.battery if depth == 0 else FULL_ENERGY
            nxt = {t for s in frontier for t in range(n) if t not in seen
                   and hop_kind(float(opt[s, t]), float(known[s, t]), power) is not None}
            seen |= nxt
            frontier = nxt
        reach.append({comp_of[s] for s in seen} - {comp_of[m.station]})
    best = 0
    for choice in itertools.product(*[[None, *sorted(r)] for r in reach]):
        picked = [c for c in choice if c is not None]
        if len(picked) != len(set(picked)):
            continue
        best = max(best, len(set().union(*[need[c] for c in picked])) if picked else 0)
    return best


@pytest.mark.parametrize("seed", range(150))
def test_random_graphs_never_unsafe_and_optimal(seed: int) -> None:
    rng = np.random.default_rng(seed)
    opt, known, st_to_v, movers = _random_instance(rng)
    victims = list(range(len(st_to_v)))
    result = plan_relocation(opt, known, st_to_v, victims, movers)
    comps = tether_components(opt)
    comp_of = {s: i for i, c in enumerate(comps) for s in c}
    fits = fits_from_full(st_to_v)
    battery = {m.robot_id: m.battery for m in movers}
    start = {m.robot_id: m.station for m in movers}
    assert len({m.robot_id for m in result.moves}) == len(result.moves)
    assert len({comp_of[m.station] for m in result.moves}) == len(result.moves)
    for move in result.moves:
        assert 1 <= len(move.hops) <= MAX_MOVE_HOPS
        at = start[move.robot_id]
        assert move.start == at
        for i, hop in enumerate(move.hops):
            power = battery[move.robot_id] if i == 0 else FULL_ENERGY
            if hop.known:  # over cells seen free: paid for before it starts
                assert hop.length == known[at, hop.to] and hop.length + RESERVE <= power + 1e-9
            else:  # one way on the optimistic estimate: never a hop the battery cannot cover even there
                assert hop.length == opt[at, hop.to] and hop.length + RESERVE <= power + 1e-9
            at = hop.to
        assert comp_of[move.station] != comp_of[move.start]
        for v in move.victims:  # it is moved only for victims its new component serves
            assert fits[v, comps[comp_of[move.station]]].any()
    assert sorted(result.covered + result.uncovered) == victims
    assert len(result.covered) == _brute_force(opt, known, st_to_v, victims, movers, MAX_MOVE_HOPS)


def test_a_chain_through_another_component() -> None:
    # Stations 0, 1, 2 on a line 90 apart: one-way hops fit (90 + 4 <= 100), tethered ones do not, and 0 to 2
    # (180) fits no battery. The victim fits only from station 2: the robot at 0 goes through 1.
    opt = _line(3, 90.0)
    known = np.full((3, 3), INF)
    np.fill_diagonal(known, 0.0)
    st_to_v = np.array([[200.0, 110.0, 10.0]])
    result = plan_relocation(opt, known, st_to_v, [0], [Mover(7, 0)])
    assert result.covered == [0]
    (move,) = result.moves
    assert (move.robot_id, [h.to for h in move.hops], move.victims) == (7, [1, 2], (0,))
    assert move.unknown_hops == 2 and not move.safe
    # With one hop allowed, nobody gets there.
    assert plan_relocation(opt, known, st_to_v, [0], [Mover(7, 0)], max_hops=1).uncovered == [0]


def test_known_ways_first_and_a_battery_that_does_not_cover() -> None:
    opt = _line(3, 80.0)
    opt[0, 2] = opt[2, 0] = 80.0  # station 2 is 80 from both
    known = np.full((3, 3), INF)
    np.fill_diagonal(known, 0.0)
    known[1, 2] = known[2, 1] = 90.0  # robot 1's way is over cells seen free
    st_to_v = np.array([[100.0, 100.0, 5.0]])
    result = plan_relocation(opt, known, st_to_v, [0], [Mover(0, 0), Mover(1, 1)])
    (move,) = result.moves
    assert move.robot_id == 1 and move.safe  # the known way, though longer
    # A robot whose battery does not cover even the optimistic way one way is not moved.
    assert plan_relocation(opt, known, st_to_v, [0], [Mover(0, 0, battery=80.0)]).moves == []


def test_every_mover_to_a_distinct_component_and_banned_moves() -> None:
    opt = _line(4, 70.0)
    known = np.full((4, 4), INF)
    np.fill_diagonal(known, 0.0)
    st_to_v = np.array([[100.0, 5.0, 100.0, 100.0], [100.0, 100.0, 5.0, 100.0], [100.0, 100.0, 6.0, 100.0]])
    movers = [Mover(0, 0), Mover(1, 3)]
    result = plan_relocation(opt, known, st_to_v, [0, 1, 2], movers)
    assert result.covered == [0, 1, 2]
    assert {(m.robot_id, m.station) for m in result.moves} == {(0, 1), (1, 2)}
    # Robot 1 tried station 2 and did not get there: robot 0 takes the component with two victims.
    again = plan_relocation(opt, known, st_to_v, [0, 1, 2], movers, banned={(1, 2)})
    assert {(m.robot_id, m.station) for m in again.moves} == {(0, 2)} or again.covered == [0, 1, 2]
    assert all((m.robot_id, m.station) != (1, 2) for m in again.moves)
    # A component a robot that stays stands in needs no move.
    assert plan_relocation(opt, known, st_to_v, [0, 1, 2], movers, served=[2]).covered == [0]


def test_bad_input_is_refused() -> None:
    opt = _line(2, 50.0)
    with pytest.raises(ValueError, match="square"):
        plan_relocation(opt[:1], opt, np.zeros((1, 2)), [0], [])
    with pytest.raises(ValueError, match="NaN"):
        plan_relocation(np.array([[0.0, np.nan], [np.nan, 0.0]]), opt, np.zeros((1, 2)), [0], [])
    with pytest.raises(ValueError, match="not one of"):
        plan_relocation(opt, opt, np.zeros((1, 2)), [0], [Mover(0, 5)])
    with pytest.raises(ValueError, match="no row"):
        plan_relocation(opt, opt, np.zeros((1, 2)), [3], [])
    with pytest.raises(ValueError, match="twice"):
        plan_relocation(opt, opt, np.zeros((1, 2)), [0], [Mover(0, 0), Mover(0, 1)])


def test_plan_routes_moves_an_idle_robot_and_keeps_the_victim() -> None:
    """The AP's plan: a victim that fits only from station 2 (91 cells from station 1, beyond the tether) and every
    robot refused; robot 1 stands idle at station 1: it is moved there (the station, then the victim), and the
    victim is not given up with a tether proof."""
    stations = np.array([[0, 0], [100, 0], [191, 0]])
    victim = np.array([[196, 0]])
    targets = np.concatenate([victim, stations]).astype(float)
    robots = [RobotPlanState(0, (0, 0), FULL_ENERGY, back=0.0, last_station=1),
              RobotPlanState(1, (100, 0), FULL_ENERGY, back=0.0, last_station=2)]
    pts = np.concatenate([targets, np.array([r.position for r in robots], dtype=float)])
    dist = np.abs(pts[:, None, 0] - targets[None, :, 0])
    known = np.full((3, 3), INF)
    np.fill_diagonal(known, 0.0)
    refused = {0: {0, 1}}
    without = plan_routes({}, [0], robots, dist, 1, forbidden=refused, refused=refused, reached_stations={1, 2})
    assert 0 in without.beyond_tether  # before: given up
    plan = plan_routes({}, [0], robots, dist, 1, forbidden=refused, refused=refused, reached_stations={1, 2},
                       station_known=known)
    assert 0 not in plan.beyond_tether and [(m.robot_id, m.station) for m in plan.moves] == [(1, 2)]
    assert plan.sequences[1] == [3, 0]
    # A robot on its way keeps its move; a move that failed is not asked again, and the victim is then given up.
    kept = plan_routes({}, [0], robots, dist, 1, forbidden=refused, refused=refused, reached_stations={1, 2},
                       station_known=known, moving={1: [3, 0]})
    assert kept.sequences[1] == [3, 0] and not kept.moves
    banned = plan_routes({}, [0], robots, dist, 1, forbidden=refused, refused=refused, reached_stations={1, 2},
                         station_known=known, banned_moves={(1, 2)})
    assert 0 in banned.beyond_tether and not banned.moves


def _corridor_robot(length: int, wall_at: int | None = None):
    from common.config import RobotConfig
    from common.world import World
    from policy.pathfinding import AStarReplanPathfinder
    from robot.body import RobotBody
    from robot.executor import TaskExecutor

    grid = np.ones((5, length + 6), dtype=np.uint8)
    grid[2, 1:length + 3] = 0  # a straight corridor, one cell wide
    if wall_at is not None:
        grid[2, wall_at] = 1
    world = World(grid, victims=np.array([[length + 2, 2]]), stations=np.array([[1, 2], [length + 1, 2]]),
                  robot_starts=np.array([[1, 2]]), seed=0)
    ex = TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(grid.shape[1], grid.shape[0]), world.targets(), 1,
                      RobotConfig())
    return ex


def _walk(ex, limit: int = 50_000) -> list:
    events = []
    for _ in range(limit):
        if not ex.busy or ex.stranded or ex.out_of_energy:
            return events
        events += ex.step()
    raise AssertionError("executor did not finish")


def test_a_relocation_the_ap_asked_crosses_a_94_cell_corridor_one_way():
    """warehouse-10-20-10-2-1 seed 2, robot 0 killed: the victims of a station 94 cells away by a straight corridor.
    A victim's own expedition turns back at its point of no return (its commit rule wants the rest 1.8 times over);
    a relocation the AP asked of an idle robot (the station, then the victim) commits on the first-walk rule and gets
    there, never dry."""
    ex = _corridor_robot(94)
    ex.assign([1, 2, 0], 1)  # charge at station 0 first (the robot starts on it), then the relocation, the victim
    events = _walk(ex)
    assert ex.rescued == [0] and not ex.out_of_energy and not ex.stranded, [(e.kind, e.code) for e in events]
    assert ex.expeditions == 1 and min(e.battery for e in events) >= 0
    alone = _corridor_robot(94)
    alone.assign([1, 0], 1)  # the victim alone: its own expedition does not commit
    _walk(alone)
    assert alone.rescued == [] and not alone.out_of_energy


def test_a_relocation_blocked_on_the_way_never_runs_dry():
    """The corridor is closed 10 cells before the far station: the robot past its point of no return stops with
    energy left (stranded) or turns back; never dry."""
    ex = _corridor_robot(94, wall_at=85)
    ex.assign([1, 2, 0], 1)
    events = _walk(ex)
    assert ex.rescued == [] and not ex.out_of_energy and all(e.battery >= 0 for e in events)


def test_one_unknown_move_at_a_time_and_failed_hops_banned_for_every_robot() -> None:
    opt = _line(4, 70.0)
    known = np.full((4, 4), INF)
    np.fill_diagonal(known, 0.0)
    st_to_v = np.array([[100.0, 5.0, 100.0, 100.0], [100.0, 100.0, 5.0, 100.0], [100.0, 100.0, 6.0, 100.0]])
    movers = [Mover(0, 0), Mover(1, 3)]
    one = plan_relocation(opt, known, st_to_v, [0, 1, 2], movers, max_unknown_moves=1)
    assert [(m.robot_id, m.station) for m in one.moves] == [(1, 2)]  # the move covering most goes first
    assert plan_relocation(opt, known, st_to_v, [0, 1, 2], movers, max_unknown_moves=0).moves == []
    # A robot did not get across 3 -> 2: neither robot is asked that hop (either way), so station 2 is out of reach
    # for robot 1 (3 -> 2 is its only way), and robot 0 goes through 1 -> 2 instead.
    banned = plan_relocation(opt, known, st_to_v, [0, 1, 2], movers, banned_hops={(2, 3)})
    assert all((m.start, m.hops[0].to) not in {(3, 2), (2, 3)} for m in banned.moves)
    assert any(m.robot_id == 0 and m.station == 2 for m in banned.moves)


def test_the_ap_follows_a_move_until_a_charge_on_its_stations_and_bans_a_hop_a_robot_stranded_on() -> None:
    from common import wire
    from common.config import load_config
    from edge.joint import KnowledgeMap
    from edge.membership import Membership
    from edge.view import APView

    cfg = load_config(overrides=["robots=2", "victims=1"])
    view = APView(cfg, 0, Membership(cfg, 0, 0.0, alive_robots={0, 1}))
    view.poi = wire.PoiMessage(version=1, width=200, height=3, victims=np.array([[196, 1]], np.uint16),
                               stations=np.array([[0, 1], [100, 1], [191, 1]], np.uint16))
    view.knowledge = KnowledgeMap(200, 3)

    def status(rid: int, x: int, state: str = "moving") -> wire.StatusMessage:
        return wire.StatusMessage(robot_id=rid, seq=1, x=x, y=1, battery=100.0, state=state, task_index=0,
                                  allocation_version=1, steps=10, energy_used=1.0, rescued=np.array([], np.uint16))

    view.status = {0: status(0, 0), 1: status(1, 100)}
    view.last_charge = {0: 1, 1: 2}
    view.state.n_victims = 1
    view.state.refused = {0: {0: (0, 1), 1: (100, 1)}}
    plan = view.route_planner([0, 1])({}, [0])
    assert [(m.robot_id, m.station) for m in plan.moves] == [(1, 2)] and plan.sequences[1] == [3, 0]
    view.record_moves(plan)
    view.adopt(wire.PlanMessage.from_sequences(0, 2, "test", np.zeros(2, np.uint8),
                                               [np.array(plan.sequences.get(r, []), np.int64) for r in (0, 1)]))
    assert view.unknown_move_in_flight() and view.moves_in_progress([0, 1]) == {1: [3, 0]}
    # While it is under way, no other move with an unknown hop is asked, and its own is kept.
    again = view.route_planner([0, 1])({}, [0])
    assert again.sequences[1] == [3, 0] and not again.moves
    # It strands on the way: the move ends, and no robot is asked the hop 1 -> 2 again (the victim is then given up).
    view.status[1] = status(1, 150, "stuck")
    assert view.moves_in_progress([0]) == {} and (1, 2) in view.banned_hops and not view.moves
    # Charged at the move's station: the move is done (the next plan decides from there).
    view.status[1] = status(1, 100)
    view.record_moves(plan)
    view.last_charge[1] = 3
    assert view.moves_in_progress([0, 1]) == {} and not view.moves


def test_with_every_robot_done_no_victim_waits_for_a_later_move() -> None:
    """Robot 0 is busy (a victim of its own), robot 1 idle but banned from the one move: the victim waits for robot
    0's later move. With no robot busy (nothing to wait for), the tether proof stands: no stall."""
    stations = np.array([[10, 0], [100, 0], [191, 0]])
    victims = np.array([[196, 0], [13, 0]])
    targets = np.concatenate([victims, stations]).astype(float)
    robots = [RobotPlanState(0, (10, 0), FULL_ENERGY, back=0.0, last_station=2),
              RobotPlanState(1, (100, 0), FULL_ENERGY, back=0.0, last_station=3)]
    pts = np.concatenate([targets, np.array([r.position for r in robots], dtype=float)])
    dist = np.abs(pts[:, None, 0] - targets[None, :, 0])
    known = np.full((3, 3), INF)
    np.fill_diagonal(known, 0.0)
    refused = {0: {0, 1}}
    kw = dict(forbidden=refused, refused=refused, reached_stations={2, 3}, station_known=known,
              banned_moves={(1, 2)})
    busy = plan_routes({0: [1]}, [0], robots, dist, 2, **kw)
    assert 0 in busy.kept_for_moves and 0 in busy.unplaced and 0 not in busy.beyond_tether
    done = plan_routes({0: [1]}, [0], robots, dist, 2, wait_for_moves=False, **kw)
    assert 0 in done.beyond_tether and not done.kept_for_moves


def _stuck_view():  # noqa: ANN202  (a view and its status maker)
    """The stuck state of warehouse-10-20-10-2-1 seed 2 (robot 0 killed early), on an AP's view: a corridor with
    stations 0, 1, 2 at x = 0, 100, 191 (target ids 1, 2, 3) and one victim by station 2."""
    from common import wire
    from common.config import load_config
    from edge.joint import KnowledgeMap
    from edge.membership import Membership
    from edge.view import APView

    cfg = load_config(overrides=["robots=2", "victims=1", "allocation.algorithm=greedy"])
    view = APView(cfg, 0, Membership(cfg, 0, 0.0, alive_robots={0, 1}))
    view.poi = wire.PoiMessage(version=1, width=200, height=3, victims=np.array([[196, 1]], np.uint16),
                               stations=np.array([[0, 1], [100, 1], [191, 1]], np.uint16))
    view.knowledge = KnowledgeMap(200, 3)
    view.state.n_victims = 1

    def status(rid: int, x: int, state: str, version: int = 1) -> wire.StatusMessage:
        return wire.StatusMessage(robot_id=rid, seq=1, x=x, y=1, battery=100.0, state=state, task_index=0,
                                  allocation_version=version, steps=10, energy_used=1.0,
                                  rescued=np.array([], np.uint16))

    return view, status


def test_a_victim_refused_for_good_elsewhere_is_offered_again_at_a_station_new_to_the_robot() -> None:
    """Both robots refused victim 0 three times standing at station 0 (for good there), then charged at station 2,
    which it fits from and where neither had charged. Before: never offered it again (no tether proof: it fits from
    a station they charged at; no move: it is their own component), and the mission stalled. Now a first charge at
    a station new to a robot asks it again from there, once per (robot, victim, station): no ping-pong."""
    from common import wire
    from edge.mission import MAX_REFUSALS_PER_VICTIM

    view, status = _stuck_view()
    for rid in (0, 1):
        assert view.record_charge(rid, 1) == []  # station 0: nothing refused yet
        for _ in range(MAX_REFUSALS_PER_VICTIM):
            assert view.state.record_refusal(0, rid, (0, 1), {"robot": rid, "victim": 0})
    assert view.state.refused[0] == {0: None, 1: None}  # for good
    assert view.record_charge(0, 1) == []  # again where it refused: nothing asked again
    assert view.record_charge(0, 3) == [0] and view.record_charge(1, 3) == [0]  # station 2, new to both
    assert view.state.refused[0] == {} and view.state.tried()[0] == {0, 1}  # tried still says who tried
    view.status = {0: status(0, 191, "done"), 1: status(1, 191, "done")}
    view.adopt(wire.PlanMessage.from_sequences(0, 1, "test", np.zeros(2, np.uint8), [np.array([], np.int64)] * 2))
    plan = view.route_planner([0, 1])({}, [0])
    assert 0 in plan.sequences[0] + plan.sequences[1] and not plan.unplaced and not plan.exhausted
    # Refused again there, for good: a charge at a station it has charged at asks nothing, and a robot is asked
    # again at most once per station (even if its view of where it charged were lost).
    for rid in (0, 1):
        for _ in range(MAX_REFUSALS_PER_VICTIM):
            view.state.record_refusal(0, rid, (191, 1), {"robot": rid, "victim": 0})
        assert view.record_charge(rid, 3) == []
    view.stations_charged[0].discard(3)
    assert view.record_charge(0, 3) == [] and view.state.refused[0] == {0: None, 1: None}
    # A victim the watchdog took back (for good, not refused three times) is not asked again at a new station.
    view.state.refused[0][1] = None
    view.state.times_refused[(1, 0)] = 0
    assert view.record_charge(1, 2) == [] and view.state.refused[0][1] is None


def test_the_stuck_state_ends_with_an_exhausted_give_up_only_when_the_fleet_has_settled() -> None:
    """The victim fits from station 0, where both robots in service charged (so no tether proof holds), both refused
    it standing there, and no move is possible (the victim's component is their own). With every robot done, none
    on a move, none asked one, it is given up with an `exhausted` proof of the AP's own records (not a reach claim);
    while a robot is busy, on a move, or given other work, it waits."""
    stations = np.array([[0, 0], [100, 0]])
    victims = np.array([[10, 0], [30, 0]])
    targets = np.concatenate([victims, stations]).astype(float)
    robots = [RobotPlanState(0, (0, 0), FULL_ENERGY, back=0.0, last_station=2),
              RobotPlanState(1, (0, 0), FULL_ENERGY, back=0.0, last_station=2)]
    pts = np.concatenate([targets, np.array([r.position for r in robots], dtype=float)])
    dist = np.abs(pts[:, None, 0] - targets[None, :, 0])
    known = np.full((2, 2), INF)
    np.fill_diagonal(known, 0.0)
    refused = {0: {0, 1}}
    kw = dict(forbidden=refused, refused=refused, reached_stations={2}, station_known=known, banned_hops={(0, 1)})
    unsettled = plan_routes({}, [0], robots, dist, 2, wait_for_moves=False, **kw)
    assert unsettled.unplaced == [0] and not unsettled.exhausted and not unsettled.beyond_tether  # the old stall
    done = plan_routes({}, [0], robots, dist, 2, wait_for_moves=False, exhaust=True, **kw)
    assert not done.moves and not done.unplaced and not done.beyond_tether and set(done.exhausted) == {0}
    proof = done.exhausted[0]
    assert proof["kind"] == "exhausted" and proof["reach_claim"] is False and "reachable" not in proof
    assert proof["refused_by"] == [0, 1] and proof["no_chain"] == [] and proof["fits_from"] == [0]
    assert 0 in proof["stations_reachable"] and proof["banned_hops"] == [[0, 1]]
    assert proof["last_stations"] == {"0": 0, "1": 0}
    # Another victim given to robot 0 now: it may charge somewhere new and be asked again there. Not settled.
    busy = plan_routes({0: [1]}, [0], robots, dist, 2, exhaust=True, **kw)
    assert busy.unplaced == [0] and not busy.exhausted and busy.sequences[0]
    moving = plan_routes({}, [0], robots, dist, 2, wait_for_moves=False, exhaust=True, moving={1: [3]}, **kw)
    assert moving.unplaced == [0] and not moving.exhausted  # a move under way may change the answer


def test_the_view_calls_the_fleet_settled_only_when_every_robot_is_done_and_none_can_come_back() -> None:
    """`APView.fleet_settled` (what `Planner.give_up_exhausted` waits for): every planning robot done with the plan
    in force, no move under way, and every other robot of the mission out of service or lost for `robot_lost_s`. A
    robot killed a moment ago (perhaps restarting) keeps it unsettled; so does a status of an older plan."""
    from common import wire

    view, status = _stuck_view()
    view.adopt(wire.PlanMessage.from_sequences(0, 1, "test", np.zeros(2, np.uint8),
                                               [np.array([0], np.int64), np.array([], np.int64)]))
    view.last_charge = {0: 3, 1: 3}
    view.state.refused = {0: {0: None, 1: None}}
    view.state.times_refused = {(0, 0): 3, (1, 0): 3}
    view.status = {0: status(0, 191, "moving"), 1: status(1, 191, "done")}
    assert not view.fleet_settled([0, 1], 10.0)  # robot 0 is busy
    view.status[0] = status(0, 191, "done", version=0)
    assert not view.fleet_settled([0, 1], 10.0)  # done with an older plan: the plan in force may not be out yet
    view.status[0] = status(0, 191, "done")
    assert view.fleet_settled([0, 1], 10.0)
    plan = view.route_planner([0, 1], exhaust=True)({}, [0])
    assert set(plan.exhausted) == {0} and not plan.unplaced
    view.moves[1] = ([3, 1], True)  # robot 1 on a move back to station 0: under way
    view.adopt(wire.PlanMessage.from_sequences(0, 1, "test", np.zeros(2, np.uint8),
                                               [np.array([0], np.int64), np.array([1], np.int64)]))
    view.status[1] = status(1, 191, "done")
    assert not view.fleet_settled([0, 1], 10.0)
    view.moves.clear()
    # Robot 1 killed: its token gone; unsettled until it is lost for robot_lost_s.
    view.members.alive_robots.discard(1)
    view.members.gone_since[("robot", 1)] = 10.0
    assert not view.fleet_settled([0], 10.0 + view.cfg.robot_lost_s / 2)
    assert view.fleet_settled([0], 11.0 + view.cfg.robot_lost_s)


def test_the_lead_gives_the_victim_up_as_exhausted_once_the_fleet_has_settled() -> None:
    """`Planner.give_up_exhausted` (what `Lead._all_done` calls before it would stop re-planning a futile state): a
    victim both robots refused for good at station 2, which it fits from and where both stand done: given up with
    an `exhausted` proof, once; not while a robot is busy; and the state is looked at again only when it changed."""
    from common import wire
    from edge.replanning import Planner

    view, status = _stuck_view()
    view.knowledge.grid[:] = 0  # every cell seen
    view.adopt(wire.PlanMessage.from_sequences(0, 1, "test", np.zeros(2, np.uint8),
                                               [np.array([0], np.int64), np.array([], np.int64)]))
    view.last_charge = {0: 3, 1: 3}
    view.stations_charged = {0: {3}, 1: {3}}
    view.state.refused = {0: {0: None, 1: None}}
    view.state.times_refused = {(0, 0): 3, (1, 0): 3}
    view.status = {0: status(0, 191, "moving"), 1: status(1, 191, "done")}
    planner = Planner(view.cfg, 0, view, None, clock=lambda: 0.0, started_at=0.0,  # type: ignore[arg-type]
                      take_in=lambda: None)
    assert not planner.give_up_exhausted(10.0) and view.state.remaining() == [0]  # robot 0 busy
    view.status[0] = status(0, 191, "done")
    assert planner.give_up_exhausted(10.0) and view.state.remaining() == []
    assert view.state.proofs[0]["kind"] == "exhausted" and view.state.given_up[0].startswith("exhausted")
    assert not planner.give_up_exhausted(11.0)  # nothing left
