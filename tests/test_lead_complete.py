"""Issue 24: one AP's credentials cannot end the mission early. Each AP has a control key of its own
(`bjot/<m>/ap/<aid>/control`) and the launcher takes a mission_complete only from the AP that leads when it comes
(app/completion.py `LeadWatch`: the lowest AP id whose liveliness token is up, the rule edge/membership.py applies),
sent in that AP's own name (app/collector_checks.py). Pure logic: the launcher's collector on a fake inbox with real
Ed25519 keys, and the robots' state files in a temporary run folder (what `bjot up` reads); the live attack is
benchmarks/forgery_harness.py's `late-complete-*` phases."""

from __future__ import annotations

import queue
import time
from pathlib import Path
from types import SimpleNamespace

from app.collector import Collector, Phase
from app.completion import NOT_THE_LEAD, LeadWatch
from app.view.timeline import Timeline
from common import wire
from common.config import MissionConfig, load_config
from common.keys import Keys
from common.run_folder import robot_state_path
from common.signing import MissionSigning, generate_keys
from common.state import RobotState
from common.transport import Inbound, Presence
from common.world import build_world

CFG = load_config(overrides=["robots=2", "aps=3", "victims=4", "world.size=16", "seed=3", "mission='lc1'",
                             "allocation.algorithm=greedy", "model.upload=false", "ap_lost_s=6"])
KEYS = Keys(CFG.mission)
LAUNCHER = MissionSigning.from_keys(generate_keys(CFG.mission, CFG.robots), "launcher")


def _complete(aid: int, seq: int = 1, sender: int | None = None) -> wire.ControlMessage:
    return wire.ControlMessage("mission_complete", 4, 4, "all victims rescued", "ap", aid if sender is None else sender,
                               seq)


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_keys_give_each_ap_its_own_control_key() -> None:
    assert KEYS.control(2) == "bjot/lc1/ap/2/control" and KEYS.control("*") == "bjot/lc1/ap/*/control"
    assert KEYS.control_ap(KEYS.control(2)) == 2
    for key in (KEYS.control("*"), "bjot/lc1/control", KEYS.plan(2), "bjot/lc1/ap/02/control", "bjot/lc1/ap/-1/control",
                "bjot/other/ap/2/control", "bjot/lc1/ap/2/control/x", "bjot/lc1/ap/²/control"):
        assert KEYS.control_ap(key) is None, key


def test_the_lead_is_the_lowest_ap_whose_token_is_up_and_hands_over_when_it_dies() -> None:
    clock, counted = _Clock(), []
    leads = LeadWatch(CFG, lambda reason, detail: counted.append((reason, detail)), clock=clock)
    assert leads.leads() == set()
    assert not leads.claim(0, _complete(0))  # no token seen yet: nobody can be told the lead
    assert counted == [(NOT_THE_LEAD, "AP 0 seq 1: no AP's liveliness token is up")]
    for a in (2, 1, 0):
        leads.presence(Presence("ap", a, True))
    leads.presence(Presence("ap", -1, True))  # outside the mission: cannot unseat the lead
    leads.presence(Presence("ap", 7, True))
    leads.presence(Presence("robot", 0, True))
    assert leads.leads() == {0}
    assert leads.claim(0, _complete(0))
    assert not leads.claim(1, _complete(1, seq=5)) and not leads.claim(1, _complete(1, seq=5))  # a repeat: once
    assert not leads.claim(2, _complete(2, seq=5))
    assert counted[1:] == [(NOT_THE_LEAD, "AP 1 seq 5: AP 0 leads"), (NOT_THE_LEAD, "AP 2 seq 5: AP 0 leads")]
    # AP 0's token vanishes: AP 1 takes over at once; AP 0 stays a lead for ap_lost_s (a router restart is no loss)
    leads.presence(Presence("ap", 0, False))
    clock.t += 5.0
    assert leads.leads() == {0, 1} and leads.claim(1, _complete(1, seq=6))
    assert not leads.claim(2, _complete(2, seq=6))
    clock.t += 2.0
    assert leads.leads() == {1}
    leads.presence(Presence("ap", 0, True))  # it came back: the lead again, AP 1 no longer
    assert leads.leads() == {0} and not leads.claim(1, _complete(1, seq=7))


def test_refused_claims_are_counted_each_and_held_in_bounded_memory() -> None:
    counted: list[str] = []
    leads = LeadWatch(CFG, lambda reason, detail: counted.append(reason))
    leads.presence(Presence("ap", 0, True))
    for n in range(5000):
        assert not leads.claim(1, _complete(1, seq=n + 1))
    assert len(counted) == 5000 and len(leads._counted) <= 1024


def _collector(cfg: MissionConfig, tmp_path: Path, signing: MissionSigning | None
               ) -> tuple[Collector, SimpleNamespace]:
    collector = Collector(cfg, [], Timeline(cfg, tmp_path / "view", build_world(cfg), live=False), Phase(), signing,
                          time.time())
    return collector, SimpleNamespace(inbox=queue.Queue(), keys=KEYS)


def _hear(collector: Collector, bus: SimpleNamespace, *items: object) -> None:
    for item in items:
        bus.inbox.put(item)
    collector.drain(bus, 0.0)


def test_a_secured_launcher_takes_the_end_from_the_lead_alone_after_the_last_rescue(tmp_path: Path) -> None:
    """The issue's attack: every victim rescued (the robots' own state files hold them all, so the records confirm
    any claim) and the lead still training; AP 1's credentials claim the end, on its own key and, in AP 0's name,
    on AP 0's key (the ACL drops that one in a secured mission; here it must at least not pass as AP 1's). Only AP
    0's own claim ends the mission."""
    cfg = CFG.model_copy(update={"output_dir": str(tmp_path)})
    for rid, victims in ((0, [0, 1]), (1, [2, 3])):
        RobotState(position=(0, 0), battery=50.0, steps=9, distance=9.0, energy_used=9.0, rescued=victims).save(
            robot_state_path(tmp_path, rid))
    collector, bus = _collector(cfg, tmp_path, LAUNCHER)
    _hear(collector, bus, Presence("ap", 0, True), Presence("ap", 1, True),
          Inbound(KEYS.control(1), _complete(1, seq=3)),  # AP 1 on its own key while AP 0 leads
          Inbound(KEYS.control(0), _complete(0, seq=3, sender=1)),  # AP 1's name on AP 0's key
          Inbound(KEYS.control(1), _complete(1, seq=4, sender=0)))  # AP 0's name on AP 1's key
    assert collector.complete is None
    assert collector.refusals.snapshot()["control"] == {NOT_THE_LEAD: 1, "sender differs from its key": 2}
    _hear(collector, bus, Inbound(KEYS.control(0), _complete(0, seq=9)))
    assert collector.complete == _complete(0, seq=9)


def test_a_secured_lead_that_died_hands_the_end_to_the_next_ap(tmp_path: Path) -> None:
    cfg = CFG.model_copy(update={"output_dir": str(tmp_path)})
    RobotState(position=(0, 0), battery=50.0, steps=9, distance=9.0, energy_used=9.0, rescued=[0, 1, 2, 3]).save(
        robot_state_path(tmp_path, 0))
    collector, bus = _collector(cfg, tmp_path, LAUNCHER)
    _hear(collector, bus, Presence("ap", 0, True), Presence("ap", 1, True), Presence("ap", 0, False),
          Inbound(KEYS.control(1), _complete(1)))
    assert collector.complete == _complete(1) and not collector.refusals.snapshot()


def test_the_lead_rule_holds_in_a_plain_mission_and_for_the_phase(tmp_path: Path) -> None:
    """Plain: no ACL, so the key and the sender a message names are anyone's word; the rule still keeps a
    non-lead AP (a mistake, a stale process) from ending the mission, and its phase from the launcher's display."""
    cfg = CFG.model_copy(update={"output_dir": None})
    collector, bus = _collector(cfg, tmp_path, None)
    phase = wire.ControlMessage("phase", 1, 4, "walking", "ap", 1, 1)
    _hear(collector, bus, Presence("ap", 1, True), Presence("ap", 0, True), Inbound(KEYS.control(1), phase),
          Inbound(KEYS.control(1), _complete(1)), Inbound(KEYS.control(7), _complete(7)))
    assert collector.complete is None and collector.phase.name == "starting"
    assert collector.refusals.snapshot()["control"] == {NOT_THE_LEAD: 1, "ap id outside the mission": 1}
    _hear(collector, bus, Inbound(KEYS.control(0), wire.ControlMessage("phase", 2, 4, "walking", "ap", 0, 1)),
          Inbound(KEYS.control(0), _complete(0)))
    assert collector.phase.name == "complete" and collector.complete == _complete(0)
