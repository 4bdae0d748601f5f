"""Role logic without Zenoh: roles take their bus, common.testing.fakebus is an in-process one, and the role
registry (app.roles) is the one table the CLI, the launcher, --netns and the report read."""

from __future__ import annotations

import argparse

import numpy as np

from app import roles
from app.cli import build_parser
from common import wire
from common.config import load_config
from common.role import RoleProcess
from common.testing.fakebus import FakeNetwork
from common.transport import Inbound
from common.world import build_world, scan_pois
from edge.ap import APProcess


def small_cfg():  # noqa: ANN201
    return load_config(overrides=["robots=2", "aps=1", "victims=4", "world.size=16", "seed=2", "mission=t1",
                                  'allocation.algorithm="greedy"', 'robot.pathfinder="astar-replan"',
                                  "model.upload=false", "allocation.further_training=false"])


def test_ap_on_a_fake_bus_plans_and_sends_tasks() -> None:
    """An APProcess built on the fake bus: the PoIs, two robots alive and reporting -> a plan and task sequences."""
    cfg = small_cfg()
    net = FakeNetwork()
    ap_bus, robot_bus = net.bus(cfg, "ap", 0), net.bus(cfg, "robot", 0)
    robot_bus.subscribe(robot_bus.keys.tasks())
    robot_bus.subscribe(robot_bus.keys.plan())
    ap = APProcess(cfg, 0, ap_bus)
    ap.setup()
    ap_bus.declare_alive()
    world = build_world(cfg)
    poi = scan_pois(world)
    robot_bus.publish(robot_bus.keys.poi(), poi)
    for rid in range(cfg.robots):
        net.bus(cfg, "robot", rid).declare_alive()
        x, y = (int(v) for v in world.robot_starts[rid])
        status = wire.StatusMessage(robot_id=rid, seq=1, x=x, y=y, battery=100.0, state=wire.RobotState.idle,
                                    task_index=0, allocation_version=-1, steps=0, energy_used=0.0,
                                    rescued=np.zeros(0, dtype=np.uint16))
        robot_bus.publish(robot_bus.keys.status(rid), status)
    ap._drain(0.0)
    ap.tick()
    plans = [m for k, m in ap_bus.published if isinstance(m, wire.PlanMessage)]
    tasks = {m.robot_id: m for k, m in ap_bus.published if isinstance(m, wire.TasksMessage)}
    assert plans and plans[0].ap_id == 0
    assert set(tasks) == {0, 1} and all(t.allocation_version == plans[0].allocation_version for t in tasks.values())
    planned = sorted(int(t) for m in tasks.values() for t in m.targets if t < len(poi.victims))
    assert planned == list(range(len(poi.victims)))  # every victim goes to some robot
    heard = [robot_bus.inbox.get_nowait().message for _ in range(robot_bus.inbox.qsize())]
    assert {type(m) for m in heard} >= {wire.PlanMessage, wire.TasksMessage}  # over the (fake) network too


# --------------------------------------------------------------------------- a new role: its file + one row


class EchoProcess(RoleProcess):
    """A role that answers every robot status with nothing but a log line: the smallest role there is."""

    role = "echo"

    def setup(self) -> None:
        self.heard: list[int] = []
        self.bus.subscribe(self.keys.status())

    def handle(self, item: object) -> None:
        if isinstance(item, Inbound) and isinstance(item.message, wire.StatusMessage):
            self.heard.append(item.message.robot_id)


ECHO = roles.RoleSpec("echo", EchoProcess, "echo every robot status", lambda cfg: 2)


def test_a_new_role_is_its_class_plus_one_registry_row() -> None:
    table = (*roles.ROLES, ECHO)
    cfg = small_cfg()
    # the launcher starts it, in order, under its node names; netns and the report name it the same way
    assert roles.mission_roles(cfg, table)[-2:] == [("echo", 0), ("echo", 1)]
    assert roles.node_name("echo", 1, table) == "echo-1"
    # the CLI has a subcommand for it
    parser = build_parser(table)
    args = parser.parse_args(["echo", "--id", "1", "--robots", "2"])
    assert isinstance(args, argparse.Namespace) and args.id == 1
    # and it runs on any bus
    net = FakeNetwork()
    echo = EchoProcess(cfg, 1, net.bus(cfg, "echo", 1))
    echo.setup()
    robot = net.bus(cfg, "robot", 0)
    robot.publish(robot.keys.status(0), wire.StatusMessage(
        robot_id=0, seq=1, x=0, y=0, battery=100.0, state=wire.RobotState.idle, task_index=0, allocation_version=-1,
        steps=0, energy_used=0.0, rescued=np.zeros(0, dtype=np.uint16)))
    echo._drain(0.0)
    assert echo.heard == [0]
