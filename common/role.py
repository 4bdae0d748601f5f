"""The loop every role process runs: read the inbox, do periodic work, stop on a control message
or a signal, and report its counters to the launcher before it exits."""

from __future__ import annotations

import logging
import os
import queue
import resource
import signal
import socket
import threading
import time
from typing import Any

from common import wire
from common.config import MissionConfig
from common.transport import Bus, Inbound, Presence
from common.trust import Refusals

log = logging.getLogger("bjot.role")

#: A process asked to stop is gone this many seconds later, finished or not.
EXIT_DEADLINE_S = 30.0
#: A role still running this long after the mission's timeout, with no stop received, stops by itself.
ORPHAN_GRACE_S = 120.0
#: A process hosting a Zenoh router (an AP of the edge topology) keeps it up this long after its own final
#: report, or until SIGTERM (the launcher sends it once every other role has reported), so that the clients
#: still sending their final reports through it are not cut off.
ROUTER_LINGER_S = 15.0


def _memory_now() -> dict[str, float]:
    """This process's proportional and private memory now (Linux smaps_rollup), in MB: what it really costs the
    host, unlike RSS, which counts every shared library page (torch's) in full in every process."""
    out: dict[str, float] = {}
    try:
        for line in open("/proc/self/smaps_rollup").read().splitlines():
            key, _, rest = line.partition(":")
            if key in ("Pss", "Private_Clean", "Private_Dirty"):
                out[key] = int(rest.split()[0]) / 1024.0
    except (OSError, ValueError, IndexError):
        return {}
    return {"pss_mb": round(out.get("Pss", 0.0), 1),
            "private_mb": round(out.get("Private_Clean", 0.0) + out.get("Private_Dirty", 0.0), 1)}


class RoleProcess:
    """Base of the scanner, AP and robot processes."""

    role = "role"

    def __init__(self, cfg: MissionConfig, pid: int, bus: Bus) -> None:
        """`bus`: the process's transport (a `ZenohBus` for `role` and `pid`; a fake one in unit tests)."""
        self.check_id(cfg, pid)
        self.cfg = cfg
        self.pid = pid
        self.bus = bus
        self.keys = bus.keys
        self.stop_requested = threading.Event()
        self.started = time.monotonic()
        self.stop_reason = ""
        self.idle_wait_s = 0.05
        self.error = ""
        self.refusals = Refusals(f"{self.role} {pid}")
        self.released = threading.Event()  # a signal: no reason to linger any more
        self.stop_at = 0.0

    @classmethod
    def check_id(cls, cfg: MissionConfig, pid: int) -> None:
        """Raise ConfigError if a mission of `cfg` has no process `pid` of this role (before any session opens)."""

    # ----------------------------------------------------------------- hooks

    def setup(self) -> None:
        """Declare subscriptions, queryables and liveliness."""

    def handle(self, item: Inbound | Presence) -> None:
        """React to one inbound message or presence change."""

    def tick(self) -> bool:
        """Periodic work; return True while there is more to do at once (no idle wait)."""
        return False

    def counters(self) -> dict[str, Any]:
        """Role-specific counters for the final report."""
        return {}

    # ----------------------------------------------------------------- loop

    def run(self) -> int:
        signal.signal(signal.SIGTERM, lambda *_: self._on_signal("SIGTERM"))
        signal.signal(signal.SIGINT, lambda *_: self._on_signal("SIGINT"))
        code = 0
        try:
            self.bus.subscribe(self.keys.stop())
            self.setup()
            self.bus.declare_alive()
            give_up_at = self.started + self.cfg.timeout_s + ORPHAN_GRACE_S
            while not self.stop_requested.is_set():
                busy = self.tick()
                self._drain(0.0 if busy else self.idle_wait_s)
                if time.monotonic() > give_up_at:
                    # No stop came long after the mission's time ran out (its launcher died): never run on forever.
                    self.request_stop("mission time over and no stop received")
        except Exception as e:  # a bug must still leave a report and a clean session behind
            log.exception("%s %d failed", self.role, self.pid)
            self.error = f"{type(e).__name__}: {e}"
            code = 1
        try:
            self.finish()
        finally:
            self.bus.close()
        return code

    def _drain(self, wait: float) -> None:
        try:
            item = self.bus.inbox.get(timeout=wait) if wait > 0 else self.bus.inbox.get_nowait()
        except queue.Empty:
            return
        while True:
            if isinstance(item, Inbound) and isinstance(item.message, wire.ControlMessage):
                self._on_control(item)
            else:
                self.handle(item)
            try:
                item = self.bus.inbox.get_nowait()
            except queue.Empty:
                return

    def _on_control(self, item: Inbound) -> None:
        """A stop counts only on the stop key (the launcher's alone under the ACL); nothing else stops a role."""
        msg = item.message
        if msg.kind.name != "stop":
            if item.key != self.keys.control():  # mission_complete is the launcher's business, on its own key
                self.refusals.refuse("control", f"{msg.kind.name} on {item.key.rsplit('/', 1)[-1]}")
        elif item.key != self.keys.stop():
            self.refusals.refuse("control", "stop off the stop key", item.key)
        else:
            self.request_stop(msg.reason or "stop")

    def presence_in_range(self, p: Presence) -> bool:
        """Whether a liveliness token names a process this mission has (`alive/ap/-1` does not); refused if not."""
        limits = {"ap": self.cfg.aps, "robot": self.cfg.robots, "scanner": 1, "launcher": 1}
        if p.role in limits and 0 <= p.pid < limits[p.role]:
            return True
        self.refusals.refuse("liveliness", "id outside the mission", f"{p.role} {p.pid}")
        return False

    def _on_signal(self, name: str) -> None:
        self.released.set()
        self.request_stop(name)

    def request_stop(self, reason: str) -> None:
        if not self.stop_requested.is_set():
            self.stop_reason = reason
            self.stop_at = time.monotonic()
            self.stop_requested.set()
            # Whatever happens while finishing (a router gone, a session that will not close), the process ends.
            watchdog = threading.Timer(EXIT_DEADLINE_S, lambda: os._exit(3))
            watchdog.daemon = True
            watchdog.start()

    def finish(self) -> None:
        """Flush what is still on the emulated links, then report the counters (unemulated)."""
        self.bus.flush(timeout=5.0)
        report = {
            "role": self.role,
            "id": self.pid,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "wall_s": round(time.monotonic() - self.started, 3),
            # the whole process: every thread, Zenoh's included (an AP of the edge topology routes in them)
            "cpu_s": round(time.process_time(), 3),
            "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            **_memory_now(),
            "stop_reason": self.stop_reason,
            "error": self.error,
            "bytes": self.bus.meter.snapshot(),
            "routers": self.bus.router_history(),
            "counters": self.counters(),
            "refused": self.refusals.snapshot(),
        }
        msg = wire.MetricsMessage(role=self.role, role_id=self.pid, pid=os.getpid(), host=socket.gethostname(),
                                  counters=report)
        # A put still queued when the session closes is lost (a slow link, a busy router): send the report
        # until the launcher confirms it has it. Stopped by a signal, no launcher may be listening: try once.
        attempts = 5 if self.stop_reason not in ("SIGTERM", "SIGINT") else 1
        # The launcher answers "not yet" by not replying, which ends the get at once, and it closes its session once
        # it holds every report: ask often (every 0.1 s) and send the report again every 2 s, `attempts` times.
        confirmed, sent, next_send = False, 0, 0.0
        end = time.monotonic() + 2.0 * attempts
        while time.monotonic() < end:
            if time.monotonic() >= next_send and sent < attempts:
                self.bus.publish_direct(self.keys.metrics(self.role, self.pid), msg)
                sent, next_send = sent + 1, time.monotonic() + 2.0
            if self.bus.confirmed(self.keys.collected(self.role, self.pid), timeout=2.0):
                confirmed = True
                log.info("%s %d: final report confirmed (sent %d times)", self.role, self.pid, sent)
                break
            time.sleep(0.1)
        if not confirmed:
            log.info("%s %d: no confirmation of the final report (the launcher may be gone already)", self.role,
                     self.pid)
            time.sleep(0.2)
        # never past the exit watchdog (EXIT_DEADLINE_S after the stop)
        left = EXIT_DEADLINE_S - (time.monotonic() - self.stop_at) - 3.0
        if self.bus.hosts_router and self.released.wait(max(0.0, min(ROUTER_LINGER_S, left))):
            log.info("%s %d: released, closing the router it hosts", self.role, self.pid)
