#!/usr/bin/env python3
"""Multi-host on one box (root): every role in its own network namespace, links shaped by tc tbf.

    deploy/netns.py up [bjot up flags]         = `bjot up --netns ...`: a whole mission, report.json with
                                                 the veth counters beside the application's byte counts
    deploy/netns.py bench [--rate-kbit 2000 --bytes 600000 --chunk 1024]
                                               time a Zenoh put stream (a model upload) through one
                                               tbf-limited veth against bytes / rate
    deploy/netns.py list                       namespaces of bjot runs (bjot<pid>-*)
    deploy/netns.py cleanup                    delete those left by runs whose launcher died

The topology and its teardown live in `common.netns` (`run_in_netns`); see docs/deploy.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from common.netns import NS_PREFIX, NodeSpec, cleanup_stale, list_namespaces, run_in_netns  # noqa: E402

PROBE = str(ROOT / "deploy" / "probe.py")
ZENOH_BASE = ["--cfg", "scouting/multicast/enabled:false", "--cfg", "transport/shared_memory/enabled:false"]


def _event(proc: subprocess.Popen[str], event: str, timeout: float) -> dict[str, Any]:
    end = time.monotonic() + timeout
    assert proc.stdout is not None
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"probe exited (rc={proc.poll()}) before {event!r}")
        msg = json.loads(line)
        if msg["event"] == event:
            return msg
    raise RuntimeError(f"no {event!r} within {timeout} s")


def bench(rate_kbit: float, n_bytes: int, chunk: int, port: int = 7447) -> dict[str, Any]:
    """Router (sink) in the router namespace, client (stream) in `robot-0`'s, tbf at `rate_kbit` between."""
    py = sys.executable
    expected = n_bytes * 8 / (rate_kbit * 1000)
    with run_in_netns([NodeSpec("robot-0", rate_kbit=rate_kbit)]) as net:
        sink = net.popen("router", [py, PROBE, "sink", *ZENOH_BASE, "--cfg", 'mode:"router"', "--cfg",
                                    f'listen/endpoints:["tcp/0.0.0.0:{port}"]', "--key", "bjot/bench",
                                    "--bytes", str(n_bytes), "--seconds", str(3 * expected + 30)],
                         stdout=subprocess.PIPE, text=True)
        _event(sink, "ready", 30)
        before = net.counters()["robot-0"]
        stream = net.popen("robot-0", [py, PROBE, "stream", *ZENOH_BASE, "--cfg", 'mode:"client"', "--cfg",
                                       f'connect/endpoints:["{net.router_endpoint(port)}"]', "--key", "bjot/bench",
                                       "--bytes", str(n_bytes), "--chunk", str(chunk), "--linger", "0.2",
                                       "--seconds", str(3 * expected + 30)],
                           stdout=subprocess.PIPE, text=True)
        sent = _event(stream, "sent", 3 * expected + 30)
        done = _event(sink, "done", 3 * expected + 30)
        after = net.counters()["robot-0"]
    took = done["t_end"] - sent["t_start"]
    wire = after.tx_bytes - before.tx_bytes
    return {"rate_kbit": rate_kbit, "bytes": n_bytes, "chunk": chunk, "received": done["bytes"],
            "seconds": round(took, 3), "bytes_over_rate_s": round(expected, 3),
            "time_ratio": round(took / expected, 4), "veth_tx_bytes": wire, "wire_over_app": round(wire / n_bytes, 4),
            "wire_over_rate_s": round(wire * 8 / (rate_kbit * 1000), 3), "tbf_drops": after.tx_dropped}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="netns.py", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("up", help="bjot up --netns (flags after `up` go to bjot up)", add_help=False)
    p = sub.add_parser("bench", help="time a put stream through one tbf-limited veth")
    p.add_argument("--rate-kbit", type=float, default=2000.0)
    p.add_argument("--bytes", type=int, default=600_000)
    p.add_argument("--chunk", type=int, default=1024, help="bytes per put (bjot's model chunk is 1 KiB)")
    sub.add_parser("list", help="namespaces of bjot runs")
    sub.add_parser("cleanup", help="delete namespaces of dead bjot runs")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["up"]:
        from common.cli import main as bjot_main

        return bjot_main(["up", "--netns", *argv[1:]])
    args = parser.parse_args(argv)
    if args.command == "bench":
        print(json.dumps(bench(args.rate_kbit, args.bytes, args.chunk), indent=2))
    elif args.command == "list":
        print("\n".join(ns for ns in list_namespaces() if ns.startswith(NS_PREFIX)))
    else:
        removed = cleanup_stale()
        print(f"removed {len(removed)} namespace(s){': ' + ', '.join(removed) if removed else ''}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
