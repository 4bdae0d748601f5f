"""What a robot's executor records: the events the AP hears about and the legs it walked (pure data)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class RobotEvent:
    """Something the AP should hear about (becomes an EventMessage on the wire)."""

    kind: str  # arrived, rescued, charged, stuck, unreachable, sequence_done
    target_id: int
    position: tuple[int, int]
    battery: float
    steps: int
    path_length: float = 0.0
    reason: str = ""
    #: For a refusal: its code (REFUSAL_REASONS), the energy the robot computed it needed, its way home.
    code: str = "none"
    need: float = 0.0
    home: float = 0.0


@dataclass
class Leg:
    """One walk from a start cell to a target (for path-quality metrics)."""

    target_id: int
    start: tuple[int, int]
    goal: tuple[int, int]
    steps: int = 0
    length: float = 0.0
    reached: bool = False
    detour: bool = False


def finite(value: float, cap: float = 65_535.0) -> float:
    """Numbers for the wire and the report: an unknown or infinite distance travels as `cap`."""
    return cap if not math.isfinite(value) else round(float(value), 3)
