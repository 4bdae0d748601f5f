"""A whole mission's walked / planned, split like `energy_stress.py`'s walk_breakdown; prints JSON, one row per run.

    python benchmarks/mission_walk_breakdown.py RUN_DIR [RUN_DIR ...]

RUN_DIR is a mission's output folder (`bjot up --out`, or `runs/NAME` under a mission matrix's `--out`): it reads
`report.json`, `config.json` and `legs.csv`, and rebuilds the true map from the config. Shares of the first plan's
estimate (`allocation.estimated_travel`), adding up to walked / planned: `plan_on_true_map` (the first plan's routes
on the true map), `extra_stops` (legs that ended at their target, at their true shortest length, less those routes:
stops, hops, retries, and routes that later plans changed, so it can be negative), `execution` (those legs as walked,
less their true shortest length) and `failed_attempts` (the rest of the walk: legs that did not end at their target
and the walks home after them).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

from common.config import MissionConfig  # noqa: E402
from common.world import build_world, distance_field  # noqa: E402


def breakdown(run: Path) -> dict[str, Any]:
    """The split for one run folder; raises ValueError with a one-line reason when the folder lacks what it needs."""
    try:
        report = json.loads((run / "report.json").read_text())
        cfg = MissionConfig.model_validate(json.loads((run / "config.json").read_text()))
        legs = list(csv.DictReader((run / "legs.csv").open()))
    except (OSError, ValueError) as e:
        raise ValueError(f"{run}: not a mission run folder ({e})") from e
    allocation, mission = report.get("allocation", {}), report.get("mission", {})
    planned = float(allocation.get("estimated_travel") or 0.0)
    walked = float(allocation.get("total_travel") or 0.0)
    on_true = mission.get("first_plan_on_true_map")
    if planned <= 0 or on_true is None:
        raise ValueError(f"{run}: the report has no first-plan estimate or no true-map cost of it")
    world = build_world(cfg)
    targets = world.targets()
    fields: dict[int, np.ndarray] = {}
    reached_walked = reached_optimal = 0.0
    for leg in legs:
        if leg["reached"] != "True":
            continue
        t = int(leg["target"])
        if t not in fields:
            fields[t] = distance_field(world.grid, [tuple(map(int, targets[t]))], corner_cutting=world.corner_cutting)
        reached_walked += float(leg["length"])
        reached_optimal += float(fields[t][int(leg["start_y"]), int(leg["start_x"])])
    return {"run": run.name, "walked_over_planned": round(walked / planned, 4),
            "plan_on_true_map": round(float(on_true) / planned, 4),
            "extra_stops": round((reached_optimal - float(on_true)) / planned, 4),
            "execution": round((reached_walked - reached_optimal) / planned, 4),
            "failed_attempts": round((walked - reached_walked) / planned, 4)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="mission run folders")
    args = ap.parse_args(argv)
    rows = []
    for run in args.runs:
        try:
            rows.append(breakdown(run))
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
