"""common.sendq: how long a paced upload waits on the queues it can see, and the kernel's TCP send queue."""

from __future__ import annotations

import socket
import time

import pytest

from common.netem import SharedBucket
from common.sendq import QueueLimits, TcpSendQueue, queue_wait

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
