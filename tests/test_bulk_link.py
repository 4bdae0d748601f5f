"""Issue 22, small messages on a scarce radio: model transfers on a Zenoh link of their own (`ZenohOptions.bulk_tos`,
docs/deploy.md "Small messages ahead of models"). The connect list it builds is checked on its own (pure); a real
router and client then show the two links open, each message on the link of its priority, and only the bulk link's
socket marked with the TOS that the kernel's queues hold back (app.netns)."""

from __future__ import annotations

import json
import os
import socket
import time

import pytest
import zenoh

from common.errors import TransportError
from common.ports import free_port
from common.zenoh_cli import BULK_PRIORITIES, MAIN_PRIORITIES, ZenohOptions, build_zenoh_config, bulk_link_endpoints

CS1 = 0x20


def test_each_router_dialled_gets_a_group_of_two_links_first_preferred_kept() -> None:
    got = bulk_link_endpoints(["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447#iface=eth0", "unixsock-stream/x.sock"], CS1)
    assert got[0] == {"strategy": "allOf", "locators": [f"tcp/10.0.0.1:7447?prio={MAIN_PRIORITIES}",
                                                         f"tcp/10.0.0.1:7447?prio={BULK_PRIORITIES}#dscp=0x20"]}
    assert got[1] == {"strategy": "allOf", "locators": [f"tcp/10.0.0.2:7447?prio={MAIN_PRIORITIES}#iface=eth0",
                                                         f"tcp/10.0.0.2:7447?prio={BULK_PRIORITIES}#iface=eth0;"
                                                         "dscp=0x20"]}
    assert got[2] == "unixsock-stream/x.sock", "no TOS on a Unix socket: it stays one link"


def test_metadata_is_kept_and_conflicts_and_bad_tos_are_refused() -> None:
    [group] = bulk_link_endpoints(["tls/ap-0:7447?rel=1"], CS1)
    assert isinstance(group, dict) and group["locators"][0] == f"tls/ap-0:7447?rel=1;prio={MAIN_PRIORITIES}"
    with pytest.raises(TransportError, match="already sets"):
        bulk_link_endpoints(["tcp/10.0.0.1:7447?prio=0-7"], CS1)
    with pytest.raises(TransportError, match="already sets"):
        bulk_link_endpoints(["tcp/10.0.0.1:7447#dscp=0x10"], CS1)
    for tos in (0, 256, -1):
        with pytest.raises(TransportError, match="1..255"):
            bulk_link_endpoints(["tcp/10.0.0.1:7447"], tos)


def test_the_built_config_dials_the_groups_and_allows_two_links() -> None:
    conf = build_zenoh_config(ZenohOptions(connect=["tcp/10.0.0.1:7447"], bulk_tos=CS1))
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 2
    [group] = json.loads(conf.get_json("connect/endpoints"))
    assert group["strategy"] == "allOf" and len(group["locators"]) == 2
    router = build_zenoh_config(ZenohOptions(mode="router", connect=[], listen=["tcp/127.0.0.1:7447"], bulk_tos=CS1))
    assert json.loads(router.get_json("transport/unicast/max_links")) == 2, "a router accepts a client's second link"
    plain = build_zenoh_config(ZenohOptions(connect=["tcp/10.0.0.1:7447"]))
    assert json.loads(plain.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(plain.get_json("transport/unicast/max_links")) == 1


def _router_sockets(port: int) -> list[tuple[int, int]]:
    """(IP TOS, bytes the kernel still holds or sent: SIOCOUTQ is 0 once acked, so TCP_INFO's bytes_acked) of this
    process's TCP connections to `port`."""
    out = []
    for name in os.listdir("/proc/self/fd"):
        try:
            fd = int(name)
            if not os.readlink(f"/proc/self/fd/{name}").startswith("socket:"):
                continue
            s = socket.socket(fileno=os.dup(fd))
        except (ValueError, OSError):
            continue
        try:
            if s.type == socket.SOCK_STREAM and s.family == socket.AF_INET and s.getpeername()[1] == port:
                info = s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 256)
                bytes_acked = int.from_bytes(info[120:128], "little")  # struct tcp_info.tcpi_bytes_acked
                out.append((s.getsockopt(socket.IPPROTO_IP, socket.IP_TOS), bytes_acked))
        except OSError:
            pass
        finally:
            s.close()
    return out


def test_a_client_sends_model_priorities_on_the_marked_link_and_the_rest_on_the_other() -> None:
    port = free_port()
    router = zenoh.open(build_zenoh_config(ZenohOptions(mode="router", connect=[], listen=[f"tcp/127.0.0.1:{port}"],
                                                        bulk_tos=CS1)))
    got: list[tuple[str, zenoh.Priority]] = []
    sub = router.declare_subscriber("t/**", lambda s: got.append((str(s.key_expr), s.priority)))
    client = zenoh.open(build_zenoh_config(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"], bulk_tos=CS1)))
    try:
        deadline = time.monotonic() + 10
        while len(list(client.info.links())) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sorted(str(link.priorities) for link in client.info.links()) == ["(0, 5)", "(6, 7)"]
        before = dict(_router_sockets(port))
        assert sorted(before) == [0, CS1], "two connections, only one marked"
        for i in range(20):
            client.put(f"t/low/{i}", b"x" * 4000, priority=zenoh.Priority.DATA_LOW)
            client.put(f"t/data/{i}", b"y" * 10)
        while len(got) < 40 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(got) == 40
        time.sleep(0.2)
        after = dict(_router_sockets(port))
        assert after[CS1] - before[CS1] >= 20 * 4000, "the model's bytes went on the marked link"
        assert after[0] - before[0] < 20 * 4000 / 10, "... and not on the other one"
    finally:
        sub.undeclare()
        client.close()
        router.close()
