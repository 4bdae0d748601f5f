"""common.repair: when the AP asks again for a model's chunks, decided on a fake clock (no sleeps)."""

from __future__ import annotations

import random

import pytest

from common.repair import INITIAL_RTO_S, PROBE_CHUNKS, RepairPlanner, RttEstimator

SIZE = 1045  # a 1 KiB chunk on the wire
RATE = 250_000 / 8 * 0.9  # bytes/s: a paced upload on a 250 kbit/s radio


def _planner(n: int = 135, **kw: object) -> RepairPlanner:
    args: dict[str, object] = {"prior_rate": RATE, "attempts": 3, "floor_s": 0.25, "cap_s": 30.0, "reply_cap_s": 5.0}
    args.update(kw)
    return RepairPlanner([SIZE] * n, n, opened_at=0.0, **args)  # type: ignore[arg-type]


def _stream(p: RepairPlanner, indices: list[int], t0: float, rate: float, jitter: float = 0.0,
            seed: int = 0, stall: tuple[int, float] | None = None) -> tuple[float, list[int]]:
    """Deliver `indices` in order at `rate` from t0 (uniform jitter, an optional (after index, seconds) stall),
    polling `due` between arrivals as the AP's loop does every 50 ms; returns the end time and what was due."""
    rng = random.Random(seed)
    t, polled, due = t0, t0, []
    for i in indices:
        t += SIZE / rate
        if stall is not None and i == stall[0] + 1:
            t += stall[1]
        arrive = t + rng.uniform(0, jitter)
        while polled + 0.05 < arrive:
            polled += 0.05
            asked = p.due(polled)
            if asked:
                p.asked(asked, polled)
                due += asked
        p.arrived(i, SIZE, arrive)
    return t, due


def test_rtt_estimator_follows_rfc_6298() -> None:
    rtt = RttEstimator()
    assert rtt.rto(0.2, 60.0) == INITIAL_RTO_S  # no sample yet
    rtt.sample(0.4)
    assert (rtt.srtt, rtt.rttvar) == (0.4, 0.2)
    assert rtt.rto(0.2, 60.0) == pytest.approx(0.4 + 4 * 0.2)
    rtt.sample(0.8)
    assert rtt.rttvar == pytest.approx(0.75 * 0.2 + 0.25 * 0.4)
    assert rtt.srtt == pytest.approx(0.875 * 0.4 + 0.125 * 0.8)
    assert rtt.rto(0.2, 0.5) == 0.5 and rtt.rto(5.0, 60.0) == 5.0  # floor and cap


def test_a_lossless_paced_stream_with_jitter_asks_for_nothing() -> None:
    p = _planner()
    end, due = _stream(p, list(range(135)), 0.1, RATE * 0.95, jitter=0.05, seed=3)
    assert due == [] and p.settled(end + 0.1)
    assert p.rate == pytest.approx(RATE * 0.95, rel=0.1)
    assert p.counts["asked"] == 0 and p.counts["spurious"] == 0


def test_a_stream_slower_than_the_prior_is_measured_not_taken_as_lost() -> None:
    """A shared cell gives a robot a third of its prior rate: once a few chunks came, expectations follow."""
    p = _planner()
    end, due = _stream(p, list(range(135)), 0.1, RATE / 3)
    assert len(due) <= PROBE_CHUNKS  # at most the first few chunks, before the rate was measured
    assert p.rate == pytest.approx(RATE / 3, rel=0.05)
    assert p.settled(end)


def test_a_stalled_stream_costs_a_probe_not_its_tail() -> None:
    """TCP holding the stream for 2.5 s after a dropped segment: late, not lost. Two chunks are probed (again
    after the RTO, backed off); they come on the stream after all (spurious), and nothing else is asked."""
    p = _planner()
    end, due = _stream(p, list(range(135)), 0.1, RATE, stall=(40, 2.5))
    assert set(due) == {41, 42} and PROBE_CHUNKS == 2 and len(due) <= 2 * PROBE_CHUNKS
    assert p.counts["spurious"] == PROBE_CHUNKS and p.settled(end)


def test_a_chunk_lost_behind_the_front_is_asked_for_once_the_stream_passed_it() -> None:
    p = _planner(10)
    for i in range(5):
        p.arrived(i, SIZE, 0.1 * (i + 1))
    p.arrived(6, SIZE, 0.7)  # 5 lost: the FIFO stream passed it at 0.7
    assert p.due(0.7 + 0.24) == []
    assert p.due(0.7 + 0.25) == [5]


def test_a_chunk_asked_for_is_not_asked_again_while_its_reply_can_be_on_the_way() -> None:
    p = _planner(10, floor_s=0.0)
    for i in (0, 1, 2, 4):
        p.arrived(i, SIZE, 0.1 * (i + 1))
    assert p.due(0.5) == [3]
    p.asked([3], 0.5)
    first = p.asks[3].deadline
    assert first == pytest.approx(0.5 + INITIAL_RTO_S + SIZE / p.rate)  # type: ignore[operator]
    assert 3 not in p.due(first - 0.01)
    assert 3 in p.due(first)
    p.asked([3], first)
    assert p.asks[3].deadline - first == pytest.approx(2 * INITIAL_RTO_S + SIZE / p.rate, rel=1e-6)  # type: ignore[operator]


def test_replies_give_rtt_samples_only_from_first_asks() -> None:
    p = _planner(10, floor_s=0.0)
    for i in (0, 1, 2, 4):
        p.arrived(i, SIZE, 0.1 * (i + 1))
    p.asked([3], 0.5)
    p.replied([(3, SIZE)], 0.9)
    assert p.rtt.samples == 1 and p.rtt.srtt == pytest.approx(0.4 - SIZE / p.rate)  # type: ignore[operator]
    assert p.counts["repaired"] == 1 and p.repaired == {3}
    # a chunk asked twice: its reply may answer either ask (Karn), so no sample
    p.arrived(6, SIZE, 1.0)
    p.asked([5], 1.3)
    p.asked([5], 5.0)
    p.replied([(5, SIZE)], 5.2)
    assert p.rtt.samples == 1


def test_a_lost_tail_is_probed_then_asked_for_on_the_link_s_evidence() -> None:
    """The last 20 chunks lost on the air: the stream goes quiet; two are probed; their reply shows the link
    delivers, so the rest, overdue, are lost and asked for."""
    p = _planner(60)
    end, due = _stream(p, list(range(40)), 0.1, RATE)
    t = end
    while not (due := p.due(t)):
        t += 0.05
    assert due == [40, 41]
    p.asked(due, t)
    p.replied([(40, SIZE), (41, SIZE)], t + 0.3)
    probes = p.due(t + 0.3)
    assert probes == [42, 43]  # the next probes; a stalled TCP stream would go on right after the reply
    p.asked(probes, t + 0.3)
    assert p.due(t + 0.3 + p.margin()) == []
    assert p.due(t + 0.3 + p.margin() + SIZE / RATE) == list(range(44, 60))


def test_a_dead_link_gives_up_after_the_attempts_and_settles() -> None:
    p = _planner(30, attempts=2)
    end, _ = _stream(p, list(range(10)), 0.1, RATE)
    t = end
    while not p.settled(t):
        due = p.due(t)
        if due:
            assert set(due) <= {10, 11}, "only the probes are asked while nothing shows the link works"
            p.asked(due, t)
        t += 0.05
        assert t < 60
    assert set(p.asks) == {10, 11} and p.asks[10].count == p.asks[11].count == 2
    assert p.given_up == set(range(10, 30))


def test_without_retransmission_chunks_count_as_lost_once_overdue() -> None:
    p = _planner(10, attempts=0)
    for i in range(10):
        if i != 4:
            p.arrived(i, SIZE, 0.05 * (i + 1))
    assert p.due(10.0) == []
    assert not p.settled(0.3 + 0.24)  # the stream passed chunk 4 at 0.3
    assert p.settled(0.3 + 0.25) and p.given_up == {4}


def test_a_cap_of_zero_settles_at_once() -> None:
    """settle_s=0 in the receiver: every derived wait is capped at 0."""
    p = _planner(5, attempts=0, floor_s=0.25, cap_s=0.0)
    for i in (0, 1, 3, 4):
        p.arrived(i, SIZE, 1.0)
    assert p.settled(1.0) and p.given_up == {2}


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="n_data"):
        RepairPlanner([SIZE] * 3, 4, opened_at=0.0)
    with pytest.raises(ValueError, match="attempts"):
        RepairPlanner([SIZE] * 3, 3, opened_at=0.0, attempts=-1)
    with pytest.raises(ValueError, match="prior_rate"):
        RepairPlanner([SIZE] * 3, 3, opened_at=0.0, prior_rate=0.0)


def _lossy_upload(seed: int, loss: float, n: int = 135, robot_dies_at: float | None = None) -> RepairPlanner:
    """A paced upload with `loss` on the stream, on each repair request and on each reply (chunk), the AP's loop
    polling every 50 ms and replies coming one RTT (0.1 s) after their request, until the planner settles."""
    rng = random.Random(seed)
    p = _planner(n)
    t = 0.0
    for i in range(n):
        t += SIZE / RATE
        if rng.random() >= loss:
            p.arrived(i, SIZE, t)
    pending: list[tuple[float, list[int]]] = []
    while not p.settled(t):
        t += 0.05
        assert t < 600, "the upload never settled"
        for at, items in [x for x in pending if x[0] <= t]:
            pending.remove((at, items))
            got = [(i, SIZE) for i in items if rng.random() >= loss]
            if got:
                p.replied(got, at)
        due = p.due(t)
        if due:
            p.asked(due, t)
            alive = robot_dies_at is None or t < robot_dies_at
            if alive and rng.random() >= loss:
                pending.append((t + 0.1, due))
    return p


def test_a_robot_that_answers_is_not_given_up_on_at_20_percent_loss() -> None:
    """Three asks lost in a row is one lost chunk in 21 at 20 % loss each way: while the robot answers some of its
    requests, the planner keeps asking (ask_limit), so no chunk of 60 lossy uploads is given up."""
    given_up = [len(_lossy_upload(seed, 0.2).given_up) for seed in range(60)]
    assert given_up == [0] * 60


def test_a_robot_that_dies_mid_repair_is_given_up_on_within_bounded_asks() -> None:
    p = _lossy_upload(7, 0.2, robot_dies_at=3.0)
    assert p.given_up, "the dead robot's missing chunks are given up, so the model is finished by fallback"
    assert max(a.count for a in p.asks.values()) <= p.attempts * 4
