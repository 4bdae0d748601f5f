"""Free ports for routers that start later: outside the kernel's ephemeral range, free, consecutive (common.ports)."""

from __future__ import annotations

import socket

import pytest

from common import ports


def test_free_ports_lie_outside_the_ephemeral_range_and_are_free() -> None:
    lo, hi = ports.ephemeral_range()
    for n in (1, 2, 8):
        for _ in range(20):
            p = ports.free_port_run(n)
            assert all(not lo <= p + k <= hi for k in range(n)) and p >= ports.LOWEST and p + n - 1 <= 65535
            with socket.socket() as s:  # free: it can be bound
                s.bind(("127.0.0.1", p + n - 1))


def test_a_port_taken_is_not_free() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        assert not ports.is_free(s.getsockname()[1])


def test_no_room_outside_the_range_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ports, "ephemeral_range", lambda: (ports.LOWEST, 65535))
    with pytest.raises(OSError, match="no 2 consecutive free ports"):
        ports.free_port_run(2)


def test_workers_draw_from_disjoint_shares(monkeypatch: pytest.MonkeyPatch) -> None:
    """BJOT_PORT_SHARE k/n: each of n test workers draws whole runs from its own slice of each range, so two
    workers never draw the same port; a malformed share is a clear error."""
    drawn: dict[int, set[int]] = {}
    for k in range(3):
        monkeypatch.setenv(ports.SHARE_ENV, f"{k}/3")
        drawn[k] = {p + i for p in (ports.free_port_run(4) for _ in range(40)) for i in range(4)}
    assert not drawn[0] & drawn[1] and not drawn[1] & drawn[2] and not drawn[0] & drawn[2]
    for bad in ("2", "3/3", "a/b", "-1/2"):
        monkeypatch.setenv(ports.SHARE_ENV, bad)
        with pytest.raises(ValueError, match="BJOT_PORT_SHARE"):
            ports.free_port()
