"""When a secured mission is complete: the launcher's own decision, never one AP's word (issue 24).

In a plain mission the lead AP's mission_complete ends the mission (the launcher sends its stop). In a secured one
an AP's credentials, or in the edge any AP process (its session is its router's, which no ACL filters), may put a
mission_complete on the control key, so the message is only a claim: the launcher ends the mission, with its own
signed stop, once the robots' own records confirm every victim rescued (`CompletionCheck`). Those records are, per
robot, its body's state file where the launcher can read it (`bjot up`: the robot saves it before it reports any
rescue, so a genuine mission_complete always finds it up to date), else the robot's latest status as the launcher
heard it on the robot's key (`bjot collect`), and only one robot i signed for that key (app/collector.py refuses,
and counts, the others before they reach `status`): in the star the ACL already lets only robot i's credentials put
there, in the edge's mesh any AP's credentials could, and only the signature tells them apart.

A claim the records do not confirm when it comes is refused (counted once per message in report.json
`refused.control` if no repeat of it is taken within GRACE_S), and never taken later on its own: the lead repeats
its genuine claim until the launcher's stop comes, and the mission ends at the first repeat the records confirm. A
mission whose lead gave victims up ends at the stall watch (`stall_s` after the last rescue), not at the claim.
"""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping

from common import wire
from common.config import MissionConfig
from common.run_folder import robot_state_path
from common.state import RobotState
from common.transport import Presence

__all__ = ["GRACE_S", "MAX_COUNTED", "MAX_PENDING", "NOT_THE_LEAD", "UNCONFIRMED", "CompletionCheck", "LeadWatch",
           "confirmed_rescues"]

#: A claim not taken this long after it was first heard is counted as refused (the lead repeats a genuine one at a
#: back-off starting near 1 s, so a genuine claim heard a moment early is taken well within it).
GRACE_S = 10.0
#: Claims waiting for their grace, and claims already counted, kept at most (the oldest go first): the sender and
#: seq of a mission_complete are any AP credential's word, so 10^5 forged claims must not grow the launcher.
MAX_PENDING = 64
#: Beyond REREADS_PER_S claims a second, the robots' records are read again on a new status or this often
#: (`CompletionCheck.missing`).
REREAD_S = 0.25
REREADS_PER_S = 16
MAX_COUNTED = 1024
#: The refusal counted for a mission_complete the robots' own records do not confirm when it comes.
UNCONFIRMED = "mission_complete the robots' own records do not confirm"
#: The refusal counted for a mission_complete from an AP that does not lead when it comes.
NOT_THE_LEAD = "mission_complete from an AP that is not the lead"


def body_rescues(cfg: MissionConfig, rid: int) -> set[int] | None:
    """The victims robot `rid`'s body state file lists, or None where there is none (another machine's robot)."""
    if not cfg.output_dir:
        return None
    try:
        return {int(v) for v in RobotState.load(robot_state_path(cfg.output_dir, rid)).rescued}
    except (OSError, ValueError, TypeError):
        return None


def confirmed_rescues(cfg: MissionConfig, status: Mapping[int, wire.StatusMessage],
                      confirmed: Mapping[int, set[int]] | None = None) -> set[int]:
    """The victims the robots' own records hold: each robot's state file where readable, else what its reports as
    heard on its own key hold (in a secured mission, signed by that robot: the collector keeps no other): with
    `confirmed` (the collector's RescueClaims), only the rescues its trail confirms; else its latest status's."""
    done: set[int] = set()
    for rid in range(cfg.robots):
        own = body_rescues(cfg, rid)
        if own is None and confirmed is not None:
            own = set(confirmed.get(rid, ()))
        elif own is None:
            st = status.get(rid)
            own = {int(v) for v in st.rescued} if st is not None else set()
        done |= own
    return {v for v in done if 0 <= v < cfg.victims}


class CompletionCheck:
    """A secured mission's mission_complete, weighed when heard (`claim`): taken only if the robots' records hold
    every victim at that moment, never kept to be taken later (an early forgery must not end the mission the
    moment the last victim is rescued, before the lead's own end of the mission: its joint training first). The
    lead repeats its genuine claim until the launcher's stop comes, so one that came just before a record caught
    up (the launcher's view of the statuses lags the lead's by up to a status period) is taken at a repeat. A
    claim (sender, seq) still not taken GRACE_S after it was first heard is counted as refused (`poll`), once: a
    genuine claim that was early by a moment is not."""

    def __init__(self, cfg: MissionConfig, status: Mapping[int, wire.StatusMessage],
                 refuse: Callable[[str, str], None], clock: Callable[[], float] = time.monotonic,
                 confirmed: Mapping[int, set[int]] | None = None) -> None:
        """`confirmed`: per robot the rescues the launcher's own checks confirm (app/collector_checks.py
        RescueClaims), the record without state files; None: the robots' latest statuses."""
        self.cfg = cfg
        self.status = status
        self.confirmed = confirmed
        self.refuse = refuse
        self.clock = clock
        # (sender, seq) -> (first heard, detail); both bounded (sender and seq are anyone's word on the control key)
        self._pending: dict[tuple[int, int], tuple[float, str]] = {}
        self._counted: OrderedDict[tuple[int, int], None] = OrderedDict()
        # (when read, the statuses then held, the victims the records lacked)
        self._missing: tuple[float, tuple[tuple[int, int, float], ...], list[int]] | None = None
        self._reads: deque[float] = deque(maxlen=REREADS_PER_S)  # when the records were last read

    def claim(self, msg: wire.ControlMessage) -> wire.ControlMessage | None:
        """`msg` if the robots' records confirm every victim now, else None (refused; counted by `poll` if it
        is not taken within GRACE_S)."""
        key = (int(msg.sender_id), int(msg.seq))
        missing = self.missing()
        if not missing:
            self._pending.pop(key, None)
            return msg
        if key not in self._pending and key not in self._counted:
            if len(self._pending) >= MAX_PENDING:  # a flood of claims: the oldest is counted now, not kept
                oldest = next(iter(self._pending))
                self._count(oldest, self._pending.pop(oldest)[1])
            self._pending[key] = (self.clock(), f"{msg.sender_role} {msg.sender_id} seq {msg.seq}: victims "
                                                f"{missing[:10]} not in the robots' records")
        return None

    def _count(self, key: tuple[int, int], detail: str) -> None:
        self._counted[key] = None
        if len(self._counted) > MAX_COUNTED:  # forgotten: a repeat of it much later is counted once more
            self._counted.popitem(last=False)
        self.refuse(UNCONFIRMED, detail)

    def poll(self, settle: bool = False) -> None:
        """Count every claim not taken GRACE_S after it was first heard (once); with `settle` (the mission is
        ending) every claim still not taken, whatever its age."""
        now = self.clock()
        for key, (first, detail) in list(self._pending.items()):
            if settle or now - first >= GRACE_S:
                del self._pending[key]
                self._count(key, detail)

    def missing(self) -> list[int]:
        """The victims the robots' own records do not hold yet: read afresh for every claim up to REREADS_PER_S
        claims a second (a lead repeats its claim every few seconds), and beyond that (a flood of claims, which
        must not read every robot's state file per message) on a new status or every REREAD_S. Records only grow,
        so a view that old can only delay a genuine claim to the lead's next repeat, never take an early one."""
        now = self.clock()
        heard = tuple((rid, int(st.seq), float(st.signed_at)) for rid, st in self.status.items())  # a new status
        reads = self._reads
        if self._missing is None or heard != self._missing[1] or now - self._missing[0] >= REREAD_S or \
                len(reads) < reads.maxlen or now - reads[0] >= 1.0:  # type: ignore[operator]
            reads.append(now)
            done = confirmed_rescues(self.cfg, self.status, self.confirmed)
            self._missing = (now, heard, [v for v in range(self.cfg.victims) if v not in done])
        return self._missing[2]


class LeadWatch:
    """Which AP leads, as the launcher sees it from the APs' liveliness tokens (`alive/ap/<aid>`, which the secured
    ACL lets AP a declare for itself alone), by the APs' own rule (edge/membership.py `is_lead`): the lowest AP id
    whose token is up, an AP whose token vanished less than `ap_lost_s` ago still counted (a router restart is no
    loss). The launcher takes the end of the mission from either AP the two views can make lead: the lowest whose
    token is up (the AP that took over from a dead lead, which the launcher may have seen go a moment before that
    AP did), and the lowest counting the recently gone (a lead whose token a router restart hid for a moment).
    While AP 0's token is up, AP 1 is neither."""

    def __init__(self, cfg: MissionConfig, refuse: Callable[[str, str], None],
                 clock: Callable[[], float] = time.monotonic) -> None:
        """`refuse(reason, detail)`: counts a claim refused (report.json `refused.control`)."""
        self.aps = cfg.aps
        self.grace_s = cfg.ap_lost_s
        self.refuse = refuse
        self.clock = clock
        self.alive: set[int] = set()
        self.gone_since: dict[int, float] = {}  # AP id -> when its token vanished (ids in the mission only)
        self._counted: OrderedDict[tuple[int, int], None] = OrderedDict()  # refused claims, counted once each

    def presence(self, p: Presence) -> None:
        """One liveliness change; tokens of other roles, or of AP ids outside the mission (`alive/ap/-1`), are
        ignored: they cannot unseat the lead."""
        if p.role != "ap" or not 0 <= p.pid < self.aps:
            return
        if p.alive:
            self.alive.add(p.pid)
            self.gone_since.pop(p.pid, None)
        elif p.pid in self.alive:
            self.alive.discard(p.pid)
            self.gone_since[p.pid] = self.clock()

    def leads(self) -> set[int]:
        """The AP ids the launcher takes as lead now (at most two, during a hand-over; none before any AP's token
        came)."""
        now = self.clock()
        recent = {a for a, t in self.gone_since.items() if now - t <= self.grace_s}
        return {min(ids) for ids in (self.alive, self.alive | recent) if ids}

    def claim(self, aid: int, msg: wire.ControlMessage) -> bool:
        """Whether AP `aid`'s mission_complete (heard on its own control key, its sender checked against the key)
        may be weighed: True from a lead; else refused, counted once per (sender, seq), never kept."""
        leads = self.leads()
        if aid in leads:
            return True
        key = (int(msg.sender_id), int(msg.seq))
        if key not in self._counted:
            self._counted[key] = None
            if len(self._counted) > MAX_COUNTED:  # bounded: a flood's claims are each counted, a repeat much later
                self._counted.popitem(last=False)  # once more
            lead = f"AP {min(leads)} leads" if leads else "no AP's liveliness token is up"
            self.refuse(NOT_THE_LEAD, f"AP {aid} seq {msg.seq}: {lead}")
        return False
