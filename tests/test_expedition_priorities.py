"""What an expedition gives way to: the robot's own station's work first, a re-plan while it can still come back, and
a first plan's station that is no relocation while work is queued where the robot stands (robot/expedition.py)."""

from __future__ import annotations

import numpy as np

from common.config import RobotConfig
from common.world import World
from policy.pathfinding import AStarReplanPathfinder
from robot.body import RobotBody
from robot.executor import TaskExecutor

# Target ids of `_two_islands`: victims first, then stations.
V_HOME, V_FAR, HOME, FAR = 0, 1, 2, 3


def _two_islands() -> TaskExecutor:
    """Station HOME and, 68 cells on, station FAR: out of the tether (2 * 67 + 4 > 100), one way within a battery.
    Victim V_HOME next to HOME, V_FAR next to FAR (each fits from its own station only). The robot starts by HOME."""
    grid = np.zeros((10, 80), dtype=np.uint8)
    world = World(grid, victims=np.array([[4, 5], [72, 5]]), stations=np.array([[2, 5], [70, 5]]),
                  robot_starts=np.array([[3, 5]]), seed=0)
    return TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(80, 10), world.targets(), 2, RobotConfig())


def _walk(ex: TaskExecutor, until=lambda ex: False, limit: int = 20_000) -> list:
    events = []
    for _ in range(limit):
        if not ex.busy or ex.stranded or ex.out_of_energy or until(ex):
            break
        events += ex.step()
    return events


def test_the_victims_of_its_own_station_go_before_an_expedition():
    """Planned far victim first: the robot puts it off, rescues its own station's victim, then sets out."""
    ex = _two_islands()
    ex.assign([HOME, V_FAR, V_HOME], 1)
    events = _walk(ex)
    rescues = [e.target_id for e in events if e.kind == "rescued"]
    assert rescues == [V_HOME, V_FAR], [(e.kind, e.target_id) for e in events]
    assert ex.expedition_rules.deferrals == 1 and ex.expeditions == 1
    assert not ex.out_of_energy and not ex.stranded


def test_with_nothing_of_its_own_left_it_sets_out_at_once():
    ex = _two_islands()
    ex.assign([HOME, V_FAR], 1)
    events = _walk(ex)
    assert [e.target_id for e in events if e.kind == "rescued"] == [V_FAR]
    assert ex.expedition_rules.deferrals == 0


def test_a_re_plan_while_it_can_still_come_back_ends_the_expedition():
    """Out 10 cells on its way to FAR (far from its point of no return), a new plan gives it V_HOME: the expedition
    ends there, its claim with it, and the hard rule takes it back to its new victim."""
    ex = _two_islands()
    ex.assign([HOME, V_FAR], 1)
    _walk(ex, until=lambda ex: ex.expedition and ex.body.position[0] >= 12)
    assert ex.expedition and not ex.expedition_rules.committed
    ex.assign([V_HOME], 2)
    assert not ex.expedition and ex.expedition_rules.claim() is None
    events = _walk(ex)
    assert ex.rescued == [V_HOME] and not ex.stranded and not ex.out_of_energy, [(e.kind, e.reason) for e in events]
    assert max(e.position[0] for e in events) < 20, "it turned back"


def test_a_re_plan_past_the_point_of_no_return_walks_on_to_the_station_first():
    """Committed (no way back over seen cells), a new plan cannot turn it round: it walks on to FAR and charges there,
    then takes up the new plan (V_HOME, now by an expedition from FAR)."""
    ex = _two_islands()
    ex.assign([HOME, V_FAR], 1)
    _walk(ex, until=lambda ex: ex.expedition_rules.committed)
    assert ex.expedition_rules.committed
    ex.assign([V_HOME], 2)
    assert ex.queue == [FAR, V_HOME] and ex.expedition
    events = _walk(ex)
    charged = [e.target_id for e in events if e.kind == "charged"]
    assert charged[:1] == [FAR], [(e.kind, e.target_id) for e in events]
    assert ex.rescued == [V_HOME] and not ex.out_of_energy and not ex.stranded


def test_a_first_plans_station_beyond_the_tether_is_no_relocation_while_work_waits_here():
    """Planned to FAR first (on a map it does not know) for V_FAR, then V_HOME: standing full at HOME, it does not set
    out one way for FAR as a relocation (nothing else to do is what a relocation asks) while V_HOME fits from where it
    stands. FAR is refused for the tether, V_FAR put off, V_HOME rescued, and then the expedition for V_FAR."""
    ex = _two_islands()
    ex.assign([HOME, FAR, V_FAR, V_HOME], 1)
    events = _walk(ex)
    kinds = [(e.kind, e.target_id) for e in events]
    assert [t for k, t in kinds if k == "rescued"] == [V_HOME, V_FAR], kinds
    assert ("unreachable", FAR) in kinds and ex.expeditions == 1
    assert not ex.stranded and not ex.out_of_energy


def test_the_aps_view_of_what_is_ahead_holds_through_a_put_off():
    """`task_index` is what the AP reads as done (`APView.ahead`: the plan from there on): a victim put off is still
    ahead, and only when every entry before one is done does it move past it."""
    ex = _two_islands()
    ex.assign([HOME, V_FAR, V_HOME], 1)
    _walk(ex, until=lambda ex: ex.expedition_rules.deferrals == 1)
    assert ex.queue == [V_HOME, V_FAR] and ex.task_index == 1, "HOME done, V_FAR put off: the plan from V_FAR on"
    _walk(ex, until=lambda ex: V_HOME in ex.rescued)
    assert ex.queue == [V_FAR] and ex.task_index == 1
    _walk(ex)
    assert ex.rescued == [V_HOME, V_FAR] and ex.task_index == 3


def test_the_station_walked_on_to_is_not_in_the_aps_plan():
    ex = _two_islands()
    ex.assign([HOME, V_FAR], 1)
    _walk(ex, until=lambda ex: ex.expedition_rules.committed)
    ex.assign([V_HOME], 2)
    assert ex.queue == [FAR, V_HOME] and ex.task_index == 0, "FAR is the robot's own: V_HOME is the plan's first"
    _walk(ex, until=lambda ex: ex.queue == [V_HOME])
    assert ex.task_index == 0
    _walk(ex)
    assert ex.task_index == 1
