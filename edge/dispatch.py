"""The AP's sends and re-sends (docs/wire.md "What is re-sent"): its group's tasks until each robot's status shows
their allocation version; the lead's plan until every robot alive in it shows its version; mission_complete until
the launcher's stop; the lead's phase. Each backs off while its receiver says nothing.

Pure: sends go to an `Outbox`, the time is an argument (the one clock read, of the first tasks message's time for
the report, is the injected clock).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common import wire
from common.config import MissionConfig
from common.keys import Keys
from common.resend import Backoff, ControlNumbers, Resend
from edge.events import Outbox
from edge.view import APView

log = logging.getLogger("bjot.ap")

#: A robot's tasks until its status shows their allocation version; the lead's plan until every robot alive in it
#: shows its version (a robot takes tasks only with their plan, from the AP the plan names, so that also says each
#: robot's AP had it); mission_complete until the launcher's stop. Each backs off while its receiver says nothing
#: and stops after `max_silent` such sends; a robot whose status shows it lacks the version (its tasks or the plan
#: lost on a lossy link) gets both again at the first gap.
TASKS_BACKOFF = Backoff(first_s=1.5, factor=2.0, cap_s=8.0, max_silent=4)
PLAN_BACKOFF = Backoff(first_s=2.0, factor=2.0, cap_s=16.0, max_silent=5)
COMPLETE_BACKOFF = Backoff(first_s=3.0, factor=2.0, cap_s=12.0, max_silent=4)
#: The lead AP sends its phase to the launcher this often (and at every change), and logs it this often.
PHASE_EVERY_S = 2.0
PHASE_LOG_S = 10.0


@dataclass
class Dispatch:
    cfg: MissionConfig
    pid: int
    keys: Keys
    view: APView
    out: Outbox
    clock: Callable[[], float]
    task_resends: dict[int, tuple[int, Resend]] = field(default_factory=dict)  # robot -> (version, re-send state)
    plan_resend: tuple[int, Resend] | None = None  # this AP's own plan in force: (version, re-send state)
    complete_resend: Resend | None = None
    control_numbers: ControlNumbers = field(default_factory=ControlNumbers)  # seq of control messages
    small_sends: dict[str, int] = field(default_factory=lambda: {
        "tasks": 0, "tasks_repeats": 0, "plan": 0, "plan_repeats": 0, "mission_complete": 0})
    first_dispatch_mono: dict[int, float] = field(default_factory=dict)  # robot -> clock of its first tasks message
    phase_name: str = ""  # the phase last published, and when it is due again
    next_phase: float = 0.0
    next_phase_log: float = 0.0

    def adopt(self, plan: wire.PlanMessage) -> None:
        """The plan in force now: its tasks are sent afresh."""
        self.view.adopt(plan)
        self.task_resends = {}

    def tasks(self, now: float) -> None:
        """This AP's group's tasks of the plan in force, to every robot whose status does not show them yet."""
        plan, poi = self.view.plan, self.view.poi
        if plan is None or poi is None:
            return
        for rid in self.view.dispatch_robots(plan):
            if int(plan.groups[rid]) != self.pid:
                continue
            st = self.view.status.get(rid)
            version, resend = self.task_resends.get(rid, (-1, None))
            if resend is None or version != plan.allocation_version:
                resend = Resend(TASKS_BACKOFF)
                self.task_resends[rid] = (plan.allocation_version, resend)
            if st is not None and st.allocation_version >= plan.allocation_version:
                resend.acked()  # its status is the acknowledgement
                continue
            if resend.done == "acked":
                resend.rearm()  # the robot went back (restarted fresh): its tasks again
            if not resend.is_due(now):
                continue
            targets = [int(t) for t in plan.sequence(rid)
                       if t >= len(poi.victims) or int(t) not in self.view.state.rescued]
            msg = wire.TasksMessage(robot_id=rid, ap_id=self.pid, allocation_version=plan.allocation_version,
                                    targets=np.array(targets, dtype=np.uint16))
            self.out.publish(self.keys.tasks(rid), msg, "robot")
            self.small_sends["tasks"] += 1
            self.small_sends["tasks_repeats"] += resend.sends > 0
            resend.sent(now)
            self.first_dispatch_mono.setdefault(rid, self.clock())

    def send_plan(self, plan: wire.PlanMessage, now: float) -> None:
        """Adopt and publish one of this AP's own plans."""
        self.adopt(plan)
        self.out.publish(self.keys.plan(self.pid), plan, "ap")
        self.small_sends["plan"] += 1
        resend = Resend(PLAN_BACKOFF)
        resend.sent(now)
        self.plan_resend = (plan.allocation_version, resend)

    def repeat_plan(self, now: float) -> None:
        """The lead's own plan again, on its back-off, until every robot alive it names shows its version (the
        cable may lose a plan, and robots hear it on the radio)."""
        plan = self.view.plan
        if plan is None or plan.ap_id != self.pid or self.plan_resend is None:
            return  # another AP's plan is its maker's to repeat, on its own key
        version, resend = self.plan_resend
        if version != plan.allocation_version:
            return
        if not self.plan_unacked(now):
            resend.acked()
        elif resend.done == "acked":
            resend.rearm()  # a robot went back (restarted fresh): it needs the plan again
        if resend.is_due(now):
            resend.sent(now)
            self.out.publish(self.keys.plan(self.pid), plan, "ap")
            self.small_sends["plan"] += 1
            self.small_sends["plan_repeats"] += 1

    def plan_unacked(self, now: float) -> list[int]:
        """Robots alive the plan in force is sent for whose status does not show its version yet."""
        plan, status = self.view.plan, self.view.status
        assert plan is not None
        v = plan.allocation_version
        return [r for r in self.view.dispatch_robots(plan) if not self.view.members.robot_lost(r, now)
                and (r not in status or status[r].allocation_version < v)]

    def heard_robot(self, rid: int, version: int) -> None:
        """A status from `rid` that shows `version`: the re-sends waiting on it know the robot is alive."""
        tasks = self.task_resends.get(rid)
        if tasks is not None and version < tasks[0]:
            tasks[1].heard(nack=True)  # the robot talks without them: lost on the way, not queued
        plan = self.view.plan
        if (self.plan_resend is not None and version < self.plan_resend[0] and plan is not None
                and rid in self.view.dispatch_robots(plan)):
            # Only a robot the plan waits on (a joiner outside it must not wake it); lacking the version, it lacks
            # the plan or its tasks (a robot takes tasks only with their plan): both go again at the first gap.
            self.plan_resend[1].heard(nack=True)

    def rearm(self, role: str, pid: int) -> None:
        """A robot or AP came (back): the plan goes out again at once, and so do the robot's tasks."""
        if self.plan_resend is not None:
            self.plan_resend[1].rearm(owed=role == "ap")  # an AP acknowledges nothing: it gets one copy
        if role == "robot" and pid in self.task_resends:
            self.task_resends[pid][1].rearm()

    def complete(self, now: float) -> None:
        """mission_complete to the launcher: once, then repeated (the same seq) on a back-off until its stop comes
        (the stop ends this process) or the launcher is silent for `COMPLETE_BACKOFF.max_silent` sends."""
        if self.complete_resend is None:
            self.complete_resend = Resend(COMPLETE_BACKOFF)
        if not self.complete_resend.is_due(now):
            return
        self.complete_resend.sent(now)
        self.small_sends["mission_complete"] += 1
        state = self.view.state
        reason = "all victims rescued" if not state.given_up else f"{len(state.given_up)} victims given up"
        self.control("mission_complete", len(state.rescued), state.n_victims, reason)

    def control(self, kind: str, done: int, total: int, reason: str) -> None:
        """A control message to the launcher, numbered: new content a new seq, a repeat the seq it had."""
        seq = self.control_numbers.number(kind, (done, total, reason))
        msg = wire.ControlMessage(kind=kind, victims_rescued=done, victims_total=total, reason=reason,
                                  sender_role="ap", sender_id=self.pid, seq=seq)
        self.out.publish(self.keys.control(self.pid), msg, "launcher")  # its own control key (common/keys.py)

    def phase(self, now: float, phase: tuple[str, int, int]) -> None:
        """The lead's phase to the launcher on the control key, on a change and every PHASE_EVERY_S; logged on a
        change and every PHASE_LOG_S with its progress."""
        name, done, total = phase
        changed = name != self.phase_name
        if not changed and now < self.next_phase:
            return
        self.next_phase = now + PHASE_EVERY_S
        self.phase_name = name
        if changed or now >= self.next_phase_log:
            self.next_phase_log = now + PHASE_LOG_S
            log.info("AP %d: phase %s%s", self.pid, name, f" ({done}/{total})" if total else "")
        self.control("phase", min(done, total), total, name[:256])
