"""The chunk path before and after, in one run: `model_transfer.py --loopback-only` of a base commit and of this
working tree, alternately, printed as JSON.

    .venv/bin/python benchmarks/chunk_path_ab.py --base b16ee1f --rounds 3 [-- --quick --loopback-repeats 9]

The base commit is exported with `git archive` into a temporary folder (no worktree) and run with it first on
PYTHONPATH, in this checkout's virtual environment; each round runs base then here, or here then base, in
alternating order, so both see the same machine load. Per chunk size: the median over rounds of each run's
ratio to raw Zenoh (its own raw path, measured in the same run), of its MB/s, and of its CPU per message by
thread group (`model_transfer.py`'s `thread_cpu_ns` columns), for `chunk_transport` (the AP in its own process).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _run(tree: Path, args: list[str]) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, str(tree / "benchmarks" / "model_transfer.py"), "--loopback-only", *args],
                         cwd=tree, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for row in runs[0]["chunk_transport"]:
        size = row["chunk_bytes"]
        rows = [next(r for r in run["chunk_transport"] if r["chunk_bytes"] == size) for run in runs]
        cpu_keys = sorted({k for r in rows for k in r["ours_cpu_us_per_message"]})
        raw_keys = sorted({k for r in rows for k in r["raw_cpu_us_per_message"]})
        out[str(size)] = {
            "ratio_median": round(statistics.median(r["ratio"] for r in rows), 3),
            "ratios": [r["ratio"] for r in rows],
            # raw's CPU per message over the chunk path's, every thread of both processes: what the ratio tends to
            # on a machine whose cores are all busy, and far steadier than the wall-time ratio between rounds
            "cpu_ratio_median": round(statistics.median(r["raw_cpu_us_per_message"]["total"]
                                                        / r["ours_cpu_us_per_message"]["total"] for r in rows), 3),
            "ours_MBps": round(statistics.median(r["ours_MBps"] for r in rows), 1),
            "raw_MBps": round(statistics.median(r["raw_MBps"] for r in rows), 1),
            "ours_cpu_us_per_message": {k: round(statistics.median(r["ours_cpu_us_per_message"].get(k, 0.0)
                                                                   for r in rows), 2) for k in cpu_keys},
            "raw_cpu_us_per_message": {k: round(statistics.median(r["raw_cpu_us_per_message"].get(k, 0.0)
                                                                  for r in rows), 2) for k in raw_keys},
            "finish_ms": round(statistics.median(r["finish_ms"] for r in rows), 1),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="the commit to compare against (any git revision)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("bench_args", nargs="*", help="after --: model_transfer.py's arguments "
                    "(default --quick --loopback-repeats 9)")
    args = ap.parse_args(argv)
    bench_args = args.bench_args or ["--quick", "--loopback-repeats", "9"]
    runs: dict[str, list[dict[str, Any]]] = {"base": [], "here": []}
    with tempfile.TemporaryDirectory(prefix="bjot-base-") as tmp:
        archive = subprocess.run(["git", "archive", args.base], cwd=ROOT, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        trees = {"base": Path(tmp), "here": ROOT}
        for i in range(args.rounds):
            for name in ("base", "here") if i % 2 == 0 else ("here", "base"):
                runs[name].append(_run(trees[name], bench_args))
    load = os.getloadavg()
    print(json.dumps({"base": args.base, "rounds": args.rounds, "bench_args": bench_args,
                      "loadavg_at_end": [round(x, 2) for x in load],
                      "before": _summary(runs["base"]), "after": _summary(runs["here"])}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
