"""The AP's pure lead (edge/lead.py): events in, actions out, its phases; no bus, no clock but the times given."""

from __future__ import annotations

import numpy as np

from common import wire
from common.config import load_config
from common.keys import Keys
from common.transport import Inbound, Presence
from common.trust import Refusals
from common.world import build_world, scan_pois
from edge.events import ForgetModelVersions, Publish, QueryPoi, Tick
from edge.lead import Lead, LeadPhase

CFG = load_config(overrides=["robots=2", "aps=1", "victims=4", "world.size=16", "seed=3", "mission=lead",
                             "allocation.algorithm=greedy", 'robot.pathfinder="astar-replan"', "model.upload=false"])
KEYS = Keys(CFG.mission)


def status(rid: int, seq: int, version: int = -1, state: wire.RobotState = wire.RobotState.idle) -> Inbound:
    x, y = (int(v) for v in build_world(CFG).robot_starts[rid])
    return Inbound(KEYS.status(rid), wire.StatusMessage(
        robot_id=rid, seq=seq, x=x, y=y, battery=100.0, state=state, task_index=0, allocation_version=version,
        steps=0, energy_used=0.0, rescued=np.zeros(0, dtype=np.uint16)))


def joined_lead(t: float = 100.0) -> Lead:
    lead = Lead(CFG, 0, KEYS, Refusals("ap 0"), clock=lambda: t, started_at=t)
    assert lead.step(t, [Tick()]) == [QueryPoi(timeout_s=1.0)], "no PoIs yet: it asks for them"
    events = [Inbound(KEYS.poi(), scan_pois(build_world(CFG))), Presence("robot", 0, True),
              Presence("robot", 1, True), status(0, 1), status(1, 1)]
    assert lead.step(t, events) == []
    return lead


def test_the_first_tick_with_every_robot_in_plans_and_dispatches() -> None:
    lead = joined_lead()
    assert lead.phase is LeadPhase.JOINING
    actions = lead.step(100.5, [Tick()])
    assert lead.phase is LeadPhase.WALKING
    plans = [a for a in actions if isinstance(a, Publish) and isinstance(a.message, wire.PlanMessage)]
    tasks = [a for a in actions if isinstance(a, Publish) and isinstance(a.message, wire.TasksMessage)]
    assert len(plans) == 1 and plans[0].receiver == "ap" and plans[0].key == KEYS.plan(0)
    assert {a.message.robot_id for a in tasks} == {0, 1} and all(a.receiver == "robot" for a in tasks)
    assert [a for a in actions if isinstance(a, Publish) and isinstance(a.message, wire.ControlMessage)
            and a.message.kind.name == "phase"], "the lead tells the launcher its phase"
    # the same time again: nothing is due (the re-sends wait for their back-off)
    assert not [a for a in lead.step(100.5, [Tick()]) if isinstance(a.message, wire.TasksMessage | wire.PlanMessage)]


def test_the_lead_completes_once_no_victim_is_open_and_repeats_it_on_a_back_off() -> None:
    lead = joined_lead()
    lead.step(100.5, [Tick()])
    for v in range(CFG.victims):
        lead.view.state.record_rescue(v, 0)
    done = [a for t in np.arange(101.0, 161.0, 0.5) for a in lead.step(float(t), [Tick()])
            if isinstance(a, Publish) and isinstance(a.message, wire.ControlMessage)
            and a.message.kind.name == "mission_complete"]
    assert lead.phase is LeadPhase.COMPLETE and lead.completed_at == 101.0
    assert 1 < len(done) <= 4 and len({a.message.seq for a in done}) == 1, "repeats keep their number"


def test_a_robot_that_comes_back_has_its_model_versions_forgotten() -> None:
    lead = joined_lead()
    assert lead.step(101.0, [Presence("robot", 1, False)]) == []
    assert lead.members.gone_for("robot", 1, 104.0) == 3.0
    assert lead.step(104.0, [Presence("robot", 1, True)]) == [ForgetModelVersions(1)]


def test_every_robot_done_with_victims_open_replans_after_a_settle() -> None:
    lead = joined_lead()
    lead.step(100.5, [Tick()])
    v = lead.view.plan.allocation_version
    lead.step(101.0, [status(r, 2, version=v, state=wire.RobotState.done) for r in range(2)])
    lead.step(101.0, [Tick()])
    assert lead.phase is LeadPhase.ALL_DONE and len(lead.planner.plans) == 1
    lead.step(101.5, [Tick()])
    assert len(lead.planner.plans) == 1, "late events may still come: not yet"
    lead.step(102.5, [Tick()])
    assert len(lead.planner.plans) == 2 and lead.planner.plans[1]["reason"].endswith("when every robot was done")
