"""The loop every role process runs: read the inbox, do periodic work, stop on a control message
or a signal, and report its counters to the launcher before it exits."""

from __future__ import annotations

import ctypes
import logging
import os
import queue
import resource
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common import wire
from common.config import MissionConfig
from common.errors import BjotError
from common.loop_timing import LoopTiming
from common.signing import MissionSigning
from common.transport import Bus, Inbound, Presence
from common.trust import Refusals

log = logging.getLogger("bjot.role")

#: The environment variable a launcher sets for the processes it starts: "PID:STARTTIME" of the launcher
#: (its /proc start time tells it apart from a later process that reuses the pid). A role started by hand
#: has none and is never tied to anything.
LAUNCHER_ENV = "BJOT_LAUNCHER"
#: How often a tied role checks that its launcher is still there (the fallback to PR_SET_PDEATHSIG).
LAUNCHER_POLL_S = 1.0
#: A role whose launcher is gone is asked to stop (SIGTERM: it tries to report once) and ends this long after,
#: finished or not.
ORPHAN_EXIT_S = 10.0
PR_SET_NAME = 15
PR_SET_PDEATHSIG = 1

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


def _start_time(pid: int) -> str | None:
    """Field 22 of /proc/PID/stat (start time in clock ticks since boot); None if there is no such process."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def launcher_identity(pid: int | None = None) -> str:
    """The value of `LAUNCHER_ENV` naming process `pid` (default: this one) as the launcher of its children."""
    pid = os.getpid() if pid is None else pid
    return f"{pid}:{_start_time(pid) or '?'}"


def _parse_launcher(value: str) -> tuple[int, str]:
    pid, _, start = value.partition(":")
    try:
        return int(pid), start
    except ValueError:
        raise BjotError(f"{LAUNCHER_ENV}={value!r}: expected PID:STARTTIME") from None


def launcher_alive(value: str) -> bool:
    """Whether the launcher named by a `LAUNCHER_ENV` value is still the process it was (a zombie is not: it
    has exited, only its parent's wait is missing)."""
    pid, start = _parse_launcher(value)
    now = _start_time(pid)
    if now is None or _state(pid) == "Z":
        return False
    return start in ("", "?") or now == start


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""


def _prctl(option: int, arg: int | bytes) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(option, arg, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _exit_soon() -> None:
    """End this process ORPHAN_EXIT_S from now, finished or not (exit code 4)."""
    timer = threading.Timer(ORPHAN_EXIT_S, lambda: os._exit(4))
    timer.daemon = True
    timer.start()


def _launcher_gone(reason: str) -> None:
    """Stop this process as SIGTERM would (a role's handler tries one last report), and end it for sure soon."""
    log.warning("%s: stopping this process (ends within %.0f s)", reason, ORPHAN_EXIT_S)
    _exit_soon()
    os.kill(os.getpid(), signal.SIGTERM)


def tie_to_launcher(watch: bool = True, settle_s: float = 5.0) -> bool:
    """Make this process end when the launcher that started it dies, even by kill -9; False (and nothing done)
    if no launcher started it (`LAUNCHER_ENV` unset: a role started by hand, on any host).

    Two ways, either enough: the kernel's parent-death signal (prctl PR_SET_PDEATHSIG, SIGTERM), set once the
    launcher is this process's parent (a role forked by the fork server is re-parented to the launcher, a
    subreaper, when the server's middle process exits: set before, it would fire at that exit); and, with
    `watch`, a daemon thread that checks every `LAUNCHER_POLL_S` that the launcher is still alive (for a parent
    in between, e.g. `ip netns exec` wrappers). The fork server passes watch=False: it forks only while
    single-threaded, and the end of its socket stops it anyway."""
    value = os.environ.get(LAUNCHER_ENV, "")
    if not value:
        return False
    pid, _ = _parse_launcher(value)
    end = time.monotonic() + settle_s
    while os.getppid() != pid and time.monotonic() < end and launcher_alive(value):
        time.sleep(0.01)
    if os.getppid() == pid:
        _prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
    if not launcher_alive(value):  # it died before the signal was armed
        _launcher_gone(f"the launcher (pid {pid}) is gone")
        return True
    if watch:
        def check() -> None:
            while launcher_alive(value):
                time.sleep(LAUNCHER_POLL_S)
            _launcher_gone(f"the launcher (pid {pid}) is gone")

        threading.Thread(target=check, name="launcher-watch", daemon=True).start()
    return True


def set_process_title(title: str) -> None:
    """Name this process for `ps`, `top`, `pgrep -f` and `kill`: its command line (setproctitle) and its comm
    name (the first 15 bytes, as `top` and `ps -o comm` show it). Roles forked from the fork server would
    otherwise all show the server's command line."""
    try:
        import setproctitle
    except ImportError:  # the title is a convenience: a role runs the same without it
        pass
    else:
        setproctitle.setproctitle(title)
    _prctl(PR_SET_NAME, title.encode()[:15])


def role_title(role: str, pid: int | None, mission: str) -> str:
    """A role process's title: `bjot robot 3 [m1]`, `bjot scanner [m1]` (`pid` None: a role without an id)."""
    return f"bjot {role}{'' if pid is None else f' {pid}'} [{mission}]"


class RoleProcess:
    """Base of the scanner, AP and robot processes."""

    role = "role"

    def __init__(self, cfg: MissionConfig, pid: int, bus: Bus, clock: Callable[[], float] | None = None) -> None:
        """`bus`: the process's transport (a `ZenohBus` for `role` and `pid`; a fake one in unit tests). `clock`: the
        time the role's logic runs on (default `time.monotonic`, one clock for every process of a host; a fake one
        in tests, which then drive `tick` and `_drain` themselves)."""
        self.check_id(cfg, pid)
        self.cfg = cfg
        self.pid = pid
        self.bus = bus
        self.keys = bus.keys
        self.clock: Callable[[], float] = clock or time.monotonic
        self.stop_requested = threading.Event()
        self.started = self.clock()
        self.started_unix = time.time()  # a signed stop must be signed after this (common/signing.py STOP_SKEW_S)
        #: a secured mission's signing keys (common/signing.py, from the role's Zenoh config); None: plain, unchecked
        self.signing: MissionSigning | None = None
        self.stop_reason = ""
        self.owns_process = False  # set by `run`: this role is its process's main loop
        self.idle_wait_s = 0.05
        self.error = ""
        self.refusals = Refusals(f"{self.role} {pid}")
        self.released = threading.Event()  # a signal: no reason to linger any more
        self.stop_at = 0.0
        self.watchdog: threading.Timer | None = None  # ends the process EXIT_DEADLINE_S after a stop, whatever
        self.loop = LoopTiming()  # the gaps between the main loop's turns (`run`): report `loop`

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
        self.owns_process = True  # the role is this process: a stop that hangs ends it (`request_stop`)
        signal.signal(signal.SIGTERM, lambda *_: self._on_signal("SIGTERM"))
        signal.signal(signal.SIGINT, lambda *_: self._on_signal("SIGINT"))
        code = 0
        try:
            self.bus.subscribe(self.keys.stop())
            self.setup()
            self.bus.declare_alive()
            give_up_at = self.started + self.cfg.timeout_s + ORPHAN_GRACE_S
            while not self.stop_requested.is_set():
                self.loop.turn()
                busy = self.tick()
                self._drain(0.0 if busy else self.idle_wait_s)
                if self.clock() > give_up_at:
                    # No stop came long after the mission's time ran out (its launcher died): never run on forever.
                    self.request_stop("mission time over and no stop received")
            self.loop.turn()  # the last turn's gap too (the stop often comes in the turn that did the last work)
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
            if self.keys.control_ap(item.key) is None:  # mission_complete: the launcher's business, on an AP's key
                self.refusals.refuse("control", f"{msg.kind.name} on {item.key.rsplit('/', 1)[-1]}")
        elif item.key != self.keys.stop():
            self.refusals.refuse("control", "stop off the stop key", item.key)
        elif not self.stop_authentic(msg):
            return
        else:
            self.request_stop(msg.reason or "stop")

    def use_signing(self, signing: MissionSigning | None) -> None:
        """A secured mission's keys: from now on only a stop signed by the launcher stops this role."""
        self.signing = signing

    def stop_authentic(self, msg: wire.ControlMessage) -> bool:
        """Whether a stop on the stop key is to be obeyed: any in a plain mission; in a secured one only with the
        launcher's valid, fresh signature (the ACL cannot tell who put it once a router forwarded it), else
        refused and counted (`control: unsigned stop`, `stop signature invalid`, ...)."""
        if self.signing is None:
            return True
        refused = self.signing.stop_refusal(msg, self.started_unix)
        if refused is None:
            return True
        self.refusals.refuse("control", refused, f"{msg.sender_role} {msg.sender_id} seq {msg.seq}")
        return False

    def presence_in_range(self, p: Presence) -> bool:
        """Whether a liveliness token names a process this mission has (`alive/ap/-1` does not); refused if not."""
        limits = {"ap": self.cfg.aps, "robot": self.cfg.robots, "scanner": 1, "launcher": 1}
        if p.role in limits and 0 <= p.pid < limits[p.role]:
            return True
        self.refusals.refuse("liveliness", "id outside the mission", f"{p.role} {p.pid}")
        return False

    def _on_signal(self, name: str) -> None:
        self.released.set()
        launcher = os.environ.get(LAUNCHER_ENV, "")
        if launcher and not launcher_alive(launcher) and not self.stop_requested.is_set():
            # the parent-death signal: no launcher will collect a report, so do not take EXIT_DEADLINE_S
            name = "launcher gone"
            _exit_soon()
        self.request_stop(name)

    def request_stop(self, reason: str) -> None:
        if not self.stop_requested.is_set():
            self.stop_reason = reason
            self.stop_at = self.clock()
            self.stop_requested.set()
            # Whatever happens while finishing (a router gone, a session that will not close), the process ends;
            # a role driven in-process (tests, the fake mission) is not the process, and never ends it.
            if self.owns_process:
                self.watchdog = threading.Timer(EXIT_DEADLINE_S, lambda: os._exit(3))
                self.watchdog.daemon = True
                self.watchdog.start()

    def finish(self) -> None:
        """Flush what is still on the emulated links, then report the counters (unemulated)."""
        self.bus.flush(timeout=5.0)
        report = {
            "role": self.role,
            "id": self.pid,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "wall_s": round(self.clock() - self.started, 3),
            # time.monotonic() is one clock for every process of a host: the report turns this process's own
            # times (an AP's plans, made_at_s) into seconds since launch with it
            "started_mono": round(self.started, 4),
            # the whole process: every thread, Zenoh's included (an AP of the edge topology routes in them)
            "cpu_s": round(time.process_time(), 3),
            "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            "loop": self.loop.snapshot(),  # the main loop's longest stall (common/loop_timing.py)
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
        attempts = 5 if self.stop_reason not in ("SIGTERM", "SIGINT", "launcher gone") else 1
        # The launcher answers "not yet" by not replying, which ends the get at once, and it closes its session once
        # it holds every report: ask often (every 0.1 s) and send the report again every 2 s, `attempts` times.
        # (Real time here: these are waits on the network, not the role's logic.)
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
        left = EXIT_DEADLINE_S - (self.clock() - self.stop_at) - 3.0
        if self.bus.hosts_router and self.released.wait(max(0.0, min(ROUTER_LINGER_S, left))):
            log.info("%s %d: released, closing the router it hosts", self.role, self.pid)
