"""Anytime allocation: the fast first plan, the learned plan weighed on the robots' current states, and the
pieces it is made of (edge.anytime)."""

from __future__ import annotations

import time

import numpy as np
import pytest

import edge.replanning as replanning
from common import wire
from common.config import load_config
from common.world import build_world, scan_pois
from edge.allocation import Allocation, AllocationProblem, NN2OptAllocator
from edge.anytime import BackgroundTraining, commit_problem, learned_orders, switch_decision
from edge.ap import APProcess
from edge.testing import lead_on_fake_bus, robot_reports


def _problem() -> AllocationProblem:
    return AllocationProblem(robot_positions=np.array([[0.0, 0.0], [10.0, 0.0]]), robot_energy=np.array([100.0, 80.0]),
                             victims=np.array([[3.0, 4.0], [10.0, 5.0], [20.0, 0.0]]),
                             stations=np.array([[5.0, 5.0]]), visited=np.zeros(3, dtype=bool), robot_ids=[0, 2])


def test_commit_problem_moves_each_robot_past_its_leg_in_progress() -> None:
    p = commit_problem(_problem(), {0: (0.0, 0.0), 2: (10.0, 0.0)}, {0: 90.0, 2: 50.0}, open_victims=[0, 2],
                       committed={0: 0})
    assert p.robot_positions.tolist() == [[3.0, 4.0], [10.0, 0.0]]
    assert p.robot_energy[0] == pytest.approx(90.0 - 5.0 - p.rescue_of(0)) and p.robot_energy[1] == 50.0
    assert p.visited.tolist() == [True, True, False]  # 0 committed, 1 closed, 2 open


def test_learned_orders_keep_the_committed_victim_first_and_drop_closed_ones() -> None:
    alloc = Allocation("mhdqn", [[1, 2, 3], [0]], [0.0, 0.0], [], {})  # 3 is a station (V = 3)
    orders = learned_orders(alloc, [0, 2], 3, open_victims={0, 2}, committed={2: 0})
    assert orders == {0: [2], 2: [0]}


@pytest.mark.parametrize(("in_force", "u_in", "learned", "u_l", "take"), [
    (100.0, 0, 97.0, 0, True), (100.0, 0, 99.0, 0, False), (100.0, 1, 150.0, 0, True), (100.0, 0, 50.0, 1, False)])
def test_switch_decision(in_force: float, u_in: int, learned: float, u_l: int, take: bool) -> None:
    took, why = switch_decision(in_force, u_in, learned, u_l, margin=0.02)
    assert took is take and why


class _Learned:
    """A stand-in learned allocator (pure logic under test is the AP's; the net is tested in test_alloc_mhdqn):
    its training takes `delay` seconds, its re-plan gives every open victim to robot 0 in id order."""

    name = "mhdqn"

    def __init__(self, delay: float, good: bool = False) -> None:
        self.delay, self.good, self.replanned_from = delay, good, None

    def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
        time.sleep(self.delay)
        return self.replan(problem)

    def replan(self, problem: AllocationProblem) -> Allocation:
        self.replanned_from = problem
        if self.good:  # the learned plan as good as nn2opt's from the current states
            return NN2OptAllocator().allocate(problem)
        open_ = [int(v) for v in np.flatnonzero(~problem.visited)]
        seqs = [open_] + [[] for _ in range(problem.n_robots - 1)]
        return Allocation(self.name, seqs, [0.0] * problem.n_robots, [], {})


def _cfg(mode: str):  # noqa: ANN202
    return load_config(overrides=["robots=2", "aps=1", "victims=6", "world.size=16", "seed=2", "mission=t1",
                                  f'allocation.mode="{mode}"', 'robot.pathfinder="astar-replan"',
                                  "model.upload=false", "allocation.further_training=false"])


def test_anytime_dispatches_a_fast_plan_first_and_weighs_the_learned_one_later() -> None:
    ap, bus = lead_on_fake_bus(_cfg("anytime"))
    learned = _Learned(delay=0.3)
    ap.lead.planner.allocator = learned
    ap.tick()
    first = [m for _, m in bus.published if isinstance(m, wire.PlanMessage)]
    assert len(first) == 1 and ap.lead.planner.plans[0]["algorithm"] == "nn2opt"
    # dispatched while the learned one trains
    assert ap.lead.planner.background is not None and ap.lead.planner.plans[0]["seconds"] < 2.0
    assert ap.lead.planner.background.wait(10.0)
    ap.tick()
    assert len(ap.lead.planner.candidates) == 1
    cand = ap.lead.planner.candidates[0]
    assert cand["algorithm"] == "mhdqn" and cand["in_force"] == 1 and "estimate" in cand and cand["why"]
    # Robot 0 gets every victim: far worse than nn2opt's split, so the plan in force stays.
    assert cand["taken"] is False and len(ap.lead.planner.plans) == 1
    assert learned.replanned_from is not None and learned.replanned_from.robot_ids == [0, 1]


def test_anytime_takes_a_learned_plan_that_beats_the_one_in_force() -> None:
    ap, bus = lead_on_fake_bus(_cfg("anytime"))
    ap.lead.planner.allocator = _Learned(delay=0.0, good=True)
    ap.tick()
    ap.lead.planner.background.wait(10.0)
    # The plan in force made artificially bad: every victim on robot 1, in reverse order.
    n_v = len(ap.lead.view.poi.victims)
    ap.lead.view.plan = ap.lead.planner.plan_message(1, "nn2opt", {0: [], 1: list(range(n_v))[::-1]}, {0: 0, 1: 0})
    ap.cfg.allocation.switch_margin = 0.0
    before = ap.lead.view.remaining_orders([0, 1])
    ap.tick()
    cand = ap.lead.planner.candidates[0]
    assert before[1] == list(range(n_v))[::-1]
    assert cand["taken"] and cand["estimate"] < cand["in_force_estimate"]
    assert len(ap.lead.planner.plans) == 2 and ap.lead.planner.plans[1]["algorithm"] == "mhdqn"
    assert "replaces v1" in ap.lead.planner.plans[1]["reason"] and ap.lead.view.plan.allocation_version == 2
    # Robot 1's leg in progress (the first victim of its old order) stays its first task; every open victim is
    # in exactly one route of the new plan.
    seqs = ap.lead.planner.plans[1]["sequences"]
    assert [t for t in seqs["1"] if t < n_v][0] == before[1][0]
    placed = sorted(t for s in seqs.values() for t in s if t < n_v)
    assert placed == sorted(set(placed)) == sorted(ap.lead.view.state.remaining())


def _joiners_cfg():  # noqa: ANN202
    return load_config(overrides=["robots=4", "aps=1", "victims=12", "world.size=16", "seed=4", "mission=t2",
                                  'robot.pathfinder="astar-replan"', "model.upload=false",
                                  "allocation.further_training=false", "allocation.algorithm=greedy",
                                  "join_timeout_s=0.05"])


def test_robots_that_report_after_the_first_plan_are_folded_in(monkeypatch: pytest.MonkeyPatch) -> None:
    """A fleet still starting: the first plan goes to the two robots heard; the two that report later get work
    from one re-plan over all four, each leg in progress kept, every open victim in exactly one route."""
    monkeypatch.setattr(replanning, "JOINER_SETTLE_S", 0.0)
    ap, bus = lead_on_fake_bus(_joiners_cfg(), reporting=[0, 1])
    time.sleep(0.1)  # the join timeout passes with robots 2 and 3 alive but silent
    ap.tick()
    assert len(ap.lead.planner.plans) == 1 and ap.lead.planner.plans[0]["robots"] == [0, 1]
    before = ap.lead.view.remaining_orders([0, 1])
    robot_reports(bus, 2)
    robot_reports(bus, 3)
    ap._drain(0.0)
    ap.tick()
    assert len(ap.lead.planner.plans) == 2, ap.lead.planner.plans
    new = ap.lead.planner.plans[1]
    assert new["robots"] == [0, 1, 2, 3] and "robots [2, 3] joined" in new["reason"]
    assert new["makespan"] < ap.lead.planner.plans[0]["makespan"]
    n_v = len(ap.lead.view.poi.victims)
    seqs = {int(r): [t for t in seq if t < n_v] for r, seq in new["sequences"].items()}
    assert seqs[2] or seqs[3], "a joiner got no victim"
    for r in (0, 1):
        assert seqs[r][:1] == before[r][:1], "a leg in progress was taken away"
    placed = sorted(t for seq in seqs.values() for t in seq)
    assert placed == sorted(set(placed)) == sorted(ap.lead.view.state.remaining())
    # Weighed once: the same joiners do not re-plan again and again.
    ap.tick()
    assert len(ap.lead.planner.plans) == 2


def test_a_joiner_that_cannot_shorten_the_mission_is_weighed_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(replanning, "JOINER_SETTLE_S", 0.0)
    ap, bus = lead_on_fake_bus(_joiners_cfg(), reporting=[0, 1, 2])
    time.sleep(0.1)
    ap.tick()
    assert len(ap.lead.planner.plans) == 1
    ap.cfg.allocation.switch_margin = 0.99  # nothing can be 99 % shorter
    robot_reports(bus, 3)
    ap._drain(0.0)
    ap.tick()
    ap.tick()
    assert len(ap.lead.planner.plans) == 1 and 3 in ap.lead.view.planned_for


def test_pretrain_first_is_the_papers_order() -> None:
    ap, bus = lead_on_fake_bus(_cfg("pretrain-first"))
    ap.lead.planner.allocator = _Learned(delay=0.0)
    ap.lead.planner.anytime = False
    ap.tick()
    assert ap.lead.planner.plans[0]["algorithm"] == "mhdqn" and ap.lead.planner.background is None


def test_background_training_reports_a_failure_instead_of_raising() -> None:
    class Broken:
        name = "mhdqn"

        def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
            raise RuntimeError("boom")

    job = BackgroundTraining(Broken(), _problem(), seed=1)
    assert job.wait(5.0) and job.result is None and isinstance(job.error, RuntimeError)


# --------------------------------------------------------------------------- what re-planning is made of


@pytest.mark.parametrize("seed", range(6))
def test_distance_fields_equal_one_dijkstra_per_point(seed: int) -> None:
    from common.world import distance_field, distance_fields

    rng = np.random.default_rng(seed)
    grid = (rng.random((23, 31)) < 0.1 + 0.07 * seed).astype(np.uint8)  # from open to mazy
    points = [(int(rng.integers(31)), int(rng.integers(23))) for _ in range(7)]
    fields = distance_fields(grid, points)
    for p, f in zip(points, fields, strict=True):
        ref = distance_field(grid, [p])
        assert np.array_equal(np.isfinite(ref), np.isfinite(f))
        assert np.array_equal(ref[np.isfinite(ref)], f[np.isfinite(f)])  # the same sums, bit for bit


def test_the_travel_variant_trains_searches_and_is_named() -> None:
    from edge.allocation import check_feasible, make_allocator

    p = AllocationProblem(robot_positions=np.array([[1.0, 1.0], [14.0, 14.0]]), robot_energy=np.array([100.0, 100.0]),
                          victims=np.array([[2.0, 9.0], [12.0, 3.0], [8.0, 8.0], [3.0, 14.0], [14.0, 6.0]]),
                          stations=np.array([[8.0, 1.0]]), visited=np.zeros(5, dtype=bool))
    alloc = make_allocator("mhdqn-travel", seed=3, pretrain_steps=1500).allocate(p, seed=3)
    assert alloc.algorithm == "mhdqn-travel" and not check_feasible(p, alloc) and not alloc.unassigned
    assert alloc.info["local_search"]["passes"] >= 1 and "tie_tolerance" in alloc.info
    again = make_allocator("mhdqn-travel", seed=3, pretrain_steps=1500).allocate(p, seed=3)
    assert again.sequences == alloc.sequences  # step budgets and a search that ends by itself: deterministic


def test_makespan_is_the_longest_robot_with_its_rescues() -> None:
    from experiments.alloc import MapPaths, makespan_on_map, robot_travel_on_map

    p = _problem()
    paths = MapPaths(np.zeros((25, 25), dtype=np.uint8))
    alloc = Allocation("x", [[0], [1, 2]], [0.0, 0.0], [], {})
    walks = robot_travel_on_map(paths, p, alloc)
    span = makespan_on_map(paths, p, alloc)
    assert span == pytest.approx(max(walks[0] + p.rescue_of(0), walks[1] + p.rescue_of(1) + p.rescue_of(2)))


def test_a_victim_rescued_by_another_robot_leaves_the_sequence_it_was_still_in() -> None:
    """Robot B reports a rescue of a victim still ahead in robot A's sequence (B came back after it was given up
    for lost, or rescued it before a re-plan reached it): the lead publishes a plan version without it, and A's
    next tasks do not list it, so it is not walked to (nor rescued) twice."""
    ap, bus = lead_on_fake_bus(_joiners_cfg())
    ap.tick()
    assert len(ap.lead.planner.plans) == 1
    plan = ap.lead.view.plan
    n_v = len(ap.lead.view.poi.victims)
    a = next(r for r in range(4) if any(t < n_v for t in plan.sequence(r)))
    b = next(r for r in range(4) if r != a)
    x = int(next(t for t in plan.sequence(a) if t < n_v))
    vx, vy = (int(c) for c in ap.lead.view.poi.victims[x])
    robot_bus = bus.network.bus(bus.cfg, "robot", b)
    ap.lead.view.assigned_ever[b].add(x)  # B held x in an earlier plan (a robot rescues only what a plan gave it)
    was = ap.lead.view.status[b]  # B walked there from its last report, within its top speed (edge/claims.py)
    steps = int(was.steps) + max(abs(vx - int(was.x)), abs(vy - int(was.y)))
    robot_bus.publish(robot_bus.keys.status(b), wire.StatusMessage(
        robot_id=b, seq=int(was.seq) + 1, x=vx, y=vy, battery=60.0, state=wire.RobotState.moving, task_index=0,
        allocation_version=plan.allocation_version, steps=steps, energy_used=float(steps),
        rescued=np.array([x], dtype=np.uint16)))
    ap._drain(0.0)
    assert ap.lead.view.state.rescued.get(x) == b
    ap.tick()
    pruned = ap.lead.planner.plans[-1]
    assert pruned["algorithm"] == "prune" and pruned["pruned"] == {str(a): [x]}, ap.lead.planner.plans
    now = ap.lead.view.plan
    assert now.allocation_version > plan.allocation_version and x not in now.sequence(a).tolist()
    others = {r: plan.sequence(r).tolist() for r in range(4) if r != a}
    assert {r: now.sequence(r).tolist() for r in range(4) if r != a} == others, "only A's sequence changes"
    tasks = [m for _, m in bus.published if isinstance(m, wire.TasksMessage) and m.robot_id == a]
    assert tasks[-1].allocation_version == now.allocation_version and x not in tasks[-1].targets.tolist()
    ap.tick()
    assert ap.lead.planner.plans[-1] is pruned, "pruned once"


def test_a_new_plan_version_passes_every_version_a_robot_holds() -> None:
    """A lead that took over without the last plan of the lead before it (robots report holding v3): its next
    plan is v4, not a second v2 or v3 that the robots would ignore; a status claiming an implausible jump is
    not followed."""
    ap, bus = lead_on_fake_bus(_joiners_cfg())
    ap.tick()
    assert ap.lead.view.plan.allocation_version == 1 and ap.lead.planner.next_version() == 2

    def holding(rid: int, version: int) -> None:
        x, y = (int(v) for v in build_world(bus.cfg).robot_starts[rid])
        robot_bus = bus.network.bus(bus.cfg, "robot", rid)
        robot_bus.publish(robot_bus.keys.status(rid), wire.StatusMessage(
            robot_id=rid, seq=5, x=x, y=y, battery=100.0, state=wire.RobotState.moving, task_index=0,
            allocation_version=version, steps=0, energy_used=0.0, rescued=np.zeros(0, dtype=np.uint16)))
        ap._drain(0.0)

    holding(0, 3)
    assert ap.lead.view.status[0].allocation_version == 3 and ap.lead.planner.next_version() == 4
    holding(1, 60_000)
    assert ap.lead.planner.next_version() == 4, "an implausible version is not followed"


def test_a_robot_left_without_targets_by_a_new_plan_is_told_so() -> None:
    """Mission-matrix small seed 116: a refusal re-plan gave robot 0's last victim to robot 3 and robot 0 nothing;
    a robot with no targets got no task message, walked on to its old victim, and it was rescued twice. Now an
    empty task list goes to every robot that holds an older plan's targets."""
    ap, bus = lead_on_fake_bus(_joiners_cfg())
    ap.tick()
    plan = ap.lead.view.plan
    a = next(r for r in range(4) if len(plan.sequence(r)))
    x, y = (int(v) for v in build_world(bus.cfg).robot_starts[a])
    robot_bus = bus.network.bus(bus.cfg, "robot", a)
    robot_bus.publish(robot_bus.keys.status(a), wire.StatusMessage(
        robot_id=a, seq=2, x=x, y=y, battery=100.0, state=wire.RobotState.moving, task_index=0,
        allocation_version=plan.allocation_version, steps=0, energy_used=0.0, rescued=np.zeros(0, dtype=np.uint16)))
    ap._drain(0.0)
    others = {r: [int(t) for t in plan.sequence(r)] for r in range(4) if r != a}
    others[next(iter(others))] += [int(t) for t in plan.sequence(a)]
    new = ap.lead.planner.plan_message(ap.lead.planner.next_version(), "test", others, {r: 0 for r in range(4)})
    ap.lead.planner.send(new, time.monotonic())
    ap.lead.dispatch.tasks(time.monotonic())
    ap.send_pending()
    to_a = [m for _, m in bus.published if isinstance(m, wire.TasksMessage) and m.robot_id == a]
    assert to_a[-1].allocation_version == new.allocation_version and len(to_a[-1].targets) == 0
    idle = [r for r in range(4) if r != a and not others[r]]
    assert not any(m.robot_id in idle and m.allocation_version == new.allocation_version
                   for _, m in bus.published if isinstance(m, wire.TasksMessage)), "no plan held: nothing to stop"


def test_an_ap_that_takes_over_as_lead_trains_the_learned_allocator_on_the_first_problem() -> None:
    """The lead's background pre-training dies with it: the AP that takes over trains its own, on the first
    problem as it saw it when it adopted the first plan, so the learned plan is still weighed and joint training
    (Algorithm 1) still follows."""
    cfg = load_config(overrides=["robots=2", "aps=2", "victims=6", "world.size=16", "seed=2", "mission=t2",
                                 'allocation.mode="anytime"', 'robot.pathfinder="astar-replan"', "ap_lost_s=0.05",
                                 "model.upload=false", "allocation.further_training=false"])
    lead, bus = lead_on_fake_bus(cfg)
    lead.lead.planner.allocator = _Learned(delay=3.0)  # still training when its AP dies
    other_bus = bus.network.bus(cfg, "ap", 1)
    other = APProcess(cfg, 1, other_bus)
    other.setup()
    other_bus.declare_alive()
    other.lead.planner.allocator = _Learned(delay=0.0)
    other_bus.publish(other_bus.keys.poi(), scan_pois(build_world(cfg)))  # as the scanner answers its query
    for rid in range(cfg.robots):
        robot_reports(other_bus, rid)
    other._drain(0.0)
    lead.tick()
    other._drain(0.0)
    planner = other.lead.planner
    assert other.lead.view.plan is not None and other.lead.view.plan.ap_id == 0 and planner.background is None
    assert planner.first_problem is not None and planner.first_problem.robot_ids == [0, 1]
    assert int((~planner.first_problem.visited).sum()) == len(lead.lead.view.poi.victims)
    [adopted] = planner.adopted
    assert "total_travel" not in adopted, "costed only once its tasks are out"
    other.tick()  # costed here: the maker's own record dies with it
    assert adopted["version"] == 1 and adopted["total_travel"] > 0 and adopted["estimated_by_ap"] == 1
    bus.close()  # the lead AP dies, its training with it
    other._drain(0.0)
    time.sleep(0.1)  # past ap_lost_s
    assert other.is_lead
    other.tick()
    assert planner.background is not None and planner.background.problem is planner.first_problem
    assert planner.background.wait(10.0)
    other.tick()
    assert [c["algorithm"] for c in planner.candidates] == ["mhdqn"], "the learned plan was weighed after take-over"
    assert planner.first_allocation is planner.background.result, "joint training compares against this plan"
