"""A fake clock for role logic that takes time as an input: `clock()` is whatever the test says it is."""

from __future__ import annotations


class FakeClock:
    """Callable like `time.monotonic`; moves only when told (`advance`, or setting `now`)."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = float(start)

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> float:
        """Move on by `seconds` (>= 0); the new time."""
        if seconds < 0:
            raise ValueError(f"a clock does not go back ({seconds} s)")
        self.now += seconds
        return self.now
