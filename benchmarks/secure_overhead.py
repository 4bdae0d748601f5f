"""What `bjot up --secure` costs: the same mission (same seed, each run with its own unique mission id) plain
and secured (per-run CA, TLS + usrpwd + ACL, one user per process), in the star topology (one secured
router) and in the default edge topology (every AP's router secured), one after the other; prints JSON with
each run's wall time, outcome, the bytes on the wire, and whether the first plans are identical (the
mission id feeds no RNG, so a seed gives the same plan whatever the id).

    .venv/bin/python benchmarks/secure_overhead.py                          # 3 robots, 1 AP, 8 victims
    .venv/bin/python benchmarks/secure_overhead.py --readme                 # the README's mission
    .venv/bin/python benchmarks/secure_overhead.py --set robot.step_delay_s=0 --repeat 2
    .venv/bin/python benchmarks/secure_overhead.py --messages               # per status / event: bytes, sign, verify

`--messages` runs no mission: what signing a robot's statuses and events (common/signing.py) costs each one, the
bytes on the wire plain and signed, and the time to sign (what the robot adds per message) and to verify (what
each AP and the launcher add per message heard), medians of `--count` runs on this machine.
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


def _median_us(fn: Any, count: int) -> float:
    times = []
    for _ in range(count):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(sorted(times)[len(times) // 2] * 1e6, 1)


def message_costs(count: int = 2000) -> dict[str, Any]:
    """Bytes per status and per event, plain and signed, and the time to sign and verify one (medians, µs)."""
    import numpy as np

    from common import wire
    from common.keys import Keys
    from common.signing import MissionSigning, generate_keys

    keys, mission = generate_keys("m1", 3), "m1"
    robot, ap = MissionSigning.from_keys(keys, "robot", 1), MissionSigning.from_keys(keys, "ap", 0)
    k = Keys(mission)
    # a mid-mission status (4 victims rescued) and a rescue event, as robot 1 sends them
    status = wire.StatusMessage(robot_id=1, seq=412, x=131, y=87, battery=63.25, state="moving", task_index=5,
                                allocation_version=3, steps=2318, energy_used=2540.5,
                                rescued=np.array([3, 9, 17, 40], dtype=np.uint16))
    event = wire.EventMessage(robot_id=1, seq=37, kind="rescued", target_id=17, x=131, y=87, battery=63.25,
                              steps=2318, path_length=2290.4, time_s=118.25)
    out: dict[str, Any] = {"count": count}
    for name, msg, key in (("status", status, k.status(1)), ("event", event, k.event(1))):
        signed = robot.sign_report(msg, key)
        data = wire.encode(signed)
        assert ap.report_refusal(wire.decode(data), key) is None
        out[name] = {
            "plain_bytes": len(wire.encode(msg)), "signed_bytes": len(data),
            "encode_plain_us": _median_us(lambda m=msg: wire.encode(m), count),
            "sign_us": _median_us(lambda m=msg, kk=key: wire.encode(robot.sign_report(m, kk)), count),
            "decode_signed_us": _median_us(lambda d=data: wire.decode(d), count),
            "verify_us": _median_us(lambda m=signed, kk=key: ap.report_refusal(m, kk), count),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", action="store_true", help="the README's mission (6 robots, 2 APs, 48 victims)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--messages", action="store_true",
                        help="no mission: bytes and sign / verify time per status and event")
    parser.add_argument("--count", type=int, default=2000, help="--messages: runs per median")
    args = parser.parse_args(argv)
    if args.messages:
        print(json.dumps(message_costs(args.count), indent=1))
        return 0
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
