"""How much a sender's path still holds, so that a paced upload keeps the queues short (docs/deploy.md, "A shared
cell per AP").

A model upload fills a radio only if it keeps a little queued at the bottleneck, and keeps small messages fast
only if that queue stays short. Where the bottleneck is decides what the sender can see of it:

- the application emulator's own link: the bytes it holds (`LinkEmulator.queue_bytes`);
- the emulator's shared cell: the cell's backlog, every robot's bytes together (`SharedBucket.backlog_s`);
- the kernel (``bjot up --netns``, tc tbf on a cell's bridge): this process's TCP send queue, the bytes written
  to the socket that its peer has not acknowledged yet (``SIOCOUTQ``), which is this robot's part of the cell's
  queue plus what is in flight. `TcpSendQueue` reads it off the sockets Zenoh opened in this process.

`queue_wait` is the pure decision: how long to wait before the next chunk, from those readings.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import struct
import termios
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

#: SIOCOUTQ (= TIOCOUTQ on Linux): bytes in a TCP socket's send queue not yet acknowledged by the peer.
SIOCOUTQ = termios.TIOCOUTQ
#: `DelayPacer` steps once per this many bytes acknowledged (a 1 KiB chunk on the wire): a 4 KiB chunk counts four
#: steps, so the pace moves as fast per second whatever the chunk size (an upload of 4 KiB chunks has a quarter of
#: the acknowledgements).
STEP_UNIT_BYTES = 1_045
#: How often the socket list is re-read (Zenoh may reconnect: a new socket, a new fd).
RESCAN_S = 1.0
#: ... and while none was found, this often (the session may still be connecting).
EMPTY_RESCAN_S = 0.2


@dataclass(frozen=True, slots=True)
class QueueLimits:
    """How much each queue may hold before the next chunk waits."""

    own_bytes: int = 2_200
    """the emulated link's own queue (a private radio, or this robot's reservations in a cell)"""
    cell_bytes: int = 1_100
    """the emulator cell's backlog, every robot's together (about one chunk: a status waits at most about two)"""
    tcp_bytes: int = 3_000
    """this process's TCP send queue and what its emulator still holds for it: a bound under `DelayPacer`,
    which keeps the cell's queue shorter still"""


def queue_wait(limits: QueueLimits, *, own_bytes: int = 0, cell_backlog_s: float = 0.0, cell_rate: float = 0.0,
               tcp_bytes: int | None = None, poll_s: float = 0.002) -> float:
    """Seconds to wait before the next chunk goes (0: send now), from what each queue holds.

    `cell_backlog_s` is the cell's backlog in seconds at its rate `cell_rate` (bytes/s): the wait is the time
    until it has drained to `limits.cell_bytes`. The other two queues drain at a rate the sender does not know,
    so a full one is polled again after `poll_s`. `tcp_bytes` None: no TCP queue seen."""
    if own_bytes < 0 or cell_backlog_s < 0 or cell_rate < 0 or poll_s <= 0:
        raise ValueError("queue readings must be >= 0 and poll_s > 0")
    wait = 0.0
    if own_bytes > limits.own_bytes:
        wait = poll_s
    if tcp_bytes is not None and tcp_bytes > limits.tcp_bytes:
        wait = max(wait, poll_s)
    if cell_rate > 0:
        over = cell_backlog_s - limits.cell_bytes / cell_rate
        if over > 0:
            wait = max(wait, over)
    return wait


class DelayPacer:
    """A delay-based pace for one sender of a shared FIFO (a kernel cell), LEDBAT's idea on what a FIFO gives
    every flow alike: the delay of its queue.

    Each chunk's sojourn runs from its send until the transport holds none of its bytes any more (the peer
    acknowledged them: `held_bytes` = the TCP send queue + what the emulator still holds); the least sojourn
    seen is the path's fixed part (latency, the chunk's own time on the channel), so sojourn - least is the
    queue's delay ahead of it, the same for every robot of the cell. Below `target_s` the pace rises, above
    it it falls, each step in proportion to how far off it is: n robots together settle where the queue holds
    about `target_s`, the cell full and a status waiting about that long. Pure: times and byte counts given."""

    def __init__(self, max_rate: float, start_rate: float, *, min_rate: float | None = None,
                 target_s: float = 0.02, step: float = 0.02, unit_bytes: int = STEP_UNIT_BYTES) -> None:
        if max_rate <= 0 or start_rate <= 0 or target_s <= 0 or not 0 < step < 1 or unit_bytes <= 0:
            raise ValueError("rates, target_s and unit_bytes must be > 0, step in (0, 1)")
        self.max_rate = float(max_rate)
        self.min_rate = float(min_rate) if min_rate is not None else self.max_rate / 50
        self.rate = min(self.max_rate, max(self.min_rate, float(start_rate)))
        self.target_s, self.step = float(target_s), float(step)
        self.unit_bytes = int(unit_bytes)
        self.least_s = float("inf")
        self.queue_s = 0.0
        self.samples = 0
        self._sent = 0
        self._flight: deque[tuple[int, float, int]] = deque()  # (bytes sent up to and with a chunk, its send time,
        # its bytes)

    def sent(self, t: float, nbytes: int) -> None:
        """A chunk of `nbytes` went at t."""
        self._sent += int(nbytes)
        self._flight.append((self._sent, t, int(nbytes)))

    def observe(self, t: float, held_bytes: int) -> float:
        """The transport holds `held_bytes` of what was sent at t: every chunk wholly delivered since the last
        call adjusts the pace. Returns the pace, bytes/s."""
        delivered = self._sent - max(0, int(held_bytes))
        while self._flight and self._flight[0][0] <= delivered:
            _, t_sent, nbytes = self._flight.popleft()
            units = max(nbytes, 1) / self.unit_bytes  # the steps are per `unit_bytes` acknowledged, whatever the chunk
            sojourn = max(0.0, t - t_sent)
            self.least_s = min(self.least_s, sojourn)
            self.queue_s = sojourn - self.least_s
            self.samples += 1
            off = (self.target_s - self.queue_s) / self.target_s  # > 0: room in the queue; < 0: too long
            # per unit_bytes acknowledged, up by a step of the whole cell's rate, down by a fraction of its own (AIMD:
            # the robots of a cell, which all see the same delay, converge to equal shares); down at half the
            # step, as a busy CPU also stretches a sojourn
            if off > 0:
                self.rate += self.step * self.max_rate * min(1.0, off) * units
            else:
                self.rate *= max(0.5, 1.0 + 0.5 * self.step * off) ** units
            self.rate = min(self.max_rate, max(self.min_rate, self.rate))
        return self.rate


def _outq(fd: int) -> int | None:
    """SIOCOUTQ of one socket fd, or None when it is not (or no longer) a TCP socket."""
    try:
        raw = fcntl.ioctl(fd, SIOCOUTQ, b"\0\0\0\0")
    except OSError:
        return None
    return int(struct.unpack("i", raw)[0])


def _tcp_peer(fd: int) -> tuple[str, int] | None:
    """(peer address, port) of a connected TCP socket fd of this process, else None (without taking the fd)."""
    try:
        dup = os.dup(fd)
    except OSError:  # closed meanwhile
        return None
    try:
        s = socket.socket(fileno=dup)
    except OSError:
        os.close(dup)
        return None
    try:
        if s.type != socket.SOCK_STREAM or s.family not in (socket.AF_INET, socket.AF_INET6):
            return None
        peer = s.getpeername()
        return str(peer[0]), int(peer[1])
    except OSError:
        return None
    finally:
        s.detach()
        os.close(dup)


class TcpSendQueue:
    """The bytes this process's TCP connections to `ports` hold unacknowledged (the most of any one of them).

    Reads the kernel's own count (``SIOCOUTQ``) on the sockets the process has open, found in /proc/self/fd and
    kept by fd number, re-checked every `RESCAN_S`; no fd is held between calls, so a socket Zenoh closes
    closes. `ports`: the routers' ports (a robot's session dials them); empty: every connected TCP socket.
    `available()` is False where no such socket exists (then a sender cannot see this queue)."""

    def __init__(self, ports: set[int] | frozenset[int] = frozenset(), *, fd_dir: str = "/proc/self/fd",
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.ports = frozenset(int(p) for p in ports)
        self.fd_dir = fd_dir
        self.clock = clock
        self._fds: list[tuple[int, str]] = []  # (fd, its /proc link: socket:[inode])
        self._scanned = -float("inf")

    def _scan(self) -> None:
        found: list[tuple[int, str]] = []
        with contextlib.suppress(OSError):
            for name in os.listdir(self.fd_dir):
                try:
                    fd = int(name)
                    link = os.readlink(f"{self.fd_dir}/{name}")
                except (ValueError, OSError):
                    continue
                if not link.startswith("socket:"):
                    continue
                peer = _tcp_peer(fd)
                if peer is not None and (not self.ports or peer[1] in self.ports):
                    found.append((fd, link))
        self._fds = found
        self._scanned = self.clock()

    def bytes(self) -> int | None:
        """The largest unacknowledged send queue among the matching sockets, bytes; None: no such socket."""
        age = self.clock() - self._scanned
        if age >= RESCAN_S or (not self._fds and age >= EMPTY_RESCAN_S):
            self._scan()
        best: int | None = None
        for fd, link in self._fds:
            try:
                if os.readlink(f"{self.fd_dir}/{fd}") != link:  # closed and reused: look again next time
                    self._scanned = -float("inf")
                    continue
            except OSError:
                self._scanned = -float("inf")
                continue
            n = _outq(fd)
            if n is not None:
                best = n if best is None else max(best, n)
        return best

    def available(self) -> bool:
        """Whether a matching TCP socket is open now."""
        return self.bytes() is not None
