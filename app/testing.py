"""A whole mission in one process on the fake bus and a fake clock, with faults (tests/test_faults_fake.py).

It runs every role (APs, robots, the scanner's queryable), so it lives above them all, in app/.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from common import wire
from common.config import MissionConfig
from common.testing.fakebus import FakeBus, FakeNetwork
from common.transport import Presence
from edge.ap import APProcess


class FakeMission:
    """A whole mission in one process on the fake bus and a fake clock: APs, robots (the real `RobotProcess`, its
    executor and pathfinder) and the scanner's queryable, stepped in turn, `dt` of fake time a round (a robot makes
    one move a round). Deterministic: nothing waits on real time. Faults: `kill` (the process's bus closes: its
    liveliness token goes), `restart` (a robot's software afresh over its saved body), `outage` (puts between
    robots and APs lost while the clock moves on), `router_down` (every token gone and every put lost, then back).

    `cfg.output_dir` must be set for a robot's body to outlive its process (`restart`)."""

    def __init__(self, cfg: MissionConfig, dt: float = 0.1, start: float = 1000.0) -> None:
        from common.testing.clock import FakeClock
        from robot.process import RobotProcess
        from scanner.process import ScannerProcess

        self._robot_cls = RobotProcess
        self.cfg, self.dt = cfg, dt
        self.clock = FakeClock(start)
        self.net = FakeNetwork()
        self.net.drop = self._dropped
        self.cut: set[frozenset[str]] = set()  # role pairs whose puts are lost now ({"robot", "ap"}: the radio)
        self.lost = 0  # puts lost to `cut` so far
        self.robot_every = 1  # robots tick every this many rounds (slow robots: a move every robot_every * dt)
        self.rounds = 0
        self.launcher = self.net.bus(cfg, "launcher", 0)
        self.completes: list[wire.ControlMessage] = []
        self.launcher.subscribe(self.launcher.keys.control("*"), lambda k, m: self._control(m))
        self.launcher.declare_alive()
        scanner = ScannerProcess(cfg, 0, self.net.bus(cfg, "scanner", 0), clock=self.clock)
        scanner.setup()
        scanner.bus.declare_alive()
        scanner.bus.publish(scanner.keys.poi(), scanner.poi, receiver="ap")
        self.aps: dict[int, APProcess] = {}
        self.robots: dict[int, Any] = {}
        for a in range(cfg.aps):
            self.aps[a] = self._start(APProcess(cfg, a, self.net.bus(cfg, "ap", a), clock=self.clock))
        for r in range(cfg.robots):
            self.restart(r)

    def _start(self, proc: Any) -> Any:
        proc.setup()
        proc.bus.declare_alive()
        return proc

    def _control(self, msg: wire.ControlMessage) -> None:
        if msg.kind.name == "mission_complete":
            self.completes.append(msg)

    def _dropped(self, sender: FakeBus, receiver: FakeBus, key: str) -> bool:
        lost = frozenset((sender.role, receiver.role)) in self.cut or frozenset(("*",)) in self.cut
        self.lost += lost
        return lost

    @property
    def now(self) -> float:
        return self.clock.now

    def step(self) -> None:
        """One round: every AP, then every robot, ticks and takes in its inbox; then the clock moves on."""
        robots_move = self.rounds % self.robot_every == 0
        for proc in [*self.aps.values(), *self.robots.values()]:
            if proc.role != "robot" or robots_move:
                proc.tick()
            proc._drain(0.0)
        self.rounds += 1
        self.clock.advance(self.dt)

    def run(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Step for up to `seconds` of fake time; True as soon as `until()` holds (False if it never did)."""
        end = self.clock.now + seconds
        while self.clock.now < end:
            if until is not None and until():
                return True
            self.step()
        return until is not None and until()

    def run_to_end(self, seconds: float) -> bool:
        """Until some AP has declared the mission complete (True), or `seconds` of fake time."""
        return self.run(seconds, lambda: bool(self.completes))

    def kill(self, role: str, pid: int) -> None:
        """kill -9: the process stops and its bus closes (its liveliness token vanishes)."""
        procs = self.aps if role == "ap" else self.robots
        procs.pop(pid).bus.close()

    def restart(self, rid: int) -> Any:
        """Robot `rid`'s software started afresh (its body from its state file, if any)."""
        robot = self._robot_cls(self.cfg, rid, self.net.bus(self.cfg, "robot", rid), clock=self.clock)
        self.robots[rid] = self._start(robot)
        return robot

    def outage(self, seconds: float, roles: tuple[str, str] = ("robot", "ap")) -> None:
        """Every put between the two roles lost for `seconds` of fake time, the mission stepping on meanwhile."""
        self.cut.add(frozenset(roles))
        self.run(seconds)
        self.cut.discard(frozenset(roles))

    def router_down(self, seconds: float) -> None:
        """The one router restarts: every liveliness token vanishes and every put is lost for `seconds`; then every
        process's session re-declares its token."""
        live = [p.bus for p in [*self.aps.values(), *self.robots.values()]]
        for bus in live:
            self.net.tokens.discard((bus.role, bus.pid))
            bus._tell_watchers(Presence(bus.role, bus.pid, False))
        self.cut.add(frozenset(("*",)))
        self.run(seconds)
        self.cut.discard(frozenset(("*",)))
        for bus in live:
            bus.declare_alive()

    def lead(self) -> APProcess:
        """The AP that leads now (the lowest id alive)."""
        return self.aps[min(self.aps)]

    def rescued(self) -> list[int]:
        """Every rescue the robots' bodies made, one entry per rescue (a victim twice: rescued twice)."""
        return sorted(int(v) for r in self.robots.values() if r.executor is not None for v in r.executor.rescued)
