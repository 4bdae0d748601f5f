"""Small messages on a scarce radio: re-sent until acknowledged or silent (common/resend.py), and the lead AP's
tasks, plan and mission_complete on the fake bus with time as an input (no sleeps, no timing luck)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common import wire
from common.config import load_config
from common.resend import Backoff, ControlNumbers, Resend
from common.world import build_world
from edge.ap import APProcess
from edge.dispatch import COMPLETE_BACKOFF, PLAN_BACKOFF, TASKS_BACKOFF
from edge.testing import lead_on_fake_bus

# --------------------------------------------------------------------------- pure logic


def test_backoff_gaps_double_up_to_the_cap() -> None:
    b = Backoff(first_s=1.5, factor=2.0, cap_s=8.0, max_silent=4)
    assert [b.gap(n) for n in range(1, 6)] == [1.5, 3.0, 6.0, 8.0, 8.0]


@pytest.mark.parametrize("bad", [dict(first_s=0.0), dict(first_s=2.0, cap_s=1.0), dict(first_s=1.0, factor=0.5),
                                 dict(first_s=1.0, max_silent=0)])
def test_backoff_refuses_nonsense(bad: dict) -> None:
    with pytest.raises(ValueError, match="invalid back-off"):
        Backoff(**bad)


def test_resend_stops_when_silent_and_resumes_when_heard() -> None:
    r = Resend(Backoff(first_s=1.0, factor=2.0, cap_s=4.0, max_silent=3))
    sent_at = []
    for t10 in range(0, 400):  # 40 s in 0.1 s steps
        t = t10 / 10
        if r.is_due(t):
            r.sent(t)
            sent_at.append(t)
    assert sent_at == [0.0, 1.0, 3.0] and r.done == "silent"
    r.heard()  # the receiver talks again: at once, and the silent count starts over
    assert r.is_due(40.0)
    r.sent(40.0)
    assert r.due == 40.0 + 4.0 and r.done == ""  # the back-off goes on from where it was (capped)
    r.heard(nack=True)  # it says it lacks it: one first gap after the last send, the back-off from the start
    assert r.due == 41.0
    r.sent(41.0)
    assert r.due == 42.0
    r.acked()
    assert not r.is_due(1e9)
    r.rearm()
    assert r.is_due(0.0) and r.sends == 0


def test_control_numbers_repeat_keeps_its_number() -> None:
    n = ControlNumbers()
    a = n.number("phase", ("walking", 1, 4))
    assert n.number("phase", ("walking", 1, 4)) == a  # a repeat
    b = n.number("phase", ("walking", 2, 4))
    c = n.number("mission_complete", (4, 4, "all"))
    assert a < b < c
    assert n.number("phase", ("walking", 2, 4)) == b  # per kind: another kind between does not renumber


# --------------------------------------------------------------------------- the lead AP on the fake bus


def _cfg(robots: int = 3, aps: int = 1):  # noqa: ANN202
    return load_config(overrides=[f"robots={robots}", f"aps={aps}", "victims=6", "world.size=16", "seed=2",
                                  "mission=t1", 'allocation.algorithm="nn2opt"', 'allocation.mode="pretrain-first"',
                                  'robot.pathfinder="astar-replan"', "model.upload=false",
                                  "allocation.further_training=false", "watchdog_s=100000"])


class Fleet:
    """Fake robots that take what the AP sends them (tasks) and report a status showing it, on request."""

    def __init__(self, ap: APProcess, bus) -> None:  # noqa: ANN001
        self.ap, self.bus = ap, bus
        self.version = {r: -1 for r in range(ap.cfg.robots)}
        self.seq = {r: 1 for r in range(ap.cfg.robots)}
        self.tasks: dict[int, list[int]] = {r: [] for r in range(ap.cfg.robots)}  # robot -> versions it was sent
        self.plans: list[int] = []
        self.starts = {r: (int(xy[0]), int(xy[1])) for r, xy in enumerate(build_world(ap.cfg).robot_starts)}
        self.buses = {r: bus.network.bus(ap.cfg, "robot", r) for r in range(ap.cfg.robots)}
        for r, b in self.buses.items():
            b.subscribe(b.keys.tasks(r), self._tasks)
        self.buses[0].subscribe(self.buses[0].keys.plan(), lambda k, m: self.plans.append(m.allocation_version))

    def _tasks(self, key: str, msg: wire.TasksMessage) -> None:
        self.tasks[msg.robot_id].append(msg.allocation_version)
        self.version[msg.robot_id] = max(self.version[msg.robot_id], msg.allocation_version)

    def report(self, r: int, version: int | None = None) -> None:
        self.seq[r] += 1
        b = self.buses[r]
        x, y = self.starts[r]
        b.publish(b.keys.status(r), wire.StatusMessage(
            robot_id=r, seq=self.seq[r], x=x, y=y, battery=100.0, state=wire.RobotState.moving, task_index=0,
            allocation_version=self.version[r] if version is None else version, steps=0, energy_used=0.0,
            rescued=np.zeros(0, dtype=np.uint16)))


def _run(ap: APProcess, fleet: Fleet, t0: float, seconds: float, reporting: set[int], dt: float = 0.1,
         every: float = 0.5) -> float:
    """Tick the AP on fake time from t0 for `seconds`, the `reporting` robots reporting every `every` s."""
    t, next_report = t0, t0
    while t < t0 + seconds:
        ap._drain(0.0)
        ap.tick(t)
        if t >= next_report:
            next_report = t + every
            for r in sorted(reporting):
                fleet.report(r)
        t = round(t + dt, 6)
    ap._drain(0.0)
    return t


def test_tasks_and_plan_go_out_once_when_every_robot_acknowledges() -> None:
    ap, bus = lead_on_fake_bus(_cfg())
    fleet = Fleet(ap, bus)
    _run(ap, fleet, time.monotonic(), 120.0, reporting={0, 1, 2})
    v = ap.lead.view.plan.allocation_version
    assert {r: seq for r, seq in fleet.tasks.items()} == {0: [v], 1: [v], 2: [v]}  # robots with targets each once
    assert fleet.plans == [v]  # the plan once: every robot's status showed it before its first repeat was due
    assert ap.lead.dispatch.plan_resend[1].done == "acked"


def test_a_silent_robot_is_sent_its_tasks_a_bounded_number_of_times() -> None:
    ap, bus = lead_on_fake_bus(_cfg())
    fleet = Fleet(ap, bus)
    t = _run(ap, fleet, time.monotonic(), 300.0, reporting={1, 2})
    v = ap.lead.view.plan.allocation_version
    assert fleet.tasks[0] == [v] * TASKS_BACKOFF.max_silent  # then nothing while it says nothing
    assert fleet.plans == [v] * PLAN_BACKOFF.max_silent  # the plan waits on robot 0 too, as boundedly
    sent = ap.counters()["small_sends"]
    assert sent["tasks_repeats"] == TASKS_BACKOFF.max_silent - 1 and sent["plan_repeats"] == PLAN_BACKOFF.max_silent - 1
    # The robot talks again (its status does not show the version): its tasks and the plan go out at once.
    fleet.report(0, version=-1)
    _run(ap, fleet, t, 0.2, reporting=set())
    assert fleet.tasks[0] == [v] * (TASKS_BACKOFF.max_silent + 1)
    assert fleet.plans == [v] * (PLAN_BACKOFF.max_silent + 1)


def test_a_robot_that_went_back_is_sent_its_tasks_again() -> None:
    ap, bus = lead_on_fake_bus(_cfg())
    fleet = Fleet(ap, bus)
    t = _run(ap, fleet, time.monotonic(), 30.0, reporting={0, 1, 2})
    v = ap.lead.view.plan.allocation_version
    assert fleet.tasks[1] == [v]
    fleet.version[1] = -1  # robot 1 restarted fresh: it holds no allocation
    fleet.report(1)
    _run(ap, fleet, t, 10.0, reporting={0, 1, 2})
    assert fleet.tasks[1] == [v, v] and fleet.version[1] == v


def test_tasks_go_at_the_first_gap_while_the_robot_says_it_lacks_them_and_back_off_in_silence() -> None:
    """A robot that talks but does not show the version (its tasks are lost on a lossy link) is re-sent to every
    first gap, for as long as it talks; once it is silent, the gaps grow and the sends stop."""
    ap, bus = lead_on_fake_bus(_cfg())
    fleet = Fleet(ap, bus)
    v_sent: list[float] = []
    bus_0 = fleet.buses[0]
    t0 = float(int(time.monotonic()))
    now = [t0]
    bus_0.subscribe(bus_0.keys.tasks(0), lambda k, m: v_sent.append(now[0]))
    for k in range(240):  # 120 s in steps of 0.5 s (exact in binary: the gaps come out exact)
        ap._drain(0.0)
        now[0] = t0 + k * 0.5
        ap.tick(now[0])
        if k < 60:
            fleet.report(0, version=-1)  # for 30 s it talks, never with the version; then it is silent
        fleet.report(1)
        fleet.report(2)
    gaps = np.diff(np.array(v_sent) - t0).round(1).tolist()
    talking = [g for g, at in zip(gaps, v_sent[1:], strict=True) if at - t0 <= 30.0]
    assert len(talking) >= 15 and set(talking) == {TASKS_BACKOFF.first_s}
    assert gaps[len(talking):] == [1.5, 3.0, 6.0]  # silent: the back-off grows from the first gap, then stops
    assert len(gaps) - len(talking) == TASKS_BACKOFF.max_silent - 1


def test_a_new_ap_gets_the_plan_again() -> None:
    ap, bus = lead_on_fake_bus(_cfg(aps=2))
    fleet = Fleet(ap, bus)
    plans: list[int] = []
    ap1 = bus.network.bus(ap.cfg, "ap", 1)
    ap1.subscribe(ap1.keys.plan(), lambda k, m: plans.append(m.allocation_version))
    t = _run(ap, fleet, time.monotonic(), 60.0, reporting={0, 1, 2})
    assert ap.lead.dispatch.plan_resend is not None and ap.lead.dispatch.plan_resend[1].done == "acked"
    before = len(plans)
    ap1.declare_alive()  # AP 1 (re)started: it may have missed the plan
    _run(ap, fleet, t, 1.0, reporting={0, 1, 2})
    assert len(plans) >= before + 1


def test_mission_complete_is_numbered_and_repeated_boundedly() -> None:
    ap, bus = lead_on_fake_bus(_cfg())
    t0 = time.monotonic()
    for k in range(600):  # 60 s with no stop coming
        ap.lead.dispatch.complete(t0 + k / 10)
        ap.send_pending()
    done = [m for _, m in bus.published if isinstance(m, wire.ControlMessage) and m.kind.name == "mission_complete"]
    assert len(done) == COMPLETE_BACKOFF.max_silent
    assert {(m.sender_role, m.sender_id, m.seq) for m in done} == {("ap", 0, done[0].seq)}  # repeats of one


def test_phase_repeats_keep_their_seq_and_a_change_gets_a_new_one() -> None:
    ap, bus = lead_on_fake_bus(_cfg())
    t0 = time.monotonic()
    ap.lead.dispatch.phase(t0, ("walking", 1, 6))
    ap.lead.dispatch.phase(t0 + 2.5, ("walking", 1, 6))
    ap.lead.dispatch.phase(t0 + 5.0, ("walking", 2, 6))
    ap.send_pending()
    seqs = [m.seq for _, m in bus.published if isinstance(m, wire.ControlMessage) and m.kind.name == "phase"]
    assert len(seqs) == 3 and seqs[0] == seqs[1] < seqs[2]


def test_a_robot_outside_the_plan_does_not_keep_it_going() -> None:
    """Robot 3 is alive but in no plan (it had not reported when the plan was made), robot 0 went silent: the
    plan stops after its bounded sends, and a word from robot 3 does not wake it (robot 0 is what it waits on)."""
    ap, bus = lead_on_fake_bus(_cfg(robots=4), reporting=[0, 1, 2])
    fleet = Fleet(ap, bus)
    t = _run(ap, fleet, time.monotonic(), 125.0, reporting={1, 2}, dt=0.5)  # join_timeout_s, then a plan over 0, 1, 2
    assert ap.lead.view.plan is not None and 3 not in ap.lead.view.dispatch_robots(ap.lead.view.plan)
    t = _run(ap, fleet, t, 300.0, reporting={1, 2}, dt=0.5)
    v = ap.lead.view.plan.allocation_version
    assert fleet.plans.count(v) == PLAN_BACKOFF.max_silent and ap.lead.dispatch.plan_resend[1].done == "silent"
    ap.lead.dispatch.heard_robot(3, -1)  # what a status of robot 3 tells the re-sends
    _run(ap, fleet, t, 1.0, reporting={1, 2})
    assert fleet.plans.count(v) == PLAN_BACKOFF.max_silent
    ap.lead.dispatch.heard_robot(0, -1)  # robot 0 talks: the plan goes out again
    _run(ap, fleet, t + 1.0, 1.0, reporting={1, 2})
    assert fleet.plans.count(v) == PLAN_BACKOFF.max_silent + 1


def test_idle_radio_benchmark_counts_what_the_radio_carries() -> None:
    """benchmarks/idle_radio.py on a short window: once acknowledged, nothing more crosses a robot's radio."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "idle_radio.py"
    spec = importlib.util.spec_from_file_location("idle_radio", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    acked = bench.run(robots=3, victims=6, seed=1, minutes=3.0, dt=0.5, silent=set())
    assert acked["steady_bytes_per_robot_minute"] == 0.0
    assert acked["radio_by_type"]["plan"]["messages"] == 3 and acked["radio_by_type"]["tasks"]["messages"] == 3
    silent = bench.run(robots=3, victims=6, seed=1, minutes=3.0, dt=0.5, silent={0})
    assert silent["per_robot"]["0"]["tasks"]["messages"] == TASKS_BACKOFF.max_silent
    assert bench.complete_copies(60.0, 0.5)["messages"] == COMPLETE_BACKOFF.max_silent
