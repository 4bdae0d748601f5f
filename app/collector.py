"""What the launcher hears and collects (app/launcher.py's part): every status, rescue, phase and final report the
launcher's session brings, each checked first (app/collector_checks.py, docs/security.md), and the stop it sends to
collect the final reports. The launcher starts, watches and stops the processes around it."""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Sequence
from typing import Any, Protocol

from app.collector_checks import RescueClaims, check_inbound
from app.completion import CompletionCheck, LeadWatch
from app.report import build_report
from app.roles import mission_roles
from app.view.timeline import Timeline
from common import wire
from common.config import MissionConfig
from common.signing import MissionSigning
from common.transport import Bus, Inbound, Presence
from common.trust import FRESH, LATE, RESTART, Refusals, ReplayGuard

log = logging.getLogger("bjot.up")

METRICS_DEADLINE_S = 20.0
#: Once every report is in, the launcher keeps its session this long: roles ask for a confirmation after sending.
CONFIRM_GRACE_S = 1.0


class Launched(Protocol):
    """A process the launcher started (app.launcher.Child): its role, id and process."""

    role: str
    id: int
    proc: Any


class Phase:
    """What the mission is doing now, for the terminal and the log: the launcher's own steps (starting the roles,
    collecting the reports, writing the run folder) and, in between, the lead AP's phase (docs/wire.md, control
    kind 2) with its progress and an ETA from the progress rate so far."""

    def __init__(self) -> None:
        self.name = "starting"
        self.done = 0
        self.total = 0
        self.since = time.monotonic()
        self._rate_from: tuple[float, int] | None = None  # (time, done) of the phase's first progress
        self.closing = False

    def set(self, name: str, done: int = 0, total: int = 0, from_ap: bool = False) -> None:
        """`from_ap`: the lead AP's phase, ignored once the launcher is closing the mission (its own steps)."""
        if from_ap and self.closing:
            return
        now = time.monotonic()
        if name != self.name:
            self.name, self.since, self._rate_from = name, now, None
            log.info("phase: %s%s", name, f" ({done}/{total})" if total else "")
        self.done, self.total = done, total
        if self._rate_from is None and total:
            self._rate_from = (now, done)

    def eta_s(self) -> float | None:
        """Seconds left at the rate since the phase's first progress report; None without a rate."""
        if not self.total or self._rate_from is None:
            return None
        t0, d0 = self._rate_from
        elapsed, gained = time.monotonic() - t0, self.done - d0
        if gained <= 0 or elapsed <= 0:
            return None
        return max(0.0, (self.total - self.done) * elapsed / gained)

    def __str__(self) -> str:
        if not self.total:
            return self.name
        eta = self.eta_s()
        return (f"{self.name} {self.done:,}/{self.total:,} ({100.0 * self.done / self.total:.0f} %"
                f"{f', ETA {eta:.0f} s' if eta is not None else ''})")


class Collector:
    """What the launcher hears and keeps: the robots' statuses and rescues, the lead's phase and completion, a stop
    another collector sent, and every role's final report (refusing, and counting, what does not check out)."""

    def __init__(self, cfg: MissionConfig, children: Sequence[Launched], timeline: Timeline, phase: Phase,
                 signing: MissionSigning | None, started_unix: float) -> None:
        """`children`: the launcher's list of processes (the same list, kept up to date by the launcher)."""
        self.cfg = cfg
        self.children = children
        self.timeline = timeline
        self.phase = phase
        self.signing = signing
        self.started_unix = started_unix
        self.metrics: dict[tuple[str, int], dict[str, Any]] = {}
        self.status: dict[int, wire.StatusMessage] = {}
        self.rescued: set[int] = set()
        self.complete: wire.ControlMessage | None = None
        self.foreign_stop: wire.ControlMessage | None = None  # a stop this launcher did not send
        self._stop_seq = 0  # seq of this launcher's stop messages
        self.stopping = False
        self.refusals = Refusals("launcher")
        # a secured mission's mission_complete is a claim the robots' own records must confirm (app/completion.py)
        self.completion: CompletionCheck | None = None  # set below, once the rescue claims are
        self._roles_cache: set[tuple[str, int]] | None = None
        # every robot's trail and rescue claims, checked as the APs do: claimed, confirmed and refused rescues
        self.claims = RescueClaims(cfg, timeline.world, self.refusals.refuse)
        # a secured mission: each robot's signed report numbers and signing times (replays refused, bounded)
        self.status_replays, self.event_replays = ReplayGuard(window=0), ReplayGuard()
        # which AP leads (its liveliness token): the end of the mission and the phase are taken from it alone
        self.leads = LeadWatch(cfg, lambda reason, detail: self.refusals.refuse("control", reason, detail))
        if signing is not None:
            self.completion = CompletionCheck(
                cfg, self.status, lambda reason, detail: self.refusals.refuse("control", reason, detail),
                confirmed=self.claims.confirmed)
        # the stall watch: the last new rescue or new plan at a robot; it runs from the first plan on (before it,
        # start-up, grouping and allocation take what they take: 137 processes starting and a greedy plan for
        # 128 robots took > 150 s here, MHDQN pre-training longer; the mission's timeout_s bounds them)
        self.last_progress = time.monotonic()
        self.planned = False

    def expected_roles(self) -> set[tuple[str, int]]:
        """Every process a mission of this config has."""
        return set(mission_roles(self.cfg))

    def drain(self, bus: Bus, wait: float) -> None:
        """Take in what the session brought (waiting up to `wait` for the first item), each checked first."""
        self.timeline.tick()
        if self.completion is not None:
            self.completion.poll()  # counts the mission_complete claims that were never taken
        try:
            item = bus.inbox.get(timeout=wait)
        except queue.Empty:
            return
        while True:
            if isinstance(item, Presence):
                self.leads.presence(item)  # the APs' tokens (the launcher watches alive/ap/*): who leads
            elif isinstance(item, Inbound) and self._refused(item):
                pass  # counted; it reaches neither the counters, the timeline nor the report
            elif isinstance(item, Inbound):
                msg = item.message
                self.timeline.hear(msg)
                if isinstance(msg, wire.MetricsMessage):
                    self.metrics[(msg.role, int(msg.role_id))] = msg.counters
                elif isinstance(msg, wire.StatusMessage):
                    before = self.status.get(msg.robot_id)
                    self.status[msg.robot_id] = msg
                    if msg.allocation_version >= 0 and (before is None or msg.allocation_version >
                                                         before.allocation_version):
                        self.planned = True  # a plan reached a robot: progress, and the stall watch runs
                        self.last_progress = time.monotonic()
                    self._note_rescues(self.claims.confirmed.get(int(msg.robot_id), ()))  # claimed, confirmed
                elif isinstance(msg, wire.EventMessage) and msg.kind.name == "rescued":
                    self._note_rescues(self.claims.confirmed.get(int(msg.robot_id), ()))
                elif isinstance(msg, wire.ControlMessage) and (aid := bus.keys.control_ap(item.key)) is not None:
                    # on AP aid's own control key, its sender that AP (app/collector_checks.py)
                    if msg.kind.name == "mission_complete":
                        self._complete_claimed(aid, msg)
                    elif msg.kind.name == "phase":
                        if aid in self.leads.leads():  # an AP starting alone thinks it leads: not the lead's phase
                            self.phase.set(msg.reason, msg.victims_rescued, msg.victims_total, from_ap=True)
                    else:
                        self.refusals.refuse("control", "stop off the stop key")
                elif isinstance(msg, wire.ControlMessage) and item.key == bus.keys.stop():
                    if msg.kind.name == "stop" and not self.stopping and self._stop_authentic(msg):
                        self.foreign_stop = msg
            try:
                item = bus.inbox.get_nowait()
            except queue.Empty:
                return

    def _complete_claimed(self, aid: int, msg: wire.ControlMessage) -> None:
        """AP `aid`'s mission_complete heard: taken only from the AP that leads now (else refused, counted); it ends a
        plain mission; a secured one only if the robots' own records confirm every victim now (app/completion.py;
        the lead repeats its claim until the stop comes)."""
        if self.complete is not None:
            return
        if not self.leads.claim(aid, msg):
            return
        if self.completion is not None:
            taken = self.completion.claim(msg)
            if taken is None:
                return
        self.complete = msg
        self.phase.set("complete", msg.victims_rescued, msg.victims_total, from_ap=True)
        self.settle_claims()

    def settle_claims(self) -> None:
        """The mission is ending: every mission_complete claim never taken is counted as refused now."""
        if self.completion is not None:
            self.completion.poll(settle=True)

    def _stop_authentic(self, msg: wire.ControlMessage) -> bool:
        """Whether a stop it did not send ends the mission: any in a plain mission; in a secured one only with the
        stop key's valid, fresh signature (refused and counted otherwise)."""
        if self.signing is None:
            return True
        refused = self.signing.stop_refusal(msg, self.started_unix)
        if refused is not None:
            self.refusals.refuse("control", refused, f"{msg.sender_role} {msg.sender_id} seq {msg.seq}")
        return refused is None

    def _signed_stop(self, stop: wire.ControlMessage) -> wire.ControlMessage:
        """The stop as sent: signed with the stop key in a secured mission (its repeats are the same bytes)."""
        if self.signing is None or self.signing.private is None:
            return stop
        return self.signing.sign_stop(stop)

    def _refused(self, item: Inbound) -> bool:
        """Whether the launcher refuses what it heard (counted): ids that do not match the key or the mission, a
        secured mission's status or event without its robot's valid signature for its key, a final report that is
        malformed, absurd, from another process id than the one launched, or that differs from the one already held
        (a role re-sends the same report until it is confirmed)."""
        msg = item.message
        if not isinstance(msg, wire.Message):
            return False
        reason = check_inbound(self.cfg, item.key, msg, self._metrics_roles())
        if reason is None and self.signing is not None and isinstance(msg, wire.StatusMessage | wire.EventMessage):
            # a secured mission: only the robot's own signature for this key (an AP's credentials may put on any
            # robot's key in the edge's mesh), so the completion decision rests on verified statuses alone
            reason = self.signing.report_refusal(msg, item.key) or self._replay_refusal(msg)
        if reason is None and isinstance(msg, wire.StatusMessage | wire.EventMessage):
            # what a robot's own key says about that robot must still be physically possible (the APs' checks)
            reason = self.claims.status(msg, time.monotonic()) if isinstance(msg, wire.StatusMessage) else \
                self.claims.event(msg, time.monotonic())
        if reason is None and isinstance(msg, wire.MetricsMessage):
            at = (msg.role, int(msg.role_id))
            launched = next((c.proc.pid for c in self.children if (c.role, c.id) == at), None)
            if launched is not None and msg.pid != launched:
                reason = "not from the process launched"
            elif at in self.metrics and self.metrics[at] != msg.counters:
                reason = "differs from the report already held"
        if reason is None:
            return False
        detail = f"on {item.key}"
        if isinstance(msg, wire.StatusMessage | wire.EventMessage):
            detail += f": seq {msg.seq} at ({msg.x},{msg.y}) after {msg.steps} steps"
        self.refusals.refuse(msg.TYPE_NAME, reason, detail)
        return True

    def _replay_refusal(self, msg: wire.StatusMessage | wire.EventMessage) -> str | None:
        """A secured mission's robot report, its signature checked: why it is refused as a replay or for its
        signing time (common/signing.py `report_time_refusal`, common/trust.py `ReplayGuard`), or None. An old
        status taken would replace the robot's latest in the record the completion decision reads."""
        assert self.signing is not None
        refused = self.signing.report_time_refusal(msg)
        if refused is not None:
            return refused
        stream = "status" if isinstance(msg, wire.StatusMessage) else "event"
        guard = self.status_replays if stream == "status" else self.event_replays
        verdict = guard.check(msg.robot_id, stream, int(msg.seq), msg.signed_at)
        return None if verdict in (FRESH, LATE, RESTART) else verdict

    def _metrics_roles(self) -> set[tuple[str, int]]:
        if self._roles_cache is None:
            self._roles_cache = self.expected_roles() | {(c.role, c.id) for c in self.children}
        return self._roles_cache

    def _note_rescues(self, victims: Any) -> None:
        before = len(self.rescued)
        self.rescued.update(v for v in victims if 0 <= v < self.cfg.victims)
        if len(self.rescued) > before:
            self.last_progress = time.monotonic()

    def collect(self, bus: Bus, stop_reason: str) -> None:
        """Ask every role to stop (`stop_reason` said in the stop) and wait for every role's metrics (or the
        deadline)."""
        expected = {(c.role, c.id) for c in self.children} if self.children else self.expected_roles()
        # One stop, repeated with the same seq (a listener tells the repeat); a second collect is a new stop.
        self._stop_seq += 1
        stop = wire.ControlMessage(kind="stop", victims_rescued=len(self.rescued), victims_total=self.cfg.victims,
                                   reason=(stop_reason or "stop")[:200], sender_role="launcher", sender_id=0,
                                   seq=self._stop_seq)
        stop = self._signed_stop(stop)
        end = time.monotonic() + METRICS_DEADLINE_S
        next_stop = 0.0
        self.stopping = True
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_stop:  # repeat: a role may still be starting its session
                bus.publish_direct(bus.keys.stop(), stop)
                next_stop = now + 1.0
            self.drain(bus, 0.1)
            running = {(c.role, c.id) for c in self.children if c.proc.poll() is None} if self.children else expected
            if expected <= set(self.metrics) or not running - set(self.metrics):
                # a moment more to answer the last roles' confirmation queries before this session closes
                grace = time.monotonic() + CONFIRM_GRACE_S
                while time.monotonic() < grace:
                    self.drain(bus, 0.05)
                break
        missing = expected - set(self.metrics)
        if missing:
            log.warning("no metrics from %s", ", ".join(f"{r} {i}" for r, i in sorted(missing)))

    def has_metrics(self, key: str) -> bool:
        """Whether the final report of the role a `collected` key names is in (the roles' confirmation)."""
        parts = key.split("/")
        try:
            return (parts[-2], int(parts[-1])) in self.metrics
        except (ValueError, IndexError):
            return False

    def drop_unusable_metrics(self, world: Any, launched: list[dict[str, Any]], wall: float,
                              started: float) -> None:
        """The checks of app/collector_checks.py refuse what they know to be wrong; this is the net under them:
        a final report that still makes the report's builder fail is dropped (counted), so that no value a role
        sends can stop report.json from being written."""
        try:
            build_report(self.cfg, world, self.metrics, launched, wall, started_mono=started)
            return
        except Exception:  # noqa: BLE001 - found and dropped below, one process at a time
            pass
        for at, m in list(self.metrics.items()):
            try:
                build_report(self.cfg, world, {at: m}, [], wall, started_mono=started)
            except Exception as e:  # noqa: BLE001 - that process's report cannot be used: said and counted
                del self.metrics[at]
                self.refusals.refuse("metrics", "unusable in the report", f"{at[0]} {at[1]}: {type(e).__name__}")
        try:
            build_report(self.cfg, world, self.metrics, launched, wall, started_mono=started)
        except Exception as e:  # noqa: BLE001 - only together do they fail: keep none rather than no report
            self.refusals.refuse("metrics", "unusable in the report", f"all: {type(e).__name__}")
            self.metrics.clear()

    def stall_reason(self, quiet_s: float) -> str:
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
