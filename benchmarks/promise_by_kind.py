"""The mission matrix's public-map rows, by map kind: missions, how many kept the promise (`row_ok`: no victim lost,
none below the joint optimum, none dry, no stall), victims below the joint optimum, robots dry and stranded; with
`--blind`, also the joint optimum's victims not rescued, split into those some robot alone and blind would have
rescued (a fleet loss: `benchmarks/lost_victims.py`'s tries with the robot's own rules) and those no robot alone and
blind could (blind-infeasible).

    python benchmarks/promise_by_kind.py /tmp/maps-A/matrix.json /tmp/maps-B/matrix.json ...   # a markdown table
    python benchmarks/promise_by_kind.py /tmp/r25/base/runs --blind --rows    # run folders (a matrix still running)
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any


def table(rows: list[dict[str, Any]], blind: bool = False) -> str:
    """A markdown table of `rows` (mission-matrix rows) by map kind, with a total line; with `blind`, the columns of
    the rows' `blind` entries (`classify_rows`)."""
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by[str(r.get("map_kind", "?"))].append(r)
    extra = " | joint-optimum victims lost | of which blind-reachable (fleet loss) | blind-unreachable" if blind else ""
    lines = ["| map kind | missions | kept the promise | below the joint optimum (missions, victims) "
             f"| robots out of energy | stranded{extra} |", "|---|---:|---:|---:|---:|---:|" + "---:|" * (3 * blind)]

    def line(name: str, rs: list[dict[str, Any]]) -> str:
        below = [r for r in rs if r.get("victims_lost_by_fleet", 0)]
        dry = sum(r.get("robots_out_of_energy", 0) for r in rs)
        out = (f"| {name} | {len(rs)} | {sum(bool(r.get('ok')) for r in rs)} | {len(below)} "
               f"({sum(r['victims_lost_by_fleet'] for r in below)}) | {dry}"
               f" | {sum(len(r.get('robots_stranded') or []) for r in rs)} |")
        if blind:
            cls = [r.get("blind") or {} for r in rs]
            out += "".join(f" {sum(len(c.get(k, [])) for c in cls)} |"
                           for k in ("lost", "blind_reachable", "blind_unreachable"))
        return out

    for kind in sorted(by):
        lines.append(line(kind, by[kind]))
    lines.append(line("**all**", rows))
    errors = [r for r in rows if "error" in r]
    if errors:  # a mission that did not run kept no promise: counted above, and said here
        lines.append(f"\n{len(errors)} of the missions ended in an error (counted as not kept): "
                     + "; ".join(f"{r.get('map')} {r.get('condition')} s{r.get('seed')}: {r['error']}" for r in errors))
    return "\n".join(lines)


def classify_rows(rows: list[dict[str, Any]]) -> None:
    """Add `blind` to each row that lost victims of the joint optimum: `lost_victims.analyse` of its run folder, the
    lost victims split into blind-reachable and blind-unreachable. A row whose folder is gone gets `blind_error`."""
    from benchmarks.lost_victims import analyse

    for r in rows:
        if not r.get("victims_lost_by_fleet") and not r.get("victims_lost"):
            continue
        try:
            a = analyse(Path(r["run_dir"]))
        except (OSError, ValueError, KeyError) as e:
            r["blind_error"] = f"{type(e).__name__}: {e}"
            continue
        r["blind"] = {"lost": [v["victim"] for v in a["lost"]],
                      "blind_reachable": [v["victim"] for v in a["lost"] if v["blind"] == "reachable"],
                      "blind_unreachable": [v["victim"] for v in a["lost"] if v["blind"] == "unreachable"],
                      "tries": {str(v["victim"]): v["blind_tries"] for v in a["lost"]}}


def rows_from_runs(folder: Path) -> list[dict[str, Any]]:
    """Matrix rows rebuilt from the run folders below `folder` (or `folder` itself), for a matrix still running: the
    row's summary (`mission_matrix.summarise`), its map's kind, `ok` by `row_ok`."""
    from benchmarks.mission_matrix import CONDITIONS, row_ok, summarise
    from common.config import MissionConfig
    from common.maps import benchmark_kind
    from common.world import build_world

    runs = [folder] if (folder / "report.json").exists() else sorted(
        d for d in folder.iterdir() if (d / "report.json").exists())
    rows = []
    for run in runs:
        report = json.loads((run / "report.json").read_text())
        cfg = MissionConfig.model_validate(json.loads((run / "config.json").read_text()))
        kind = benchmark_kind(Path(cfg.world.map).stem) if cfg.world.map else "generated"
        name = Path(cfg.world.map).stem if cfg.world.map else "generated"
        if cfg.world.crop:
            name += "@" + ":".join(str(int(c)) for c in cfg.world.crop)
        # The folder is MAP-SIZE-CONDITION-sSEED (mission_matrix.run_one).
        cond = next((c for c in sorted(CONDITIONS, key=len, reverse=True) if run.name.endswith(f"-{c}-s{cfg.seed}")),
                    "?")
        row = {"map": name, "map_kind": kind, "condition": cond, "seed": cfg.seed, "run_dir": str(run),
               **summarise(report, build_world(cfg))}
        row["ok"] = row_ok(row)
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("matrices", nargs="+", type=Path,
                   help="matrix.json files of benchmarks/mission_matrix.py, or folders of run folders (its runs/)")
    p.add_argument("--rows", action="store_true", help="also one line per mission")
    p.add_argument("--blind", action="store_true",
                   help="split the lost victims into blind-reachable and blind-unreachable (lost_victims.py's tries)")
    p.add_argument("--json", type=Path, help="write the rows (with their classification) here")
    args = p.parse_args(argv)
    rows: list[dict[str, Any]] = []
    for m in args.matrices:
        try:
            rows.extend(rows_from_runs(m) if m.is_dir() else json.loads(m.read_text())["rows"])
        except (OSError, ValueError, KeyError) as e:
            print(f"promise_by_kind: {m}: not a mission matrix nor run folders ({e})", file=sys.stderr)
            return 2
    if args.blind:
        classify_rows(rows)
    print(table(rows, blind=args.blind))
    if args.rows:
        for r in rows:
            if "error" in r:
                print(f"{r['map']:32s} {r['condition']:18s} s{r['seed']} ERROR {r['error']}")
                continue
            b = r.get("blind")
            cls = f" lost {b['lost']} blind-reachable {b['blind_reachable']}" if b else ""
            print(f"{r['map']:32s} {r['condition']:18s} s{r['seed']} {'ok  ' if r.get('ok') else 'FAIL'} "
                  f"{r['victims_rescued']}/{r['victims_total']} optimum {r.get('victims_achievable_at_start')} "
                  f"dry {r.get('robots_out_of_energy')} stranded {r.get('robots_stranded')}{cls}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
