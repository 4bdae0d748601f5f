"""When a secured mission is complete: the launcher's own decision, never one AP's word (issue 24).

In a plain mission the lead AP's mission_complete ends the mission (the launcher sends its stop). In a secured one
an AP's credentials, or in the edge any AP process (its session is its router's, which no ACL filters), may put a
mission_complete on the control key, so the message is only a claim: the launcher ends the mission, with its own
signed stop, once the robots' own records confirm every victim rescued (`CompletionCheck`). Those records are, per
robot, its body's state file where the launcher can read it (`bjot up`: the robot saves it before it reports any
rescue, so a genuine mission_complete always finds it up to date), else the robot's latest status as the launcher
heard it on the robot's key (`bjot collect`; in the star the ACL lets only robot i's credentials put there).

A claim the records do not confirm is held, counted once per message (report.json `refused.control`), and checked
again as the mission goes on: a genuine mission then ends at its real completion; a mission whose lead gave victims
up ends at the stall watch (`stall_s` after the last rescue), not at the claim.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

from common import wire
from common.config import MissionConfig
from common.run_folder import robot_state_path
from common.state import RobotState

__all__ = ["RECHECK_S", "UNCONFIRMED", "CompletionCheck", "confirmed_rescues"]

#: How often a held claim is checked again against the robots' records (state files are read then).
RECHECK_S = 1.0
#: The refusal counted for a mission_complete the robots' own records do not (yet) confirm.
UNCONFIRMED = "mission_complete the robots' own records do not confirm (held)"


def _state_file_rescues(cfg: MissionConfig, rid: int) -> set[int] | None:
    if not cfg.output_dir:
        return None
    try:
        return {int(v) for v in RobotState.load(robot_state_path(cfg.output_dir, rid)).rescued}
    except (OSError, ValueError, TypeError):
        return None


def confirmed_rescues(cfg: MissionConfig, status: Mapping[int, wire.StatusMessage]) -> set[int]:
    """The victims the robots' own records hold: each robot's state file where readable, else its latest status as
    heard on its own key."""
    done: set[int] = set()
    for rid in range(cfg.robots):
        own = _state_file_rescues(cfg, rid)
        if own is None:
            st = status.get(rid)
            own = {int(v) for v in st.rescued} if st is not None else set()
        done |= own
    return {v for v in done if 0 <= v < cfg.victims}


class CompletionCheck:
    """A secured mission's mission_complete, weighed: `claim` a message heard, `confirmed` the one that ends the
    mission once the robots' records hold every victim (None until then)."""

    def __init__(self, cfg: MissionConfig, status: Mapping[int, wire.StatusMessage],
                 refuse: Callable[[str, str], None], clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.status = status
        self.refuse = refuse
        self.clock = clock
        self.pending: wire.ControlMessage | None = None  # the latest claim heard, not confirmed yet
        self._counted: set[tuple[int, int]] = set()  # (sender, seq) of claims counted as refused
        self._next_check = 0.0

    def claim(self, msg: wire.ControlMessage) -> wire.ControlMessage | None:
        """Weigh a mission_complete heard: itself if the records confirm it now, else None (held, counted)."""
        self.pending = msg
        self._next_check = 0.0
        return self.poll()

    def poll(self) -> wire.ControlMessage | None:
        """The held claim once the records confirm it (at most every RECHECK_S), else None."""
        msg = self.pending
        now = self.clock()
        if msg is None or now < self._next_check:
            return None
        self._next_check = now + RECHECK_S
        missing = self.missing()
        if not missing:
            self.pending = None
            return msg
        key = (int(msg.sender_id), int(msg.seq))
        if key not in self._counted:
            self._counted.add(key)
            self.refuse(UNCONFIRMED, f"{msg.sender_role} {msg.sender_id} seq {msg.seq}: victims {missing[:10]} "
                                     "not in the robots' records")
        return None

    def missing(self) -> list[int]:
        """The victims the robots' own records do not hold yet."""
        done = confirmed_rescues(self.cfg, self.status)
        return [v for v in range(self.cfg.victims) if v not in done]
