"""APs on the in-process fake bus, for unit tests and benchmarks (no Zenoh, no timing).

`lead_on_fake_bus(cfg)`: a lead AP, the PoIs of the config's world published, every robot alive and reporting from
its start with a full battery; nothing planned yet (call `ap.tick()`). A whole mission on the fake bus, robots
included, is `app.testing.FakeMission` (edge imports no robot).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common import wire
from common.config import MissionConfig
from common.testing.fakebus import FakeBus, FakeNetwork
from common.world import build_world, scan_pois
from edge.ap import APProcess


def lead_on_fake_bus(cfg: MissionConfig, robot_state: wire.RobotState = wire.RobotState.idle,
                     reporting: list[int] | None = None,
                     clock: Callable[[], float] | None = None) -> tuple[APProcess, FakeBus]:
    """`reporting`: the robots that have reported (default: every one); the others are alive, silent so far
    (`robot_reports` makes one report later). `clock`: the AP's (default the real one)."""
    net = FakeNetwork()
    ap_bus, robot_bus = net.bus(cfg, "ap", 0), net.bus(cfg, "robot", 0)
    ap = APProcess(cfg, 0, ap_bus, clock=clock)
    ap.setup()
    ap_bus.declare_alive()
    world = build_world(cfg)
    robot_bus.publish(robot_bus.keys.poi(), scan_pois(world))
    for rid in range(cfg.robots):
        net.bus(cfg, "robot", rid).declare_alive()
        if reporting is None or rid in reporting:
            robot_reports(ap_bus, rid, robot_state)
    ap._drain(0.0)
    return ap, ap_bus


def robot_reports(ap_bus: FakeBus, rid: int, robot_state: wire.RobotState = wire.RobotState.idle) -> None:
    """Robot `rid`'s first status, from its start with a full battery (the AP takes it in at its next drain)."""
    world = build_world(ap_bus.cfg)
    x, y = (int(v) for v in world.robot_starts[rid])
    robot_bus = ap_bus.network.bus(ap_bus.cfg, "robot", rid)
    robot_bus.publish(robot_bus.keys.status(rid), wire.StatusMessage(
        robot_id=rid, seq=1, x=x, y=y, battery=100.0, state=robot_state, task_index=0,
        allocation_version=-1, steps=0, energy_used=0.0, rescued=np.zeros(0, dtype=np.uint16)))
