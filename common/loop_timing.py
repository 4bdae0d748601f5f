"""How long a role's main loop went between two of its turns: the stall an attack (or a bug) can cause.

Each turn of `RoleProcess.run` (common/role.py) calls `LoopTiming.turn`. The wall gap between two turns is what the
loop's inbox waited; on a loaded machine part of it is only the kernel running other processes. So each gap is split:
`run_delay` (the loop thread's time waiting on a run queue, Linux schedstat: the load's share, which no message can
cause) and `own` (the rest: the loop's own CPU, and its blocking waits, its idle wait for the inbox included, at most
`RoleProcess.idle_wait_s`). Work done on the loop that should not be (a long computation, a query that waits on a
reply) shows in `own`; a busy machine alone does not. Where schedstat cannot be read, `own` is the wall gap.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

#: Gaps counted above these (seconds): the first a sign, the second the bound (issue 24: no AP loop stall over 1 s).
STALL_WARN_S = 0.25
STALL_MAX_S = 1.0


def _schedstat_reader() -> Callable[[], float | None]:
    """A reader of the calling thread's run-queue wait (seconds; Linux `/proc/thread-self/schedstat`, field 2), or
    one that returns None where there is none. The file stays open: one pread a turn."""
    try:
        fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
    except OSError:
        return lambda: None

    def read() -> float | None:
        try:
            return int(os.pread(fd, 64, 0).split()[1]) / 1e9
        except (OSError, ValueError, IndexError):
            return None

    return read


class LoopTiming:
    """The gaps between the turns of one thread's loop: the longest, how many passed `STALL_WARN_S` and
    `STALL_MAX_S`, the same for the loop's own part of each gap (the gap less its run-queue wait), the most CPU one
    turn took, and when the worst one came. `turn` must be called from the loop's thread."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.started = clock()
        self.turns = 0
        self.max_gap_s = 0.0
        self.max_own_s = 0.0
        self.max_turn_cpu_s = 0.0
        self.gaps_over_warn = self.gaps_over_max = 0
        self.own_over_warn = self.own_over_max = 0
        self.worst: dict[str, float] = {}
        self._delay: Callable[[], float | None] | None = None
        self._last: tuple[float, float, float | None] | None = None  # (wall, thread cpu, run delay) at the last turn

    def turn(self) -> None:
        """A turn of the loop begins: the gap since the last one is weighed."""
        if self._delay is None:
            self._delay = _schedstat_reader()  # opened on the loop's own thread
        now, cpu, delay = self.clock(), time.thread_time(), self._delay()
        last, self._last = self._last, (now, cpu, delay)
        self.turns += 1
        if last is None:
            return
        gap, used = max(0.0, now - last[0]), max(0.0, cpu - last[1])
        waited = max(0.0, delay - last[2]) if delay is not None and last[2] is not None else 0.0
        own = max(0.0, gap - waited)
        self.max_turn_cpu_s = max(self.max_turn_cpu_s, used)
        self.gaps_over_warn += gap > STALL_WARN_S
        self.gaps_over_max += gap > STALL_MAX_S
        self.own_over_warn += own > STALL_WARN_S
        self.own_over_max += own > STALL_MAX_S
        self.max_gap_s = max(self.max_gap_s, gap)
        if own >= self.max_own_s:
            self.max_own_s = own
            # `at_mono`: when it ended on the clock (time.monotonic: the host's, which the other roles' times use)
            self.worst = {"at_s": round(now - self.started, 3), "at_mono": round(now, 3), "gap_s": round(gap, 4),
                          "own_s": round(own, 4), "cpu_s": round(used, 4), "run_delay_s": round(waited, 4)}

    def snapshot(self) -> dict[str, Any]:
        """For the role's final report (`loop`): every value a finite number, `worst` included."""
        return {"turns": self.turns, "max_gap_s": round(self.max_gap_s, 4), "max_own_s": round(self.max_own_s, 4),
                "max_turn_cpu_s": round(self.max_turn_cpu_s, 4),
                "gaps_over_0_25_s": self.gaps_over_warn, "gaps_over_1_s": self.gaps_over_max,
                "own_over_0_25_s": self.own_over_warn, "own_over_1_s": self.own_over_max,
                "run_delay_known": self._delay is not None and self._last is not None and self._last[2] is not None,
                "worst": dict(self.worst)}
