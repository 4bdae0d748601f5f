"""common.sendq: how long a paced upload waits on the queues it can see, and the kernel's TCP send queue."""

from __future__ import annotations

import socket
import time

import pytest

from common.netem import SharedBucket
from common.sendq import STEP_UNIT_BYTES, DelayPacer, QueueLimits, TcpSendQueue, queue_wait

LIMITS = QueueLimits(own_bytes=2_200, cell_bytes=1_100, tcp_bytes=4_500)


def test_nothing_queued_sends_at_once() -> None:
    assert queue_wait(LIMITS) == 0.0
    assert queue_wait(LIMITS, own_bytes=2_200, tcp_bytes=4_500) == 0.0


def test_own_or_tcp_queue_full_polls_again() -> None:
    assert queue_wait(LIMITS, own_bytes=2_201, poll_s=0.003) == 0.003
    assert queue_wait(LIMITS, tcp_bytes=9_000, poll_s=0.003) == 0.003
    assert queue_wait(LIMITS, tcp_bytes=None) == 0.0  # no TCP queue seen: no wait for it


def test_cell_backlog_waits_until_one_chunk_is_left() -> None:
    rate = 125_000.0  # 1 Mbit/s
    # 20 ms of backlog, the limit is 1,100 B = 8.8 ms of it: wait the 11.2 ms it takes to drain to that
    assert queue_wait(LIMITS, cell_backlog_s=0.020, cell_rate=rate) == pytest.approx(0.020 - 1_100 / rate)
    assert queue_wait(LIMITS, cell_backlog_s=0.008, cell_rate=rate) == 0.0
    # the longer of the waits wins
    assert queue_wait(LIMITS, cell_backlog_s=0.020, cell_rate=rate, own_bytes=10_000, poll_s=0.05) == 0.05


def test_bad_readings_are_refused() -> None:
    with pytest.raises(ValueError):
        queue_wait(LIMITS, own_bytes=-1)
    with pytest.raises(ValueError):
        queue_wait(LIMITS, poll_s=0)


def test_shared_bucket_backlog(tmp_path) -> None:
    cell = SharedBucket(tmp_path / "c.cell", 1_000.0, 100)
    assert cell.backlog_s(0.0) == 0.0
    cell.consume(100, 0.0)  # within the bucket: no backlog
    assert cell.backlog_s(0.0) == 0.0
    cell.consume(500, 0.0)  # 0.5 s on the channel
    assert cell.backlog_s(0.0) == pytest.approx(0.5)
    assert cell.backlog_s(0.4) == pytest.approx(0.1)
    assert cell.backlog_s(1.0) == 0.0
    other = SharedBucket(tmp_path / "c.cell", 1_000.0, 100)  # another process's view of the same cell
    other.consume(200, 0.4)
    assert cell.backlog_s(0.4) == pytest.approx(0.3)
    cell.close()
    other.close()


def test_tcp_send_queue_reads_the_kernel() -> None:
    """A real connection whose peer does not read: the bytes it holds unacknowledged show, and go once read."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    port = srv.getsockname()[1]
    q = TcpSendQueue({port})
    assert q.bytes() is None and not q.available()  # no connection to that port yet
    client = socket.create_connection(("127.0.0.1", port))
    peer, _ = srv.accept()
    try:
        q._scanned = -float("inf")  # the connection is new: look now, not at the next rescan
        assert q.bytes() == 0
        client.setblocking(False)
        sent = 0
        try:
            while True:
                sent += client.send(b"x" * 65_536)
        except BlockingIOError:
            pass
        held = q.bytes()
        assert held is not None and 0 < held <= sent
        got = 0
        deadline = time.monotonic() + 30
        while q.bytes() and time.monotonic() < deadline:
            try:
                got += len(peer.recv(1 << 20, socket.MSG_DONTWAIT))
            except BlockingIOError:
                time.sleep(0.005)
        assert q.bytes() == 0 and got <= sent
    finally:
        client.close()
        peer.close()
        srv.close()
    q._scanned = -float("inf")
    assert q.bytes() is None  # closed: nothing held, no fd kept open by the probe


def test_senders_that_wait_on_the_cell_fill_it_and_keep_its_queue_short(tmp_path) -> None:
    """Six paced uploads on one emulated cell (the real SharedBucket, a fake clock): each sender waits as the
    pacer does (`queue_wait` on the cell's backlog, then its own pace of 0.9 of the cell). While two or more
    upload, the cell is busy >= 0.9 of the time, and no chunk is offered with more than ~2 chunks queued."""
    from common.netem import TokenBucket

    rate, chunk, chunks, n = 125_000.0, 1_045, 135, 6
    cell = SharedBucket(tmp_path / "cell", rate, 16_384)
    limits = QueueLimits()
    t, step = 0.0, 0.0005
    left = [chunks] * n
    start = [0.3 * i for i in range(n)]  # staggered starts
    pace = [TokenBucket(0.9 * rate, 2_200, 0.0) for _ in range(n)]
    next_at = list(start)
    busy: list[tuple[float, float]] = []
    worst_backlog = 0.0
    ends = [0.0] * n
    paced = [False] * n  # the chunk has its pace token: it goes at next_at whatever the queue
    while any(left):
        for i in range(n):
            if not left[i] or t < next_at[i]:
                continue
            backlog = cell.backlog_s(t)
            if not paced[i]:  # as the pacer: first the queues, then the pace, then send
                wait = queue_wait(limits, cell_backlog_s=backlog, cell_rate=rate)
                if wait > 0:
                    next_at[i] = t + wait
                    continue
                go = pace[i].consume(chunk, t)
                if go > t:
                    paced[i], next_at[i] = True, go
                    continue
            paced[i] = False
            worst_backlog = max(worst_backlog, backlog)
            s, e = cell.consume(chunk, t)
            busy.append((s, e))
            ends[i] = e
            left[i] -= 1
            next_at[i] = t
        t += step
    cell.close()
    # the interval with two or more uploads: from the second start to the second-last end
    a, b = sorted(start)[1], sorted(ends)[-2]
    carried = sum(max(0.0, min(e, b) - max(s, a)) for s, e in busy)
    assert carried / (b - a) >= 0.9
    assert worst_backlog * rate <= limits.cell_bytes + 2 * chunk


def test_delay_pacer_rises_while_the_queue_is_short_and_falls_when_it_grows() -> None:
    dp = DelayPacer(max_rate=100_000.0, start_rate=10_000.0, target_s=0.02)
    t = 0.0
    for _ in range(5):  # each chunk acknowledged 10 ms after it went: the least sojourn, no queue
        dp.sent(t, 1_000)
        t += 0.010
        dp.observe(t, 0)
    assert dp.queue_s == pytest.approx(0.0) and dp.rate > 10_000.0
    risen = dp.rate
    dp.sent(t, 1_000)
    dp.observe(t + 0.005, 1_000)  # still held: no sample
    assert dp.rate == risen and dp.samples == 5
    dp.observe(t + 0.110, 0)  # acknowledged 110 ms on: 100 ms of queue ahead of it
    assert dp.queue_s == pytest.approx(0.100) and dp.rate < risen
    for _ in range(200):  # never above the cell, never below its floor
        dp.sent(t, 1_000)
        t += 0.010
        dp.observe(t, 0)
    assert dp.rate == 100_000.0
    for _ in range(200):
        dp.sent(t, 1_000)
        t += 1.0
        dp.observe(t, 0)
    assert dp.rate == pytest.approx(dp.min_rate)
    with pytest.raises(ValueError):
        DelayPacer(max_rate=0.0, start_rate=1.0)


def test_delay_pacer_steps_per_byte_so_bigger_chunks_move_it_as_fast() -> None:
    """The same bytes acknowledged in 4 KiB chunks or in 1 KiB chunks move the pace alike, up while the queue is
    short and down while it is long: an upload of 4 KiB chunks, a quarter of the acknowledgements, ramps as fast."""
    def run(chunk: int, n: int, queue_s: float) -> float:
        dp = DelayPacer(max_rate=125_000.0, start_rate=20_000.0, target_s=0.08)
        t = 0.0
        dp.sent(t, STEP_UNIT_BYTES)
        dp.observe(t + 0.01, 0)  # the least sojourn: 10 ms
        for _ in range(n):
            t += 0.1
            dp.sent(t, chunk)
            dp.observe(t + 0.01 + queue_s, 0)
        return dp.rate

    for queue_s in (0.0, 0.04, 0.2):  # room, half the target, far above it
        small, big = run(STEP_UNIT_BYTES, 40, queue_s), run(4 * STEP_UNIT_BYTES, 10, queue_s)
        assert big == pytest.approx(small, rel=0.02), queue_s
    assert run(4 * STEP_UNIT_BYTES, 10, 0.0) > 20_000.0 + 0.5 * (125_000.0 - 20_000.0)
    with pytest.raises(ValueError):
        DelayPacer(max_rate=1.0, start_rate=1.0, unit_bytes=0)


def test_delay_pacers_sharing_one_fifo_fill_it_with_a_short_queue() -> None:
    """Six DelayPacers on one simulated FIFO of 125,000 B/s (a fake clock, acknowledgements at once): together
    they keep it >= 0.9 busy, its queue within a few targets (each robot's TCP queue bounds it too), and their
    rates within 2x of each other."""
    rate, chunk, n, target = 125_000.0, 1_045, 6, 0.02
    pacers = [DelayPacer(0.9 * rate, 0.9 * rate / n * (1 + i / 3), target_s=target) for i in range(n)]
    next_send = [0.0] * n
    fifo_free = 0.0  # when the channel has sent everything queued so far
    acks: list[list[float]] = [[] for _ in range(n)]  # per pacer: when each of its chunks is acknowledged
    t, step, busy, queue_seen = 0.0, 0.001, 0.0, []
    while t < 20.0:
        for i, dp in enumerate(pacers):
            held = chunk * sum(1 for a in acks[i] if a > t)
            dp.observe(t, held)
            acks[i] = [a for a in acks[i] if a > t]
            if t >= next_send[i] and held <= 3_000:
                start = max(t, fifo_free)
                queue_seen.append(start - t)
                fifo_free = start + chunk / rate
                busy += chunk / rate
                acks[i].append(fifo_free)
                dp.sent(t, chunk)
                next_send[i] = t + chunk / dp.rate
        t += step
    assert busy / t >= 0.9
    late = sorted(queue_seen[len(queue_seen) // 2:])  # once settled
    assert late[len(late) // 2] <= 3 * target
    rates = [dp.rate for dp in pacers]
    assert max(rates) <= 2 * min(rates)
