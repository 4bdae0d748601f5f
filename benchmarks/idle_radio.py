"""Bytes per robot-minute of idle radio: what a lead AP puts on the robots' radios while a plan is in force and
nothing changes (no model upload, no re-plan), counted per message type on each robot's side.

The AP runs on the in-process fake bus (`edge.testing.lead_on_fake_bus`: the wire codec in the loop, nothing
lost) and on a fake clock: the AP module's `time.monotonic` reads a counter this script advances by `--dt`
each round, so ten minutes take a second or two and no result depends on the machine's speed. Each fake robot
subscribes to what a robot subscribes to on the radio (its tasks key and the plan key: `common/keys.py`) and
counts what it receives in a `common.meter.ByteMeter`; it reports a status every `robot.status_period_s` that
shows the allocation version of the last tasks it received (the acknowledgement, as a real robot's does). The
AP's control messages (phase, mission_complete) go to the launcher on the control link, not over a robot's
radio: they are counted apart.

Scenarios: `acked` (every robot reports), `silent` (robot 0 alive but never reports after its first status:
how many tasks it is sent), `lossy` (every robot's radio loses `--loss` of what it receives and of the statuses
it sends, Bernoulli, seeded: what the re-sends cost there, and how long until each robot holds its tasks), and
`complete` (the lead's mission_complete over a minute: how many copies).

    PYTHONPATH=. .venv/bin/python benchmarks/idle_radio.py                    # 6 robots, 48 victims, 10 minutes
    PYTHONPATH=. .venv/bin/python benchmarks/idle_radio.py --minutes 2 --robots 4

Prints one JSON object. Run it on an older checkout (PYTHONPATH there) for the "before" numbers: it only needs
`edge.testing.lead_on_fake_bus` and the AP's `tick()`.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from common import wire  # noqa: E402
from common.config import MissionConfig, load_config  # noqa: E402
from common.meter import ByteMeter  # noqa: E402
from common.world import build_world  # noqa: E402
from edge.testing import lead_on_fake_bus  # noqa: E402


class FakeClock:
    """The AP module's clock: `monotonic()` is whatever this script says it is."""

    def __init__(self, start: float) -> None:
        self.now = start

    def monotonic(self) -> float:
        return self.now

    def time(self) -> float:  # anything else of the time module the AP might read
        return self.now

    def sleep(self, seconds: float) -> None:
        raise RuntimeError("the AP slept on the fake clock")


def mission(robots: int, victims: int, seed: int) -> MissionConfig:
    # A quick allocator and A* robots: no torch, no background training; the watchdog past the window, so that
    # robots that stand still (fake ones do) keep the plan in force: nothing but the re-sends is measured.
    return load_config(overrides=[f"robots={robots}", "aps=1", f"victims={victims}", f"seed={seed}",
                                  "mission=idle-radio", 'allocation.algorithm="nn2opt"',
                                  'allocation.mode="pretrain-first"',
                                  'robot.pathfinder="astar-replan"', "model.upload=false",
                                  "allocation.further_training=false", "watchdog_s=100000"])


class FakeRobot:
    """What one robot's radio receives from the AP, and the status it reports back."""

    def __init__(self, cfg: MissionConfig, rid: int, ap_bus: Any, clock: FakeClock, loss: float = 0.0) -> None:
        self.rid = rid
        self.clock, self.loss = clock, loss
        self.rng = random.Random(1000 + rid)
        self.lost = 0
        self.tasks_at: float | None = None  # when it first held tasks
        self.meter = ByteMeter(f"robot-{rid}")
        self.bus = ap_bus.network.bus(cfg, "robot", rid)
        self.version = -1  # the tasks it holds
        self.waiting = -1  # tasks received whose plan may not have come yet
        self.plans: set[int] = set()
        self.seq = 1  # lead_on_fake_bus sent seq 1
        self.xy = tuple(int(v) for v in build_world(cfg).robot_starts[rid])
        for key in (self.bus.keys.tasks(rid), self.bus.keys.plan()):
            self.bus.subscribe(key, self._heard)

    def _heard(self, key: str, msg: Any) -> None:
        self.meter.count_received(msg.TYPE_NAME, len(wire.encode(msg)))  # on the air: it cost the radio
        if self.loss and self.rng.random() < self.loss:
            self.lost += 1
            return
        if isinstance(msg, wire.PlanMessage):
            self.plans.add(msg.allocation_version)
        elif isinstance(msg, wire.TasksMessage) and msg.robot_id == self.rid:
            self.waiting = max(self.waiting, msg.allocation_version)
        if self.waiting > self.version and self.waiting in self.plans:  # as a robot: tasks only with their plan
            self.version = self.waiting
            if self.tasks_at is None:
                self.tasks_at = self.clock.now

    def report(self) -> None:
        self.seq += 1
        if self.loss and self.rng.random() < self.loss:
            return  # lost on the way up
        self.bus.publish(self.bus.keys.status(self.rid), wire.StatusMessage(
            robot_id=self.rid, seq=self.seq, x=self.xy[0], y=self.xy[1], battery=100.0,
            state=wire.RobotState.moving if self.version >= 0 else wire.RobotState.idle, task_index=0,
            allocation_version=self.version, steps=0, energy_used=0.0, rescued=np.zeros(0, dtype=np.uint16)))

    def received(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for by_type in self.meter.snapshot()["recv"].values():
            for t, c in by_type.items():
                got = out.setdefault(t, {"messages": 0, "bytes": 0})
                got["messages"] += c["received"]["messages"]
                got["bytes"] += c["received"]["bytes"]
        return out


def _total(received: dict[str, dict[str, int]]) -> int:
    return sum(c["bytes"] for c in received.values())


def _control_counts(ap_bus: Any, since: int) -> dict[str, Any]:
    msgs = [m for k, m in ap_bus.published[since:] if isinstance(m, wire.ControlMessage)]
    out: dict[str, Any] = {}
    for m in msgs:
        e = out.setdefault(m.kind.name, {"messages": 0, "bytes": 0, "distinct": set()})
        e["messages"] += 1
        e["bytes"] += len(wire.encode(m))
        e["distinct"].add(getattr(m, "seq", None) or (m.victims_rescued, m.victims_total, m.reason))
    for e in out.values():
        e["distinct"] = len(e["distinct"])  # new messages (by seq where the layout has one)
    return out


def run(robots: int, victims: int, seed: int, minutes: float, dt: float, silent: set[int],
        loss: float = 0.0) -> dict[str, Any]:
    clock = FakeClock(float(int(time.monotonic())))
    cfg = mission(robots, victims, seed)
    ap, bus = lead_on_fake_bus(cfg, clock=clock.monotonic)
    fleet = [FakeRobot(cfg, r, bus, clock, loss) for r in range(robots)]
    start, steps = clock.now, round(minutes * 60.0 / dt)
    t_end = start + steps * dt
    next_status = clock.now
    first_plan_at: float | None = None
    after_first_minute: int | None = None  # bytes every robot had received one minute after the first plan
    start_published = len(bus.published)
    for k in range(steps):
        clock.now = start + k * dt  # not a running sum: no drift over thousands of rounds
        ap._drain(0.0)
        ap.tick()
        if first_plan_at is None and ap.lead.view.plan is not None:
            first_plan_at = clock.now
        if after_first_minute is None and first_plan_at is not None and clock.now >= first_plan_at + 60.0:
            after_first_minute = sum(_total(robot.received()) for robot in fleet if robot.rid not in silent)
        if clock.now >= next_status:
            next_status = clock.now + cfg.robot.status_period_s
            for robot in fleet:
                if robot.rid not in silent:
                    robot.report()
    clock.now = t_end
    window_min = (t_end - (first_plan_at or t_end)) / 60.0
    per_robot = [robot.received() for robot in fleet]
    by_type: dict[str, dict[str, int]] = {}
    for got in per_robot:
        for t, c in got.items():
            e = by_type.setdefault(t, {"messages": 0, "bytes": 0})
            e["messages"] += c["messages"]
            e["bytes"] += c["bytes"]
    listening = [r for r in range(robots) if r not in silent]
    total = sum(_total(per_robot[r]) for r in listening)
    steady_min = window_min - 1.0
    return {
        "robots": robots, "victims": victims, "seed": seed, "minutes": minutes, "dt_s": dt,
        "silent_robots": sorted(silent), "loss": loss, "plan_versions": len(ap.lead.planner.plans),
        "lost_on_receive": sum(r.lost for r in fleet),
        # seconds from the first plan until each robot held its tasks (None: never)
        "tasks_after_s": {str(r.rid): None if r.tasks_at is None or first_plan_at is None
                          else round(r.tasks_at - first_plan_at, 2) for r in fleet},
        "radio_by_type": by_type,
        "per_robot": {str(r): per_robot[r] for r in range(robots)},
        # over the whole window from the first plan, and from one minute after it (the steady state)
        "bytes_per_robot_minute": round(total / len(listening) / window_min, 1) if window_min > 0 else None,
        "steady_bytes_per_robot_minute": round((total - (after_first_minute or 0)) / len(listening) / steady_min, 1)
        if steady_min > 0 and after_first_minute is not None else None,
        "control_to_launcher": _control_counts(bus, start_published),
    }


def complete_copies(seconds: float, dt: float) -> dict[str, Any]:
    """The lead's mission_complete over `seconds` with no stop coming: how many copies, how many new messages."""
    clock = FakeClock(time.monotonic())
    ap, bus = lead_on_fake_bus(mission(2, 2, 1), clock=clock.monotonic)
    since = len(bus.published)
    t_end = clock.now + seconds
    while clock.now < t_end:
        ap.lead.dispatch.complete(clock.now)
        ap.send_pending()
        clock.now += dt
    return {"seconds": seconds, **_control_counts(bus, since).get("mission_complete", {})}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=6)
    p.add_argument("--victims", type=int, default=48)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--dt", type=float, default=0.1, help="fake seconds per round")
    p.add_argument("--loss", type=float, default=0.2, help="the lossy scenario's loss, each way")
    args = p.parse_args(argv)
    if args.robots < 2 or args.minutes <= 0 or args.dt <= 0 or not 0 <= args.loss < 1:
        p.error("--robots >= 2, --minutes > 0, --dt > 0, 0 <= --loss < 1")
    cfg = mission(args.robots, args.victims, args.seed)
    status = len(wire.encode(wire.StatusMessage(robot_id=0, seq=1000, x=10, y=10, battery=100.0,
                                                state=wire.RobotState.moving, task_index=0, allocation_version=1,
                                                steps=100, energy_used=1.0, rescued=np.zeros(0, dtype=np.uint16))))
    out = {
        # what each robot sends up regardless (its status is the acknowledgement and its liveness), for scale
        "robot_status_reference": {
            "status_bytes": status,
            "busy_bytes_per_robot_minute": round(status * 60.0 / cfg.robot.status_period_s, 1),
            "idle_bytes_per_robot_minute": round(status * 60.0 / cfg.robot.idle_status_period_s, 1)},
        "acked": run(args.robots, args.victims, args.seed, args.minutes, args.dt, set()),
        "silent": run(args.robots, args.victims, args.seed, args.minutes, args.dt, {0}),
        "lossy": run(args.robots, args.victims, args.seed, args.minutes, args.dt, set(), args.loss),
        "complete": complete_copies(60.0, args.dt),
    }
    print(json.dumps(out, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
