"""Degraded links: whole missions (`run_mission`, real processes over Zenoh) on a 50 kbit/s wireless link
under Bernoulli loss 0-60 % and two Gilbert-Elliott burst profiles. Outside CI; prints a table and JSON.

    .venv/bin/python benchmarks/loss_sweep.py                 # 6 robots, 2 APs, 48 victims, 48x48 map
    .venv/bin/python benchmarks/loss_sweep.py --quick         # 3 robots, 2 APs, 12 victims, 24x24 map
    .venv/bin/python benchmarks/loss_sweep.py --only bern30 ge-long --out runs/loss-sweep
    .venv/bin/python benchmarks/loss_sweep.py --also-bernoulli 80 90 95      # only these: where does it break?

Per profile: completed, victims rescued, robots out of energy, the victims not reached and why
(report.json `mission.victims_missed`), wall time, wireless bytes offered / dropped (and messages), and,
when the mission did not complete, a diagnosis read from the run folder (stop reason, process exit codes,
warnings and errors in the role logs). Each run folder stays under --out for `bjot report`.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.launcher import run_mission  # noqa: E402
from common.config import load_config  # noqa: E402

#: name -> --set overrides of links.wireless.loss
PROFILES: dict[str, list[str]] = {
    **{f"bern{p:02d}": ([f"links.wireless.loss.p={p / 100}"] if p else []) for p in (0, 10, 20, 30, 40, 50, 60)},
    # Gilbert-Elliott, loss only in the bad state: mean burst 1/p_bad_to_good, stationary loss p_gb/(p_gb+p_bg)
    "ge-short": ['links.wireless.loss.model="gilbert_elliott"', "links.wireless.loss.p_good_to_bad=0.05",
                 "links.wireless.loss.p_bad_to_good=0.5"],  # bursts of 2, 9.1 % loss
    "ge-long": ['links.wireless.loss.model="gilbert_elliott"', "links.wireless.loss.p_good_to_bad=0.05",
                "links.wireless.loss.p_bad_to_good=0.1"],  # bursts of 10, 33 % loss
}  # fmt: skip
GE_EXPECTED = {"ge-short": (2.0, 0.05 / 0.55), "ge-long": (10.0, 0.05 / 0.15)}

_LOG_LINE = re.compile(r" (WARNING|ERROR|CRITICAL) ")


def mission_overrides(args: argparse.Namespace) -> list[str]:
    if args.quick:
        size = ["robots=3", "aps=2", "victims=12", "world.size=24"]
    else:
        size = [f"robots={args.robots}", f"aps={args.aps}", f"victims={args.victims}", f"world.size={args.map_size}"]
    return [*size, f"seed={args.seed}", f"timeout_s={args.timeout}", "join_timeout_s=30",
            f"links.wireless.bandwidth_kbps={args.kbps}", f"links.wireless.latency_ms={args.latency_ms}",
            *args.set]


def diagnose(run_dir: Path, report: dict[str, Any], max_lines: int = 12) -> dict[str, Any]:
    """Why a mission did not complete: stop reason, exits, the AP's give-up reasons, log warnings/errors."""
    logs: dict[str, list[str]] = {}
    for log in sorted((run_dir / "logs").glob("*.log")):
        lines = [ln.rstrip() for ln in log.read_text(errors="replace").splitlines()
                 if _LOG_LINE.search(ln) or "Traceback" in ln]
        if lines:
            more = [f"... {len(lines) - max_lines} more"] if len(lines) > max_lines else []
            logs[log.stem] = lines[:max_lines] + more
    return {
        "stop_reason": report.get("stop_reason"),
        "exits": {f"{p['role']}-{p['id']}": p.get("exit_code") for p in report["processes"] if p.get("exit_code")},
        "not_reported": [f"{p['role']}-{p['id']}" for p in report["processes"] if not p.get("reported")],
        "robot_states": {r["id"]: {"battery": r.get("battery"), "out_of_energy": r.get("out_of_energy"),
                                   "rescued": len(r.get("rescued", []))} for r in report.get("robots", [])},
        "log_warnings": logs,
    }


def run_profile(name: str, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    cfg = load_config(overrides=[*mission_overrides(args), *PROFILES[name]])
    run_dir = out / name
    t0 = time.monotonic()
    report = run_mission(cfg, run_dir=run_dir, live=False, quiet=True)
    ms = report["mission"]
    wl = report["bytes"]["by_link"].get("wireless", {})
    row: dict[str, Any] = {
        "profile": name,
        "loss": cfg.links["wireless"].loss.model_dump(),
        "completed": ms["completed"],
        "victims_rescued": ms["victims_rescued"],
        "victims_total": ms["victims_total"],
        "robots_out_of_energy": ms["robots_out_of_energy"],
        "victims_missed": ms["victims_missed"],
        "duplicate_rescues": ms.get("duplicate_rescues", 0),
        "wall_s": ms["wall_s"],
        "run_s": round(time.monotonic() - t0, 1),
        "wireless_offered_bytes": wl.get("offered", 0),
        "wireless_dropped_bytes": wl.get("dropped", 0),
        "wireless_messages": wl.get("messages", 0),
        "wireless_messages_dropped": wl.get("messages_dropped", 0),
        "wireless_dropped_by_reason": wl.get("messages_dropped_by_reason", {}),
        "measured_loss": round(wl["messages_dropped"] / wl["messages"], 3) if wl.get("messages") else None,
        "bytes_balance_problems": report.get("bytes_balance_problems", []),
        "stop_reason": report.get("stop_reason"),
        "run_dir": str(run_dir),
    }
    if not ms["completed"] or ms["robots_out_of_energy"]:
        row["diagnosis"] = diagnose(run_dir, report)
    return row


def table(rows: list[dict[str, Any]]) -> str:
    head = (f"{'profile':<10}{'loss':>7}{'done':>6}{'rescued':>9}{'out of E':>9}{'wall s':>8}{'offered B':>11}"
            f"{'dropped B':>11}{'msgs':>7}{'lost':>6}  missed")
    lines = [head, "-" * len(head)]
    for r in rows:
        missed = ", ".join(f"{v}: {why}" for v, why in list(r["victims_missed"].items())[:3])
        if len(r["victims_missed"]) > 3:
            missed += f", ... ({len(r['victims_missed'])} in all)"
        loss = f"{r['measured_loss']:.0%}" if r["measured_loss"] is not None else "-"
        lines.append(
            f"{r['profile']:<10}{loss:>7}{'yes' if r['completed'] else 'NO':>6}"
            f"{r['victims_rescued']:>5}/{r['victims_total']:<3}{r['robots_out_of_energy']:>9}{r['wall_s']:>8.1f}"
            f"{r['wireless_offered_bytes']:>11}{r['wireless_dropped_bytes']:>11}{r['wireless_messages']:>7}"
            f"{r['wireless_messages_dropped']:>6}  {missed or '-'}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="3 robots, 2 APs, 12 victims, 24x24 map")
    p.add_argument("--robots", type=int, default=6)
    p.add_argument("--aps", type=int, default=2)
    p.add_argument("--victims", type=int, default=48)
    p.add_argument("--map-size", type=int, default=48)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--kbps", type=float, default=50.0, help="wireless bandwidth, kbit/s")
    p.add_argument("--latency-ms", type=float, default=20.0, help="wireless one-way latency")
    p.add_argument("--timeout", type=float, default=600.0, help="each mission's wall-time limit, s")
    p.add_argument("--only", nargs="+", choices=sorted(PROFILES), help="run these profiles only")
    p.add_argument("--also-bernoulli", nargs="+", type=int, default=[], metavar="PERCENT",
                   help="add Bernoulli profiles beyond the sweep, e.g. 80 90 (to find where missions break)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra config override")
    p.add_argument("--out", default="runs/loss-sweep", help="folder for the run folders and sweep.json")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(args.only or ([] if args.also_bernoulli else PROFILES))
    for pct in args.also_bernoulli:
        PROFILES[f"bern{pct:02d}"] = [f"links.wireless.loss.p={pct / 100}"]
        names.append(f"bern{pct:02d}")
    rows = []
    for name in names:
        print(f"[loss_sweep] {name} ...", file=sys.stderr, flush=True)
        rows.append(run_profile(name, args, out))
        print(table(rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
    result = {"overrides": mission_overrides(args), "profiles": PROFILES, "ge_expected": GE_EXPECTED, "runs": rows}
    stem = "sweep" if not (args.only or args.also_bernoulli) else "sweep-" + "-".join(names)
    (out / f"{stem}.json").write_text(json.dumps(result, indent=2) + "\n")
    print(table(rows))
    print(json.dumps(result, indent=2))
    return 0 if all(r["completed"] and not r["robots_out_of_energy"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
