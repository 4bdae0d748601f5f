"""What `bjot up --secure` costs: the same mission (same seed, each run with its own unique mission id) plain
and secured (per-run CA, TLS + usrpwd + ACL, one user per process), in the star topology (one secured
router) and in the default edge topology (every AP's router secured), one after the other; prints JSON with
each run's wall time, outcome, the bytes on the wire, and whether the first plans are identical (the
mission id feeds no RNG, so a seed gives the same plan whatever the id).

    .venv/bin/python benchmarks/secure_overhead.py                          # 3 robots, 1 AP, 8 victims
    .venv/bin/python benchmarks/secure_overhead.py --readme                 # the README's mission
    .venv/bin/python benchmarks/secure_overhead.py --set robot.step_delay_s=0 --repeat 2
"""

from __future__ import annotations

import argparse
import json
import secrets
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.launcher import run_mission  # noqa: E402
from common.config import load_config  # noqa: E402

SMALL = ["robots=3", "aps=1", "victims=8", "world.size=24", "seed=1", 'allocation.algorithm="greedy"']
README = ["robots=6", "aps=2", "victims=48", "seed=1"]


def one(overrides: list[str], secure: bool, out: Path, topology: str = "star") -> dict[str, Any]:
    cfg = load_config(overrides=[*overrides, f"mission=m1-{secrets.token_hex(4)}"])
    t0 = time.monotonic()
    report = run_mission(cfg, run_dir=out / f"{'secure' if secure else 'plain'}-{topology}-{cfg.mission}",
                         live=False, quiet=True, secure=secure, topology=topology)
    ms = report["mission"]
    plans = report["allocation"]["plans"]
    return {"secure": secure, "topology": topology, "mission": cfg.mission, "completed": ms["completed"],
            "victims_rescued": ms["victims_rescued"], "victims_total": ms["victims_total"],
            "wall_s": ms["wall_s"], "up_s": round(time.monotonic() - t0, 2), "stop_reason": report["stop_reason"],
            "bytes_delivered": sum(c["delivered"] for c in report["bytes"]["by_link"].values()),
            "first_plan": plans[0].get("sequences") if plans else None, "refused": report["refused"]["total"],
            "security": report.get("security")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", action="store_true", help="the README's mission (6 robots, 2 APs, 48 victims)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="bjot-secure-overhead-"))
    overrides = [*(README if args.readme else SMALL), *args.set]
    runs = [one(overrides, secure, out, topo) for _ in range(args.repeat)
            for secure, topo in ((False, "star"), (True, "star"), (False, "edge"), (True, "edge"))]

    def walls(secure: bool, topo: str) -> list[float]:
        return [r["wall_s"] for r in runs if r["secure"] == secure and r["topology"] == topo]

    result = {
        "mission": overrides, "runs": [{k: v for k, v in r.items() if k != "first_plan"} for r in runs],
        **{f"{'secure' if sec else 'plain'}_{topo}_wall_s": walls(sec, topo)
           for topo in ("star", "edge") for sec in (False, True)},
        **{f"secure_over_plain_{topo}": round(sum(walls(True, topo)) / sum(walls(False, topo)), 3)
           for topo in ("star", "edge")},
        "same_first_plan": all(r["first_plan"] == runs[0]["first_plan"] for r in runs),
        "run_folders": str(out),
    }
    print(json.dumps(result, indent=1))
    return 0 if all(r["completed"] for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
