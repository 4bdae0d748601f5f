"""The launcher's own physical checks on a robot's reports (app/collector_checks.py `RescueClaims`, issue 24): what
robot r's own key signs about robot r must still be possible, or it never reaches the launcher's record, on which
the completion decision rests without state files (`bjot collect`). Pure logic: real keys, the launcher's collector
fed through its inbox, times as arguments."""

from __future__ import annotations

import dataclasses
import queue
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from app.collector import Collector, Phase
from app.collector_checks import RescueClaims
from app.view.timeline import Timeline
from common import wire
from common.config import load_config
from common.keys import Keys
from common.signing import MissionSigning, generate_keys
from common.transport import Inbound, Presence
from common.world import build_world

CFG = load_config(overrides=["robots=3", "aps=1", "victims=4", "world.size=16", "seed=3", "mission='cc1'",
                             "allocation.algorithm=greedy", 'robot.pathfinder="astar-replan"', "model.upload=false",
                             "robot.step_delay_s=0.1"])
WORLD = build_world(CFG)
KEYS = Keys(CFG.mission)
MISSION_KEYS = generate_keys(CFG.mission, CFG.robots)
LAUNCHER = MissionSigning.from_keys(MISSION_KEYS, "launcher")
START = [(int(x), int(y)) for x, y in WORLD.robot_starts]
VICTIM = [(int(x), int(y)) for x, y in WORLD.victims]


def _cheb(a: tuple[int, int], b: tuple[int, int]) -> int:
    return max(abs(a[0] - b[0]), abs(a[1] - b[1]))


def _status(rid: int, seq: int, at: tuple[int, int], steps: int, rescued: list[int] = (), battery: float = 90.0,
            energy: float = 0.0) -> wire.StatusMessage:
    return wire.StatusMessage(robot_id=rid, seq=seq, x=at[0], y=at[1], battery=battery, state="moving",
                              task_index=0, allocation_version=1, steps=steps, energy_used=energy,
                              rescued=np.array(rescued, dtype=np.uint16))


def _rescued(rid: int, seq: int, v: int, steps: int, at: tuple[int, int] | None = None) -> wire.EventMessage:
    x, y = at or VICTIM[v]
    return wire.EventMessage(robot_id=rid, seq=seq, kind="rescued", target_id=v, x=x, y=y, battery=80.0,
                             steps=steps, path_length=1.0, time_s=1.0)


def test_a_robots_own_lie_is_claimed_not_confirmed_and_a_real_walk_is() -> None:
    refused: list[tuple[str, str]] = []
    claims = RescueClaims(CFG, WORLD, lambda t, why, detail: refused.append((t, why)))
    # robot 0 where it starts, one step on, "I rescued all 4": claimed, every claim off its path
    assert claims.status(_status(0, 1, START[0], 1, [0, 1, 2, 3]), now=10.0) is None
    far = [v for v in range(4) if _cheb(START[0], VICTIM[v]) > 1]  # beyond reach of one step
    assert far and claims.claimed[0] == {0, 1, 2, 3} and not claims.confirmed[0] & set(far)
    assert refused.count(("status", "rescue claim off the robot's reported path")) == len(far)
    # the same claims repeated in the next status are not counted again
    claims.status(_status(0, 2, START[0], 1, [0, 1, 2, 3]), now=10.5)
    assert refused.count(("status", "rescue claim off the robot's reported path")) == len(far)
    # robot 0 really walks to a far victim (at its pace) and rescues it: confirmed, by its event and its status
    v = far[0]
    walk = _cheb(START[0], VICTIM[v])
    assert claims.event(_rescued(0, 1, v, 1 + walk), now=10.5 + walk * 0.1) is None
    assert v in claims.confirmed[0]
    summary = claims.summary()
    assert summary["claimed"] == 4 and v in summary["by_robot"]["0"]["confirmed"]
    assert {(r["robot"], r["victim"]) for r in summary["refused"]} == {(0, u) for u in far if u != v}


def test_impossible_reports_are_refused() -> None:
    claims = RescueClaims(CFG, WORLD)
    s0 = START[1]
    far = (15 - s0[0], 15 - s0[1])
    assert claims.status(_status(1, 1, s0, 2**32 - 1), now=1.0) == "steps beyond the robot's top speed"
    assert claims.status(_status(1, 1, far, 1), now=1.0) == "position unreachable from its last reports"
    assert claims.status(_status(1, 1, (40, 1), 1), now=1.0) == "position off the map"
    assert claims.status(_status(1, 1, s0, 1, battery=101.0), now=1.0) == \
        "energy beyond what its steps and rescues cost"
    assert claims.status(_status(1, 1, s0, 10, energy=100.0), now=1.0) == \
        "energy beyond what its steps and rescues cost"
    assert claims.status(_status(1, 1, s0, 4), now=1.0) is None
    # steps bounded by elapsed time at the robot's top speed (10 moves a second here), from the first report
    assert claims.status(_status(1, 2, s0, 4 + 500), now=2.0) == "steps beyond the robot's top speed"
    assert claims.status(_status(1, 2, s0, 4 + 10), now=2.0) is None
    assert claims.status(_status(1, 3, s0, 5), now=2.5) == "steps went back"
    # a rescued event away from its victim
    v = max(range(4), key=lambda u: _cheb(s0, VICTIM[u]))
    assert claims.event(_rescued(1, 1, v, 14, at=s0), now=2.5) is None  # a plausible point ...
    assert v not in claims.confirmed.get(1, set()) and claims.refused[(1, v)] == "rescue away from the victim"


def _collector(tmp_path: Path) -> tuple[Collector, SimpleNamespace]:
    cfg = CFG.model_copy(update={"output_dir": None})  # `bjot collect`: no state files, the statuses decide
    collector = Collector(cfg, [], Timeline(cfg, tmp_path, WORLD, live=False), Phase(), LAUNCHER, time.time())
    return collector, SimpleNamespace(inbox=queue.Queue(), keys=KEYS)


def test_without_state_files_a_robots_own_signed_lie_cannot_complete_the_mission(tmp_path: Path) -> None:
    """Issue 24: robot 0's key signs 'I rescued all 4' (one step on) and an AP key sends mission_complete: the
    launcher's record holds the claims, confirms none of them, and refuses the claim."""
    robot0 = MissionSigning.from_keys(MISSION_KEYS, "robot", 0)
    collector, bus = _collector(tmp_path)
    first = robot0.sign_report(_status(0, 1, START[0], 0), KEYS.status(0))
    lie = robot0.sign_report(_status(0, 2, START[0], 1, [0, 1, 2, 3]), KEYS.status(0))
    complete = wire.ControlMessage("mission_complete", 4, 4, "all rescued (forged)", "ap", 0, 7)
    bus.inbox.put(Presence("ap", 0, True))  # AP 0 leads: its claim is weighed on the records
    for key, msg in ((KEYS.status(0), first), (KEYS.status(0), lie), (KEYS.control(0), complete)):
        bus.inbox.put(Inbound(key, msg))
    collector.drain(bus, 0.0)
    assert collector.complete is None
    near = {v for v in range(4) if _cheb(START[0], VICTIM[v]) <= 1}  # by its start: possible in one step
    assert collector.rescued == near != {0, 1, 2, 3}
    assert collector.claims.claimed[0] == {0, 1, 2, 3} and collector.claims.confirmed[0] == near
    refused = collector.refusals.snapshot()["status"]
    assert refused["rescue claim off the robot's reported path"] == 4 - len(near)
    # a status of robot 0 that jumps across the map is refused and never replaces its record
    jump = robot0.sign_report(_status(0, 3, (15 - START[0][0], 15 - START[0][1]), 2), KEYS.status(0))
    bus.inbox.put(Inbound(KEYS.status(0), jump))
    collector.drain(bus, 0.0)
    assert collector.status[0] == lie
    assert collector.refusals.snapshot()["status"]["position unreachable from its last reports"] == 1


def test_a_plain_launcher_checks_the_claims_too(tmp_path: Path) -> None:
    cfg = CFG.model_copy(update={"output_dir": None})
    collector = Collector(cfg, [], Timeline(cfg, tmp_path, WORLD, live=False), Phase(), None, time.time())
    bus = SimpleNamespace(inbox=queue.Queue(), keys=KEYS)
    bus.inbox.put(Inbound(KEYS.status(2), _status(2, 1, START[2], 1, [0, 1, 2, 3])))
    collector.drain(bus, 0.0)
    assert collector.claims.claimed[2] == {0, 1, 2, 3}
    assert collector.rescued == {v for v in range(4) if _cheb(START[2], VICTIM[v]) <= 1}
    ok = dataclasses.replace(_status(2, 2, START[2], 1))
    bus.inbox.put(Inbound(KEYS.status(2), ok))
    collector.drain(bus, 0.0)
    assert collector.status[2] == ok


def test_a_status_far_ahead_of_the_robots_pace_is_refused() -> None:
    """Robot 0's own key at seq +400, one step on: taken, its steps would make the robot's genuine next statuses
    (the robot standing still, rescuing) look like steps going back."""
    claims = RescueClaims(CFG, WORLD)
    assert claims.status(_status(0, 1, START[0], 3), now=1.0) is None
    assert claims.status(_status(0, 401, START[0], 4, [0, 1, 2, 3]), now=1.5) == "sequence ahead of the robot's pace"
    assert claims.status(_status(0, 2, START[0], 3), now=2.0) is None  # the genuine next one, standing still


def test_a_lying_status_leaves_no_point_that_would_refuse_the_robots_genuine_reports() -> None:
    """A forger's 'robot 1 rescued all 4', its latest position one step on: its claims are refused, and its point
    is not kept, so the genuine report that follows (which the forged point would have ruled out) is taken."""
    claims = RescueClaims(CFG, WORLD)
    s0 = START[1]
    step = (s0[0] + (1 if s0[0] < 8 else -1), s0[1])  # one cell towards the middle
    assert claims.status(_status(1, 1, s0, 0), now=1.0) is None
    assert claims.status(_status(1, 2, s0, 1, [0, 1, 2, 3]), now=1.2) is None  # the lie: at s0 after 1 step
    assert claims.refused and not claims.confirmed[1] - {v for v in range(4) if _cheb(s0, VICTIM[v]) <= 1}
    # the genuine robot was one cell on after 1 step, two after 2: the lie's point would rule out neither, but its
    # steps would make the robot's next status (1 step, standing) look like steps going back
    assert claims.status(_status(1, 2, step, 1), now=1.4) is None
    assert 1 not in claims.trails[1].steps or claims.trails[1].points[claims.trails[1].steps.index(1)] == step
