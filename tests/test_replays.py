"""Replays of a robot's own signed reports, and bounded per-sender state (issue 24). A secured robot signs each
status and event with a strictly rising signing time (docs/wire.md §5); every AP (edge/vetting.py) and the launcher
(app/collector.py) refuse, and count, a report signed outside the time window, one heard already, one older than
the window, and one from an earlier process of the robot, in memory bounded per robot (common/trust.py
`ReplayGuard`). Pure logic with real Ed25519 keys, the pure Lead and the launcher's collector; no clock luck: every
time is an argument or far from any bound."""

from __future__ import annotations

import dataclasses
import queue
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.collector import Collector, Phase
from app.completion import MAX_COUNTED, MAX_PENDING, CompletionCheck
from app.view.timeline import Timeline
from common import wire
from common.config import load_config
from common.keys import Keys
from common.signing import REPORT_MAX_AGE_S, STOP_SKEW_S, MissionSigning, generate_keys
from common.transport import Inbound
from common.trust import FRESH, LATE, REPLAY_WINDOW, RESTART, Refusals, ReplayGuard
from common.world import build_world, scan_pois
from edge.lead import Lead

CFG = load_config(overrides=["robots=3", "aps=2", "victims=4", "world.size=16", "seed=3", "mission='rp1'",
                             "allocation.algorithm=greedy", 'robot.pathfinder="astar-replan"', "model.upload=false"])
KEYS = Keys(CFG.mission)
MISSION_KEYS = generate_keys(CFG.mission, CFG.robots)
AP = MissionSigning.from_keys(MISSION_KEYS, "ap", 1)
LAUNCHER = MissionSigning.from_keys(MISSION_KEYS, "launcher")
SCANNER = MissionSigning.from_keys(MISSION_KEYS, "scanner")


def _robot(rid: int) -> MissionSigning:
    """Robot `rid`'s keys as one robot process holds them (a new object: a restarted process)."""
    return MissionSigning.from_keys(MISSION_KEYS, "robot", rid)


STARTS = [(int(x), int(y)) for x, y in build_world(CFG).robot_starts]


def _status(rid: int, seq: int, steps: int = 0, version: int = -1, rescued: tuple[int, ...] = ()
            ) -> wire.StatusMessage:
    x, y = STARTS[rid]
    return wire.StatusMessage(robot_id=rid, seq=seq, x=x, y=y, battery=100.0, state="idle", task_index=0,
                              allocation_version=version, steps=steps, energy_used=0.0,
                              rescued=np.array(rescued, dtype=np.uint16))


def _event(rid: int, seq: int) -> wire.EventMessage:
    x, y = STARTS[rid]
    return wire.EventMessage(robot_id=rid, seq=seq, kind="charged", target_id=5, x=x, y=y, battery=100.0,
                             steps=0, path_length=0.0, time_s=1.0)


# --------------------------------------------------------------------------- the guard


def test_the_guard_takes_each_report_once_and_tells_a_restart_from_a_replay() -> None:
    g = ReplayGuard(window=4)
    assert g.check(2, "event", 10, 100.0) == FRESH
    assert g.check(2, "event", 11, 101.0) == FRESH
    assert g.check(2, "event", 11, 101.0) == "replayed"  # the same report again
    assert g.check(2, "event", 9, 99.0) == LATE  # out of order, within the window, unheard: taken once
    assert g.check(2, "event", 9, 99.0) == "replayed"
    assert g.check(2, "event", 20, 110.0) == FRESH
    assert g.check(2, "event", 12, 102.0) == "older than the last heard"  # 8 below: beyond the window
    assert g.check(2, "event", 25, 105.0) == "sequence and signing time disagree"  # higher, signed earlier
    # the robot's process restarts: numbers afresh, signs later than everything heard
    assert g.check(2, "event", 0, 200.0) == RESTART
    assert g.check(2, "event", 1, 201.0) == FRESH
    # its earlier process's reports, replayed: signed before this process's first report
    assert g.check(2, "event", 19, 109.0) == "sequence and signing time disagree"
    for seq, at in ((0, 99.5), (1, 100.5), (1, 199.9)):
        assert g.check(2, "event", seq, at) == "from an earlier robot process"
    # statuses: no window, anything at or below the last one heard is refused
    s = ReplayGuard(window=0)
    assert s.check(1, "status", 5, 50.0) == FRESH
    assert s.check(1, "status", 5, 50.0) == "replayed"
    assert s.check(1, "status", 4, 49.0) == "older than the last heard"
    assert s.check(1, "status", 6, 51.0) == FRESH


def test_the_guard_holds_one_record_per_robot_whatever_the_flood() -> None:
    g = ReplayGuard()
    for seq in range(100_000):  # 10^5 of one robot's reports, each new: one record, a window of bits
        assert g.check(0, "event", seq, 1000.0 + seq * 1e-3) == FRESH
    assert len(g) == 1 and g._streams[(0, "event")][3].bit_length() <= REPLAY_WINDOW + 1
    assert g.check(0, "event", 99_999 - REPLAY_WINDOW, 1000.0) == "replayed"  # the window's bottom, heard
    assert g.check(0, "event", 99_998 - REPLAY_WINDOW, 1000.0) == "older than the last heard"
    g.forget(0)
    assert len(g) == 0


# --------------------------------------------------------------------------- the signing time


def test_a_reports_signing_time_is_signed_and_bounded() -> None:
    robot = _robot(1)
    now = time.time()
    signed = robot.sign_report(_status(1, 3), KEYS.status(1), now_unix=now)
    assert AP.report_refusal(signed, KEYS.status(1)) is None and AP.report_time_refusal(signed, now) is None
    # the time is covered by the signature: moved, the signature fails
    assert AP.report_refusal(dataclasses.replace(signed, signed_at=now + 5.0), KEYS.status(1)) == "signature invalid"
    hour_old = _robot(1).sign_report(_status(1, 3), KEYS.status(1), now_unix=now - 3600.0)
    assert AP.report_refusal(hour_old, KEYS.status(1)) is None  # a genuine signature ...
    assert AP.report_time_refusal(hour_old, now) == "signed too long ago (a replay)"  # ... from an hour ago
    assert AP.report_time_refusal(dataclasses.replace(signed, signed_at=now - REPORT_MAX_AGE_S + 1.0), now) is None
    ahead = dataclasses.replace(signed, signed_at=now + STOP_SKEW_S + 1.0)
    assert AP.report_time_refusal(ahead, now) == "signed in the future"
    assert AP.report_time_refusal(dataclasses.replace(signed, signed_at=0.0), now) == "no signing time"
    # the wire: a signing time without a signature is well formed (and refused as unsigned); 0 is left out
    bare = dataclasses.replace(_status(1, 3), signed_at=now)
    assert wire.decode(wire.encode(bare)) == bare and AP.report_refusal(bare, KEYS.status(1)) == "unsigned"
    assert wire.encode(dataclasses.replace(signed, signed_at=0.0, signature=b"")) == wire.encode(_status(1, 3))


# --------------------------------------------------------------------------- the AP


def _lead(t: float = 100.0) -> Lead:
    lead = Lead(CFG, 1, KEYS, Refusals("ap 1"), clock=lambda: t, started_at=t)
    lead.vetting.signing = AP
    lead.step(t, [Inbound(KEYS.poi(), SCANNER.sign_poi(scan_pois(build_world(CFG)), KEYS.poi()))])
    assert lead.view.poi is not None
    return lead


def test_a_secured_ap_refuses_replayed_statuses_and_events_and_counts_them() -> None:
    lead = _lead()
    robot = _robot(2)
    first = robot.sign_report(_status(2, 0), KEYS.status(2))  # its first status: no plan yet
    later = robot.sign_report(_status(2, 1, version=1), KEYS.status(2))
    lead.step(100.0, [Inbound(KEYS.status(2), first), Inbound(KEYS.status(2), later)])
    assert lead.view.status[2] == later
    # replays: the latest again, and the robot's first status (allocation -1, lower seq), which before looked like
    # a restart of robot 2 (its trail and event numbers reset)
    lead.step(101.0, [Inbound(KEYS.status(2), later), Inbound(KEYS.status(2), first)])
    assert lead.view.status[2] == later
    assert lead.refusals.snapshot()["status"] == {"replayed": 1, "older than the last heard": 1}
    # a status recorded an hour ago (keys that outlive a run: compose, Kubernetes)
    old = _robot(2).sign_report(_status(2, 50, version=1), KEYS.status(2), now_unix=time.time() - 3600)
    lead.step(102.0, [Inbound(KEYS.status(2), old)])
    assert lead.view.status[2] == later
    assert lead.refusals.snapshot()["status"]["signed too long ago (a replay)"] == 1
    # events: each genuine one once, a replay counted
    ev = robot.sign_report(_event(2, 0), KEYS.event(2))
    assert lead.vetting.event(ev, KEYS.event(2), 103.0) and not lead.vetting.event(ev, KEYS.event(2), 103.5)
    assert lead.refusals.snapshot()["event"] == {"replayed": 1}


def test_a_robot_that_really_restarts_is_taken_as_restarted_and_its_old_reports_are_not() -> None:
    lead = _lead()
    old_process = _robot(0)
    old_first = old_process.sign_report(_status(0, 0), KEYS.status(0))
    old_ev = old_process.sign_report(_event(0, 0), KEYS.event(0))
    lead.step(100.0, [Inbound(KEYS.status(0), old_first),
                      Inbound(KEYS.status(0), old_process.sign_report(_status(0, 1, version=1), KEYS.status(0)))])
    assert lead.vetting.event(old_ev, KEYS.event(0), 100.5)
    new_process = _robot(0)  # the same key, a new process: numbers afresh, signs later
    restart = new_process.sign_report(_status(0, 0), KEYS.status(0))
    verdict = lead.vetting.status(restart, KEYS.status(0), 101.0)
    assert verdict is not None and verdict.restarted
    lead.view.status[0] = restart  # what the Lead records for an accepted status
    new_ev = new_process.sign_report(_event(0, 0), KEYS.event(0))
    assert lead.vetting.event(new_ev, KEYS.event(0), 101.5)  # its event 0 is new, though seq 0 was heard
    # the earlier process's reports, replayed after the restart, are not
    assert lead.vetting.status(old_first, KEYS.status(0), 102.0) is None
    assert not lead.vetting.event(old_ev, KEYS.event(0), 102.0)
    snap = lead.refusals.snapshot()
    assert snap["status"] == snap["event"] == {"from an earlier robot process": 1}


def test_a_plain_ap_keeps_no_replay_state() -> None:
    lead = Lead(CFG, 1, KEYS, Refusals("ap 1"), clock=lambda: 100.0, started_at=100.0)
    lead.step(100.0, [Inbound(KEYS.poi(), scan_pois(build_world(CFG)))])
    ev = _event(2, 1)
    assert lead.vetting.event(ev, KEYS.event(2), 101.0) and lead.vetting.event(ev, KEYS.event(2), 101.5)
    assert len(lead.vetting.event_replays) == 0 and not lead.refusals.snapshot()


def test_ten_thousand_forged_reports_grow_no_ap_state() -> None:
    """Unsigned, with robot ids of the mission and beyond, or the robot's own flood of distinct signed events:
    the AP's per-sender state stays one record per robot of the mission."""
    lead = _lead()
    vet = lead.vetting
    robot = _robot(1)
    for n in range(10_000):
        vet.event(_event(1, n), KEYS.event(1), 100.0)  # unsigned
        vet.status(_status(1, n), KEYS.status(1), 100.0)
    for n in range(2_000):  # out-of-mission ids: refused before any state (Lead checks ids against the key)
        rid = CFG.robots + n
        vet.event(dataclasses.replace(_event(0, n), robot_id=rid), f"bjot/rp1/robot/{rid}/event", 100.0)
    for n in range(3_000):
        vet.event(robot.sign_report(_event(1, n), KEYS.event(1)), KEYS.event(1), 100.0)
    assert len(vet.event_replays) <= CFG.robots and len(vet.status_replays) <= CFG.robots
    assert len(vet.refuted_proofs) <= 256 and len(vet.refused_claims) <= CFG.robots * CFG.victims
    snap = lead.refusals.snapshot()
    assert snap["event"]["unsigned"] == 10_000 and snap["event"]["robot id outside the mission"] == 2_000


def test_a_status_listing_every_victim_id_is_counted_once_not_per_id() -> None:
    lead = _lead()
    robot = _robot(1)
    lead.step(100.0, [Inbound(KEYS.status(1), robot.sign_report(_status(1, 0), KEYS.status(1)))])
    flood = robot.sign_report(_status(1, 1, rescued=tuple(range(65_535))), KEYS.status(1))
    lead.step(100.5, [Inbound(KEYS.status(1), flood)])
    assert lead.refusals.snapshot()["status"]["victim id outside the PoI set"] == 1
    assert not any(v >= CFG.victims for _, v in lead.vetting.refused_claims)


# --------------------------------------------------------------------------- the launcher


def _collector(tmp_path: Path) -> tuple[Collector, SimpleNamespace]:
    cfg = CFG.model_copy(update={"output_dir": None})  # `bjot collect`: no state files, the statuses decide
    collector = Collector(cfg, [], Timeline(cfg, tmp_path, build_world(cfg), live=False), Phase(), LAUNCHER,
                          time.time())
    return collector, SimpleNamespace(inbox=queue.Queue(), keys=KEYS)


def test_the_launcher_refuses_replays_so_its_record_keeps_each_robots_latest(tmp_path: Path) -> None:
    collector, bus = _collector(tmp_path)
    robot = _robot(2)
    early = robot.sign_report(_status(2, 0, steps=0), KEYS.status(2))
    vx, vy = (int(c) for c in build_world(CFG).victims[1])  # robot 2 walked to victim 1 and rescued it
    walk = max(abs(vx - STARTS[2][0]), abs(vy - STARTS[2][1]))
    latest = robot.sign_report(dataclasses.replace(_status(2, 1, steps=walk, version=1, rescued=(1,)), x=vx, y=vy),
                               KEYS.status(2))
    ev = robot.sign_report(_event(2, 0), KEYS.event(2))
    hour_old = _robot(2).sign_report(dataclasses.replace(latest, seq=9, signature=b""), KEYS.status(2),
                                     now_unix=time.time() - 3600)
    for msg, key in ((early, KEYS.status(2)), (latest, KEYS.status(2)), (ev, KEYS.event(2)), (early, KEYS.status(2)),
                     (latest, KEYS.status(2)), (ev, KEYS.event(2)), (hour_old, KEYS.status(2))):
        bus.inbox.put(Inbound(key, msg))
    collector.drain(bus, 0.0)
    assert collector.status[2] == latest and collector.rescued == {1}
    snap = collector.refusals.snapshot()
    assert snap["status"] == {"older than the last heard": 1, "replayed": 1, "signed too long ago (a replay)": 1}
    assert snap["event"] == {"replayed": 1}


def test_a_flood_of_forged_mission_completes_keeps_the_launchers_claims_bounded() -> None:
    counted: list[str] = []
    t = [0.0]
    check = CompletionCheck(CFG.model_copy(update={"output_dir": None}), {}, lambda r, d: counted.append(r),
                            clock=lambda: t[0])
    for n in range(20_000):
        assert check.claim(wire.ControlMessage("mission_complete", 4, 4, "forged", "ap", n % 256, n + 1)) is None
    assert len(check._pending) <= MAX_PENDING and len(check._counted) <= MAX_COUNTED
    check.poll(settle=True)
    assert len(counted) == 20_000  # each forged claim counted, once


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
