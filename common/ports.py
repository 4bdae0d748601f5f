"""Free TCP ports on 127.0.0.1 for routers that start a few seconds later, outside the kernel's ephemeral range.

A port the kernel hands out with `bind(0)` lies in the ephemeral range, the same range it takes the source port of
every outgoing connection from: between the check and the router's own bind (a fork server, imports, seconds on a
loaded machine) any process's connection can take it, and Zenoh's clients open many (what happened:
docs/history.md). A port below (or above) that range is never given to a connection, so only another explicit bind
can take it; the ports are drawn at random there and checked free."""

from __future__ import annotations

import os
import random
import socket
from pathlib import Path

#: Linux's default ephemeral range, when /proc does not say.
DEFAULT_EPHEMERAL = (32768, 60999)
#: The lowest port drawn: above the registered services most hosts run.
LOWEST = 10000

_draw = random.SystemRandom()  # not the seeded generators: two runs with one seed must not draw one port


def ephemeral_range() -> tuple[int, int]:
    """The kernel's range for the source ports of outgoing connections (inclusive)."""
    try:
        lo, hi = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        return DEFAULT_EPHEMERAL
    return lo, hi


def is_free(port: int) -> bool:
    """Whether a TCP socket can bind 127.0.0.1:`port` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


#: "k/n": this process draws only from the k-th of n equal slices of each range (0 <= k < n), so that n test
#: workers running at once (pytest-xdist, tests/conftest.py sets it) never draw the same port; unset: all of it.
SHARE_ENV = "BJOT_PORT_SHARE"


def port_share() -> tuple[int, int]:
    """(k, n) from BJOT_PORT_SHARE, (0, 1) when unset; ValueError on a malformed value."""
    raw = os.environ.get(SHARE_ENV, "").strip()
    if not raw:
        return 0, 1
    try:
        k, n = (int(v) for v in raw.split("/"))
    except ValueError:
        raise ValueError(f"{SHARE_ENV}={raw!r}: expected k/n, e.g. 0/2") from None
    if not 0 <= k < n:
        raise ValueError(f"{SHARE_ENV}={raw!r}: expected 0 <= k < n")
    return k, n


def _slice(first: int, last: int, k: int, n: int) -> tuple[int, int]:
    size = (last - first + 1) // n
    return first + k * size, first + (k + 1) * size - 1


def free_port_run(n: int = 1, tries: int = 200) -> int:
    """A port p with p .. p+n-1 all free on 127.0.0.1 now and outside the ephemeral range (the edge's AP routers
    listen on port + a), within this process's share of it (BJOT_PORT_SHARE)."""
    lo, hi = ephemeral_range()
    k, workers = port_share()
    shares = [_slice(a, b, k, workers) for a, b in ((LOWEST, lo - 1), (hi + 1, 65535))]
    spans = [(a, b - n + 1) for a, b in shares if b - a + 1 >= n]
    for _ in range(tries):
        if not spans:
            break
        first, last = _draw.choice(spans)
        p = _draw.randint(first, last)
        if all(is_free(p + k) for k in range(n)):
            return p
    raise OSError(f"found no {n} consecutive free ports on 127.0.0.1 outside the ephemeral range {lo}-{hi}")


def free_port() -> int:
    """One port free on 127.0.0.1 now, outside the ephemeral range."""
    return free_port_run(1)
