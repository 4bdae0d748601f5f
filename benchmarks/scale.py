"""Scale: whole missions (every role its own process) as the robot and AP counts grow, star against edge,
one mission at a time; prints one JSON object (and writes it with --out).

    nice -n 19 .venv/bin/python benchmarks/scale.py --sizes 8:2 --topologies star,edge --out scale-8.json
    nice -n 19 .venv/bin/python benchmarks/scale.py --sizes 8:2,32:4,128:8 --out scale.json
    nice -n 19 .venv/bin/python benchmarks/scale.py --sizes 32:4 --netns --out scale-netns.json     # root

A size ``R:A`` is R robots and A APs; victims = --victims-per-robot x R (default 3), stations = R. Per mission:

- ``radio_bytes_per_robot``: bytes the application handed Zenoh on the robot <-> AP link (both directions:
  the robots' and the APs' sends on that link profile), divided by the robots; ``robot_sent_bytes_mean`` /
  ``robot_received_bytes_mean``: what one robot sent and what was delivered to it (Zenoh fans a put out to
  every subscriber, so a receiver's count can grow with N while every sender's stays flat); with --netns
  also the veth bytes (both directions) of each robot's radio link;
- ``ap_cpu_s``: CPU seconds of each AP process (every thread: an edge AP routes in them), mean and max, and
  ``router_cpu_s``, the star's central router;
- ``dispatch_to_first_move_s``: from the first tasks message an AP sent a robot to that robot's first move,
  median and max (report.json ``timing``);
- ``start_to_first_dispatch_s`` (process start-up, grouping, allocation) and ``wall_s`` (to the mission's end);
- ``rss_mb``: the processes' peak resident memory, summed and per robot (shared library pages counted in every
  process); ``private_mb``: their private memory at the end (what each really adds);
  ``min_mem_available_mb``: the host's lowest MemAvailable while the mission ran; ``load_max``: the highest
  1-minute load average seen.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.launcher import DEFAULT_SPAWNER, SPAWNERS, prepare_launcher, run_mission_netns  # noqa: E402
from common.config import load_config  # noqa: E402
from common.errors import BjotError  # noqa: E402


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """'8:2,32:4' -> [(8, 2), (32, 4)]; ValueError naming the bad item."""
    out = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        robots, _, aps = item.partition(":")
        try:
            out.append((int(robots), int(aps or 1)))
        except ValueError:
            raise ValueError(f"--sizes item {item!r}: expected ROBOTS:APS, e.g. 32:4") from None
    return out


class HostWatch:
    """Samples the host's MemAvailable and load average every second while a mission runs."""

    def __init__(self) -> None:
        self.min_available_mb = float("inf")
        self.load_max = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            for line in Path("/proc/meminfo").read_text().splitlines():
                if line.startswith("MemAvailable:"):
                    self.min_available_mb = min(self.min_available_mb, int(line.split()[1]) / 1024.0)
            self.load_max = max(self.load_max, float(Path("/proc/loadavg").read_text().split()[0]))
            self._stop.wait(1.0)

    def __enter__(self) -> HostWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def _mean(values: Any) -> float | None:
    values = list(values)
    return round(statistics.mean(values), 1) if values else None


def summarize(report: dict[str, Any], host: HostWatch, topology: str) -> dict[str, Any]:
    """One row of the table from a mission's report.json."""
    ms = report["mission"]
    robots = ms["robots"]
    wireless = report["bytes"]["by_link"].get("wireless", {})
    procs = report["processes"]
    ap_cpu = [p["cpu_s"] for p in procs if p["role"] == "ap" and p.get("cpu_s") is not None]
    robot_rss = [p["max_rss_mb"] for p in procs if p["role"] == "robot" and p.get("max_rss_mb") is not None]
    robot_private = [p["private_mb"] for p in procs if p["role"] == "robot" and p.get("private_mb") is not None]
    timing = report.get("timing", {})
    first = timing.get("first_dispatch_mono")
    row: dict[str, Any] = {
        "topology": topology, "spawner": report.get("spawner"), "robots": robots, "aps": ms["aps"],
        "victims": ms["victims_total"],
        "completed": ms["completed"], "victims_rescued": ms["victims_rescued"],
        "stop_reason": report.get("stop_reason", ""), "wall_s": ms["wall_s"],
        "processes_reported": sum(1 for p in procs if p["reported"]), "processes": len(procs),
        "radio_bytes_per_robot": round(wireless.get("delivered", 0) / robots, 1),
        "radio_messages_per_robot": round(wireless.get("messages", 0) / robots, 1),
        # what each robot's radio carried at the application level: its sends and everything delivered to it
        "robot_sent_bytes_mean": _mean(p["app_bytes"]["sent"] for p in procs if p["role"] == "robot" and
                                       "app_bytes" in p),
        "robot_received_bytes_mean": _mean(p["app_bytes"]["received"] for p in procs if p["role"] == "robot" and
                                           "app_bytes" in p),
        "ap_received_bytes_mean": _mean(p["app_bytes"]["received"] for p in procs if p["role"] == "ap" and
                                        "app_bytes" in p),
        "ap_cpu_s_mean": round(statistics.mean(ap_cpu), 2) if ap_cpu else None,
        "ap_cpu_s_max": max(ap_cpu) if ap_cpu else None,
        "ap_cpu_s_per_robot": round(sum(ap_cpu) / robots, 3) if ap_cpu else None,
        "robot_cpu_s_mean": _mean(p["cpu_s"] for p in procs if p["role"] == "robot" and p.get("cpu_s") is not None),
        "cpu_s_total": round(sum(p.get("cpu_s") or 0.0 for p in procs), 1),
        "robots_in_first_plan": len((report.get("allocation", {}).get("plans") or [{}])[0].get("robots", [])),
        "router_cpu_s": report.get("router_cpu_s"),
        "dispatch_to_first_move_s_median": timing.get("median_dispatch_to_first_move_s"),
        "dispatch_to_first_move_s_max": timing.get("max_dispatch_to_first_move_s"),
        "robots_moved": len(timing.get("dispatch_to_first_move_s", {})),
        "start_to_first_dispatch_s": round(first - report["started_mono"], 2)
        if first is not None and report.get("started_mono") is not None else None,
        "rss_mb_total": round(sum(p["max_rss_mb"] or 0 for p in procs), 0),
        "rss_mb_per_robot": round(statistics.mean(robot_rss), 1) if robot_rss else None,
        "private_mb_per_robot": round(statistics.mean(robot_private), 1) if robot_private else None,
        "private_mb_total": round(sum(p.get("private_mb") or 0 for p in procs), 0),
        "min_mem_available_mb": round(host.min_available_mb, 0),
        "load_max": host.load_max,
    }
    if "netns" in report:
        radio = [link for link in report["netns"]["links"].values() if link["role"] == "robot"]
        row["veth_radio_bytes_per_robot"] = round(sum(link["tx_bytes"] + link["rx_bytes"] for link in radio)
                                                  / max(1, len(radio)), 1)
        cable = [link for link in report["netns"]["links"].values() if link["role"] == "ap"]
        row["veth_ap_link_bytes_per_ap"] = round(sum(link["tx_bytes"] + link["rx_bytes"] for link in cable)
                                                 / max(1, len(cable)), 1)
    return row


COLUMNS = (("topology", "topology"), ("spawner", "spawn"), ("robots", "robots"), ("aps", "APs"),
           ("completed", "complete"),
           ("robots_in_first_plan", "robots in 1st plan"), ("robots_moved", "robots that moved"),
           ("wall_s", "time to end s"), ("start_to_first_dispatch_s", "start to 1st dispatch s"),
           ("dispatch_to_first_move_s_median", "dispatch to 1st move s (median)"),
           ("dispatch_to_first_move_s_max", "(max)"), ("robot_sent_bytes_mean", "radio B sent / robot"),
           ("robot_received_bytes_mean", "radio B received / robot"), ("ap_cpu_s_mean", "AP CPU s (mean)"),
           ("ap_cpu_s_max", "(max)"), ("router_cpu_s", "star router CPU s"),
           ("robot_cpu_s_mean", "robot CPU s (mean)"), ("cpu_s_total", "CPU s, all processes"),
           ("private_mb_per_robot", "private MB / robot"), ("min_mem_available_mb", "host MemAvailable min MB"),
           ("load_max", "load max"))


def markdown(rows: list[dict[str, Any]]) -> str:
    """The rows as a markdown table (docs/scale.md)."""
    def cell(v: Any) -> str:
        return "-" if v is None else f"{v:g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(title for _, title in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(cell(r.get(key)) for key, _ in COLUMNS) + " |" for r in rows]
    return "\n".join(lines)


def run_one(robots: int, aps: int, topology: str, args: argparse.Namespace) -> dict[str, Any]:
    cfg = load_config(args.config, [f"robots={robots}", f"aps={aps}", f"victims={args.victims_per_robot * robots}",
                                    f"seed={args.seed}", f"timeout_s={args.timeout}", *args.set])
    run_dir = Path(args.runs) / f"{topology}-{robots}r{aps}a"
    started = time.monotonic()
    with HostWatch() as host:
        try:
            if args.netns:
                report = run_mission_netns(cfg, run_dir, quiet=True, topology=topology, spawner=args.spawn)
            else:
                report = prepare_launcher(cfg, run_dir, topology=topology, spawner=args.spawn).run()
        except BjotError as e:
            return {"topology": topology, "robots": robots, "aps": aps, "completed": False, "error": str(e),
                    "wall_s": round(time.monotonic() - started, 1), "min_mem_available_mb": host.min_available_mb}
    row = summarize(report, host, topology)
    row["run_dir"] = str(run_dir)
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="8:2,32:4,128:8", help="ROBOTS:APS,... (default 8:2,32:4,128:8)")
    p.add_argument("--topologies", default="star,edge")
    p.add_argument("--victims-per-robot", type=int, default=3)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--timeout", type=float, default=1800.0, help="each mission's timeout_s")
    p.add_argument("--config", help="a mission TOML to start from (default: the default mission)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--netns", action="store_true", help="every role in its own network namespace (root)")
    p.add_argument("--spawn", choices=SPAWNERS, default=DEFAULT_SPAWNER,
                   help="fork (default): roles forked from the warm fork server; exec: each a fresh interpreter")
    p.add_argument("--runs", default="runs/scale", help="folder of the run folders")
    p.add_argument("--out", help="also write the JSON here")
    p.add_argument("--markdown", nargs="+", metavar="JSON", help="print the rows of these --out files as a "
                                                                 "markdown table, run nothing")
    args = p.parse_args(argv)
    if args.markdown:
        print(markdown([r for f in args.markdown for r in json.loads(Path(f).read_text())["rows"]]))
        return 0
    try:
        sizes = parse_sizes(args.sizes)
    except ValueError as e:
        p.error(str(e))
    rows = []
    for robots, aps in sizes:
        for topology in [t.strip() for t in args.topologies.split(",") if t.strip()]:
            row = run_one(robots, aps, topology, args)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
            if args.out:  # after every mission: a later one may take the machine down
                Path(args.out).write_text(json.dumps({"netns": args.netns, "set": args.set, "rows": rows}, indent=2))
    print(json.dumps({"netns": args.netns, "set": args.set, "rows": rows}, indent=2))
    return 0 if all(r["completed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
