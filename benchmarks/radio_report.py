"""Per-robot model-upload waste from a run's report.json: application bytes sent per model, chunks re-asked,
filled, tbf drops (docs/deploy.md "Repair that tells late from lost"); the radio's model chunks dropped and re-sent
and the manifests re-sent, counted by message type (`resent_counts`); with a cell (links.wireless.cell_kbps),
how much of each cell's capacity the model streams used while two or more of them overlapped.

    python benchmarks/radio_report.py RUN_DIR [RUN_DIR ...]
    python benchmarks/radio_report.py --lines RUN_DIR [RUN_DIR ...]     # one JSON line per run
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

#: A 1 KiB model chunk's message on the wire (docs/wire.md §2.8: a full 1 KiB chunk with its envelope)
CHUNK_WIRE_BYTES = 1_045


def summarise(run_dir: str | Path) -> list[dict[str, Any]]:
    """One row per robot: sent/model, re-asked chunks (max over the APs that rebuilt its model), filled."""
    report = json.loads((Path(run_dir) / "report.json").read_text())
    sent = {p["id"]: p.get("app_bytes", {}).get("sent", 0) for p in report["processes"] if p["role"] == "robot"}
    links = report.get("netns", {}).get("links", {})
    rows = []
    for robot in report["robots"]:
        rid = robot["id"]
        uploads = robot.get("model_uploads", [])
        model = sum(u["wire_bytes"] for u in uploads)
        entries = [m for m in report.get("models", []) if m["robot"] == rid]
        asked = max((m.get("repair", {}).get("asked", 0) for m in entries), default=0)
        spurious = max((m.get("repair", {}).get("spurious", 0) for m in entries), default=0)
        lost = max((m.get("lost", 0) for m in entries), default=0)
        filled = {k: max((m["filled"].get(k, 0) for m in entries), default=0)
                  for k in ("retransmit", "fec", "peer_mean", "fallback")}
        link = links.get(f"robot-{rid}", {})
        radio = robot.get("model_radio") or {}
        rows.append({"robot": rid, "models": len(uploads), "model_B": model, "sent_B": sent.get(rid, 0),
                     "sent_over_model": round(sent.get(rid, 0) / model, 3) if model else None,
                     "asked": asked, "spurious": spurious, "lost": lost, "filled": filled,
                     "exact": all(m.get("hash_verified") for m in entries) if entries else None,
                     "tbf_drops": link.get("tx_dropped"),
                     # what this robot handed its radio and the link dropped at once, by message type
                     "chunks_dropped": radio.get("sent_model_chunk_dropped", 0)
                     + radio.get("resent_model_chunk_dropped", 0) if radio else None,
                     "chunks_resent": radio.get("resent_model_chunk") if radio else None,
                     "manifests_resent": radio.get("resent_model_manifest") if radio else None})
    return rows


def cell_use(run_dir: str | Path) -> dict[str, Any]:
    """Per AP cell: the model bytes its robots' streams carried over the time at least one of them was coming
    in (the union of their first-to-last chunk spans, on the AP's clock), over the cell's capacity; and the
    same while two or more overlapped (each stream taken as uniform over its span: a rough figure). Where the
    run sampled the cell's uplink over time (``cells/ap-<A>-up-veth.csv`` under --netns: the bytes tc's veth
    sent, framing included; ``-emulator.csv``: the emulator cell's bytes), also what it carried while two or
    more streams overlapped over the capacity: `wire_use_overlap`, `emulator_use_overlap`."""
    run = Path(run_dir)
    report = json.loads((run / "report.json").read_text())
    cfg = json.loads((run / "config.json").read_text())
    cell_kbps, aps = cfg["links"]["wireless"].get("cell_kbps", 0.0), cfg["aps"]
    if not cell_kbps:
        return {}
    streams: dict[int, tuple[float, float, int]] = {}
    for m in report.get("models", []):
        rep = m.get("repair") or {}
        if rep.get("stream_first") is None:
            continue
        first, last, nbytes = rep["stream_first"], rep["stream_last"], rep["stream_bytes"]
        old = streams.get(m["robot"])  # every AP reports it: the widest view
        streams[m["robot"]] = (min(first, old[0]), max(last, old[1]), max(nbytes, old[2])) if old else \
            (first, last, nbytes)
    out = {}
    cap = cell_kbps * 125.0
    for ap in range(aps):
        mine = [v for r, v in streams.items() if r % aps == ap and v[1] > v[0]]
        union_s, overlap_s, carried, spans = overlap(mine)
        total = sum(n for _, _, n in mine)
        row: dict[str, Any] = {"uploads": len(mine), "model_bytes": total, "upload_s": round(union_s, 3),
                               "use": round(total / union_s / cap, 3) if union_s else None,
                               "overlap_s": round(overlap_s, 3),
                               "use_overlap": round(carried / overlap_s / cap, 3) if overlap_s else None}
        for source, key in (("veth", "wire_use_overlap"), ("emulator", "emulator_use_overlap")):
            samples = read_samples(run / "cells" / f"ap-{ap}-up-{source}.csv")
            if samples and overlap_s:
                row[key] = round(sum(bytes_between(samples, a, b) for a, b in spans) / overlap_s / cap, 3)
        out[f"ap-{ap}"] = row
    return out


def overlap(streams: list[tuple[float, float, int]]) -> tuple[float, float, float, list[tuple[float, float]]]:
    """Of streams (first arrival, last arrival, bytes): (seconds at least one was coming in, seconds two or more
    were, the bytes they carried in those seconds taken each stream as uniform over its span, those spans)."""
    edges = sorted({t for f, last, _ in streams for t in (f, last)})
    union_s, overlap_s, carried = 0.0, 0.0, 0.0
    spans: list[tuple[float, float]] = []
    for a, b in zip(edges, edges[1:], strict=False):
        active = [(f, last, n) for f, last, n in streams if f <= a and last >= b]
        union_s += (b - a) if active else 0.0
        if len(active) >= 2:
            overlap_s += b - a
            spans.append((a, b))
            carried += sum(n * (b - a) / (last - f) for f, last, n in active)
    return union_s, overlap_s, carried, spans


def read_samples(path: Path) -> list[tuple[float, int]]:
    """A cell's samples (app.netns.write_cell_samples): (monotonic time, bytes carried so far); [] if none."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines()[1:]:
        t, b = line.split(",")
        rows.append((float(t), int(b)))
    return rows


def bytes_between(samples: list[tuple[float, int]], a: float, b: float) -> float:
    """Bytes the counter moved between times a and b, linear between samples (0 outside what was sampled)."""
    def at(t: float) -> float:
        if not samples or t <= samples[0][0]:
            return float(samples[0][1]) if samples else 0.0
        for (t0, b0), (t1, b1) in zip(samples, samples[1:], strict=False):
            if t0 <= t <= t1:
                return b0 + (b1 - b0) * ((t - t0) / (t1 - t0) if t1 > t0 else 1.0)
        return float(samples[-1][1])

    return at(b) - at(a)


def run_line(run_dir: str | Path) -> dict[str, Any]:
    """One run in one line: completed, models, chunks re-asked and filled (every robot together; filled without
    the robot's own bytes: by peer mean or fallback), sent/model (least, most), models exact, tbf drops, the
    radio's chunks dropped and re-sent and manifests re-sent (`resent_counts`), and per cell its use while two or
    more uploads overlapped."""
    run = Path(run_dir)
    report = json.loads((run / "report.json").read_text())
    rows = summarise(run)
    ratios = [r["sent_over_model"] for r in rows if r["sent_over_model"] is not None]
    out: dict[str, Any] = {
        "run": run.name, "completed": bool(report.get("mission", {}).get("completed")),
        "models": sum(r["models"] for r in rows), "asked": sum(r["asked"] for r in rows),
        "filled": {k: sum(r["filled"][k] for r in rows) for k in ("retransmit", "fec", "peer_mean", "fallback")},
        "sent_over_model": [min(ratios), max(ratios)] if ratios else None,
        "exact": all(r["exact"] for r in rows if r["exact"] is not None),
        "tbf_drops": sum(r["tbf_drops"] or 0 for r in rows)}
    out.update(resent_counts(report))
    out["filled_without_own_bytes"] = sum(out["filled"][k] for k in ("peer_mean", "fallback"))
    cells = cell_use(run)
    if cells:
        out["cells"] = {ap: {k: c.get(k) for k in ("use", "overlap_s", "use_overlap", "wire_use_overlap",
                                                   "emulator_use_overlap") if k in c} for ap, c in cells.items()}
    return out


def resent_counts(report: dict[str, Any]) -> dict[str, Any]:
    """The radio's model chunks dropped and re-sent, counted by message type (exact): of the radio link's
    ``bytes.by_link_type.wireless`` (common.meter.merge), the model_chunk messages the emulator dropped (any
    reason, re-sent copies included) and re-sent (repair replies: a dropped re-sent copy is re-sent again), and
    apart from them the manifests re-sent (a lost manifest's query brings one back). Only the robots send chunks
    on the radio; the APs' forwards of repaired chunks go over the cable. The robots' own counts of what they
    handed the radio (report.json robots[].model_radio: dropped at submit only) go beside them as a check.

    A report from before the per-type counts has no ``by_link_type``: then the old estimate, bytes
    re-sent over the chunks' mean message size, marked ``"counted": "bytes"``. {} when no chunk was dropped."""
    link = report.get("bytes", {}).get("by_link", {}).get("wireless") or {}
    types = (report.get("bytes", {}).get("by_link_type") or {}).get("wireless")
    radio = [r.get("model_radio") or {} for r in report.get("robots", [])]
    robots = {"sent": sum(r.get("sent_model_chunk", 0) for r in radio),
              "dropped": sum(r.get("sent_model_chunk_dropped", 0) + r.get("resent_model_chunk_dropped", 0)
                             for r in radio),
              "resent": sum(r.get("resent_model_chunk", 0) for r in radio),
              "manifests_resent": sum(r.get("resent_model_manifest", 0) for r in radio),
              # re-sent though the radio had delivered the last copy (late, or lost past the emulator), and
              # re-sent more than once
              "resent_after_delivered": sum(r.get("resent_model_chunk_after_delivered", 0) for r in radio),
              "resent_again": sum(r.get("resent_model_chunk_again", 0) for r in radio)}
    if types is not None:
        chunk, manifest = types.get("model_chunk") or {}, types.get("model_manifest") or {}
        dropped, resent = chunk.get("messages_dropped", 0), chunk.get("messages_retransmitted", 0)
        out: dict[str, Any] = {
            "counted": "messages", "chunks_dropped": dropped, "chunks_resent": resent,
            "resent_over_dropped": round(resent / dropped, 3) if dropped else None,
            "manifests_dropped": manifest.get("messages_dropped", 0),
            "manifests_resent": manifest.get("messages_retransmitted", 0)}
        if any(radio):
            out["robots_counted"] = robots
        return out
    chunk = report.get("bytes", {}).get("by_type", {}).get("model_chunk") or {}
    if not chunk.get("dropped"):
        return {}
    # the chunks' mean message size: 1 KiB chunks in the emulator, bigger on a kernel-shaped link with a bulk link
    size = chunk["bytes"] / chunk["messages"] if chunk.get("messages") else CHUNK_WIRE_BYTES
    dropped_est = chunk["dropped"] / size
    resent_est = link.get("retransmitted", 0) / size
    return {"counted": "bytes", "chunks_dropped": round(dropped_est, 1), "chunks_resent": round(resent_est, 1),
            "messages_resent": link.get("messages_retransmitted", 0),
            "resent_over_dropped": round(resent_est / dropped_est, 3)}


def main(argv: list[str]) -> int:
    lines = "--lines" in argv
    argv = [a for a in argv if a != "--lines"]
    if not argv:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    for run in argv:
        try:
            if lines:
                print(json.dumps(run_line(run)))
                continue
            rows = summarise(run)
        except (OSError, KeyError, ValueError) as e:
            print(f"{run}: cannot read report.json: {e}", file=sys.stderr)
            return 1
        print(run)
        for r in rows:
            print("  " + json.dumps(r))
        cells = cell_use(run)
        if cells:
            print("  cells while models upload: " + json.dumps(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
