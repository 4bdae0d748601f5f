"""Checks on well-formed messages that a credential can still lie in: plausible version and sequence steps,
ids in range, keys that match the ids inside the message, and a count of everything refused.

A message that decodes is not yet true: a robot's own credentials may claim rescues it never made, a
client on a plain router may send any id or version. Every role refuses such messages here, counts
them per message type and reason (the final report's `refused`), and says so at warning level, at
most once a second per reason so that a flood cannot flood the log. Pure logic, no I/O.
"""

from __future__ import annotations

import logging
import math
import time
from collections import defaultdict
from typing import Any

__all__ = ["FRESH", "LATE", "MAX_SEQ_STEP", "MAX_VERSION", "MAX_VERSION_STEP", "REPLAY_WINDOW", "RESTART", "Refusals",
           "ReplayGuard", "id_in_key", "merge_refusals", "next_version", "plausible_step"]

#: A new allocation version may be at most this far ahead of the highest one known (versions rise by one per
#: plan; a receiver may have missed a few). A forged 2^32-1 never takes over.
MAX_VERSION_STEP = 1000
#: The highest allocation version any role accepts or makes: far below the wire's 2^32-1, so that no +1 on an
#: accepted version can overflow the field.
MAX_VERSION = 2**31
#: A status sequence number may be at most this far ahead of the last one (an outage of minutes loses a few
#: hundred): a forged 2^32-1 cannot make every later genuine status look old.
MAX_SEQ_STEP = 1000

log = logging.getLogger("bjot.trust")


def plausible_step(new: int, known: int | None, max_step: int, limit: int = MAX_VERSION) -> bool:
    """Whether `new` may follow `known` (None: nothing known yet): strictly higher, at most `max_step` ahead
    and at most `limit`."""
    if new > limit:
        return False
    if known is None:
        return new <= max_step
    return known < new <= known + max_step


def next_version(version: int | None) -> int | None:
    """The version after `version` (None: the first, 1), or None where it would pass MAX_VERSION."""
    nxt = 1 if version is None else version + 1
    return nxt if nxt <= MAX_VERSION else None


def id_in_key(key: str, after: str) -> int | None:
    """The integer chunk that follows the chunk `after` in a key (`.../robot/3/status`, 'robot' -> 3), or None."""
    parts = key.split("/")
    for i, part in enumerate(parts[:-1]):
        if part == after:
            try:
                return int(parts[i + 1])
            except ValueError:
                return None
    return None


class Refusals:
    """Refused well-formed messages, counted per (message type, reason), logged at warning level, rate-limited."""

    def __init__(self, who: str, log_every_s: float = 1.0) -> None:
        self.who = who
        self.log_every_s = log_every_s
        self.counts: dict[tuple[str, str], int] = defaultdict(int)
        self._logged_at: dict[tuple[str, str], float] = {}
        self._since_log: dict[tuple[str, str], int] = defaultdict(int)

    def refuse(self, msg_type: str, reason: str, detail: str = "") -> None:
        """Count one refused `msg_type` message for `reason` (a short fixed phrase: the counter's name)."""
        key = (msg_type, reason)
        self.counts[key] += 1
        self._since_log[key] += 1
        now = time.monotonic()
        if now - self._logged_at.get(key, -1e9) >= self.log_every_s:
            more = self._since_log[key] - 1
            log.warning("%s: refused %s: %s%s%s", self.who, msg_type, reason, f" ({detail})" if detail else "",
                        f" (+{more} more since the last report)" if more else "")
            self._logged_at[key] = now
            self._since_log[key] = 0

    def total(self) -> int:
        return sum(self.counts.values())

    def snapshot(self) -> dict[str, dict[str, int]]:
        """{message type: {reason: count}} for the final report."""
        out: dict[str, dict[str, int]] = {}
        for (msg_type, reason), n in sorted(self.counts.items()):
            out.setdefault(msg_type, {})[reason] = n
        return out


def merge_refusals(snapshots: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """The sum of several `Refusals.snapshot()`s."""
    out: dict[str, dict[str, int]] = {}
    for snap in snapshots:
        for msg_type, reasons in (snap or {}).items():
            for reason, n in reasons.items():
                out.setdefault(msg_type, {})[reason] = out.get(msg_type, {}).get(reason, 0) + int(n)
    return out


#: How many sequence numbers below the highest one heard a `ReplayGuard` still takes (once each): events that
#: came out of order; older ones are refused. One bit each: a robot's stream costs a few machine words.
REPLAY_WINDOW = 256
#: `ReplayGuard.check` verdicts that take the report (anything else is a refusal's counter name).
FRESH, LATE, RESTART = "fresh", "late", "restart"


class ReplayGuard:
    """A secured mission's check that a robot's signed report (status or event) was not heard before, in bounded
    memory: per (sender, stream) the highest `seq` heard with its signing time, the signing time of the first
    report of the robot's current process, and a bitmask of the `window` numbers below the highest.

    A robot process numbers its reports 0, 1, ... and signs each with a strictly rising `signed_at`
    (common/signing.py), so, for a report whose signature is already checked:
    - seq above the highest, signed later: new (`FRESH`);
    - seq at or below the highest, signed later than everything heard: the robot's process restarted and numbers
      afresh (`RESTART`; the stream starts over);
    - seq below the highest, signed earlier, within the window and not heard, by the current process: a report
      that came out of order (`LATE`, taken once; with `window` 0, as for statuses, none is);
    - otherwise a replay, refused: heard already (`"replayed"`), older than the window (`"older than the last
      heard"`), signed before the first report of a process heard to restart (`"from an earlier robot process"`),
      or a number above the highest signed earlier than it (`"sequence and signing time disagree"`: an earlier
      process's). Where the receiver joined a process mid-stream (its first report heard was not a restart),
      where that process began is unknown: a report of an earlier process, still within REPORT_MAX_AGE_S and
      the window and never heard here, is taken as late (it is genuine, only old; the content checks follow).

    Memory: one small record per (sender, stream); the caller checks the sender is one of the mission's before
    (`robot id outside the mission`), so network input cannot add entries beyond robots x streams."""

    def __init__(self, window: int = REPLAY_WINDOW) -> None:
        self.window = window
        self._streams: dict[tuple[int, str], list[Any]] = {}  # -> [first_at, top_seq, top_at, seen bits]

    def check(self, sender: int, stream: str, seq: int, signed_at: float) -> str:
        """The verdict on one report (FRESH, LATE or RESTART: taken and noted; else the refusal's reason)."""
        key = (int(sender), stream)
        rec = self._streams.get(key)
        seq = int(seq)
        if rec is None:
            # joined mid-stream: where this process began is unknown, so an earlier report of it may still come
            self._streams[key] = [-math.inf, seq, signed_at, 1]
            return FRESH
        first_at, top_seq, top_at, seen = rec
        if seq > top_seq:
            if signed_at <= top_at:
                return "sequence and signing time disagree"
            shift = seq - top_seq
            rec[1], rec[2], rec[3] = seq, signed_at, ((seen << shift) | 1) & ((1 << (self.window + 1)) - 1)
            return FRESH
        if signed_at > top_at:
            self._streams[key] = [signed_at, seq, signed_at, 1]
            return RESTART
        if signed_at < first_at:
            return "from an earlier robot process"
        back = top_seq - seq
        if back > self.window:
            return "older than the last heard"
        if seen >> back & 1:
            return "replayed"
        rec[3] = seen | (1 << back)
        return LATE

    def forget(self, sender: int) -> None:
        """Drop what is known of `sender` (every stream)."""
        for key in [k for k in self._streams if k[0] == sender]:
            del self._streams[key]

    def __len__(self) -> int:
        return len(self._streams)
