"""Signed statuses and events (common/signing.py, issue 24): in the secured edge an AP's credentials may put on any
robot's key, so a robot's status or event counts only with that robot's signature for the key it came on. Pure
logic with real Ed25519 keys: the wire layout (plain bytes unchanged), the signature's coverage, the AP's vetting
(edge/vetting.py through the pure Lead) and the launcher's collector and completion decision (app/collector.py,
app/completion.py) without state files, as `bjot collect` is. tests/test_forgery.py plays the attack live."""

from __future__ import annotations

import dataclasses
import queue
import struct
import time
from pathlib import Path
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from app.collector import Collector, Phase
from app.view.timeline import Timeline
from common import wire
from common.config import load_config
from common.errors import ConfigError
from common.keys import Keys
from common.signing import MissionSigning, generate_keys, report_signed_bytes
from common.testing.fakebus import FakeNetwork
from common.transport import Inbound, Presence
from common.trust import Refusals
from common.world import build_world, scan_pois
from edge.lead import Lead
from robot.process import RobotProcess
from scanner.process import ScannerProcess

CFG = load_config(overrides=["robots=3", "aps=2", "victims=4", "world.size=16", "seed=3", "mission='sr1'",
                             "allocation.algorithm=greedy", 'robot.pathfinder="astar-replan"', "model.upload=false"])
KEYS = Keys(CFG.mission)
MISSION_KEYS = generate_keys(CFG.mission, CFG.robots)
AP = MissionSigning.from_keys(MISSION_KEYS, "ap", 1)
LAUNCHER = MissionSigning.from_keys(MISSION_KEYS, "launcher")
ROBOT = [MissionSigning.from_keys(MISSION_KEYS, "robot", i) for i in range(CFG.robots)]


def _status(rid: int, seq: int, rescued: list[int] = (), steps: int = 0, version: int = -1) -> wire.StatusMessage:
    x, y = (int(v) for v in build_world(CFG).robot_starts[rid])
    return wire.StatusMessage(robot_id=rid, seq=seq, x=x, y=y, battery=100.0, state="idle", task_index=0,
                              allocation_version=version, steps=steps, energy_used=0.0,
                              rescued=np.array(rescued, dtype=np.uint16))


def _event(rid: int, seq: int, kind: str = "charged", target: int = 5) -> wire.EventMessage:
    x, y = (int(v) for v in build_world(CFG).robot_starts[rid])
    return wire.EventMessage(robot_id=rid, seq=seq, kind=kind, target_id=target, x=x, y=y, battery=100.0,
                             steps=0, path_length=0.0, time_s=1.0)


def _signed_status(rid: int, seq: int, rescued: list[int] = (), steps: int = 0, version: int = -1
                   ) -> wire.StatusMessage:
    return ROBOT[rid].sign_report(_status(rid, seq, rescued, steps, version), KEYS.status(rid))  # type: ignore[return-value]


# --------------------------------------------------------------------------- the wire


def test_a_plain_status_and_event_keep_their_layout_and_a_signed_one_adds_two_fields() -> None:
    st, ev = _status(1, 3, [0, 2]), _event(1, 4)
    plain_st, plain_ev = wire.encode(st), wire.encode(ev)
    assert plain_st[0] == 0x90 | 13 and plain_ev[0] == 0x90 | 15  # [version, type, 11 / 13 fields]: as before
    assert msgpack.unpackb(plain_st)[-1] == np.array([0, 2], "<u2").tobytes()  # still the rescue list, last
    signed_st = ROBOT[1].sign_report(st, KEYS.status(1), now_unix=1_800_000_000.5)
    signed_ev = ROBOT[1].sign_report(ev, KEYS.event(1), now_unix=1_800_000_001.25)
    assert signed_st.signed_at == 1_800_000_000.5 and signed_ev.signed_at == 1_800_000_001.25
    # the same fields, byte for byte, then the signature (bin 8 of 64 bytes) and the signing time (f64)
    assert wire.encode(signed_st) == bytes([0x90 | 15]) + plain_st[1:] + b"\xc4\x40" + signed_st.signature + \
        b"\xcb" + struct.pack(">d", 1_800_000_000.5)
    assert wire.encode(signed_ev) == b"\xdc\x00\x11" + plain_ev[1:] + b"\xc4\x40" + signed_ev.signature + \
        b"\xcb" + struct.pack(">d", 1_800_000_001.25)
    # what the signature covers: the message with an empty signature and its signing time (docs/wire.md §5)
    covered = report_signed_bytes(CFG.mission, KEYS.status(1), signed_st)
    assert covered.endswith(plain_st[1:] + b"\xc4\x00\xcb" + struct.pack(">d", 1_800_000_000.5))
    # a signer's own times rise strictly, even within one clock tick
    times = [ROBOT[1].sign_report(st, KEYS.status(1)).signed_at for _ in range(50)]
    assert all(b > a for a, b in zip(times, times[1:], strict=False))
    assert wire.decode(wire.encode(signed_st)) == signed_st and wire.decode(wire.encode(signed_ev)) == signed_ev
    with pytest.raises(wire.WireError, match="expected 0 or 64"):
        dataclasses.replace(st, signature=b"x" * 10)
    bad = msgpack.unpackb(plain_st)
    with pytest.raises(wire.WireError, match="empty optional field is left out"):
        wire.decode(msgpack.packb([*bad, b""], use_bin_type=True))


# --------------------------------------------------------------------------- the signature


def test_a_robots_signature_covers_every_field_and_the_key_and_only_its_key_makes_it() -> None:
    signed = _signed_status(2, 7, [1])
    key = KEYS.status(2)
    assert AP.report_refusal(signed, key) is None and LAUNCHER.report_refusal(signed, key) is None
    for change in ({"seq": 8}, {"rescued": np.array([1, 3], dtype=np.uint16)}, {"steps": 1}, {"battery": 99.0},
                   {"allocation_version": 2}):
        assert AP.report_refusal(dataclasses.replace(signed, **change), key) == "signature invalid", change
    # moved to another key (another mission's, or the event key): not what robot 2 signed
    assert AP.report_refusal(signed, "bjot/other/robot/2/status") == "signature invalid"
    assert AP.report_refusal(signed, KEYS.event(2)) == "signature invalid"
    other = MissionSigning(mission="other", stop_public=AP.stop_public, robot_public=AP.robot_public)
    assert other.report_refusal(signed, key) == "signature invalid"
    assert AP.report_refusal(_status(2, 7), key) == "unsigned"
    # robot 0's key cannot sign as robot 2, nor can an AP's or the launcher's config
    with pytest.raises(ConfigError, match="not robot 2's"):
        ROBOT[0].sign_report(_status(2, 7), key)
    with pytest.raises(ConfigError, match="no signing key"):
        AP.sign_report(_status(2, 7), key)
    as_robot0 = dataclasses.replace(_status(2, 7), signature=ROBOT[0].private.sign(  # type: ignore[union-attr]
        report_signed_bytes(CFG.mission, key, _status(2, 7))))
    assert AP.report_refusal(as_robot0, key) == "signature invalid"


def test_a_secured_robot_signs_what_it_sends_and_needs_its_own_key() -> None:
    net = FakeNetwork()
    proc = RobotProcess(CFG, 1, net.bus(CFG, "robot", 1))
    listener = net.bus(CFG, "ap", 0)
    listener.subscribe(KEYS.status())
    proc.use_signing(ROBOT[1])
    proc._publish_status()
    item = listener.inbox.get(timeout=2.0)
    assert isinstance(item.message, wire.StatusMessage) and AP.report_refusal(item.message, item.key) is None
    with pytest.raises(ConfigError, match="no signing key of its own"):
        RobotProcess(CFG, 2, net.bus(CFG, "robot", 2)).use_signing(AP)


# --------------------------------------------------------------------------- the AP


def _lead(signing: MissionSigning | None, t: float = 100.0) -> Lead:
    lead = Lead(CFG, 1, KEYS, Refusals("ap 1"), clock=lambda: t, started_at=t)
    lead.vetting.signing = signing
    lead.step(t, [Inbound(KEYS.poi(), scan_pois(build_world(CFG)))])
    return lead


def test_a_secured_ap_takes_only_the_robots_own_statuses_and_events_and_counts_the_rest() -> None:
    lead = _lead(AP)
    genuine = _signed_status(2, 1)
    lead.step(100.0, [Inbound(KEYS.status(2), genuine)])
    assert lead.view.status[2] == genuine
    # AP 1's identity on the mesh: statuses in robot 2's name claiming every victim, unsigned and "signed" with
    # the only key it has (none of robot 2's), and robot 0's genuine status moved onto robot 2's key
    forged = _status(2, 2, [0, 1, 2, 3])
    lying = dataclasses.replace(forged, signature=ROBOT[0].private.sign(b"x"))  # type: ignore[union-attr]
    lead.step(101.0, [Inbound(KEYS.status(2), forged), Inbound(KEYS.status(2), lying),
                      Inbound(KEYS.event(2), _event(2, 1, "rescued", 0))])
    assert lead.view.status[2] == genuine and not lead.view.state.rescued
    assert lead.refusals.snapshot()["status"] == {"unsigned": 1, "signature invalid": 1}
    assert lead.refusals.snapshot()["event"] == {"unsigned": 1}
    # a genuine event counts once: its replay (the same signed bytes) is refused and counted
    charged = ROBOT[2].sign_report(_event(2, 1), KEYS.event(2))
    assert lead.vetting.event(charged, KEYS.event(2), 101.5)
    assert not lead.vetting.event(charged, KEYS.event(2), 102.0)
    assert lead.refusals.snapshot()["event"] == {"unsigned": 1, "replayed": 1}


def test_a_plain_ap_still_takes_unsigned_statuses() -> None:
    lead = _lead(None)
    lead.step(100.0, [Inbound(KEYS.status(2), _status(2, 1))])
    assert 2 in lead.view.status and not lead.refusals.snapshot()
    charged = _event(2, 1)
    assert lead.vetting.event(charged, KEYS.event(2), 101.0) and lead.vetting.event(charged, KEYS.event(2), 101.5)


# --------------------------------------------------------------------------- the launcher (no state files)


def _collector(tmp_path: Path, signing: MissionSigning | None) -> tuple[Collector, SimpleNamespace]:
    cfg = CFG.model_copy(update={"output_dir": None})  # `bjot collect`: no state files, the statuses decide
    collector = Collector(cfg, [], Timeline(cfg, tmp_path, build_world(cfg), live=False), Phase(), signing,
                          time.time())
    return collector, SimpleNamespace(inbox=queue.Queue(), keys=KEYS)


def _complete(seq: int) -> wire.ControlMessage:
    return wire.ControlMessage("mission_complete", 4, 4, "all rescued", "ap", 0, seq)


def _walked(rid: int, victims: list[int], seq: int) -> wire.StatusMessage:
    """Robot `rid`'s signed status after walking from its start to each of `victims` in turn (a step a cell), at
    the last one, claiming them: what the launcher's own trail check (app/collector_checks.py) finds possible."""
    world = build_world(CFG)
    at, steps = tuple(int(v) for v in world.robot_starts[rid]), 0
    for v in victims:
        nxt = tuple(int(c) for c in world.victims[v])
        steps += max(abs(nxt[0] - at[0]), abs(nxt[1] - at[1]))
        at = nxt
    st = dataclasses.replace(_status(rid, seq, victims, steps=steps, version=1), x=at[0], y=at[1])
    return ROBOT[rid].sign_report(st, KEYS.status(rid))  # type: ignore[return-value]


def test_forged_statuses_and_a_forged_complete_do_not_end_a_secured_mission_without_state_files(
        tmp_path: Path) -> None:
    collector, bus = _collector(tmp_path, LAUNCHER)
    for item in (Presence("ap", 0, True),  # AP 0 leads: its claims are weighed on the records
                 Inbound(KEYS.status(0), _walked(0, [0], 1)),
                 Inbound(KEYS.status(2), _status(2, 9, [1, 2, 3], steps=30, version=1)),  # AP 1 as robot 2
                 Inbound(KEYS.event(2), _event(2, 3, "rescued", 3)),
                 Inbound(KEYS.control(0), _complete(1))):
        bus.inbox.put(item)
    collector.drain(bus, 0.0)
    assert collector.complete is None and collector.rescued == {0} and 2 not in collector.status
    refused = collector.refusals.snapshot()
    assert refused["status"] == {"unsigned": 1} and refused["event"] == {"unsigned": 1}
    # robot 2 really rescues the rest: its own signed status confirms the lead's repeat
    for v in (1, 2, 3):  # its rescued events on the way, then its status: its trail passes every victim
        x, y = (int(c) for c in build_world(CFG).victims[v])
        bus.inbox.put(Inbound(KEYS.event(2), ROBOT[2].sign_report(dataclasses.replace(
            _event(2, 10 + v, "rescued", v), x=x, y=y, steps=_walked(2, list(range(1, v + 1)), 1).steps),
            KEYS.event(2))))
    bus.inbox.put(Inbound(KEYS.status(2), _walked(2, [1, 2, 3], 2)))
    bus.inbox.put(Inbound(KEYS.control(0), _complete(1)))
    collector.drain(bus, 0.0)
    assert collector.complete is not None and collector.rescued == {0, 1, 2, 3}


def test_a_plain_launcher_takes_unsigned_statuses(tmp_path: Path) -> None:
    collector, bus = _collector(tmp_path, None)
    bus.inbox.put(Inbound(KEYS.status(2), _status(2, 9, [1, 2], steps=30, version=1)))
    collector.drain(bus, 0.0)
    assert collector.rescued == {1, 2} and not collector.refusals.snapshot()


# --------------------------------------------------------------------------- the PoI set (the scanner's)

SCANNER = MissionSigning.from_keys(MISSION_KEYS, "scanner")


def test_the_scanner_signs_the_poi_set_and_a_secured_ap_takes_no_other() -> None:
    poi = scan_pois(build_world(CFG))
    assert wire.encode(poi)[0] == 0x90 | 7  # plain: [version, type, 5 fields], as before
    net = FakeNetwork()
    scanner = ScannerProcess(CFG, 0, net.bus(CFG, "scanner"))
    scanner.use_signing(SCANNER)
    signed = scanner.poi
    assert signed.signature and AP.poi_refusal(signed, KEYS.poi()) is None
    assert AP.poi_refusal(signed, "bjot/other/poi") == "signature invalid"
    with pytest.raises(ConfigError, match="no signing key of its own"):
        ScannerProcess(CFG, 0, net.bus(CFG, "scanner")).use_signing(AP)
    with pytest.raises(ConfigError, match="only the scanner"):
        ROBOT[0].sign_poi(poi, KEYS.poi())
    lead = Lead(CFG, 1, KEYS, Refusals("ap 1"), clock=lambda: 100.0, started_at=100.0)
    lead.vetting.signing = AP
    # AP 1's identity puts a PoI set first: unsigned, then one signed with robot 0's key; neither is taken
    forged = dataclasses.replace(poi, victims=poi.victims[::-1].copy())
    lying = dataclasses.replace(forged, signature=ROBOT[0].private.sign(b"x"))  # type: ignore[union-attr]
    lead.step(100.0, [Inbound(KEYS.poi(), forged), Inbound(KEYS.poi(), lying)])
    assert lead.view.poi is None
    assert lead.refusals.snapshot()["poi"] == {"unsigned": 1, "signature invalid": 1}
    lead.step(100.5, [Inbound(KEYS.poi(), signed)])
    assert lead.view.poi == signed
    plain = Lead(CFG, 1, KEYS, Refusals("ap 1"), clock=lambda: 100.0, started_at=100.0)
    plain.step(100.0, [Inbound(KEYS.poi(), poi)])
    assert plain.view.poi == poi


def test_a_secured_robot_takes_only_the_signed_poi_set() -> None:
    net = FakeNetwork()
    proc = RobotProcess(CFG, 1, net.bus(CFG, "robot", 1))
    proc.use_signing(ROBOT[1])
    poi = scan_pois(build_world(CFG))
    assert not proc._poi_signed(Inbound(KEYS.poi(), poi))
    assert proc.refusals.snapshot()["poi"] == {"unsigned": 1}
    assert proc._poi_signed(Inbound(KEYS.poi(), SCANNER.sign_poi(poi, KEYS.poi())))
