"""benchmarks/radio_report.py: a cell's use while uploads overlap, from the AP's streams and the sampled load."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("radio_report", ROOT / "benchmarks" / "radio_report.py")
assert _spec is not None and _spec.loader is not None
rr = importlib.util.module_from_spec(_spec)
sys.modules["radio_report"] = rr
_spec.loader.exec_module(rr)


def test_bytes_between_interpolates_the_samples() -> None:
    samples = [(0.0, 0), (1.0, 1000), (2.0, 1000), (3.0, 4000)]
    assert rr.bytes_between(samples, 0.5, 1.0) == pytest.approx(500)
    assert rr.bytes_between(samples, 1.0, 2.0) == 0
    assert rr.bytes_between(samples, 0.0, 3.0) == pytest.approx(4000)
    assert rr.bytes_between(samples, 2.5, 9.0) == pytest.approx(1500)  # past the last sample: flat
    assert rr.bytes_between([], 0.0, 1.0) == 0


def test_cell_use_over_the_overlap_from_the_sampled_load(tmp_path: Path) -> None:
    # two robots of AP 0's cell of 1,000 kbit/s (125,000 B/s): streams over [0, 2] s and [1, 3] s
    (tmp_path / "config.json").write_text(json.dumps({"aps": 1, "links": {"wireless": {"cell_kbps": 1000.0}}}))
    models = [{"robot": 0, "repair": {"stream_first": 0.0, "stream_last": 2.0, "stream_bytes": 250_000}},
              {"robot": 1, "repair": {"stream_first": 1.0, "stream_last": 3.0, "stream_bytes": 250_000}}]
    (tmp_path / "report.json").write_text(json.dumps({"models": models}))
    (tmp_path / "cells").mkdir()
    # the veth carried 112,500 B in the overlap [1, 2] s: 0.9 of the cell
    (tmp_path / "cells" / "ap-0-up-veth.csv").write_text("t_mono_s,bytes\n0.0,0\n1.0,125000\n2.0,237500\n")
    cell = rr.cell_use(tmp_path)["ap-0"]
    assert cell["overlap_s"] == pytest.approx(1.0) and cell["upload_s"] == pytest.approx(3.0)
    assert cell["use_overlap"] == pytest.approx(2.0)  # each stream taken as uniform: 125,000 B/s each
    assert cell["wire_use_overlap"] == pytest.approx(0.9)
    assert "emulator_use_overlap" not in cell  # no emulator samples in this run


def test_dropped_chunks_are_counted_at_their_own_mean_size(tmp_path: Path) -> None:
    """Chunks of 4 KiB (a kernel-shaped link with a bulk link) lost by the emulator count as chunks, not as bytes
    over a 1 KiB chunk: 5 of 40 dropped, 5 re-sent, and a lost manifest's 301 B re-sent is not a sixth chunk."""
    (tmp_path / "config.json").write_text(json.dumps({"aps": 1, "links": {"wireless": {}}}))
    size = 4119  # a 4 KiB chunk with its envelope
    report = {"mission": {"completed": True}, "processes": [], "robots": [], "models": [],
              "bytes": {"by_type": {"model_chunk": {"messages": 40, "bytes": 40 * size, "dropped": 5 * size}},
                        "by_link": {"wireless": {"messages_retransmitted": 6, "retransmitted": 5 * size + 301}}}}
    (tmp_path / "report.json").write_text(json.dumps(report))
    line = rr.run_line(tmp_path)
    assert line["chunks_dropped"] == pytest.approx(5.0) and line["chunks_resent"] == pytest.approx(5.1)
    assert line["resent_over_dropped"] == pytest.approx(1.02, abs=0.01) and line["messages_resent"] == 6
    assert line["counted"] == "bytes", "a report without per-type counts: the estimate, marked so"


def test_resent_chunks_are_counted_by_message_type_where_the_report_has_them(tmp_path: Path) -> None:
    """With bytes.by_link_type (common.meter.merge) the radio's chunks dropped and re-sent are exact message
    counts: the manifests re-sent go apart, the cable's forwards of repaired chunks are not the radio's, and a
    chunk filled by peer mean or fallback counts as filled without the robot's own bytes."""
    (tmp_path / "config.json").write_text(json.dumps({"aps": 1, "links": {"wireless": {}}}))
    size = 4119
    by_link_type = {"wireless": {
        "model_chunk": {"messages": 140, "messages_dropped": 14, "messages_retransmitted": 15},
        "model_manifest": {"messages": 5, "messages_dropped": 2, "messages_retransmitted": 3}},
        "cable": {"model_chunk": {"messages": 30, "messages_dropped": 0, "messages_retransmitted": 30}}}
    models = [{"robot": 0, "hash_verified": True, "lost": 1,
               "filled": {"retransmit": 0, "fec": 0, "peer_mean": 0, "fallback": 1}}]
    report = {"mission": {"completed": True}, "processes": [], "models": models,
              "robots": [{"id": 0, "model_uploads": [{"wire_bytes": 140 * size}],
                          "model_radio": {"sent_model_chunk": 125, "sent_model_chunk_dropped": 12,
                                          "resent_model_chunk": 15, "resent_model_chunk_dropped": 2,
                                          "resent_model_manifest": 3}}],
              "bytes": {"by_type": {"model_chunk": {"messages": 170, "bytes": 170 * size, "dropped": 14 * size}},
                        "by_link": {"wireless": {"messages_retransmitted": 18, "retransmitted": 15 * size + 903}},
                        "by_link_type": by_link_type}}
    (tmp_path / "report.json").write_text(json.dumps(report))
    line = rr.run_line(tmp_path)
    assert line["counted"] == "messages"
    assert (line["chunks_dropped"], line["chunks_resent"], line["manifests_resent"]) == (14, 15, 3)
    assert line["resent_over_dropped"] == pytest.approx(15 / 14, abs=1e-3)
    assert line["robots_counted"] == {"sent": 125, "dropped": 14, "resent": 15, "manifests_resent": 3,
                                     "resent_after_delivered": 0, "resent_again": 0}
    assert line["filled_without_own_bytes"] == 1
    [row] = rr.summarise(tmp_path)
    assert (row["chunks_dropped"], row["chunks_resent"], row["manifests_resent"]) == (14, 15, 3)
