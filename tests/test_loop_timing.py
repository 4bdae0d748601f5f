"""A role's own measure of its main loop (common/loop_timing.py), and the launcher's check of it (issue 24: no AP loop
stall over 1 s)."""

from __future__ import annotations

import math
import time

from app.collector_checks import _loop_timing
from common.loop_timing import STALL_MAX_S, STALL_WARN_S, LoopTiming


def test_gaps_are_weighed_between_turns_and_the_worst_is_kept() -> None:
    """A fake clock: turns 0.01, 0.3 and 1.2 s apart. The longest gap, the counts over 0.25 s and 1 s, and when the
    worst ended; on the fake clock no run-queue wait can be told apart, so the loop's own part is at most the gap."""
    now = [100.0]
    loop = LoopTiming(clock=lambda: now[0])
    for step in (0.01, 0.3, 1.2, 0.02):
        loop.turn()
        now[0] += step
    loop.turn()
    snap = loop.snapshot()
    assert snap["turns"] == 5 and math.isclose(snap["max_gap_s"], 1.2)
    assert snap["gaps_over_0_25_s"] == 2 and snap["gaps_over_1_s"] == 1
    assert snap["max_own_s"] <= snap["max_gap_s"] and snap["own_over_1_s"] <= 1
    assert STALL_WARN_S < STALL_MAX_S


def test_a_blocking_wait_on_the_loop_is_its_own_stall_and_cpu_is_counted() -> None:
    """A sleep (a blocking wait, as a query that never answers) is the loop's own: not a run-queue wait. A busy turn's
    CPU is measured on the loop's thread."""
    loop = LoopTiming()
    loop.turn()
    time.sleep(0.3)
    loop.turn()
    end = time.thread_time() + 0.05
    while time.thread_time() < end:
        pass
    loop.turn()
    snap = loop.snapshot()
    assert snap["max_own_s"] >= 0.25 and snap["own_over_0_25_s"] >= 1
    assert snap["max_turn_cpu_s"] >= 0.05
    assert snap["worst"]["gap_s"] >= snap["worst"]["own_s"] >= 0.25


def test_the_launcher_takes_a_loop_snapshot_and_refuses_anything_else() -> None:
    loop = LoopTiming()
    loop.turn()
    loop.turn()
    assert _loop_timing(loop.snapshot())
    for bad in ("fast", {"max_gap_s": "1"}, {"max_gap_s": -1.0}, {"max_gap_s": float("nan")},
                {"worst": {"gap_s": b"x"}}, {"worst": [1.0]}, {str(i): 0 for i in range(40)}):
        assert not _loop_timing(bad), bad
