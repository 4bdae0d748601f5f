"""Byte accounting (docs/contract.md §7): counters, JSON snapshots, and the merge into report.json's `bytes` section."""

from __future__ import annotations

import json
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.meter import DROP_REASONS, ByteMeter, check_balance, combine, format_table, merge


def _sender_meter(process: str, chunks: int, lost: int) -> ByteMeter:
    m = ByteMeter(process)
    for i in range(chunks):
        m.count_offered("wireless", "model_chunk", 1000)
        if i < lost:
            m.count_dropped("wireless", "model_chunk", 1000, "loss")
        else:
            m.count_delivered("wireless", "model_chunk", 1000)
    for _ in range(lost):  # every lost chunk retransmitted once, and it gets through
        m.count_offered("wireless", "model_chunk", 1000, retransmit=True)
        m.count_delivered("wireless", "model_chunk", 1000)
    m.count_offered("cable", "poi", 230)
    m.count_delivered("cable", "poi", 230)
    return m


def test_counts_and_snapshot_shape() -> None:
    m = _sender_meter("robot/1", chunks=10, lost=3)
    snap = m.snapshot()
    assert json.loads(json.dumps(snap)) == snap, "JSON-ready"
    e = snap["send"]["wireless"]["model_chunk"]
    assert e["offered"] == {"messages": 13, "bytes": 13_000}
    assert e["retransmitted"] == {"messages": 3, "bytes": 3000}
    assert e["delivered"] == {"messages": 10, "bytes": 10_000}
    assert e["dropped"] == {"loss": {"messages": 3, "bytes": 3000}}
    assert snap["process"] == "robot/1"


def test_merge_report_fields_and_invariant() -> None:
    merged = merge([_sender_meter("robot/1", 10, 3).snapshot()])
    w = merged["by_link"]["wireless"]
    for f in ("messages", "offered", "dropped", "delivered", "retransmitted"):
        assert f in w
    assert w["messages"] == 13 and w["offered"] == 13_000 and w["retransmitted"] == 3000
    assert w["offered"] == w["delivered"] + w["dropped"] and w["in_flight"] == 0
    assert w["dropped_by_reason"] == {r: (3000 if r == "loss" else 0) for r in DROP_REASONS}
    assert merged["by_type"]["model_chunk"]["messages"] == 13 and merged["by_type"]["model_chunk"]["bytes"] == 13_000
    assert merged["by_type"]["poi"]["bytes"] == 230
    assert check_balance(merged) == []


def test_merge_counts_each_links_types_in_messages() -> None:
    """bytes.by_link_type: per link and message type, messages dropped and re-sent (a dropped re-sent copy counts
    in both), so a report tells the radio's re-sent chunks from its re-sent manifests and the cable's forwards."""
    m = _sender_meter("robot/1", 10, 3)
    m.count_offered("wireless", "model_chunk", 1000, retransmit=True)  # a re-sent copy, lost again
    m.count_dropped("wireless", "model_chunk", 1000, "loss")
    m.count_offered("wireless", "model_manifest", 301, retransmit=True)  # a manifest re-sent
    m.count_delivered("wireless", "model_manifest", 301)
    m.count_passed("cable", "model_chunk", 2000, messages=2, retransmit=True)  # an AP's forwards
    merged = merge([m.snapshot(), _sender_meter("robot/2", 5, 1).snapshot()])
    chunk = merged["by_link_type"]["wireless"]["model_chunk"]
    assert (chunk["messages"], chunk["messages_dropped"], chunk["messages_retransmitted"]) == (14 + 6, 4 + 1, 4 + 1)
    assert chunk["dropped"] == 5000 and chunk["retransmitted"] == 5000 and chunk["messages_delivered"] == 15
    assert merged["by_link_type"]["wireless"]["model_manifest"]["messages_retransmitted"] == 1
    assert merged["by_link_type"]["cable"]["model_chunk"]["messages_retransmitted"] == 2
    # by_type sums every link: the cable's forwards are in it, which is why the radio's count is per link
    assert merged["by_type"]["model_chunk"]["messages_retransmitted"] == 5 + 2
    assert merged["by_type"]["model_chunk"]["messages_dropped"] == 5


def test_merge_of_two_snapshots_adds_up() -> None:
    a = _sender_meter("robot/1", 10, 3).snapshot()
    b = _sender_meter("robot/2", 20, 5).snapshot()
    ra, rb, rab = merge([a]), merge([b]), merge([a, b])
    for link in ("wireless", "cable"):
        for f, v in rab["by_link"][link].items():
            if isinstance(v, dict):
                assert v == {k: ra["by_link"][link][f][k] + rb["by_link"][link][f][k] for k in v}
            else:
                assert v == ra["by_link"][link][f] + rb["by_link"][link][f], f
    for t in ("model_chunk", "poi"):
        for f, v in rab["by_type"][t].items():
            assert v == ra["by_type"][t][f] + rb["by_type"][t][f]
    assert rab["snapshots"] == 2
    # combine() keeps the snapshot shape, so merges can be nested (e.g. per host, then per mission).
    assert merge([combine([a]), combine([b])])["by_link"] == rab["by_link"]
    assert json.loads(json.dumps(rab)) == rab


def test_received_malformed_and_recovered() -> None:
    m = ByteMeter("ap/0")
    m.count_received("model_chunk", 1000, link="wireless")
    m.count_received("model_chunk", 1000)
    m.count_malformed("unknown", 17)
    m.count_recovered("wireless", "model_chunk", 1000, "peer_mean")
    merged = merge([m.snapshot()])
    mc = merged["by_type"]["model_chunk"]
    assert mc["received_messages"] == 2 and mc["received_bytes"] == 2000 and mc["recovered"] == 1000
    assert mc["messages"] == 0, "received-only types still appear, with nothing offered"
    assert merged["by_type"]["unknown"]["malformed_messages"] == 1
    assert merged["by_link"]["wireless"]["recovered"] == 1000
    assert check_balance(merged) == []


def test_in_flight_breaks_balance_and_is_reported() -> None:
    m = ByteMeter()
    m.count_offered("wireless", "status", 50)
    merged = merge([m.snapshot()])
    assert merged["by_link"]["wireless"]["in_flight"] == 50
    assert "still in flight" in check_balance(merged)[0]


def test_bad_inputs_raise() -> None:
    m = ByteMeter()
    with pytest.raises(ValueError, match="drop reason"):
        m.count_dropped("w", "t", 1, "cosmic-ray")
    with pytest.raises(ValueError, match="recovery method"):
        m.count_recovered("w", "t", 1, "magic")
    with pytest.raises(ValueError, match="snapshot"):
        merge([{"by_link": {}}])


def test_thread_safe_counting() -> None:
    m = ByteMeter()

    def work() -> None:
        for _ in range(5000):
            m.count_offered("wireless", "status", 3)
            m.count_delivered("wireless", "status", 3)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    w = merge([m.snapshot()])["by_link"]["wireless"]
    assert w["messages"] == 20_000 and w["offered"] == w["delivered"] == 60_000


def test_format_table_lists_links_and_types() -> None:
    text = format_table(merge([_sender_meter("r", 4, 1).snapshot()]))
    assert "wireless" in text and "cable" in text and "model_chunk" in text and "poi" in text


_EVENTS = st.lists(
    st.tuples(
        st.sampled_from(["wireless", "cable"]),
        st.sampled_from(["status", "model_chunk", "poi"]),
        st.integers(0, 70_000),
        st.sampled_from(["delivered", *DROP_REASONS]),
        st.booleans(),
    ),
    max_size=200,
)


@settings(max_examples=60, deadline=None)
@given(events=_EVENTS, cut=st.integers(0, 200))
def test_any_split_into_processes_merges_to_the_same_report(events: list, cut: int) -> None:
    def meter_of(evs: list) -> ByteMeter:
        m = ByteMeter()
        for link, t, n, outcome, retransmit in evs:
            m.count_offered(link, t, n, retransmit=retransmit)
            if outcome == "delivered":
                m.count_delivered(link, t, n)
            else:
                m.count_dropped(link, t, n, outcome)
        return m

    whole = merge([meter_of(events).snapshot()])
    parts = merge([meter_of(events[:cut]).snapshot(), meter_of(events[cut:]).snapshot()])
    assert parts["by_link"] == whole["by_link"] and parts["by_type"] == whole["by_type"]
    assert check_balance(whole) == []
    assert sum(c["bytes"] for c in whole["by_type"].values()) == sum(c["offered"] for c in whole["by_link"].values())


def test_received_counts_from_many_threads_add_up_exactly() -> None:
    """count_received takes no lock (each thread counts into cells of its own): eight threads counting at once,
    with snapshots taken meanwhile, end with every message and byte counted once, per link and type."""
    meter = ByteMeter()
    start = threading.Barrier(9)
    per_thread = 5_000

    def count(i: int) -> None:
        start.wait()
        for n in range(per_thread):
            meter.count_received("model_chunk", 10 + i)
            if n % 1000 == 0:
                meter.count_received("status", 1, link="wireless")

    threads = [threading.Thread(target=count, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    start.wait()
    while any(t.is_alive() for t in threads):  # snapshots while the threads count: never an error
        meter.snapshot()
    for t in threads:
        t.join()
    meter.count_malformed("model_chunk", 3)
    recv = meter.snapshot()["recv"]
    assert recv["unknown"]["model_chunk"] == {"received": {"messages": 8 * per_thread,
                                                           "bytes": per_thread * sum(10 + i for i in range(8))},
                                              "malformed": {"messages": 1, "bytes": 3}}
    assert recv["wireless"]["status"]["received"] == {"messages": 8 * 5, "bytes": 8 * 5}
    assert merge([meter.snapshot()])["by_type"]["model_chunk"]["received_messages"] == 8 * per_thread


def test_a_received_counter_is_summed_into_snapshots() -> None:
    """received_counter hands out a cell its owner adds to (under a lock of its own): snapshots sum it with what
    count_received counted, under the same link and type, and the type shows before anything is counted."""
    meter = ByteMeter()
    cell = meter.received_counter("model_chunk")
    assert meter.snapshot()["recv"]["unknown"]["model_chunk"]["received"] == {"messages": 0, "bytes": 0}
    cell[0] += 3
    cell[1] += 300
    meter.count_received("model_chunk", 7)
    assert meter.snapshot()["recv"]["unknown"]["model_chunk"]["received"] == {"messages": 4, "bytes": 307}
    assert merge([meter.snapshot()])["by_type"]["model_chunk"]["received_bytes"] == 307
