"""Is a robot's claim possible? Each robot's reported positions form a trail of (steps, x, y) points; a robot
moves one cell (8-connected) per step, so between two reports `a` and `b` it can be at most
`steps_b - steps_a` cells (Chebyshev distance) from either. A status or event at a point the trail rules out
is a teleport, and a rescue of a victim the trail never came near is impossible. Pure logic, no I/O.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

__all__ = ["RESCUE_REACH", "RobotTrail", "chebyshev"]

#: A rescue happens on the victim's cell; one cell of slack covers a claim reported from next to it.
RESCUE_REACH = 1
#: Points kept per robot: a long mission's oldest reports go (their rescues were checked when they came).
TRAIL_POINTS = 4096


def chebyshev(a: tuple[int, int], b: tuple[int, int]) -> int:
    """Fewest 8-connected moves from a to b on an open grid: a lower bound on the steps between them."""
    return max(abs(a[0] - b[0]), abs(a[1] - b[1]))


@dataclass
class RobotTrail:
    """One robot's reported (steps, position) points, sorted by steps."""

    steps: list[int] = field(default_factory=list)
    points: list[tuple[int, int]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.steps)

    def consistent(self, steps: int, xy: tuple[int, int]) -> bool:
        """Whether a report of `xy` after `steps` steps fits the points around it."""
        i = bisect.bisect_left(self.steps, steps)
        if i > 0 and chebyshev(self.points[i - 1], xy) > steps - self.steps[i - 1]:
            return False
        if i < len(self.steps) and chebyshev(xy, self.points[i]) > self.steps[i] - steps:
            return False
        return True

    def add(self, steps: int, xy: tuple[int, int]) -> None:
        """Record a point (check it with `consistent` first)."""
        i = bisect.bisect_left(self.steps, steps)
        if i < len(self.steps) and self.steps[i] == steps:
            return
        self.steps.insert(i, steps)
        self.points.insert(i, xy)
        if len(self.steps) > TRAIL_POINTS:
            del self.steps[0], self.points[0]

    def passed_near(self, xy: tuple[int, int], reach: int = RESCUE_REACH) -> bool:
        """Whether the robot can have been within `reach` cells of `xy` between two of its reports (or at one)."""
        for i, p in enumerate(self.points):
            if chebyshev(p, xy) <= reach:
                return True
            if i + 1 < len(self.points):
                budget = self.steps[i + 1] - self.steps[i]
                if chebyshev(p, xy) + chebyshev(xy, self.points[i + 1]) <= budget + 2 * reach:
                    return True
        return False

    def last_steps(self) -> int | None:
        return self.steps[-1] if self.steps else None

    def reset(self) -> None:
        self.steps.clear()
        self.points.clear()
