"""Checks on well-formed messages that a credential can still lie in: plausible version and sequence steps,
ids in range, keys that match the ids inside the message, and a count of everything refused.

A message that decodes is not yet true: a robot's own credentials may claim rescues it never made, a
client on a plain router may send any id or version. Every role refuses such messages here, counts
them per message type and reason (the final report's `refused`), and says so at warning level, at
most once a second per reason so that a flood cannot flood the log. Pure logic, no I/O.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from typing import Any

__all__ = ["MAX_SEQ_STEP", "MAX_VERSION", "MAX_VERSION_STEP", "Refusals", "id_in_key", "merge_refusals", "next_version",
           "plausible_step"]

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
