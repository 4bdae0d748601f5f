"""Re-plan latency on the lead AP: victims come back (refused, a robot lost, taken back by the watchdog) and the AP
makes a new plan version by insertion into the plan in force (the anytime default), against a full re-allocation
of the remaining victims measured in the same process (nn2opt; MHDQN training with --mhdqn, as `pretrain-first`
did whenever every robot was done).

The real `APProcess` on the in-process fake bus (no network in the timing): the default mission's map, 6 robots
at their starts, the first plan made, then `--returned` victims handed back, `--repeats` times each.

    python benchmarks/replan_latency.py [--returned 1,10] [--repeats 15] [--mhdqn]

Prints JSON: per count, the median and max milliseconds of the insertion re-plan, and of the full re-allocation.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common import wire  # noqa: E402
from common.config import load_config  # noqa: E402
from edge.allocation import make_allocator  # noqa: E402
from edge.ap import APProcess  # noqa: E402
from edge.testing import lead_on_fake_bus  # noqa: E402


def lead_with_first_plan(seed: int) -> APProcess:
    cfg = load_config(overrides=["robots=6", "aps=1", "victims=48", f"seed={seed}", "mission=bench",
                                 'allocation.algorithm="nn2opt"', "model.upload=false",
                                 "allocation.further_training=false"])
    ap, _ = lead_on_fake_bus(cfg, robot_state=wire.RobotState.moving)
    ap.tick()
    assert ap.lead.view.plan is not None
    return ap


def main(argv: list[str] | None = None) -> int:
    ap_ = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap_.add_argument("--returned", default="1,10", help="comma-separated counts of victims handed back")
    ap_.add_argument("--repeats", type=int, default=15)
    ap_.add_argument("--seed", type=int, default=1)
    ap_.add_argument("--mhdqn", action="store_true", help="also time a full MHDQN re-allocation (tens of seconds)")
    args = ap_.parse_args(argv)
    logging.disable(logging.INFO)
    out: dict[str, object] = {"seed": args.seed, "repeats": args.repeats, "results": {}}
    rng = np.random.default_rng(args.seed)
    for k in (int(x) for x in args.returned.split(",")):
        insertion, full = [], []
        for _ in range(args.repeats):
            ap = lead_with_first_plan(args.seed)
            victims = [int(v) for v in rng.choice(ap.lead.view.state.remaining(), size=k, replace=False)]
            ap.lead.planner.returned = {v: "benchmark: handed back" for v in victims}
            t0 = time.perf_counter()
            ap.lead.planner.make("benchmark", time.monotonic(), quick=True)
            insertion.append((time.perf_counter() - t0) * 1e3)
            assert ap.lead.planner.plans[-1]["algorithm"] == "insertion"
            placed = {t for s in ap.lead.planner.plans[-1]["sequences"].values() for t in s}
            assert set(victims) <= placed, "a returned victim was not re-planned"
            # The baseline in the same process: a full re-allocation of every remaining victim.
            ap.lead.planner.returned = {v: "benchmark: handed back" for v in victims}
            ap.lead.view.plan = None  # forces the allocator's path
            t0 = time.perf_counter()
            ap.lead.planner.make("benchmark: full", time.monotonic())
            full.append((time.perf_counter() - t0) * 1e3)
        row = {"insertion_ms_median": round(statistics.median(insertion), 2),
               "insertion_ms_max": round(max(insertion), 2), "full_nn2opt_ms_median": round(statistics.median(full), 2)}
        row["speedup"] = round(row["full_nn2opt_ms_median"] / max(row["insertion_ms_median"], 1e-9), 1)
        out["results"][str(k)] = row  # type: ignore[index]
    if args.mhdqn:
        ap = lead_with_first_plan(args.seed)
        ap.lead.planner.allocator = make_allocator("mhdqn", seed=args.seed)
        ap.lead.view.plan = None
        t0 = time.perf_counter()
        ap.cfg.allocation.mode = "pretrain-first"
        ap.lead.planner.anytime = False
        ap.lead.planner.make("benchmark: full mhdqn", time.monotonic())
        out["full_mhdqn_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
