"""The robot's state file (where: `common.run_folder.robot_state_path`): its simulated body, saved before
every event.

One model for its writer (robot.process, which resumes a restarted robot from it) and its reader (the
report, which stands it in for a robot killed for good that sent no metrics).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel

__all__ = ["LegRecord", "RobotState"]


class LegRecord(BaseModel):
    """One walk from a start cell to a target (robot.executor.Leg)."""

    target_id: int
    start: tuple[int, int]
    goal: tuple[int, int]
    steps: int = 0
    length: float = 0.0
    reached: bool = False
    detour: bool = False


class RobotState(BaseModel):
    """The body (position, battery, odometry) and what it has done (rescues, charges, legs)."""

    position: tuple[int, int]
    battery: float
    steps: int
    distance: float
    energy_used: float
    rescued: list[int] = []
    charges: int = 0
    legs: list[LegRecord] = []

    def save(self, path: Path) -> None:
        """Write atomically (a temporary file, then a rename): a crash never leaves half a file."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(self.model_dump_json())
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> RobotState:
        """Read a state file; raises OSError (none) or ValueError (unreadable: pydantic's ValidationError is one)."""
        return cls.model_validate_json(path.read_text())
