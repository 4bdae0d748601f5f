"""Application-level checks on well-formed messages (issue 15, item 4), on the in-process fake bus: forged
plans, tasks, statuses, events, liveliness and stops are refused, counted per type and reason, and no
handler crashes on any well-formed message (the handlers are fuzzed, not only the decoder)."""

from __future__ import annotations

import dataclasses
import logging
import random

import numpy as np
import pytest

from app.report import rescue_truth
from common import wire
from common.config import load_config
from common.testing import fuzzing
from common.testing.fakebus import FakeNetwork
from common.transport import Inbound, Presence
from common.trust import MAX_VERSION, MAX_VERSION_STEP, Refusals, next_version, plausible_step
from common.world import build_world, scan_pois
from edge.ap import APProcess
from edge.claims import RobotTrail
from robot.process import RobotProcess

U32_MAX = 2**32 - 1


def small_cfg(**over: str):  # noqa: ANN201
    sets = {"robots": "3", "aps": "1", "victims": "8", "world.size": "16", "seed": "2", "mission": "t1",
            "allocation.algorithm": '"greedy"', "robot.pathfinder": '"astar-replan"', "model.upload": "false",
            "allocation.further_training": "false", **over}
    return load_config(overrides=[f"{k}={v}" for k, v in sets.items()])


def status(rid: int, seq: int, xy: tuple[int, int], steps: int, rescued: list[int] = (), version: int = -1,
           state: str = "idle") -> wire.StatusMessage:
    return wire.StatusMessage(robot_id=rid, seq=seq, x=xy[0], y=xy[1], battery=100.0, state=state, task_index=0,
                              allocation_version=version, steps=steps, energy_used=0.0,
                              rescued=np.array(rescued, dtype=np.uint16))


class Mission:
    """An AP on a fake bus with the PoIs and every robot alive and reporting from its start: it has planned."""

    def __init__(self, **over: str) -> None:
        self.cfg = small_cfg(**over)
        self.net = FakeNetwork()
        self.world = build_world(self.cfg)
        self.poi = scan_pois(self.world)
        self.ap = APProcess(self.cfg, 0, self.net.bus(self.cfg, "ap", 0))
        self.ap.setup()
        self.ap.bus.declare_alive()
        self.attacker = self.net.bus(self.cfg, "robot", 0)  # a plain client: any key, any message
        self.attacker.publish(self.attacker.keys.poi(), self.poi)
        self.seq = [0] * self.cfg.robots
        for rid in range(self.cfg.robots):
            self.net.bus(self.cfg, "robot", rid).declare_alive()
            self.report(rid, self.start(rid), 0, version=-1)  # no plan yet: a robot holds none
        self.ap._drain(0.0)
        self.ap.tick()
        assert self.ap.lead.view.plan is not None and self.ap.lead.view.plan.allocation_version == 1

    def start(self, rid: int) -> tuple[int, int]:
        return tuple(int(v) for v in self.world.robot_starts[rid])  # type: ignore[return-value]

    def report(self, rid: int, xy: tuple[int, int], steps: int, rescued: list[int] = (), version: int = 1) -> None:
        self.seq[rid] += 1
        self.attacker.publish(self.attacker.keys.status(rid), status(rid, self.seq[rid], xy, steps, rescued, version))

    def send(self, key: str, msg: wire.Message) -> None:
        self.attacker.publish(key, msg)
        self.ap._drain(0.0)
        self.ap.tick()

    def refused(self) -> dict[str, dict[str, int]]:
        return self.ap.refusals.snapshot()


# --------------------------------------------------------------------------- pure logic


def test_version_steps_and_the_next_version_never_overflow() -> None:
    assert plausible_step(5, 4, MAX_VERSION_STEP) and plausible_step(1, None, MAX_VERSION_STEP)
    assert not plausible_step(U32_MAX, 4, MAX_VERSION_STEP) and not plausible_step(4, 4, MAX_VERSION_STEP)
    assert not plausible_step(4 + MAX_VERSION_STEP + 1, 4, MAX_VERSION_STEP)
    assert next_version(None) == 1 and next_version(7) == 8 and next_version(MAX_VERSION) is None
    assert MAX_VERSION < U32_MAX


def test_trail_rules_out_teleports_and_claims_off_the_path() -> None:
    trail = RobotTrail()
    trail.add(0, (0, 0))
    trail.add(10, (10, 0))
    assert trail.consistent(5, (5, 3)) and not trail.consistent(5, (5, 6))  # 6 cells off in 5 steps
    assert not trail.consistent(12, (10, 5))
    assert trail.passed_near((4, 2)) and trail.passed_near((10, 1))
    assert not trail.passed_near((5, 9))  # 9 cells out and back within 10 steps: impossible


def test_refusals_are_counted_per_type_and_reason_and_logged_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    r = Refusals("ap 0")
    with caplog.at_level(logging.WARNING, logger="bjot.trust"):
        for _ in range(500):
            r.refuse("tasks", "version jump")
        r.refuse("plan", "version jump")
    assert r.snapshot() == {"plan": {"version jump": 1}, "tasks": {"version jump": 500}}
    lines = [m for m in caplog.messages if "refused" in m]
    assert 2 <= len(lines) <= 4, lines  # one per reason per second, not one per message


def test_report_truth_comes_from_the_robots_and_a_disagreement_is_an_anomaly() -> None:
    cfg = small_cfg()
    robots = [{"id": 0, "counters": {"rescued": [0, 1]}}, {"id": 1, "counters": {"rescued": [2]}}]
    # the AP was told robot 1 rescued 3..7 too (a forged status): the robot's own list says otherwise
    aps = [{"counters": {"rescued_by": {"0": 0, "1": 0, "2": 1, "3": 1, "4": 1, "5": 1, "6": 1, "7": 1}}}]
    truth, anomalies = rescue_truth(cfg, robots, aps)
    assert truth == [0, 1, 2]
    assert anomalies == [{"kind": "ap_credited_rescues_the_robot_did_not_make", "robot": 1,
                          "victims": [3, 4, 5, 6, 7]}]
    # robot 2 left no counters at all: the APs' word is all there is, and no disagreement
    aps = [{"counters": {"rescued_by": {"0": 0, "1": 0, "2": 1, "3": 2}}}]
    assert rescue_truth(cfg, robots, aps) == ([0, 1, 2, 3], [])


# --------------------------------------------------------------------------- the AP


def test_ap_refuses_a_forged_max_version_plan_and_never_overflows_its_own_version() -> None:
    m = Mission()
    keys = m.attacker.keys
    forged = wire.PlanMessage.from_sequences(0, U32_MAX, "x", np.zeros(3, dtype=np.uint8), [[0], [1], [2]])
    m.send(keys.plan(0), forged)
    assert m.ap.lead.view.plan.allocation_version == 1  # not taken, and no +1 of 2^32-1
    assert m.refused()["plan"] == {"in this AP's name, never made by it": 1}
    other = wire.PlanMessage.from_sequences(0, U32_MAX, "x", np.zeros(3, dtype=np.uint8), [[0], [1], [2]])
    m.send(keys.plan(3), other)  # an AP id outside the mission, on a key that is not its own
    assert m.refused()["plan"]["ap id outside the mission or differs from its key"] == 1


def test_ap_overtakes_a_plausible_plan_forged_in_its_name() -> None:
    m = Mission()
    forged = wire.PlanMessage.from_sequences(0, 5, "x", np.zeros(3, dtype=np.uint8), [[0], [1], [2]])
    m.send(m.attacker.keys.plan(0), forged)
    assert m.ap.lead.view.plan.allocation_version == 6 and m.ap.lead.view.plan.ap_id == 0
    targets = m.ap.lead.view.plan.targets
    assert [int(t) for t in targets] != [0, 1, 2] or len(targets) > 3  # its own plan again
    assert m.refused()["plan"] == {"in this AP's name, never made by it": 1}


def test_ap_ignores_liveliness_outside_the_mission_and_stays_lead() -> None:
    m = Mission()
    m.ap.handle(Presence("ap", -1, True))
    m.ap.handle(Presence("robot", 9, True))
    assert m.ap.is_lead and -1 not in m.ap.lead.members.alive_aps and 9 not in m.ap.lead.members.alive_robots
    assert m.refused() == {"liveliness": {"id outside the mission": 2}}


def test_ap_refuses_an_impossible_rescue_claim_and_keeps_a_possible_one() -> None:
    m = Mission()
    start = m.start(1)
    m.report(1, start, 3, rescued=list(range(8)))  # "robot 1 rescued all 8", 3 steps from its start
    m.ap._drain(0.0)
    far = [v for v in range(8) if max(abs(int(m.poi.victims[v][0]) - start[0]),
                                      abs(int(m.poi.victims[v][1]) - start[1])) > 3]
    assert far, "the test needs victims beyond 3 steps of robot 1's start"
    assert not set(far) & set(m.ap.lead.view.state.rescued)
    mine = m.ap.lead.view.assigned_ever[1]  # what the plan gave robot 1: the others are refused whatever the trail says
    off_path = [v for v in far if v in mine]
    not_given = [v for v in range(8) if v not in mine]
    assert not set(not_given) & set(m.ap.lead.view.state.rescued)
    refused = m.refused()["status"]
    assert refused.get("rescue claim off the robot's reported path", 0) == len(off_path)
    assert refused["rescue claim of a victim no plan gave the robot"] == len(not_given)
    m.report(1, start, 4, rescued=list(range(8)))  # the same claims again: counted once per robot and victim
    m.ap._drain(0.0)
    assert m.refused()["status"] == refused
    # a victim the plan gave it and it walked to: at the victim's cell, enough steps later
    assert off_path, "the test needs a victim of robot 1's plan beyond 3 steps of its start"
    v = off_path[0]
    vx, vy = int(m.poi.victims[v][0]), int(m.poi.victims[v][1])
    steps = 4 + max(abs(vx - start[0]), abs(vy - start[1]))
    event = wire.EventMessage(robot_id=1, seq=1, kind="rescued", target_id=v, x=vx, y=vy, battery=90.0,
                              steps=steps, path_length=1.0, time_s=1.0)
    far2 = max(abs(vx - m.start(2)[0]), abs(vy - m.start(2)[1])) > 1
    m.send(m.attacker.keys.event(2), dataclasses.replace(event, robot_id=2, steps=1))  # 1 step from its start
    m.send(m.attacker.keys.event(1), dataclasses.replace(event, robot_id=1))
    assert m.ap.lead.view.state.rescued.get(v) == (1 if far2 else 2)
    assert m.refused()["event"] == {"position unreachable from its last reports": 1} or not far2


def test_ap_refuses_a_status_off_its_key_a_teleport_and_a_sequence_jump() -> None:
    m = Mission()
    keys = m.attacker.keys
    m.send(keys.status(2), status(1, 5, m.start(1), 1, [], 1))
    m.send(keys.status(1), status(1, 6, (15, 15) if m.start(1) != (15, 15) else (0, 0), 1, [], 1))
    m.send(keys.status(1), status(1, U32_MAX, m.start(1), 2, [], 1))
    m.send(keys.status(1), status(1, 400, m.start(1), 2, [], 1))  # the seq 400: ahead of the robot's pace
    assert m.refused()["status"] == {"robot id differs from its key": 1, "position unreachable from its last "
                                     "reports": 1, "sequence jump": 1, "sequence ahead of the robot's pace": 1}


def test_ap_refuses_claims_in_a_forged_restart() -> None:
    """A status that looks like a restarted robot (no allocation, numbering from 0, steps back to 0) standing on
    a victim and claiming it: a body that started afresh has rescued nothing."""
    m = Mission()
    m.report(1, m.start(1), 5)
    m.ap._drain(0.0)
    v = 0
    vx, vy = int(m.poi.victims[v][0]), int(m.poi.victims[v][1])
    m.send(m.attacker.keys.status(1), status(1, 0, (vx, vy), 0, [v], -1))
    assert v not in m.ap.lead.view.state.rescued
    assert m.refused()["status"] == {"steps went back": 1}


def test_stop_counts_only_on_the_stop_key() -> None:
    m = Mission()
    stop = wire.ControlMessage("stop", 0, 8, "forged", "launcher", 0, 1)
    m.ap._on_control(Inbound(m.ap.keys.control(0), stop))
    assert not m.ap.stop_requested.is_set() and m.refused() == {"control": {"stop off the stop key": 1}}
    m.ap._on_control(Inbound(m.ap.keys.stop(), stop))
    assert m.ap.stop_requested.is_set()
    # In-process the role is not its process: no exit watchdog (its os._exit 30 s on would end the test run).
    assert m.ap.watchdog is None


# --------------------------------------------------------------------------- the robot


class RobotSide:
    """A robot process on the fake bus, with AP 0 (of 2) alive and the PoIs served."""

    def __init__(self) -> None:
        self.cfg = small_cfg(aps="2")
        self.net = FakeNetwork()
        world = build_world(self.cfg)
        scanner = self.net.bus(self.cfg, "scanner", 0)
        poi = scan_pois(world)
        scanner.serve(scanner.keys.poi(), lambda key, payload: [(key, poi)])
        self.net.bus(self.cfg, "ap", 0).declare_alive()
        self.net.bus(self.cfg, "ap", 1).declare_alive()
        self.robot = RobotProcess(self.cfg, 0, self.net.bus(self.cfg, "robot", 0))
        self.robot.setup()
        self.robot._drain(0.0)
        self.robot.tick()
        assert self.robot.executor is not None and self.robot.lead_ap() == 0
        self.attacker = self.net.bus(self.cfg, "ap", 1)

    def send(self, key: str, msg: wire.Message) -> None:
        self.attacker.publish(key, msg)
        self.robot._drain(0.0)

    def version(self) -> int:
        return self.robot.executor.allocation_version


def plan(ap: int, version: int, groups: list[int], seqs: list[list[int]]) -> wire.PlanMessage:
    return wire.PlanMessage.from_sequences(ap, version, "greedy", np.array(groups, dtype=np.uint8), seqs)


def test_robot_takes_tasks_only_from_its_group_ap_with_plausible_versions() -> None:
    r = RobotSide()
    keys = r.attacker.keys
    # the forgery: v2^32-1 from AP 7
    r.send(keys.tasks(0), wire.TasksMessage(0, 7, U32_MAX, np.array([1], dtype=np.uint16)))
    r.send(keys.tasks(0), wire.TasksMessage(0, 1, U32_MAX, np.array([1], dtype=np.uint16)))
    assert r.version() == -1
    # tasks before their plan wait for it; the plan says robot 0 is AP 1's
    r.send(keys.tasks(0), wire.TasksMessage(0, 1, 1, np.array([2, 0], dtype=np.uint16)))
    assert r.version() == -1
    r.send(keys.plan(0), plan(0, 1, [1, 0, 0], [[2, 0], [1], [3]]))
    assert r.version() == 1
    # AP 0 is the lead, but robot 0 is not in its group at v2; and targets the plan does not give it
    r.send(keys.plan(0), plan(0, 2, [1, 0, 0], [[4], [1], [3]]))
    r.send(keys.tasks(0), wire.TasksMessage(0, 0, 2, np.array([4], dtype=np.uint16)))
    r.send(keys.tasks(0), wire.TasksMessage(0, 1, 2, np.array([5], dtype=np.uint16)))
    assert r.version() == 1
    # a plan from AP 1 while AP 0, the lead, is alive
    r.send(keys.plan(1), plan(1, 3, [1, 0, 0], [[5], [1], [3]]))
    r.send(keys.tasks(0), wire.TasksMessage(0, 1, 2, np.array([4], dtype=np.uint16)))
    assert r.version() == 2
    assert r.robot.refusals.snapshot() == {
        "plan": {"not from the lead AP": 1},
        "tasks": {"ap id outside the mission": 1, "not from the robot's group AP": 1, "targets not in the plan": 1,
                  "version jump": 1},
    }


# --------------------------------------------------------------------------- handler fuzzing


def _aimed(rnd: random.Random, msg: wire.Message, cfg) -> wire.Message:  # noqa: ANN001
    """Half the time, ids of this mission, so that the handlers' deeper checks are reached too."""
    if rnd.random() < 0.5:
        return msg
    names = {f.name for f in dataclasses.fields(msg)}
    over = {}
    if "robot_id" in names:
        over["robot_id"] = rnd.randrange(cfg.robots)
    if "ap_id" in names:
        over["ap_id"] = rnd.randrange(cfg.aps)
    if isinstance(msg, wire.PlanMessage):
        seqs = [[rnd.randrange(12) for _ in range(rnd.randint(0, 3))] for _ in range(cfg.robots)]
        return plan(over["ap_id"], rnd.choice([2, 3, 1000, U32_MAX]), [rnd.randrange(cfg.aps)] * cfg.robots, seqs)
    try:
        return dataclasses.replace(msg, **over)
    except wire.WireError:
        return msg


def _keys_for(keys, msg: wire.Message, rnd: random.Random) -> str:  # noqa: ANN001
    rid = getattr(msg, "robot_id", rnd.randrange(3))
    return rnd.choice([keys.status(rid), keys.event(rid), keys.tasks(rid), keys.knowledge(rid), keys.plan(0),
                       keys.plan(1), keys.control(1), keys.stop(), keys.poi(), keys.status(rnd.randrange(9))])


@pytest.mark.parametrize("seed", [1, 2])
def test_handlers_never_crash_on_well_formed_messages(seed: int) -> None:
    rnd = random.Random(seed)
    m = Mission(aps="2")
    r = RobotSide()
    for _ in range(600):
        msg = _aimed(rnd, fuzzing.random_message(rnd), m.cfg)
        if isinstance(msg, wire.ControlMessage) and msg.kind.name == "stop":
            continue  # a stop on the stop key stops the role, as it must
        for role in (m.ap, r.robot):
            role.handle(Inbound(_keys_for(role.keys, msg, rnd), msg))
            role.tick()
        if rnd.random() < 0.05:
            m.ap.handle(Presence(rnd.choice(["ap", "robot", "scanner", "x"]), rnd.randint(-3, 300),
                                 rnd.random() < 0.5))
    assert m.ap.lead.view.plan is not None and m.ap.lead.view.plan.allocation_version <= MAX_VERSION
    assert m.ap.refusals.total() > 0 and r.robot.refusals.total() > 0


# --------------------------------------------------------------------------- mission ids, loopback


def test_default_mission_ids_are_unique_and_plans_do_not_depend_on_them() -> None:
    from app.cli import unique_mission

    default = load_config(overrides=["seed=2"])
    a, b = unique_mission(default), unique_mission(default)
    assert a.mission != b.mission and a.mission.startswith("m1-")
    chosen = load_config(overrides=["mission=site-a"])
    assert unique_mission(chosen).mission == "site-a"  # a chosen id is kept
    # same seed, other mission id: the same first plan (the id feeds no RNG)
    plans = [Mission(mission=m).ap.lead.view.plan for m in ("t1", "other-mission")]
    assert [s.tolist() for s in plans[0].sequences()] == [s.tolist() for s in plans[1].sequences()]


@pytest.mark.parametrize(("endpoint", "loopback"), [
    ("tcp/127.0.0.1:7447", True), ("tls/localhost:7447", True), ("tcp/[::1]:7447", True),
    ("unixsock-stream//tmp/r.sock", True), ("tcp/0.0.0.0:7447", False), ("tcp/[::]:7447", False),
    ("tls/10.0.0.1:7447", False), ("tcp/router:7447", False)])
def test_loopback_endpoints(endpoint: str, loopback: bool) -> None:
    from app.zenoh_security import is_loopback

    assert is_loopback(endpoint) is loopback


def test_a_router_config_is_secured_only_with_authentication_and_a_deny_acl() -> None:
    from app.zenoh_security import acl_config, router_config, router_is_secured

    users = "/etc/bjot/secrets/users.txt"
    assert router_is_secured(router_config(users_file=users, acl=acl_config({"m1": (2, 1)}))) == (True, "")
    ok, missing = router_is_secured(router_config(users_file=users))
    assert not ok and "access control" in missing
    ok, missing = router_is_secured(router_config(acl=acl_config({"m1": (2, 1)})))
    assert not ok and "authentication" in missing


# ---------------------------------------------------------- issue 24: claims a credential cannot lie past

def event_bytes(rid: int, seq: int, kind: int, target: int, xy: tuple[int, int], steps: int, reason: int = 0,
                need: float = 0.0, home: float = 0.0) -> bytes:
    """An event as an attacker writes it from docs/wire.md §2.4: plain msgpack, positional, format version 1."""
    import msgpack

    return msgpack.packb([1, 4, rid, seq, kind, target, xy[0], xy[1], 90.0, steps, 1.0, 1.0, reason, need, home])


def status_bytes(rid: int, seq: int, xy: tuple[int, int], steps: int, rescued: list[int], version: int = 1) -> bytes:
    import msgpack

    packed = b"".join(int(v).to_bytes(2, "little") for v in rescued)
    return msgpack.packb([1, 3, rid, seq, xy[0], xy[1], 90.0, 1, 0, version, steps, 1.0, packed], use_bin_type=True)


def hear(m: Mission, key: str, data: bytes) -> None:
    m.send(key, wire.decode(data))


def test_speed_bound_takes_time_as_an_input_and_the_loosest_anchor() -> None:
    from edge.claims import STEP_SLACK, STEP_SLACK_S, SpeedBound, top_speed

    assert top_speed(0.1) == 10.0 and top_speed(0.0) > 1000
    b = SpeedBound(speed=10.0, limit=10_000)
    assert b.allows(5, 100.0)  # nothing heard yet: only the limit holds
    b.note(5, 100.0)
    most = 5 + 10.0 * (2.0 + STEP_SLACK_S) + STEP_SLACK
    assert b.allows(int(most), 102.0) and not b.allows(int(most) + 1, 102.0)
    assert not b.allows(2**32 - 1, 1e9)  # the limit: no mission lasts long enough
    b.note(5, 101.0)  # a later report that allows less does not become the anchor
    assert b.anchor == (100.0, 5)
    b.note(100, 102.0)  # the first report came late: this one allows more
    assert b.anchor == (102.0, 100)


def test_a_status_with_steps_2_to_the_32_is_refused_and_credits_nothing() -> None:
    m = Mission()
    mine = sorted(m.ap.lead.view.assigned_ever[1])
    hear(m, m.attacker.keys.status(1), status_bytes(1, 5, m.start(1), 2**32 - 1, mine))
    assert m.refused()["status"] == {"steps beyond the robot's top speed": 1}
    assert not m.ap.lead.view.state.rescued
    assert m.ap.lead.view.status[1].steps == 0  # the last genuine status stands


def test_steps_beyond_top_speed_since_first_heard_are_refused() -> None:
    m = Mission(**{"robot.step_delay_s": "1.0"})  # one move a second: a second or two since the start
    far = m.world.width  # farther than any time this test takes allows, but within the step limit
    hear(m, m.attacker.keys.status(1), status_bytes(1, 5, m.start(1), far * 3, []))
    assert m.refused()["status"] == {"steps beyond the robot's top speed": 1}


def test_a_claim_of_a_victim_no_plan_gave_the_robot_waits_for_one() -> None:
    m = Mission()
    theirs = next(v for v in range(8) if v not in m.ap.lead.view.assigned_ever[1])
    vx, vy = (int(c) for c in m.poi.victims[theirs])
    # robot 1 "walked" to robot X's victim and claims it, by event and by status, plausibly in steps
    steps = max(abs(vx - m.start(1)[0]), abs(vy - m.start(1)[1]))
    hear(m, m.attacker.keys.event(1), event_bytes(1, 1, 1, theirs, (vx, vy), steps))
    hear(m, m.attacker.keys.status(1), status_bytes(1, 5, (vx, vy), steps + 1, [theirs]))
    assert theirs not in m.ap.lead.view.state.rescued
    assert m.refused()["event"] == {"rescue claim of a victim no plan gave the robot": 1}
    assert "status" not in m.refused()  # counted once per robot and victim, whichever message claimed it
    # once a plan gives it the victim, the status (which repeats every rescue) credits it
    m.ap.lead.view.assigned_ever[1].add(theirs)
    hear(m, m.attacker.keys.status(1), status_bytes(1, 6, (vx, vy), steps + 2, [theirs]))
    assert m.ap.lead.view.state.rescued.get(theirs) == 1


def test_one_robots_beyond_reach_is_checked_on_the_aps_own_map() -> None:
    m = Mission()
    v = sorted(m.ap.lead.view.assigned_ever[1])[0]
    vx, vy = (int(c) for c in m.poi.victims[v])
    # robot 1 says no full battery does victim v (beyond_reach, code 1): the AP's map has a short way
    hear(m, m.attacker.keys.event(1), event_bytes(1, 1, 4, v, m.start(1), 0, reason=1, need=500.0, home=300.0))
    assert v not in m.ap.lead.view.state.given_up
    assert m.refused()["event"] == {"beyond_reach the AP's own map refutes": 1}
    assert m.ap.lead.vetting.refuted_proofs[0]["victim"] == v
    assert v in m.ap.lead.view.state.remaining()  # re-planned: another robot gets it
    owners = [r for r in range(3) if v in [int(t) for t in m.ap.lead.view.plan.sequence(r)]]
    assert 1 not in owners  # not robot 1, where it stands
    # walled in on the AP's own map too (the robots' sensed obstacles): now it is given up
    ring = [(vx + dx, vy + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if (dx, dy) != (0, 0)
            and 0 <= vx + dx < m.world.width and 0 <= vy + dy < m.world.height]
    cells = np.array(sorted(ring, key=lambda c: c[1] * m.world.width + c[0]), dtype=np.int64)
    m.send(m.attacker.keys.knowledge(2), wire.KnowledgeMessage(2, 1, m.world.width, m.world.height, cells,
                                                                np.zeros((0, 2), dtype=np.int64)))
    hear(m, m.attacker.keys.event(2), event_bytes(2, 1, 4, v, m.start(2), 0, reason=1, need=500.0, home=65535.0))
    assert v in m.ap.lead.view.state.given_up


def test_knowledge_on_another_robots_key_is_refused() -> None:
    m = Mission()
    cells = np.array([[0, 0]], dtype=np.int64)
    m.send(m.attacker.keys.knowledge(1), wire.KnowledgeMessage(2, 1, m.world.width, m.world.height, cells,
                                                                np.zeros((0, 2), dtype=np.int64)))
    assert m.refused()["knowledge"] == {"robot id differs from its key": 1}


def test_a_claim_refused_off_the_path_is_credited_once_the_robot_gets_there() -> None:
    """A forger on robot 1's key claims its planned victim early: refused. The genuine robot walks there later
    and its status (its rescued event lost) claims it again: credited, so the lie does not cost the mission."""
    m = Mission()
    start = m.start(1)
    far = [v for v in sorted(m.ap.lead.view.assigned_ever[1])
           if max(abs(int(m.poi.victims[v][0]) - start[0]), abs(int(m.poi.victims[v][1]) - start[1])) > 3]
    assert far, "the test needs a victim of robot 1's plan beyond 3 steps of its start"
    v = far[0]
    hear(m, m.attacker.keys.status(1), status_bytes(1, 2, start, 1, [v]))
    assert v not in m.ap.lead.view.state.rescued
    assert m.refused()["status"] == {"rescue claim off the robot's reported path": 1}
    vx, vy = (int(c) for c in m.poi.victims[v])
    steps = 1 + max(abs(vx - start[0]), abs(vy - start[1]))
    hear(m, m.attacker.keys.status(1), status_bytes(1, 3, (vx, vy), steps, [v]))
    assert m.ap.lead.view.state.rescued.get(v) == 1
    assert m.refused()["status"] == {"rescue claim off the robot's reported path": 1}  # not counted again


def test_energy_beyond_what_the_steps_and_rescues_cost_is_refused() -> None:
    import msgpack

    m = Mission()
    start = m.start(1)
    # 5 steps cost at most 5 x sqrt(2) and no rescue was made: 500 used, or a battery of 1e9, cannot be
    for battery, used in ((90.0, 500.0), (1e9, 1.0)):
        data = msgpack.packb([1, 3, 1, m.seq[1] + 1, start[0], start[1], battery, 1, 0, 1, 5, used, b""],
                             use_bin_type=True)
        hear(m, m.attacker.keys.status(1), data)
    assert m.refused()["status"] == {"energy beyond what its steps and rescues cost": 2}
    hear(m, m.attacker.keys.status(1), status_bytes(1, m.seq[1] + 1, start, 5, []))  # energy 1.0 in 5 steps: fine
    assert m.ap.lead.view.status[1].steps == 5
