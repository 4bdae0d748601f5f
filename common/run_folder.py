"""Where the roles keep files in the run folder (RUN_DIR, the mission config's `output_dir`), in one place.

- `state/robot-<id>.json`: a robot's simulated body (common.state.RobotState), so a restarted robot resumes;
- `models/robot-<id>-v<version>.npz`: the exact weights a robot uploaded (simulation only), so the AP can
  report the error of what it rebuilt.

The launcher's own files (config.json, report.json, logs/, timeline.jsonl) are app's; the emulated radio cells
(cells/) are common.netem's.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["load_original", "original_path", "robot_state_path", "save_original"]

log = logging.getLogger("bjot.run_folder")


def robot_state_path(output_dir: str | Path, robot_id: int) -> Path:
    """Where robot `robot_id` of the run in `output_dir` keeps its state."""
    return Path(output_dir) / "state" / f"robot-{int(robot_id)}.json"


def original_path(output_dir: str | Path, robot_id: int, version: int) -> Path:
    """Where a robot's original weights of one model version are saved in the run folder."""
    return Path(output_dir) / "models" / f"robot-{int(robot_id)}-v{int(version)}.npz"


def save_original(output_dir: str | Path, robot_id: int, version: int, tensors: Mapping[str, np.ndarray]) -> Path:
    """Save the exact weights a robot uploads (simulation only; the AP computes weight_rmse against them)."""
    path = original_path(output_dir, robot_id, version)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **{name: np.asarray(value) for name, value in tensors.items()})
    os.replace(tmp, path)  # the AP may read it at any moment: it sees the whole file or none
    return path


def load_original(output_dir: str | Path | None, robot_id: int, version: int) -> dict[str, np.ndarray] | None:
    """The weights `save_original` wrote, or None when there is no such file (or it is unreadable).

    `np.load(allow_pickle=False)`: a run folder is data, never code."""
    if output_dir is None:
        return None
    path = original_path(output_dir, robot_id, version)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}
    except (OSError, ValueError) as e:
        log.warning("cannot read original weights %s: %s", path, e)
        return None
