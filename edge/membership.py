"""Who is alive, as an AP sees it from liveliness tokens, and who leads: the lowest AP id alive.

Pure: every method takes the time it runs at (`now`), so a fake clock drives it in tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.config import MissionConfig
from common.transport import Presence


@dataclass
class Change:
    """What one liveliness change means to the AP: a process that came (or came back), or one that left."""

    came: bool = False  # a robot or AP this AP did not hold alive (a (re)started process: what it had may be lost)
    returned: bool = False  # it had been gone (its token vanished before): a restarted robot numbers afresh
    left: bool = False


@dataclass
class Membership:
    """The APs and robots alive, and since when the others are gone (a router restart is no loss: grace times)."""

    cfg: MissionConfig
    pid: int
    started_at: float
    alive_aps: set[int] = field(default_factory=set)
    alive_robots: set[int] = field(default_factory=set)
    gone_since: dict[tuple[str, int], float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.alive_aps.add(self.pid)

    def is_lead(self, now: float) -> bool:
        """The lowest AP id alive, or gone for less than its grace time (a router restart is not a loss)."""
        recent = {a for (role, a), t in self.gone_since.items() if role == "ap" and now - t <= self.cfg.ap_lost_s}
        return self.pid == min(self.alive_aps | recent)

    def presence(self, p: Presence, now: float) -> Change | None:
        """Take in one liveliness change; None for roles the AP does not track (scanner, launcher)."""
        alive = self.alive_aps if p.role == "ap" else self.alive_robots if p.role == "robot" else None
        if alive is None:
            return None
        me = (p.role, p.pid) == ("ap", self.pid)
        if p.alive:
            came = p.pid not in alive and not me
            alive.add(p.pid)
            return Change(came=came, returned=self.gone_since.pop((p.role, p.pid), None) is not None)
        if me:
            return Change()
        alive.discard(p.pid)
        self.gone_since[(p.role, p.pid)] = now
        return Change(left=True)

    def gone_for(self, role: str, pid: int, now: float) -> float:
        """Seconds since a process's liveliness token vanished (0 while it is alive)."""
        t = self.gone_since.get((role, pid))
        return 0.0 if t is None else now - t

    def robot_lost(self, rid: int, now: float) -> bool:
        """A robot without a liveliness token for `robot_lost_s`: since its token vanished, or, for one this AP
        never saw alive (it died before this AP started), since this AP started."""
        if rid in self.alive_robots:
            return False
        since = self.gone_since.get(("robot", rid), self.started_at)
        return now - since > self.cfg.robot_lost_s

    def lost_aps(self, owners: set[int], now: float) -> set[int]:
        """The APs among `owners` gone past their grace time (`ap_lost_s`)."""
        return {a for a in owners if a not in self.alive_aps and self.gone_for("ap", a, now) > self.cfg.ap_lost_s}
