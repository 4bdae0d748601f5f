"""`bjot up`: a router and every role as separate OS processes on this machine, one whole mission,
a live status, then the run folder (config, logs, report.json, CSVs, plots).

The children talk only through Zenoh on 127.0.0.1. On completion (or timeout, or Ctrl-C) the
launcher asks every role to stop, collects each one's counters, and stops any child that does not
exit by a deadline.
"""

from __future__ import annotations

import logging
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from app import netns
from app.report import build_report, print_report, write_run_outputs
from app.roles import mission_roles, node_name, role_spec
from common import wire
from common.config import MissionConfig, save_config
from common.errors import BjotError
from common.transport import Inbound, ZenohBus
from common.world import build_world
from common.zenoh_cli import ZenohOptions

log = logging.getLogger("bjot.up")

STOP_DEADLINE_S = 20.0
METRICS_DEADLINE_S = 20.0


@dataclass
class Child:
    role: str
    id: int
    proc: subprocess.Popen
    log_path: Path


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, timeout: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise BjotError(f"the router exited with code {proc.returncode} before listening on port {port}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise BjotError(f"the router did not listen on 127.0.0.1:{port} within {timeout:.0f} s")


def default_run_dir(cfg: MissionConfig) -> Path:
    return Path("runs") / f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{cfg.mission}"


def bjot_command() -> list[str]:
    return [sys.executable, "-m", "app.cli"]


def _unwrapped(name: str, argv: list[str]) -> list[str]:
    return argv


@dataclass
class Spawn:
    """Where a mission's processes run and how they reach the router: the one thing `bjot up` and
    `bjot up --netns` do differently (this host and 127.0.0.1, or one network namespace per node)."""

    router_listen: list[str]
    """the router's --listen endpoints"""
    child_endpoint: str
    """what every role --connects to"""
    child_config: Path
    """the mission config every role reads"""
    wait_for_router: Callable[[subprocess.Popen], None]
    """returns once the router listens (raises if it exited)"""
    wrap: Callable[[str, list[str]], list[str]] = _unwrapped
    """the command line of a node, given its name (netns: run it inside the node's namespace)"""


def local_spawn(endpoint: str, port: int, config: Path) -> Spawn:
    """Every process on this host, the router on 127.0.0.1:`port`."""
    return Spawn(router_listen=[endpoint], child_endpoint=endpoint, child_config=config,
                 wait_for_router=lambda proc: wait_for_port(port, 15.0, proc))


class Launcher:
    """Starts, watches and stops the processes of one mission."""

    def __init__(self, cfg: MissionConfig, run_dir: Path, port: int = 0, live: bool = True,
                 spawn: Spawn | None = None) -> None:
        self.cfg = cfg
        self.run_dir = run_dir
        self.port = port or free_port()
        self.live = live
        self.children: list[Child] = []
        self.router: Child | None = None
        self.metrics: dict[tuple[str, int], dict[str, Any]] = {}
        self.status: dict[int, wire.StatusMessage] = {}
        self.rescued: set[int] = set()
        self.complete: wire.ControlMessage | None = None
        self.stop_reason = ""
        self.endpoint = f"tcp/127.0.0.1:{self.port}"  # the launcher's own session
        self.spawn = spawn or local_spawn(self.endpoint, self.port, run_dir / "config.json")
        self.bus: ZenohBus | None = None
        self.started = time.monotonic()
        self.started_epoch = time.time()  # robots stamp moves and rescues in wall-clock time
        self.faults: list[dict[str, Any]] = []
        self.router_restarting = False
        self.last_progress = time.monotonic()  # the last new rescue (or the start): the stall watch

    # ----------------------------------------------------------------- processes

    def _spawn(self, role: str, pid: int, args: list[str], suffix: str = "") -> Child:
        name = node_name(role, pid)
        log_path = self.run_dir / "logs" / f"{name}{suffix}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        with open(log_path, "wb") as out:
            proc = subprocess.Popen(self.spawn.wrap(name, [*bjot_command(), *args]), stdout=out,
                                    stderr=subprocess.STDOUT, env=env, start_new_session=True)
        return Child(role, pid, proc, log_path)

    def _start_router(self, suffix: str = "") -> None:
        listen = [a for ep in self.spawn.router_listen for a in ("--listen", ep)]
        self.router = self._spawn("router", 0, ["router", *listen], suffix=suffix)
        self.spawn.wait_for_router(self.router.proc)

    def _role_args(self, role: str, pid: int) -> list[str]:
        """The command line of one role: `bjot ROLE [--id I] --config C --connect E`."""
        ident = ["--id", str(pid)] if role_spec(role).has_id else []
        return [role, *ident, "--config", str(self.spawn.child_config), "--connect", self.spawn.child_endpoint]

    def start(self) -> None:
        self._start_router()
        for role, pid in mission_roles(self.cfg):
            self.children.append(self._spawn(role, pid, self._role_args(role, pid)))

    def stop_children(self, deadline_s: float = STOP_DEADLINE_S) -> None:
        end = time.monotonic() + deadline_s
        for c in self.children:
            while c.proc.poll() is None and time.monotonic() < end:
                time.sleep(0.05)
        for c in [*self.children, *([self.router] if self.router else [])]:
            if c.proc.poll() is None:
                if c is not self.router:
                    log.warning("%s %d did not exit in time: terminating", c.role, c.id)
                _signal_group(c.proc, signal.SIGTERM)
        for c in [*self.children, *([self.router] if self.router else [])]:
            try:
                c.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                _signal_group(c.proc, signal.SIGKILL)
                c.proc.wait(timeout=5.0)

    # ----------------------------------------------------------------- watching

    def open(self) -> None:
        """Start the router and every role, and the launcher's own session."""
        self.started = self.last_progress = time.monotonic()
        self.start()
        self._connect(self.endpoint)

    def run(self) -> dict[str, Any]:
        """Run the mission to its end (complete, timeout, Ctrl-C) and return the report."""
        interrupted = False
        try:
            self.open()
            try:
                self._watch(self.bus, self.started)
            except KeyboardInterrupt:
                interrupted = True
                self.stop_reason = "interrupted (Ctrl-C)"
                log.warning("interrupted: stopping every process")
            report = self.finish()
        finally:
            self.shutdown()
        if interrupted:
            raise KeyboardInterrupt
        return report

    def wait_until(self, condition: Any, timeout: float) -> bool:
        """Follow the mission until `condition()` holds (tests drive faults between such waits)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self._drain(self.bus, 0.1)
            if condition():
                return True
        return False

    def finish(self, watch: bool = False) -> dict[str, Any]:
        """Collect every role's counters, stop the processes, write the run folder; returns the report."""
        if watch:
            self._watch(self.bus, self.started)
        self._collect(self.bus)
        self.shutdown()
        wall = time.monotonic() - self.started
        world = build_world(self.cfg)
        launched = [{"role": c.role, "id": c.id, "pid": c.proc.pid, "host": socket.gethostname(),
                     "exit_code": c.proc.returncode} for c in self.children] or \
            [{"role": r, "id": i, "pid": None, "host": "?", "exit_code": None}
             for r, i in sorted(self.expected_roles())]
        report = build_report(self.cfg, world, self.metrics, launched, wall, started_epoch=self.started_epoch,
                              extra={"stop_reason": self.stop_reason, "router": self.endpoint,
                                     "faults": self.faults})
        write_run_outputs(self.run_dir, report, world, self.metrics)
        return report

    def shutdown(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        self.stop_children()

    def _connect(self, endpoint: str) -> None:
        """The launcher's own session: metrics, control, status and events; it confirms final reports."""
        self.bus = ZenohBus(self.cfg, "launcher", 0, ZenohOptions(mode="client", connect=[endpoint]))
        keys = self.bus.keys
        for expr in (keys.all_metrics(), keys.control(), keys.status(), keys.event()):
            self.bus.subscribe(expr)
        self.bus.acknowledge(keys.collected(), self._has_metrics)

    def _has_metrics(self, key: str) -> bool:
        parts = key.split("/")
        try:
            return (parts[-2], int(parts[-1])) in self.metrics
        except (ValueError, IndexError):
            return False

    def expected_roles(self) -> set[tuple[str, int]]:
        """Every process a mission of this config has (for `bjot collect`, which started none of them)."""
        return set(mission_roles(self.cfg))

    def attach(self, endpoint: str) -> None:
        """Follow a mission whose processes run elsewhere (started by hand, compose, Kubernetes)."""
        self.started = self.last_progress = time.monotonic()
        self.endpoint = endpoint
        self._connect(endpoint)

    # ----------------------------------------------------------------- fault injection

    def child(self, role: str, pid: int) -> Child:
        return next(c for c in self.children if (c.role, c.id) == (role, pid))

    def kill(self, role: str, pid: int, sig: int = signal.SIGKILL) -> None:
        """Kill a role's process (kill -9 by default), as a crash would."""
        c = self.child(role, pid)
        _signal_group(c.proc, sig)
        c.proc.wait(timeout=10)
        self.faults.append({"t": round(time.monotonic() - self.started, 2), "fault": f"kill {role} {pid}"})

    def restart(self, role: str, pid: int) -> None:
        c = self.child(role, pid)
        new = self._spawn(role, pid, self._role_args(role, pid), suffix="-restart")
        self.children[self.children.index(c)] = new
        self.faults.append({"t": round(time.monotonic() - self.started, 2), "fault": f"restart {role} {pid}"})

    def restart_router(self, down_s: float = 1.0) -> None:
        """Kill the router, wait, start a new one on the same port: every process must reconnect."""
        assert self.router is not None
        self.router_restarting = True
        _signal_group(self.router.proc, signal.SIGKILL)
        self.router.proc.wait(timeout=10)
        time.sleep(down_s)
        self._start_router(suffix="-restart")
        self.router_restarting = False
        self.faults.append({"t": round(time.monotonic() - self.started, 2), "fault": "restart router"})

    def _watch(self, bus: ZenohBus, started: float) -> None:
        deadline = started + self.cfg.timeout_s
        display = _LiveStatus(self) if self.live else None
        next_log = 0.0
        try:
            while True:
                now = time.monotonic()
                self._drain(bus, 0.2)
                if display:
                    display.update(now - started)
                elif now >= next_log:
                    next_log = now + 5.0
                    log.info("t=%.0fs rescued %d/%d, robots reporting %d/%d", now - started, len(self.rescued),
                             self.cfg.victims, len(self.status), self.cfg.robots)
                if self.complete is not None:
                    self.stop_reason = f"mission complete: {self.complete.reason}"
                    return
                if now - self.last_progress > self.cfg.stall_s and len(self.rescued) < self.cfg.victims:
                    self.stop_reason = self._stall_reason(now - self.last_progress)
                    log.warning("mission %s", self.stop_reason)
                    return
                if now >= deadline:
                    self.stop_reason = f"timeout after {self.cfg.timeout_s:.0f} s"
                    log.warning("mission timed out after %.0f s", self.cfg.timeout_s)
                    return
                dead = [c for c in self.children if c.proc.poll() is not None and c.proc.returncode != 0]
                if dead and all(c.proc.poll() is not None for c in self.children if c.role == "robot"):
                    self.stop_reason = "every robot exited"
                    return
                if dead and all(c.proc.poll() is not None for c in self.children if c.role == "ap"):
                    self.stop_reason = "every AP exited"
                    return
                if self.router and self.router.proc.poll() is not None and not self.router_restarting:
                    self.stop_reason = f"the router exited with code {self.router.proc.returncode}"
                    return
        finally:
            if display:
                display.close()

    def _stall_reason(self, quiet_s: float) -> str:
        """'stalled: …' naming the victims left and every robot's last state."""
        left = [v for v in range(self.cfg.victims) if v not in self.rescued]
        robots = []
        for rid in range(self.cfg.robots):
            st = self.status.get(rid)
            robots.append(f"robot {rid} never reported" if st is None else
                          f"robot {rid} {st.state.name} at ({st.x},{st.y}) battery {st.battery:.0f} "
                          f"plan v{st.allocation_version} task {st.task_index}")
        return (f"stalled: no rescue for {quiet_s:.0f} s (stall_s {self.cfg.stall_s:.0f}); victims left "
                f"{left[:20]}{' ...' if len(left) > 20 else ''}; " + "; ".join(robots))

    def _drain(self, bus: ZenohBus, wait: float) -> None:
        try:
            item = bus.inbox.get(timeout=wait)
        except queue.Empty:
            return
        while True:
            if isinstance(item, Inbound):
                msg = item.message
                if isinstance(msg, wire.MetricsMessage):
                    self.metrics[(msg.role, int(msg.role_id))] = msg.counters
                elif isinstance(msg, wire.StatusMessage):
                    self.status[msg.robot_id] = msg
                    self._note_rescues(int(v) for v in msg.rescued)
                elif isinstance(msg, wire.EventMessage) and msg.kind.name == "rescued":
                    self._note_rescues([int(msg.target_id)])
                elif isinstance(msg, wire.ControlMessage) and msg.kind.name == "mission_complete":
                    self.complete = msg
            try:
                item = bus.inbox.get_nowait()
            except queue.Empty:
                return

    def _note_rescues(self, victims: Any) -> None:
        before = len(self.rescued)
        self.rescued.update(v for v in victims if 0 <= v < self.cfg.victims)
        if len(self.rescued) > before:
            self.last_progress = time.monotonic()

    def _collect(self, bus: ZenohBus) -> None:
        """Ask every role to stop and wait for every role's metrics (or the deadline)."""
        expected = {(c.role, c.id) for c in self.children} if self.children else self.expected_roles()
        stop = wire.ControlMessage(kind="stop", victims_rescued=len(self.rescued), victims_total=self.cfg.victims,
                                   reason=(self.stop_reason or "stop")[:200])
        end = time.monotonic() + METRICS_DEADLINE_S
        next_stop = 0.0
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_stop:  # repeat: a role may still be starting its session
                bus.publish_direct(bus.keys.control(), stop)
                next_stop = now + 1.0
            self._drain(bus, 0.1)
            running = {(c.role, c.id) for c in self.children if c.proc.poll() is None} if self.children else expected
            if expected <= set(self.metrics) or not running - set(self.metrics):
                break
        missing = expected - set(self.metrics)
        if missing:
            log.warning("no metrics from %s", ", ".join(f"{r} {i}" for r, i in sorted(missing)))


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class _LiveStatus:
    """A rich live table of the robots while the mission runs."""

    def __init__(self, launcher: Launcher) -> None:
        from rich.console import Console
        from rich.live import Live

        self.launcher = launcher
        self.live = Live(console=Console(stderr=True), refresh_per_second=4, transient=False)
        self.live.start()

    def update(self, elapsed: float) -> None:
        from rich.table import Table

        la = self.launcher
        t = Table(title=f"bjot mission {la.cfg.mission}: {len(la.rescued)}/{la.cfg.victims} victims rescued, "
                        f"{elapsed:.0f}s / {la.cfg.timeout_s:.0f}s")
        for col in ("robot", "state", "position", "battery", "alloc", "task", "rescued", "steps"):
            t.add_column(col, justify="right")
        for rid in range(la.cfg.robots):
            st = la.status.get(rid)
            if st is None:
                t.add_row(str(rid), "starting", "", "", "", "", "", "")
                continue
            t.add_row(str(rid), st.state.name, f"({st.x},{st.y})", f"{st.battery:.1f}", f"v{st.allocation_version}",
                      str(st.task_index), str(len(st.rescued)), str(st.steps))
        self.live.update(t)

    def close(self) -> None:
        self.live.stop()


def prepare_run(cfg: MissionConfig, run_dir: Path | None = None) -> tuple[MissionConfig, Path]:
    """What every `bjot up` does before a process starts (also with --netns): check the world, fix the run
    folder (also the config's output_dir, where roles keep state files) and the shared clock origin for
    outages in the config, save it as RUN_DIR/config.json. Returns the config the children get and the folder."""
    run_dir = (run_dir or default_run_dir(cfg)).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    build_world(cfg)  # a bad map or an infeasible PoI placement fails here, before any process starts
    # A reused folder: robots of this mission must not resume bodies of an earlier one.
    shutil.rmtree(run_dir / "state", ignore_errors=True)
    cfg = cfg.model_copy(update={"output_dir": str(run_dir), "clock_origin_unix": time.time() + 1.0})
    save_config(cfg, run_dir)
    return cfg, run_dir


def prepare_launcher(cfg: MissionConfig, run_dir: Path | None = None, port: int = 0,
                     live: bool = False) -> Launcher:
    """`prepare_run`, then a launcher for that config and folder."""
    cfg, run_dir = prepare_run(cfg, run_dir)
    return Launcher(cfg, run_dir, port=port, live=live and sys.stderr.isatty())


def run_mission(cfg: MissionConfig, run_dir: Path | None = None, live: bool = True, netns: bool = False,
                port: int = 0, quiet: bool = False) -> dict[str, Any]:
    """Run one whole mission; returns the report (also written to RUN_DIR/report.json)."""
    if netns:
        # It runs the same `prepare_run`; port 0 (any free port) becomes its default there.
        return run_mission_netns(cfg, run_dir, live=live, port=port, quiet=quiet)
    launcher = prepare_launcher(cfg, run_dir, port=port, live=live)
    report = launcher.run()
    if not quiet:
        print_report(report)
        print(f"run folder: {launcher.run_dir}")  # the folder used, also when none was given
    return report


def run_mission_netns(cfg: MissionConfig, run_dir: Path | None = None, live: bool = False, port: int = 7447,
                      quiet: bool = False) -> dict[str, Any]:
    """`bjot up --netns`: one whole mission with the router and every role in its own namespace.

    Bandwidths of the wireless and cable profiles are enforced by tc tbf on the veths (the
    children's emulator keeps latency, jitter, loss and outages); report.json gets a ``netns``
    section with every veth's counters beside the application's own byte count per node.
    `port`: the router's port inside its namespace (0 = the default 7447: every namespace has its own ports).
    """
    ok, why = netns.netns_available()
    if not ok:
        raise netns.NetnsError(f"--netns: {why}")
    port = port or 7447
    # The same preparation as without --netns, before any namespace exists: the world check, the run folder as
    # output_dir, the shared clock origin for outages, config.json (the mission as asked, bandwidths included).
    cfg, run_dir = prepare_run(cfg, run_dir)
    world = build_world(cfg)
    plan = netns.plan_netns(cfg)
    # what the children read: the same mission with the kernel-enforced bandwidths zeroed in their emulator
    child_config = run_dir / "config.netns-children.json"
    child_config.write_text(plan.child_config.model_dump_json(indent=2))

    with netns.run_in_netns(plan.nodes) as net:

        router_socket = net.socket_dir / "router.sock"
        spawn = Spawn(router_listen=net.router_listen(port), child_endpoint=net.router_endpoint(port),
                      child_config=child_config, wrap=net.wrap,
                      wait_for_router=lambda proc: netns.wait_for_unix_socket(router_socket, 15.0, proc))
        launcher = Launcher(plan.child_config, run_dir, port=port, live=live and sys.stderr.isatty(), spawn=spawn)
        launcher.endpoint = net.launcher_endpoint  # the launcher's own session, from the host namespace
        report = launcher.run()  # every child has exited when this returns
        counters = net.counters()
        links = {name: asdict(link) for name, link in net.links.items()}
        router_endpoint = net.router_endpoint(port)

    tx, rx = netns.app_bytes_by_node(launcher.metrics)
    section = netns.link_report(counters, tx, rx)
    section["kernel_links"] = plan.kernel_links
    section["children_config"] = child_config.name
    section["topology"] = links
    section["router_endpoint"] = router_endpoint
    report["netns"] = section
    write_run_outputs(run_dir, report, world, launcher.metrics)
    if not quiet:
        print_report(report)
        print(netns.format_netns_table(section))
        print(f"run folder: {run_dir}")
    return report




def collect_mission(cfg: MissionConfig, endpoint: str, run_dir: Path | None = None, live: bool = True,
                    quiet: bool = False) -> dict[str, Any]:
    """`bjot collect`: follow a mission started elsewhere until it completes (or times out), stop every
    role, gather their counters and write the run folder, as `bjot up` does for its own children."""
    run_dir = (run_dir or default_run_dir(cfg)).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir)
    launcher = Launcher(cfg, run_dir, live=live and sys.stderr.isatty())
    try:
        launcher.attach(endpoint)
        try:
            launcher._watch(launcher.bus, launcher.started)
        except KeyboardInterrupt:
            launcher.stop_reason = "interrupted (Ctrl-C)"
        report = launcher.finish()
    finally:
        launcher.shutdown()
    if not quiet:
        print_report(report)
        print(f"run folder: {run_dir}")
    return report
