"""`bjot up`: every role as separate OS processes on this machine, one whole mission, a live status,
then the run folder (config, logs, report.json, CSVs, plots).

The children talk only through Zenoh on 127.0.0.1: in the edge topology (the default) each AP hosts a
Zenoh router the others dial (app.topology), and with `--secure` each site's router is a `bjot router` process of
its own, its AP a client of it (no AP holds a router's credentials); in the star topology one `bjot router` serves
them all.
On completion (or timeout, or Ctrl-C) the launcher asks every role to stop, collects each one's counters,
and stops any child that does not exit by a deadline.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import zenoh

from app import netns
from app.collector import Collector, Phase
from app.forkserver import ForkedProcess, ForkServer, ForkServerError
from app.ps import LauncherRecord
from app.report import build_report, failover_section, print_report, write_run_outputs
from app.roles import mission_roles, node_name, role_spec
from app.topology import DEFAULT_TOPOLOGY, Topology, ap_client_dial, check_topology, edge_dial, servers
from app.view.timeline import Timeline, view_keys
from app.zenoh_security import SecureRun, prepare_secure_run
from common import wire
from common.config import MissionConfig, save_config
from common.errors import BjotError
from common.ports import free_port, free_port_run
from common.role import LAUNCHER_ENV, launcher_identity
from common.signing import load_signing
from common.transport import ZenohBus
from common.world import build_world
from common.zenoh_cli import ZenohOptions

log = logging.getLogger("bjot.up")

STOP_DEADLINE_S = 20.0


@dataclass
class Child:
    role: str
    id: int
    proc: subprocess.Popen | ForkedProcess
    log_path: Path


class StopSignal(KeyboardInterrupt):
    """SIGTERM or SIGHUP to `bjot up` / `bjot collect`: handled as Ctrl-C is (every role stopped, the whole
    report written); the command then exits with 128 + the signal's number (143, 129; Ctrl-C: 130)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.name = signal.Signals(signum).name


#: The signals that stop a mission the way Ctrl-C does (`kill`, `timeout`, systemd, docker, CI send SIGTERM; a
#: closed terminal SIGHUP).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class _StopSignals:
    """While active (a `with` block in the main thread), SIGTERM and SIGHUP raise `StopSignal` in the main
    thread, once; after that, or after `finishing()`, a further one is logged and ignored, so that the roles'
    reports are collected and the run folder written whatever else arrives. Ctrl-C keeps Python's own
    KeyboardInterrupt."""

    def __init__(self) -> None:
        self.armed = False
        self.received: StopSignal | None = None
        self._old: dict[int, Any] = {}
        self._held = 0

    def __enter__(self) -> _StopSignals:
        if threading.current_thread() is threading.main_thread():
            self.armed = True
            for sig in STOP_SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()
        self.armed = False

    def finishing(self) -> None:
        """From now on a stop signal no longer interrupts: the report is being written."""
        self.armed = False

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """A signal inside this block interrupts at its end (a role half-started by the fork server would
        otherwise be running without the launcher knowing its pid)."""
        self._held += 1
        try:
            yield
        finally:
            self._held -= 1
        if not self._held and self.received is not None and self.armed:
            self.armed = False
            raise self.received

    def _handle(self, signum: int, frame: object) -> None:
        if self.armed and self.received is None:
            self.received = StopSignal(signum)
            if not self._held:
                self.armed = False
                raise self.received
            return
        log.warning("%s received while stopping: finishing the report first", signal.Signals(signum).name)


def interrupt_reason(e: KeyboardInterrupt) -> str:
    """The report's stop_reason for an interruption: it names the signal."""
    return f"interrupted ({e.name})" if isinstance(e, StopSignal) else "interrupted (Ctrl-C, SIGINT)"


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


def _no_netns(name: str) -> str | None:
    return None


#: How `bjot up` starts its roles: forked from a warm fork server (app.forkserver), or each a fresh interpreter.
SPAWNERS = ("fork", "exec")
DEFAULT_SPAWNER = "fork"


@dataclass
class Spawn:
    """Where a mission's processes run and how they reach each other: what `bjot up` and `bjot up --netns`
    do differently (this host and 127.0.0.1, or one network namespace per node), per topology."""

    topology: Topology
    listen: Callable[[str, int], list[str]]
    """(role, id) of a server (`app.topology.servers`: the router, or an AP) -> its --listen endpoints"""
    connect: Callable[[str, int], list[str]]
    """(role, id) -> the endpoints it --connects to, first preferred (("launcher", 0): the launcher's own)"""
    child_config: Path
    """the mission config every role reads"""
    wait_listening: Callable[[str, int, subprocess.Popen], None]
    """returns once that server listens (raises if it exited)"""
    netns_of: Callable[[str], str | None] = _no_netns
    """the network namespace a node runs in, given its name (None: this process's own)"""
    router_args: tuple[str, ...] = ()
    """more flags of every server (`bjot router`, an edge AP in router mode); netns: --insecure, its veths
    being the namespaces' own network"""

    def wrap(self, name: str, argv: list[str]) -> list[str]:
        """The command line that runs `argv` as node `name` (inside its namespace, if it has one)."""
        return netns.exec_argv(self.netns_of(name), argv)


def local_spawn(topology: Topology, aps: int, config: Path, port: int = 0, proto: str = "tcp") -> Spawn:
    """Every process on this host, over `proto` (tcp; tls when secured). Star: the router on 127.0.0.1:`port`;
    edge: AP `a` listens on 127.0.0.1:`port`+a (`port` 0: free ports)."""
    if topology == "star":
        star_port = port or free_port()
        ep = f"{proto}/127.0.0.1:{star_port}"
        return Spawn("star", listen=lambda role, pid: [ep], connect=lambda role, pid: [ep], child_config=config,
                     wait_listening=lambda role, pid, proc: wait_for_port(star_port, 60.0, proc))
    base = port or free_port_run(aps)
    ports = [base + a for a in range(aps)]

    def ap_ep(a: int) -> str:
        return f"{proto}/127.0.0.1:{ports[a]}"

    return Spawn("edge", listen=lambda role, pid: [ap_ep(pid)],
                 connect=lambda role, pid: [ap_ep(a) for a in edge_dial(role, pid, aps)], child_config=config,
                 wait_listening=lambda role, pid, proc: wait_for_port(ports[pid], 60.0, proc))


class Launcher:
    """Starts, watches and stops the processes of one mission."""

    def __init__(self, cfg: MissionConfig, run_dir: Path, port: int = 0, live: bool = True,
                 spawn: Spawn | None = None, topology: str = DEFAULT_TOPOLOGY, secure: SecureRun | None = None,
                 session_config: str | None = None, spawner: str = DEFAULT_SPAWNER) -> None:
        """`secure`: every process with its own user and config (`bjot up --secure`; its topology is this one's);
        `session_config`: the Zenoh config of the launcher's own session (`bjot collect`, secured router);
        `spawner`: "fork" (every role forked from one warm fork server) or "exec" (each a fresh interpreter)."""
        if spawner not in SPAWNERS:
            raise BjotError(f"unknown spawner {spawner!r}: choose one of {', '.join(SPAWNERS)}")
        self.spawner = spawner
        self.fork_server: ForkServer | None = None
        self.cfg = cfg
        self.run_dir = run_dir
        self.port = port or free_port()  # star: the router's; edge: AP 0's (AP a: port + a)
        self.live = live
        self.children: list[Child] = []
        self.router: Child | None = None  # the star's router
        self.site_routers: list[Child] = []  # the secured edge's: site a's router at index a
        self.stop_reason = ""
        self.interrupted: KeyboardInterrupt | None = None  # Ctrl-C, or a StopSignal
        self.cell_sampler: netns.CounterSampler | None = None  # the emulated cells' load over time, if any
        self.signals: _StopSignals | None = None  # SIGTERM/SIGHUP handling, set by `run_mission`
        if secure is not None and secure.topology != check_topology(topology):
            raise BjotError(f"the secured run was prepared for the {secure.topology} topology, not {topology}")
        self.secure = secure
        self.session_config = session_config or (str(secure.user_config("launcher", None)) if secure else None)
        # A secured mission's keys (common/signing.py): the launcher signs its stop with the stop key, and refuses
        # a stop it did not send unless that one is validly signed too (another collector with the key).
        self.signing = load_signing(self.session_config, cfg.mission)
        self.started_unix = time.time()
        self.spawn = spawn or local_spawn(check_topology(topology), cfg.aps, run_dir / "config.json", self.port,
                                          proto="tls" if secure else "tcp")
        self.topology: Topology = self.spawn.topology
        # The secured edge: every site's router a process of its own (`bjot router` with that site's router
        # certificate), every AP a client of it with its AP certificate (docs/security.md, least privilege).
        self.split_sites = self.topology == "edge" and secure is not None
        self.endpoints = self.spawn.connect("launcher", 0)  # the launcher's own session
        self.bus: ZenohBus | None = None
        self.collector_meter: Any = None
        self.started = time.monotonic()
        self.faults: list[dict[str, Any]] = []
        self.router_restarting = False
        self.router_cpu_s: float | None = None
        self.site_router_cpu_s: dict[int, float | None] = {}
        self.timeline = Timeline(cfg, run_dir, build_world(cfg))  # RUN_DIR/timeline.jsonl; the view reads it
        self.phase = Phase()
        # What the launcher hears and collects (app/collector.py); the names below are its objects, never rebound.
        self.collector = Collector(cfg, self.children, self.timeline, self.phase, self.signing, self.started_unix)
        self.metrics = self.collector.metrics
        self.status = self.collector.status
        self.rescued = self.collector.rescued
        self.refusals = self.collector.refusals
        self.record: LauncherRecord | None = None  # RUN_DIR/launcher.json, for `bjot ps` and `bjot stop` (app.ps)
        self._next_record = 0.0

    # ----------------------------------------------------------------- processes

    def _start_fork_server(self) -> None:
        """With the fork spawner, the fork server every role is forked from; if it cannot start, every role
        starts as a fresh interpreter instead (slower, more memory, same mission)."""
        if self.spawner != "fork" or self.fork_server is not None:
            return
        server = ForkServer(role_env(), self.run_dir / "logs" / "forkserver.log",
                            title=f"bjot forkserver [{self.cfg.mission}]")
        try:
            server.start()
        except ForkServerError as e:
            log.warning("%s: starting every role as a fresh interpreter instead", e)
            self.spawner = "exec"
            return
        self.fork_server = server

    def _spawn(self, role: str, pid: int, args: list[str], suffix: str = "") -> Child:
        name = node_name(role, pid)
        log_path = self.run_dir / "logs" / f"{name}{suffix}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        proc: subprocess.Popen | ForkedProcess
        # a stop signal waits until the process is known (its Child kept), then interrupts
        with self.signals.held() if self.signals is not None else contextlib.nullcontext():
            if self.fork_server is not None:
                proc = self.fork_server.spawn(args, log_path, self.spawn.netns_of(name))
            else:
                with open(log_path, "wb") as out:
                    proc = subprocess.Popen(self.spawn.wrap(name, [*bjot_command(), *args]), stdout=out,
                                            stderr=subprocess.STDOUT, env=role_env(), start_new_session=True)
            child = Child(role, pid, proc, log_path)
            if role == "router" and self.split_sites:
                self.site_routers.append(child)
            elif role == "router":
                self.router = child
            else:
                self.children.append(child)
        return child

    def _start_router(self, suffix: str = "") -> None:
        listen = [a for ep in self.spawn.listen("router", 0) for a in ("--listen", ep)]
        secured = ["--config", str(self.secure.router_config)] if self.secure else []
        self._spawn("router", 0, ["router", *listen, *secured, *self.spawn.router_args], suffix=suffix)
        assert self.router is not None
        self.spawn.wait_listening("router", 0, self.router.proc)

    def _role_args(self, role: str, pid: int) -> list[str]:
        """The command line of one role: `bjot ROLE [--id I] --config C [--mode router --listen L] --connect E...`
        (an AP of the edge topology hosts its router: router mode, listening; in the secured edge it is a client
        of its site's router, then of the others in ring order)."""
        ident = ["--id", str(pid)] if role_spec(role).has_id else []
        args = [role, *ident, "--config", str(self.spawn.child_config)]
        connect = self.spawn.connect(role, pid)
        if role == "ap" and self.split_sites:
            connect = [ep for b in ap_client_dial(pid, self.cfg.aps) for ep in self.spawn.listen("ap", b)]
        elif (role, pid) in servers(self.topology, self.cfg.aps):
            args += ["--mode", "router", *(a for ep in self.spawn.listen(role, pid) for a in ("--listen", ep)),
                     *self.spawn.router_args]
        secured = ["--zenoh-config", str(self.secure.user_config(role, pid))] if self.secure else []
        return [*args, *(a for ep in connect for a in ("--connect", ep)), *secured]

    def start(self) -> None:
        """The servers first (the router, or every AP with its router), each waited for until it listens,
        so that every client finds one; then every other role."""
        self._start_fork_server()
        first = servers(self.topology, self.cfg.aps)
        if self.topology == "star":
            self._start_router()
        elif self.split_sites:  # every site's router first (each dials those below it), then every role
            assert self.secure is not None
            for a in range(self.cfg.aps):  # logs router-<a>.log
                self._spawn("router", a, site_router_args(self.spawn, self.secure, a), suffix=f"-{a}")
            for a, c in enumerate(self.site_routers):
                self.spawn.wait_listening("ap", a, c.proc)
            first = []
        else:
            for role, pid in first:
                self._spawn(role, pid, self._role_args(role, pid))
            for c in list(self.children):
                self.spawn.wait_listening(c.role, c.id, c.proc)
        for role, pid in mission_roles(self.cfg):
            if (role, pid) not in first:
                self._spawn(role, pid, self._role_args(role, pid))

    def stop_children(self, deadline_s: float = STOP_DEADLINE_S) -> None:
        """Wait for the roles to exit (they were asked to stop), then end the servers: the star's router, or
        the edge's APs, which keep their routers up after their own report until this SIGTERM (so that every
        client's final report can still pass through them); then anything left."""
        end = time.monotonic() + deadline_s
        hosts = [] if self.split_sites else servers(self.topology, self.cfg.aps)
        clients = [c for c in self.children if (c.role, c.id) not in hosts]
        routers = [c for c in self.children if (c.role, c.id) in hosts] + ([self.router] if self.router else []) + \
            self.site_routers
        for c in clients:
            while c.proc.poll() is None and time.monotonic() < end:
                time.sleep(0.05)
        if self.router is not None and self.router.proc.poll() is None:
            self.router_cpu_s = _cpu_seconds(self.router.proc.pid)  # the star's router reports no counters
        for c in self.site_routers:  # nor do the secured edge's site routers
            if c.proc.poll() is None:
                self.site_router_cpu_s[c.id] = _cpu_seconds(c.proc.pid)
        for c in [*clients, *routers]:
            if c.proc.poll() is None:
                if c in clients:
                    log.warning("%s %d did not exit in time: terminating", c.role, c.id)
                _signal_group(c.proc, signal.SIGTERM)
        for c in [*clients, *routers]:
            try:
                c.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                _signal_group(c.proc, signal.SIGKILL)
                c.proc.wait(timeout=5.0)

    # ----------------------------------------------------------------- watching

    def open(self) -> None:
        """Start the router and every role, and the launcher's own session."""
        self.started = self.collector.last_progress = time.monotonic()
        self.timeline.start(self.started)
        self.phase.set("starting the roles", 0, len(mission_roles(self.cfg)))
        self.record = LauncherRecord(self.run_dir, self.cfg.mission, "up")
        self.update_record()
        self.start()
        reader = netns.emulator_cell_reader(self.cfg)
        if reader is not None:
            self.cell_sampler = netns.CounterSampler(reader).start()
        self._connect(self.endpoints)
        self.phase.set("joining")  # until the lead AP says more

    def run(self) -> dict[str, Any]:
        """Run the mission to its end (complete, timeout, Ctrl-C, SIGTERM, SIGHUP) and return the report; an
        interruption is kept in `self.interrupted` (the caller re-raises it once the report is out)."""
        try:
            try:
                self.open()
                self._watch(self.bus, self.started)
            except KeyboardInterrupt as e:  # StopSignal too: SIGTERM, SIGHUP
                self.interrupted = e
                self.stop_reason = interrupt_reason(e)
                log.warning("%s: stopping every process", self.stop_reason)
            if self.signals is not None:
                self.signals.finishing()
            report = self.finish()
        finally:
            self.shutdown()
            self.close_record()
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
        if self.bus is not None:  # None: interrupted while starting, before the launcher's session opened
            self.phase.closing = True
            self.phase.set("collecting the reports")
            self.update_record()
            self.collector.collect(self.bus, self.stop_reason)
        own_routers = self.bus.router_history() if self.bus is not None else []
        self.phase.set("stopping the roles")
        self.shutdown()
        self.phase.set("writing the report")
        wall = time.monotonic() - self.started
        world = build_world(self.cfg)
        launched = [{"role": c.role, "id": c.id, "pid": c.proc.pid, "host": socket.gethostname(),
                     "exit_code": c.proc.returncode} for c in self.children] or \
            [{"role": r, "id": i, "pid": None, "host": "?", "exit_code": None}
             for r, i in sorted(self.expected_roles())]
        self.collector.drop_unusable_metrics(world, launched, wall, self.started)
        report = build_report(self.cfg, world, self.metrics, launched, wall, started_mono=self.started,
                              extra={"stop_reason": self.stop_reason, "topology": self.topology,
                                     "spawner": self.spawner,
                                     "router": ", ".join(self.endpoints), "router_cpu_s": self.router_cpu_s,
                                     # the secured edge: each site's router, a process of its own
                                     "site_routers": [{"id": c.id, "pid": c.proc.pid, "exit_code": c.proc.returncode,
                                                       "cpu_s": self.site_router_cpu_s.get(c.id)}
                                                      for c in self.site_routers],
                                     "started_mono": round(self.started, 4),
                                     "faults": self.faults,
                                     "failover": failover_section(self.metrics, self.faults, own_routers),
                                     "launcher_refused": self._refusals_at_the_end(),
                                     # the robots' rescue claims as the launcher's own checks weighed them
                                     "rescue_claims": self.collector.claims.summary(),
                                     "security": {"tls": all(e.startswith("tls/") for e in self.endpoints),
                                                  "per_process_users": self.secure is not None,
                                                  # a certificate per process (its CN the ACL's subject), no password
                                                  "mtls": self.secure is not None,
                                                  "access_control": self.secure is not None}})
        self.update_record()
        cells = netns.cells_section(self.cfg, report)  # the shared radio cells (links.wireless.cell_kbps)
        if cells is not None:
            if self.cell_sampler is not None:
                cells["samples"] = netns.write_cell_samples(self.run_dir, self.cell_sampler.stop(), "emulator")
                self.cell_sampler = None
            report["cells"] = cells
        write_run_outputs(self.run_dir, report, world, self.metrics)
        try:  # the view's files are extras: whatever a role sent, they never cost the run its report
            self.timeline.close(report, self.collector_meter.snapshot() if self.collector_meter else None)
        except Exception as e:  # noqa: BLE001 - logged, the report stands
            log.error("the timeline or mission.mcap could not be written: %s: %s", type(e).__name__, e)
        self.close_record()
        return report

    def update_record(self) -> None:
        """Rewrite RUN_DIR/launcher.json (and its copy `bjot ps` lists): the phase, the rescues, the roles."""
        if self.record is None:
            return
        self._next_record = time.monotonic() + 2.0
        roles = [{"role": c.role, "id": c.id, "pid": c.proc.pid} for c in self.children]
        if self.router is not None:
            roles.append({"role": "router", "id": 0, "pid": self.router.proc.pid})
        roles += [{"role": "router", "id": c.id, "pid": c.proc.pid} for c in self.site_routers]
        if self.fork_server is not None and self.fork_server.proc is not None:
            roles.append({"role": "forkserver", "id": 0, "pid": self.fork_server.proc.pid})
        self.record.update(phase=str(self.phase), rescued=len(self.rescued), victims=self.cfg.victims,
                           since_launch_s=round(time.monotonic() - self.started, 1), roles=roles)

    def close_record(self) -> None:
        if self.record is not None:
            self.record.remove()

    def shutdown(self) -> None:
        if self.bus is not None:
            try:
                self.bus.close()
            except zenoh.ZError as e:
                # The counters are in; a session whose router vanished (a killed container: its address answers
                # nothing) can time out closing. Losing the report over it would lose the whole run.
                log.warning("the launcher's Zenoh session did not close cleanly: %s", str(e).split(" at ")[0])
            self.bus = None
        self.stop_children()
        if self.fork_server is not None:
            self.fork_server.close()
            self.fork_server = None

    def _refusals_at_the_end(self) -> dict[str, Any]:
        """The launcher's refusals for the report, every mission_complete claim never taken counted in."""
        self.collector.settle_claims()
        return self.refusals.snapshot()

    def _connect(self, endpoints: list[str]) -> None:
        """The launcher's own session: metrics, every AP's control key, the APs' liveliness, status and events; it
        confirms final reports."""
        self.bus = ZenohBus(self.cfg, "launcher", 0, ZenohOptions(mode="client", connect=list(endpoints),
                                                                  config_file=self.session_config))
        self.collector_meter = self.bus.meter  # what the launcher itself sent: nothing emulated (docs/view.md)
        keys = self.bus.keys
        for expr in (keys.all_metrics(), keys.control("*"), keys.stop(), keys.status(), keys.event(),
                     *view_keys(keys)):
            self.bus.subscribe(expr)
        self.bus.watch_presence("ap")  # the APs' tokens: the end of the mission is taken from the lead alone
        self.bus.acknowledge(keys.collected(), self.collector.has_metrics)

    @property
    def complete(self) -> wire.ControlMessage | None:
        """The lead AP's mission_complete, once heard."""
        return self.collector.complete

    def expected_roles(self) -> set[tuple[str, int]]:
        """Every process a mission of this config has (for `bjot collect`, which started none of them)."""
        return set(mission_roles(self.cfg))

    def attach(self, endpoints: list[str]) -> None:
        """Follow a mission whose processes run elsewhere (started by hand, compose, Kubernetes): dial
        `endpoints` (a router, or one or more AP routers), the first that answers."""
        self.started = self.collector.last_progress = time.monotonic()
        self.timeline.start(self.started)
        self.record = LauncherRecord(self.run_dir, self.cfg.mission, "collect")
        self.update_record()
        self.endpoints = list(endpoints)
        self._connect(self.endpoints)
        self.phase.set("joining")  # until the lead AP says more

    # ----------------------------------------------------------------- fault injection

    def child(self, role: str, pid: int) -> Child:
        """A role's process, or ("router", a) the secured edge's site router a."""
        return next(c for c in [*self.children, *self.site_routers] if (c.role, c.id) == (role, pid))

    def kill(self, role: str, pid: int, sig: int = signal.SIGKILL) -> None:
        """Kill a role's process (kill -9 by default), as a crash would."""
        c = self.child(role, pid)
        _signal_group(c.proc, sig)
        killed = time.monotonic()
        c.proc.wait(timeout=10)
        self.faults.append({"t": round(killed - self.started, 2), "t_mono": round(killed, 4),
                            "fault": f"kill {role} {pid}"})

    def restart(self, role: str, pid: int) -> None:
        c = self.child(role, pid)
        at = self.children.index(c)
        self.children.remove(c)
        new = self._spawn(role, pid, self._role_args(role, pid), suffix="-restart")  # appended to self.children
        self.children.insert(at, self.children.pop())  # where the old one was: the report keeps its order
        assert self.children[at] is new
        self.faults.append({"t": round(time.monotonic() - self.started, 2), "fault": f"restart {role} {pid}"})

    def restart_router(self, down_s: float = 1.0) -> None:
        """Kill the router, wait, start a new one on the same port: every process must reconnect (star only;
        in the edge topology a router dies with its AP: `kill("ap", a)`; in the secured edge a site's router is a
        process of its own: `kill("router", a)`)."""
        if self.router is None:
            raise BjotError(f"no central router to restart in the {self.topology} topology")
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
        heard = self.collector
        try:
            while True:
                now = time.monotonic()
                self._drain(bus, 0.2)
                if now >= self._next_record:
                    self.update_record()
                if display:
                    display.update(now - started)
                elif now >= next_log:
                    next_log = now + 5.0
                    log.info("t=%.0f s since launch: %s; rescued %d/%d, robots reporting %d/%d", now - started,
                             self.phase, len(self.rescued), self.cfg.victims, len(self.status), self.cfg.robots)
                if heard.complete is not None:
                    self.stop_reason = f"mission complete: {heard.complete.reason}"
                    return
                if heard.foreign_stop is not None:  # the roles are stopping: say so now, not at the timeout
                    self.stop_reason = f"stopped by a stop this launcher did not send ({heard.foreign_stop.reason!r})"
                    log.warning("mission %s", self.stop_reason)
                    return
                if heard.planned and now - heard.last_progress > self.cfg.stall_s and \
                        len(self.rescued) < self.cfg.victims:
                    self.stop_reason = heard.stall_reason(now - heard.last_progress)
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

    def _drain(self, bus: ZenohBus, wait: float) -> None:
        """One step of the launcher's loop: take in what its session brought (app/collector.py)."""
        self.collector.drain(bus, wait)


def site_router_args(spawn: Spawn, secure: SecureRun, a: int) -> list[str]:
    """Site `a`'s router of the secured edge: `bjot router` on AP a's endpoint with its own config (its
    certificate, the ACL, the site routers below it to dial)."""
    listen = [x for ep in spawn.listen("ap", a) for x in ("--listen", ep)]
    return ["router", *listen, "--config", str(secure.user_config("router", a)), *spawn.router_args]


def role_env() -> dict[str, str]:
    """The environment of every role process (and of the fork server they are forked from); LAUNCHER_ENV ties
    each to this process (`common.role.tie_to_launcher`: they end when it dies, even by kill -9)."""
    return dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
                **{LAUNCHER_ENV: launcher_identity()})


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a running process (Linux /proc), None if it cannot be read."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return round((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), 3)
    except (OSError, IndexError, ValueError):
        return None


def _signal_group(proc: subprocess.Popen | ForkedProcess, sig: int) -> None:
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
                        f"{elapsed:.0f} s since launch / timeout {la.cfg.timeout_s:.0f} s\nphase: {la.phase}")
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
    # a bad map or an infeasible PoI placement fails here, before any process starts and before the run folder
    # exists: refused input leaves nothing behind
    build_world(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    # A reused folder: robots of this mission must not resume bodies of an earlier one.
    shutil.rmtree(run_dir / "state", ignore_errors=True)
    cfg = cfg.model_copy(update={"output_dir": str(run_dir), "clock_origin_unix": time.time() + 1.0})
    save_config(cfg, run_dir)
    return cfg, run_dir


def prepare_launcher(cfg: MissionConfig, run_dir: Path | None = None, port: int = 0,
                     live: bool = False, topology: str = DEFAULT_TOPOLOGY, secure: bool = False,
                     spawner: str = DEFAULT_SPAWNER) -> Launcher:
    """`prepare_run`, then a launcher for that config and folder (`secure`: `prepare_secure_run`'s per-run CA,
    users and ACL in RUN_DIR/secrets, for the star's router or every AP's router of the edge, removed when the
    mission is over)."""
    topo = check_topology(topology)
    run_dir = (run_dir or default_run_dir(cfg)).resolve()
    fresh = not run_dir.exists()
    try:
        cfg, run_dir = prepare_run(cfg, run_dir)
        # edge: AP a's router on port + a (local_spawn), so the certificates and configs name the ports it uses
        port = port or free_port_run(1 if topo == "star" else cfg.aps)
        sec = prepare_secure_run(run_dir / "secrets", cfg.mission, cfg.robots, cfg.aps, port, topo) if secure \
            else None
        return Launcher(cfg, run_dir, port=port, live=live and sys.stderr.isatty(), topology=topo, secure=sec,
                        spawner=spawner)
    except BjotError:
        if fresh:  # refused before anything ran (no openssl, ...): no half-made run folder stays behind
            shutil.rmtree(run_dir, ignore_errors=True)
        raise


def run_mission(cfg: MissionConfig, run_dir: Path | None = None, live: bool = True, netns: bool = False,
                port: int = 0, quiet: bool = False, topology: str = DEFAULT_TOPOLOGY, view: bool = False,
                view_port: int | None = None, secure: bool = False, spawner: str = DEFAULT_SPAWNER) -> dict[str, Any]:
    """Run one whole mission; returns the report (also written to RUN_DIR/report.json).

    `view`: serve the live page (app/view) on `view_port` (None: 8765, or any free port if that is taken).
    `secure`: TLS + mTLS + ACL with a per-run CA, on the star's router or every AP's (`prepare_launcher`)."""
    from app.view.server import serve_live, view_socket  # not at the top: every role process imports this module

    sock = view_socket("127.0.0.1", view_port) if view else None  # a port in use fails before anything starts
    if netns:
        # It runs the same `prepare_run`; port 0 (any free port) becomes its default there.
        return run_mission_netns(cfg, run_dir, live=live, port=port, quiet=quiet, topology=topology, view_sock=sock,
                                 spawner=spawner)
    with _StopSignals() as signals:
        launcher = prepare_launcher(cfg, run_dir, port=port, live=live, topology=topology, secure=secure,
                                    spawner=spawner)
        try:
            with serve_live(launcher.timeline.log, sock):
                launcher.signals = signals
                report = launcher.run()
        finally:
            if launcher.secure is not None:  # the run's passwords and router key: of no use once it is over
                shutil.rmtree(launcher.secure.dir, ignore_errors=True)
    if not quiet:
        print_report(report)
        print(f"run folder: {launcher.run_dir}")  # the folder used, also when none was given
    if launcher.interrupted is not None:
        raise launcher.interrupted
    return report


def run_mission_netns(cfg: MissionConfig, run_dir: Path | None = None, live: bool = False, port: int = 7447,
                      quiet: bool = False, topology: str = DEFAULT_TOPOLOGY,
                      view_sock: socket.socket | None = None, spawner: str = DEFAULT_SPAWNER,
                      drive: Callable[[Launcher], None] | None = None) -> dict[str, Any]:
    """`bjot up --netns`: one whole mission with every role (and the star's router) in its own namespace.

    Bandwidths of the wireless and cable profiles are enforced by tc tbf on the veths (the
    children's emulator keeps latency, jitter, loss and outages); report.json gets a ``netns``
    section with every veth's counters beside the application's own byte count per node.
    Edge: each robot's radio veth ends in its AP's namespace, the APs and the scanner are cabled together
    (`netns.EdgeNetnsTopology`); star: every node's veth ends in the router's namespace.
    `port`: the routers' port inside their namespaces (0 = the default 7447: every namespace has its own ports).
    `drive`: called with the launcher once every process runs (tests inject faults with it), after which the
    mission is followed to its end as usual.
    """
    topo = check_topology(topology)
    ok, why = netns.netns_available()
    if not ok:
        raise netns.NetnsError(f"--netns: {why}")
    port = port or 7447
    # The same preparation as without --netns, before any namespace exists: the world check, the run folder as
    # output_dir, the shared clock origin for outages, config.json (the mission as asked, bandwidths included).
    cfg, run_dir = prepare_run(cfg, run_dir)
    world = build_world(cfg)
    plan = netns.plan_netns(cfg, topo)
    # what the children read: the same mission with the kernel-enforced bandwidths zeroed in their emulator
    child_config = run_dir / "config.netns-children.json"
    child_config.write_text(plan.child_config.model_dump_json(indent=2))

    from app.view.server import serve_live  # not at the top: every role process imports this module

    with _StopSignals() as signals, netns.run_in_netns(plan.nodes, home=plan.home, cell_kbit=plan.cell_kbit) as net:
        spawn = _netns_spawn(net, topo, cfg.aps, port, child_config)
        cells_reader = netns.NetnsCellReader(net.cells) if isinstance(net, netns.EdgeNetnsTopology) and net.cells \
            else None
        sampler = netns.CounterSampler(cells_reader).start() if cells_reader is not None else None
        launcher = Launcher(plan.child_config, run_dir, port=port, live=live and sys.stderr.isatty(), spawn=spawn,
                            spawner=spawner)
        with serve_live(launcher.timeline.log, view_sock):
            if drive is None:
                launcher.signals = signals
                report = launcher.run()  # every child has exited when this returns
            else:
                try:
                    launcher.open()
                    drive(launcher)
                    report = launcher.finish(watch=True)
                finally:
                    launcher.shutdown()
        cell_samples = sampler.stop() if sampler is not None else {}
        if cells_reader is not None:
            cells_reader.close()
        counters = net.counters()
        cells = net.cell_counters() if isinstance(net, netns.EdgeNetnsTopology) else {}
        links = {name: asdict(link) for name, link in net.links.items()}
        endpoints = {node_name(role, pid): spawn.connect(role, pid) for role, pid in mission_roles(cfg)}

    tx, rx = netns.app_bytes_by_node(launcher.metrics)
    section = netns.link_report(counters, tx, rx)
    section["kernel_links"] = plan.kernel_links
    section["children_config"] = child_config.name
    section["topology"] = links
    section["wiring"] = topo
    section["endpoints"] = endpoints
    if cells:
        section["cells"] = cells
        section["cell_samples"] = netns.write_cell_samples(run_dir, cell_samples, "veth")
    report["netns"] = section
    write_run_outputs(run_dir, report, world, launcher.metrics)
    if not quiet:
        print_report(report)
        print(netns.format_netns_table(section))
        print(f"run folder: {run_dir}")
    if launcher.interrupted is not None:
        raise launcher.interrupted
    return report


def _netns_spawn(net: netns.NetnsTopology, topology: Topology, aps: int, port: int, child_config: Path) -> Spawn:
    """How the processes of a --netns mission reach each other: the launcher (host namespace) through Unix
    sockets, every role over its veth."""
    if topology == "star":
        router_socket = net.socket_dir / "router.sock"
        return Spawn("star", listen=lambda role, pid: net.router_listen(port),
                     connect=lambda role, pid: [net.launcher_endpoint if role == "launcher"
                                                else net.router_endpoint(port)],
                     child_config=child_config, netns_of=net.netns_of, router_args=("--insecure",),
                     wait_listening=lambda role, pid, proc: netns.wait_for_unix_socket(router_socket, 60.0, proc))
    assert isinstance(net, netns.EdgeNetnsTopology)

    def connect(role: str, pid: int) -> list[str]:
        order = [node_name("ap", a) for a in edge_dial(role, pid, aps)]
        if role == "launcher":
            return [f"unixsock-stream/{net.ap_socket(ap)}" for ap in order]
        return [net.ap_endpoint(node_name(role, pid), ap, port) for ap in order]

    return Spawn("edge", listen=lambda role, pid: net.ap_listen(node_name(role, pid), port), connect=connect,
                 child_config=child_config, netns_of=net.netns_of, router_args=("--insecure",),
                 wait_listening=lambda role, pid, proc: netns.wait_for_unix_socket(
                     net.ap_socket(node_name(role, pid)), 60.0, proc))


def collect_mission(cfg: MissionConfig, endpoints: list[str], run_dir: Path | None = None, live: bool = True,
                    quiet: bool = False, view: bool = False, view_port: int | None = None,
                    zenoh_config: str | None = None) -> dict[str, Any]:
    """`bjot collect`: follow a mission started elsewhere until it completes (or times out), stop every
    role, gather their counters and write the run folder, as `bjot up` does for its own children."""
    from app.view.server import serve_live, view_socket  # not at the top: every role process imports this module

    sock = view_socket("127.0.0.1", view_port) if view else None
    run_dir = (run_dir or default_run_dir(cfg)).resolve()
    build_world(cfg)  # refused input (a bad map) leaves no run folder behind
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir)
    launcher = Launcher(cfg, run_dir, live=live and sys.stderr.isatty(), session_config=zenoh_config)
    with _StopSignals() as signals, serve_live(launcher.timeline.log, sock):
        try:
            try:
                launcher.attach(endpoints)
                launcher._watch(launcher.bus, launcher.started)
            except KeyboardInterrupt as e:  # StopSignal too: SIGTERM, SIGHUP
                launcher.interrupted = e
                launcher.stop_reason = interrupt_reason(e)
                log.warning("%s: stopping every role", launcher.stop_reason)
            signals.finishing()
            report = launcher.finish()
        finally:
            launcher.shutdown()
            launcher.close_record()
    if not quiet:
        print_report(report)
        print(f"run folder: {run_dir}")
    if launcher.interrupted is not None:
        raise launcher.interrupted
    return report
