"""The fault cases of tests/test_faults.py, fast and deterministic: a whole mission in one process on the fake bus
and a fake clock (app/testing.py `FakeMission`: the real APs, robots and the scanner's queryable). A kill is a bus
that closes, an outage is the clock moving on while puts are lost; nothing waits on real time.

Each case of the table injects its fault mid-mission and checks that the mission still completes with every victim
rescued exactly once and no robot out of energy, and what is particular to that fault.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from app.testing import FakeMission
from common.config import MissionConfig, load_config

VICTIMS = 10
#: Fake seconds a round (a robot moves one cell a round); a mission of this world takes about 15 s of fake time.
DT = 0.25


def mission_cfg(tmp_path: Path, *extra: str) -> MissionConfig:
    # As tests/test_faults.py, on a smaller world; no pacing sleeps (the fake clock paces the robots).
    return load_config(overrides=["robots=3", "aps=2", f"victims={VICTIMS}", "world.size=24", "seed=5",
                                  "robot.step_delay_s=0", "timeout_s=150", "allocation.algorithm=greedy",
                                  "robot.pathfinder=astar-replan", "robot_lost_s=8", "ap_lost_s=6",
                                  f"output_dir={tmp_path}", *extra])


def lead_rescued(m: FakeMission) -> dict[int, int]:
    return m.lead().lead.view.state.rescued


def assert_complete_once(m: FakeMission) -> None:
    assert m.completes, f"no mission_complete after {m.now:.0f} s: rescued {sorted(lead_rescued(m))}"
    done = m.completes[0]
    assert (done.victims_rescued, done.victims_total) == (VICTIMS, VICTIMS), done
    lead = m.lead().lead.view
    assert sorted(lead.state.rescued) == list(range(VICTIMS)) and lead.state.duplicate_rescues == 0
    rescues = m.rescued()  # what the robots alive at the end did: no victim twice
    assert len(rescues) == len(set(rescues)), rescues
    assert not [r for r, st in lead.status.items() if st.state.name == "out_of_energy"]


# --------------------------------------------------------------------------- the faults


def killed_robot_restarts(m: FakeMission) -> None:
    assert m.run(60, lambda: len(lead_rescued(m)) >= 3), "mission did not start"
    before = list(m.robots[1].executor.rescued)
    m.kill("robot", 1)
    m.run(2.0)
    robot = m.restart(1)
    assert m.run_to_end(120)
    assert set(before) <= set(robot.executor.rescued), "the restarted robot forgot a rescue its body made"
    assert robot.executor.allocation_version >= 1, "the AP did not re-send its remaining targets"


def robot_never_returns(m: FakeMission) -> None:
    assert m.run(60, lambda: 2 in m.robots and m.robots[2].executor is not None
                 and m.robots[2].executor.allocation_version >= 1)
    m.kill("robot", 2)  # as soon as it has its first plan: its victims are surely still to do
    assert m.run_to_end(120)
    lead = m.lead().lead
    assert len(lead.planner.plans) >= 2, "the lost robot's victims needed a new allocation"
    assert any(t["robot"] == 2 and t["why"] == "lost" for t in lead.takeback.events), lead.takeback.events
    assert all(2 not in p["robots"] for p in lead.planner.plans[1:]), "a dead robot was planned"
    # lost only after robot_lost_s of fake time
    assert min(t["t"] for t in lead.takeback.events if t["robot"] == 2) >= m.cfg.robot_lost_s


def killed_lead_ap(m: FakeMission) -> None:
    assert m.run(60, lambda: all(r.executor is not None and r.executor.allocation_version >= 1
                                 for r in m.robots.values()))
    m.kill("ap", 0)  # the lead: AP 1 must take over its robots and the lead role
    assert m.run_to_end(120)
    lead = m.lead()
    assert lead.pid == 1 and lead.is_lead
    regroup = [p for p in lead.lead.planner.plans if p["algorithm"] == "regroup"]
    assert regroup and set(regroup[0]["groups"].values()) == {1}, "AP 1 did not take over AP 0's robots"
    assert m.completes[0].sender_id == 1


def router_restart(m: FakeMission) -> None:
    assert m.run(60, lambda: len(lead_rescued(m)) >= 2)
    m.router_down(1.0)
    assert m.run_to_end(120)
    lead = m.lead().lead
    assert lead.members.alive_robots == {0, 1, 2} and lead.members.alive_aps == {0, 1}, "every process is back"
    assert not lead.takeback.events, "a router restart is no loss (grace times)"


def wireless_outage(m: FakeMission) -> None:
    # From the moment every robot has reported: the first plan's tasks go out into the outage.
    assert m.run(30, lambda: len(m.lead().lead.view.status) == m.cfg.robots)
    radio = frozenset(("robot", "ap"))
    m.cut.add(radio)  # every put between robots and APs lost for 10 s
    m.step()  # what was on its way before (in the APs' inboxes) still comes in
    rescued_before, lost_before = len(lead_rescued(m)), m.lost
    m.run(10.0 - DT)
    m.cut.discard(radio)
    assert m.lost > lost_before
    assert len(lead_rescued(m)) == rescued_before, "the APs heard nothing of the robots meanwhile"
    sends = {a: ap.lead.dispatch.small_sends for a, ap in m.aps.items()}
    assert m.lead().lead.view.plan is not None and all(r.executor.allocation_version < 1 for r in m.robots.values())
    assert m.run_to_end(120)
    assert sum(s["tasks_repeats"] for s in sends.values()) > 0, "the lost tasks were sent again"


def cannot_progress(m: FakeMission) -> None:
    """Robots that make one move every 12 s rescue nothing within stall_s (12 s): the launcher's stall watch (no
    rescue for stall_s once a plan reached a robot) ends such a mission; the AP must not declare it complete."""
    m.robot_every = 48
    assert m.run(60, lambda: any(r.executor is not None and r.executor.allocation_version >= 1
                                 for r in m.robots.values())), "no plan reached a robot"
    planned_at = m.now
    m.run(m.cfg.stall_s + 1.0)
    assert not lead_rescued(m) and not m.completes, "stalled: nothing rescued, nothing complete"
    assert m.now - planned_at > m.cfg.stall_s
    assert m.lead().lead.phase.name == "WALKING"


@dataclass(frozen=True)
class Case:
    name: str
    fault: Callable[[FakeMission], None]
    extra: tuple[str, ...] = ()
    completes: bool = True


CASES = [
    Case("killed robot restarts and rejoins", killed_robot_restarts),
    Case("robot that never returns has its tasks reallocated", robot_never_returns),
    Case("killed lead AP: AP 1 takes over the lead and its robots", killed_lead_ap, ("ap_lost_s=3",)),
    Case("router restart: every process reconnects, nothing counts as lost", router_restart),
    Case("ten second outage on every wireless link", wireless_outage),
    Case("a mission that cannot progress is not declared complete", cannot_progress, ("stall_s=12",),
         completes=False),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_fault_on_a_fake_clock(tmp_path: Path, case: Case) -> None:
    m = FakeMission(mission_cfg(tmp_path, *case.extra), dt=DT)
    case.fault(m)
    if case.completes:
        assert_complete_once(m)


def test_a_fault_case_runs_the_same_twice(tmp_path: Path) -> None:
    """Deterministic: the same fault, the same plans, rescues and mission time."""
    runs = []
    for k in range(2):
        m = FakeMission(mission_cfg(tmp_path / str(k)), dt=DT)
        robot_never_returns(m)
        plans = [(p["algorithm"], p.get("sequences")) for p in m.lead().lead.planner.plans]
        runs.append((plans, dict(lead_rescued(m)), round(m.now, 6)))
    assert runs[0] == runs[1]
