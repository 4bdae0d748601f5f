"""The mission matrix's public-map rows, by map kind: missions, how many kept the promise (`row_ok`: no victim lost,
none below the joint optimum, none dry, no stall), victims below the joint optimum, robots dry and stranded.

    python benchmarks/promise_by_kind.py /tmp/maps-A/matrix.json /tmp/maps-B/matrix.json ...   # a markdown table
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any


def table(rows: list[dict[str, Any]]) -> str:
    """A markdown table of `rows` (mission-matrix rows) by map kind, with a total line."""
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by[str(r.get("map_kind", "?"))].append(r)
    lines = ["| map kind | missions | kept the promise | below the joint optimum (missions, victims) "
             "| robots out of energy | stranded |", "|---|---:|---:|---:|---:|---:|"]

    def line(name: str, rs: list[dict[str, Any]]) -> str:
        below = [r for r in rs if r.get("victims_lost_by_fleet", 0)]
        dry = sum(r.get("robots_out_of_energy", 0) for r in rs)
        return (f"| {name} | {len(rs)} | {sum(bool(r.get('ok')) for r in rs)} | {len(below)} "
                f"({sum(r['victims_lost_by_fleet'] for r in below)}) | {dry}"
                f" | {sum(len(r.get('robots_stranded') or []) for r in rs)} |")

    for kind in sorted(by):
        lines.append(line(kind, by[kind]))
    lines.append(line("**all**", rows))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("matrices", nargs="+", type=Path, help="matrix.json files of benchmarks/mission_matrix.py")
    p.add_argument("--rows", action="store_true", help="also one line per mission")
    args = p.parse_args(argv)
    rows: list[dict[str, Any]] = []
    for m in args.matrices:
        try:
            rows.extend(json.loads(m.read_text())["rows"])
        except (OSError, ValueError, KeyError) as e:
            print(f"promise_by_kind: {m}: not a mission matrix ({e})", file=sys.stderr)
            return 2
    print(table(rows))
    if args.rows:
        for r in rows:
            print(f"{r['map']:32s} {r['condition']:18s} s{r['seed']} {'ok  ' if r.get('ok') else 'FAIL'} "
                  f"{r['victims_rescued']}/{r['victims_total']} optimum {r.get('victims_achievable_at_start')} "
                  f"dry {r.get('robots_out_of_energy')} stranded {r.get('robots_stranded')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
