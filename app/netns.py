"""Multi-host on one box: every role in its own Linux network namespace, star-wired to a router namespace
(the star topology) or wired as the edge (`EdgeNetnsTopology`: robots' radios to their AP's namespace, the APs
cabled together).

`run_in_netns(nodes)` creates, for one run,

- a router namespace ``bjot<pid>-router`` holding the router's address (``10.213.0.1`` on its loopback
  by default) and one veth end per node (``n0``, ``n1``, ...);
- one namespace per node (``bjot<pid>-robot-0``, ...) holding the other veth end (``eth0``,
  ``10.213.<i+1>.2/24``) and a default route to the router namespace;
- `tc tbf` on both ends of every shaped veth (``tbf`` shapes egress, so one qdisc per direction);

and tears everything down when the block ends, whatever happened: it kills every process still
inside its namespaces, then deletes the namespaces (which deletes the veths). No address is ever
put on an interface outside the namespaces it created.

The launcher itself stays in the host namespace; it reaches the router through the Unix socket
`NetnsTopology.launcher_endpoint` (the router must listen on it), which crosses no veth, so the
veth counters hold role traffic only. `NetnsTopology.counters()` reads the veth byte counters
(``ip -s -j link``, the wire truth: Ethernet + IP + TCP + Zenoh framing), and `link_report()`
puts them beside the application's own byte counts for report.json.

Turn Zenoh shared memory off in every process of such a run (``transport.shared_memory.enabled:
false``): /dev/shm is shared across network namespaces, so large payloads would bypass the veths.

Needs root (CAP_NET_ADMIN) and iproute2; `netns_available()` says whether this host can do it.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from app.roles import ROLES, mission_roles, node_name
from app.topology import DEFAULT_TOPOLOGY, home_ap
from common.config import MissionConfig
from common.errors import BjotError
from common.meter import totals
from common.netem import cell_dir, read_cell, read_cells

NS_PREFIX = "bjot"
ROUTER = "router"
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,40}$")
_MTU = 1500
TCP_CC = "cubic"


class NetnsError(BjotError):
    """A namespace, veth or qdisc could not be created or read (message names the command)."""


@dataclass(frozen=True)
class NodeSpec:
    """One process's namespace and its link to the router namespace."""

    name: str
    """the node's name, e.g. ``robot-0`` (letters, digits, ``_.-``)"""
    rate_kbit: float = 0.0
    """tbf rate in kbit/s applied in both directions of the link; 0 = unshaped"""
    up_rate_kbit: float | None = None
    """node -> router rate if different from `rate_kbit` (None = same)"""
    burst_bytes: int = 0
    """tbf bucket depth; 0 = max(10 ms of rate, 2 MTU)"""
    queue_ms: float = 1000.0
    """how long a packet may wait in tbf before it is dropped (sets tbf's byte limit)"""
    role: str = ""
    """the role, for reports (defaults to the name up to its last ``-``)"""


@dataclass
class LinkInfo:
    """What was built for one node."""

    node: str
    role: str
    netns: str
    router_if: str
    node_if: str
    router_addr: str
    node_addr: str
    down_rate_kbit: float
    up_rate_kbit: float
    far_netns: str = ""
    """the namespace of the far end (`router_if` lives there): the router's (star), an AP's or the cable's (edge)"""
    kind: str = "star"
    """``star`` (to the router), ``radio`` (a robot to its AP) or ``cable`` (an AP or the scanner to the others)"""
    peer: str = ROUTER
    """the node at the far end: ``router``, ``ap-I`` (a radio link) or ``cable``"""


@dataclass
class LinkCounters:
    """Veth byte counters of one link, from the node's side (tx = node -> router)."""

    node: str
    role: str
    tx_bytes: int
    rx_bytes: int
    tx_packets: int
    rx_packets: int
    tx_dropped: int
    router_tx_dropped: int
    up_rate_kbit: float
    down_rate_kbit: float
    kind: str = "star"
    peer: str = ROUTER


def netns_available() -> tuple[bool, str]:
    """(True, "") when this process can create network namespaces; else (False, why)."""
    if os.name != "posix" or not Path("/proc/self/ns/net").exists():
        return False, "network namespaces need Linux"
    if os.geteuid() != 0:
        return False, "network namespaces need root (CAP_NET_ADMIN)"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return False, f"`{tool}` (iproute2) not found"
    return True, ""


def _run(argv: Sequence[str], *, check: bool = True, timeout: float = 20.0) -> subprocess.CompletedProcess[str]:
    try:
        proc = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise NetnsError(f"{' '.join(argv)}: {e}") from e
    if check and proc.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: {proc.stderr.strip() or f'exit {proc.returncode}'}")
    return proc


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists (one of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def list_namespaces() -> list[str]:
    """Every network namespace name that `ip netns` knows."""
    out = _run(["ip", "-j", "netns", "list"], check=False).stdout.strip()
    if not out:
        return []
    try:
        return [entry["name"] for entry in json.loads(out)]
    except (ValueError, KeyError, TypeError):
        return [line.split()[0] for line in out.splitlines() if line.strip()]


def _kill_namespace_processes(ns: str, deadline_s: float = 3.0) -> None:
    pids = [int(p) for p in _run(["ip", "netns", "pids", ns], check=False).stdout.split() if p.isdigit()]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = [p for p in pids if pid_alive(p)]
        for p in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, sig)
        end = time.monotonic() + deadline_s
        while pids and time.monotonic() < end:
            pids = [p for p in pids if pid_alive(p)]
            time.sleep(0.05)
        if not pids:
            return


def delete_namespace(ns: str) -> None:
    """Kill what runs inside `ns`, then delete it (its veths go with it)."""
    _kill_namespace_processes(ns)
    _run(["ip", "netns", "delete", ns], check=False)


def cleanup_stale(prefix: str = NS_PREFIX) -> list[str]:
    """Delete namespaces left by a bjot run whose launcher died (``<prefix><pid>-*`` with a dead pid)."""
    removed = []
    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)-")
    for ns in list_namespaces():
        m = pattern.match(ns)
        if m and not pid_alive(int(m.group(1))):
            delete_namespace(ns)
            removed.append(ns)
    return removed


#: The IP TOS byte of bulk traffic: DSCP CS1 ("lower effort", RFC 8622; 802.11's WMM puts it in AC_BK, the
#: background access category). A robot's model uploads leave on a Zenoh link of their own marked so
#: (`common.zenoh_cli.ZenohOptions.bulk_tos`), and every shaped veth queues them behind everything else.
BULK_TOS = 0x20


def _tbf(ns: str, dev: str, rate_kbit: float, burst_bytes: int, queue_ms: float) -> None:
    # One MTU per packet on a shaped veth: with GSO the stack hands tbf 64 KB super-packets, far more than its
    # bucket and most of its queue, and tbf drops dozens of segments at once (seen: 290 drops, TCP backing off
    # for seconds, a model's chunks all given up by the AP); a radio carries frames, not 64 KB bursts.
    _run(["ip", "-n", ns, "link", "set", "dev", dev, "gso_max_segs", "1"])
    rate_bps = rate_kbit * 1000.0 / 8.0
    burst = burst_bytes or max(int(rate_bps * 0.010), 2 * (_MTU + 14))
    limit = max(int(rate_bps * queue_ms / 1000.0), 4 * (_MTU + 14)) + burst
    _run(
        ["tc", "-n", ns, "qdisc", "replace", "dev", dev, "root", "handle", "1:", "tbf",
         "rate", f"{rate_kbit:g}kbit", "burst", str(burst), "limit", str(limit)]
    )  # fmt: skip
    _strict_priority(ns, dev, limit)


def _strict_priority(ns: str, dev: str, limit: int) -> None:
    """Inside tbf (classful: one class, 1:1) a strict priority of two classes: packets marked `BULK_TOS` (model
    uploads, on their own TCP connection) wait in class 10:2 while class 10:1 (everything else: status, events,
    tasks, ACKs, Zenoh's control) has a packet; each a byte FIFO of tbf's own limit. 802.11e/WMM does the same
    on the air with its access categories: a small message waits for no queued model byte, only for the frame
    tbf holds next (tbf takes its child's next packet before it has the tokens for it: at most one MTU).

    This kernel has HTB but not `prio`: two HTB classes of a rate tbf never lets them reach, so HTB never holds
    one back and serves them by `prio` alone."""
    _run(["tc", "-n", ns, "qdisc", "add", "dev", dev, "parent", "1:1", "handle", "10:", "htb", "default", "1"])
    for cls, prio in ((1, 0), (2, 1)):
        _run(["tc", "-n", ns, "class", "add", "dev", dev, "parent", "10:", "classid", f"10:{cls}", "htb",
              "rate", "10gbit", "burst", "64k", "cburst", "64k", "quantum", "1514", "prio", str(prio)])
        _run(["tc", "-n", ns, "qdisc", "add", "dev", dev, "parent", f"10:{cls}", "handle", f"1{cls}:", "bfifo",
              "limit", str(limit)])
    _run(["tc", "-n", ns, "filter", "add", "dev", dev, "parent", "10:", "protocol", "ip", "prio", "1", "u32",
          "match", "ip", "tos", f"{BULK_TOS:#04x}", "0xfc", "flowid", "10:2"])


def exec_argv(namespace: str | None, argv: Sequence[str]) -> list[str]:
    """The command line that runs `argv` inside network namespace `namespace` (None: as it is)."""
    return list(argv) if namespace is None else ["ip", "netns", "exec", namespace, *argv]

class NetnsTopology:
    """A router namespace and one namespace per node; use it through `run_in_netns`."""

    def __init__(
        self,
        nodes: Sequence[NodeSpec | str],
        *,
        subnet: str = "10.213.0.0/16",
        tag: str | None = None,
        socket_dir: str | Path | None = None,
    ) -> None:
        specs = [n if isinstance(n, NodeSpec) else NodeSpec(name=n) for n in nodes]
        names = [s.name for s in specs]
        for name in names:
            if not _NAME_RE.match(name) or name == ROUTER:
                raise NetnsError(f"bad node name {name!r}: use letters, digits, '_.-', not {ROUTER!r}")
        if len(set(names)) != len(names):
            raise NetnsError(f"node names must be unique: {names}")
        net = ipaddress.ip_network(subnet)
        if net.version != 4 or net.prefixlen > 16:
            raise NetnsError(f"subnet {subnet}: need an IPv4 /16 or larger (one /24 per link)")
        if len(specs) > 254:
            raise NetnsError(f"{len(specs)} nodes: at most 254")
        self.specs = specs
        self.tag = tag or f"{NS_PREFIX}{os.getpid()}-"
        self._base = net.network_address
        self.router_ns = self.tag + ROUTER
        self.router_addr = str(self._base + 1)
        self.links: dict[str, LinkInfo] = {}
        self.final_counters: dict[str, LinkCounters] = {}
        self._created: list[str] = []
        self._procs: list[subprocess.Popen[Any]] = []
        self._own_socket_dir = socket_dir is None
        self.socket_dir = Path(socket_dir) if socket_dir else Path(tempfile.mkdtemp(prefix="bjot-netns-"))
        self.closed = False

    # ------------------------------------------------------------------ building

    def _add_ns(self, ns: str) -> None:
        if ns in list_namespaces():
            raise NetnsError(f"network namespace {ns} already exists (another run? `ip netns delete {ns}`)")
        _run(["ip", "netns", "add", ns])
        self._created.append(ns)
        _run(["ip", "-n", ns, "link", "set", "lo", "up"])
        # A new namespace inherits the host's TCP congestion control; this host's BBR (v1) ignores loss and keeps
        # overfilling tbf's queue (seen: a model upload on a 250 kbit/s radio retransmitted 6x and the AP gave
        # up on its chunks). CUBIC, Linux's default, backs off on loss, as TCP over a real radio would.
        _run(["ip", "netns", "exec", ns, "sysctl", "-q", "-w", f"net.ipv4.tcp_congestion_control={TCP_CC}"],
             check=False)
        # No tail loss probe (RFC 8985's TLP: the last segment sent again when no ACK came within 2 SRTT): a radio
        # shared by several uploads varies its queue's delay by more than that, and a paced chunk is always a
        # tail, so every probe was spurious (measured in the 1 Mbit/s cell: 22 probes, 22 DSACKed, 3 % of the
        # model's bytes sent twice). Real losses are still recovered by RACK and the RTO; Linux: 0 = no TLP.
        _run(["ip", "netns", "exec", ns, "sysctl", "-q", "-w", "net.ipv4.tcp_early_retrans=0"], check=False)

    def build(self) -> NetnsTopology:
        """Create the namespaces, veths, addresses, routes and qdiscs (undone by `close`)."""
        self._add_ns(self.router_ns)
        _run(["ip", "-n", self.router_ns, "addr", "add", f"{self.router_addr}/32", "dev", "lo"])
        _run(["ip", "netns", "exec", self.router_ns, "sysctl", "-q", "-w", "net.ipv4.ip_forward=0"], check=False)
        for i, spec in enumerate(self.specs):
            ns = self.tag + spec.name
            self._add_ns(ns)
            r_if, n_if = f"n{i}", "eth0"
            r_addr, n_addr = str(self._base + 256 * (i + 1) + 1), str(self._base + 256 * (i + 1) + 2)
            _run(["ip", "link", "add", r_if, "netns", self.router_ns,
                  "type", "veth", "peer", "name", n_if, "netns", ns])  # fmt: skip
            _run(["ip", "-n", self.router_ns, "addr", "add", f"{r_addr}/24", "dev", r_if])
            _run(["ip", "-n", ns, "addr", "add", f"{n_addr}/24", "dev", n_if])
            _run(["ip", "-n", self.router_ns, "link", "set", r_if, "up"])
            _run(["ip", "-n", ns, "link", "set", n_if, "up"])
            _run(["ip", "-n", ns, "route", "add", "default", "via", r_addr])
            up = spec.rate_kbit if spec.up_rate_kbit is None else spec.up_rate_kbit
            if spec.rate_kbit > 0:
                _tbf(self.router_ns, r_if, spec.rate_kbit, spec.burst_bytes, spec.queue_ms)
            if up > 0:
                _tbf(ns, n_if, up, spec.burst_bytes, spec.queue_ms)
            role = spec.role or (spec.name.rsplit("-", 1)[0] if "-" in spec.name else spec.name)
            self.links[spec.name] = LinkInfo(spec.name, role, ns, r_if, n_if, r_addr, n_addr, spec.rate_kbit, up)
        return self

    # ------------------------------------------------------------------ using

    def netns_of(self, node: str) -> str:
        """The namespace name of `node` (``router`` for the router namespace)."""
        if node == ROUTER:
            return self.router_ns
        if node not in self.links:
            raise NetnsError(f"unknown node {node!r}; nodes: {', '.join(self.links)}")
        return self.links[node].netns

    def router_endpoint(self, port: int = 7447, proto: str = "tcp") -> str:
        """The endpoint every node dials: the router namespace's address, the same from every node."""
        return f"{proto}/{self.router_addr}:{port}"

    def router_listen(self, port: int = 7447, proto: str = "tcp") -> list[str]:
        """What the router listens on: the address nodes dial plus the launcher's Unix socket."""
        return [f"{proto}/0.0.0.0:{port}", self.launcher_endpoint]

    @property
    def launcher_endpoint(self) -> str:
        """A Unix-socket endpoint for processes of the host namespace (the launcher); crosses no veth."""
        return f"unixsock-stream/{self.socket_dir / 'router.sock'}"

    def wrap(self, node: str, argv: Sequence[str]) -> list[str]:
        """`argv` prefixed so that it runs inside `node`'s namespace (``router`` for the router's)."""
        return exec_argv(self.netns_of(node), argv)

    def popen(self, node: str, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen[Any]:
        """Start `argv` inside `node`'s namespace; the process is stopped by `close` if still running."""
        proc = subprocess.Popen(self.wrap(node, argv), **kwargs)
        self._procs.append(proc)
        return proc

    def counters(self) -> dict[str, LinkCounters]:
        """Current veth counters per node (node side: tx = node -> router; plus router-side drops)."""
        out: dict[str, LinkCounters] = {}
        for name, link in self.links.items():
            node = _link_stats(link.netns, link.node_if)
            far_ns = link.far_netns or self.router_ns
            router = _link_stats(far_ns, link.router_if)
            out[name] = LinkCounters(
                node=name,
                role=link.role,
                tx_bytes=node["tx"]["bytes"],
                rx_bytes=node["rx"]["bytes"],
                tx_packets=node["tx"]["packets"],
                rx_packets=node["rx"]["packets"],
                tx_dropped=node["tx"].get("dropped", 0) + _qdisc_drops(link.netns, link.node_if),
                router_tx_dropped=router["tx"].get("dropped", 0) + _qdisc_drops(far_ns, link.router_if),
                up_rate_kbit=link.up_rate_kbit,
                down_rate_kbit=link.down_rate_kbit,
                kind=link.kind,
                peer=link.peer,
            )
        return out

    # ------------------------------------------------------------------ teardown

    def close(self, deadline_s: float = 5.0) -> None:
        """Stop our processes (SIGTERM, then SIGKILL after `deadline_s`), read the counters, delete everything."""
        if self.closed:
            return
        self.closed = True
        try:
            for proc in self._procs:
                if proc.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        proc.terminate()
            end = time.monotonic() + deadline_s
            for proc in self._procs:
                try:
                    proc.wait(timeout=max(0.0, end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            if self.links and self.router_ns in self._created:
                with contextlib.suppress(NetnsError):
                    self.final_counters = self.counters()
        finally:
            for ns in reversed(self._created):
                delete_namespace(ns)
            self._created.clear()
            if self._own_socket_dir:
                shutil.rmtree(self.socket_dir, ignore_errors=True)

    def __enter__(self) -> NetnsTopology:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class EdgeNetnsTopology(NetnsTopology):
    """The edge topology in namespaces: no router namespace; each robot's radio veth ends in its home AP's
    namespace, and the APs and the scanner are cabled to a ``cable`` namespace (the AP sites' wired
    network: it forwards IP and runs no process).

    - radio link of robot ``i``: ``eth0`` 10.213.<i+1>.2/24 in the robot's namespace <-> ``w<i>``
      10.213.<i+1>.1/24 in its AP's namespace; tbf at the radio rate on both ends (one per direction);
    - cable link ``k`` (the scanner, then each AP): ``eth0`` 10.214.<k+1>.2/24 in the node's namespace <->
      ``c<k>`` 10.214.<k+1>.1/24 in the cable namespace; tbf at the cable rate on the node's end only, so a
      byte that crosses the cable from one site to another is shaped once, leaving its sender's site;
    - AP namespaces forward IP (a robot whose AP died reaches another AP's router through its AP's site
      and the cable); the cable namespace routes each radio subnet to its AP.

    A robot dials its AP's radio address first; every other dial (AP to AP, scanner, failover) goes to an
    AP's cable address. The launcher dials every AP's Unix socket (`ap_socket`), which crosses no veth.

    With `cell_kbit` > 0 (links.wireless.cell_kbps) each AP's robots share one cell instead of private radios:
    a ``cell-<ap>`` namespace holds a bridge ``br0``; robot ``i``'s ``eth0`` 10.215.<a+1>.<i+2>/24 is wired to
    its port ``r<i>``; the bridge's link to the AP, ``toap`` (a bridge port) <-> ``wc`` 10.215.<a+1>.1/24 in
    the AP's namespace, carries one tbf per direction at the cell's rate (``toap``: the robots to the AP;
    ``wc``: the AP to them). A robot's own radio rate, if any, still shapes its ``eth0`` and its port.
    """

    def __init__(self, nodes: Sequence[NodeSpec | str], home: Mapping[str, str], *, cell_kbit: float = 0.0,
                 cell_queue_ms: float = 1000.0, **kwargs: Any) -> None:
        super().__init__(nodes, subnet="10.213.0.0/16", **kwargs)
        if cell_kbit < 0:
            raise NetnsError(f"cell rate must be >= 0 kbit/s, got {cell_kbit}")
        self.home = dict(home)
        """radio node -> its AP node; every other node is on the cable"""
        self.cell_kbit = float(cell_kbit)
        self.cell_queue_ms = cell_queue_ms
        self.cells: dict[str, str] = {}
        """AP node -> its cell's namespace (cell mode)"""
        self.cell_base = ipaddress.ip_network("10.215.0.0/16").network_address
        self.final_cells: dict[str, dict[str, Any]] = {}
        self.router_ns = self.tag + "cable"
        self.cable_base = ipaddress.ip_network("10.214.0.0/16").network_address
        names = {s.name for s in self.specs}
        for node, ap in self.home.items():
            if node not in names or ap not in names or ap in self.home:
                raise NetnsError(f"radio link {node} -> {ap}: both must be nodes, and {ap} on the cable")
        if len(self.home) > 254 or len(self.specs) - len(self.home) > 254:
            raise NetnsError("at most 254 radio links and 254 cable links")

    def build(self) -> EdgeNetnsTopology:
        self._add_ns(self.router_ns)
        _run(["ip", "netns", "exec", self.router_ns, "sysctl", "-q", "-w", "net.ipv4.ip_forward=1"])
        cabled = [s for s in self.specs if s.name not in self.home]
        radios = [s for s in self.specs if s.name in self.home]
        for spec in self.specs:
            self._add_ns(self.tag + spec.name)
        for k, spec in enumerate(cabled):
            ns = self.tag + spec.name
            c_if, c_addr, n_addr = f"c{k}", str(self.cable_base + 256 * (k + 1) + 1), \
                str(self.cable_base + 256 * (k + 1) + 2)
            self._veth(self.router_ns, c_if, c_addr, ns, "eth0", n_addr)
            _run(["ip", "-n", ns, "route", "add", "default", "via", c_addr])
            _run(["ip", "netns", "exec", ns, "sysctl", "-q", "-w", "net.ipv4.ip_forward=1"])
            up = spec.rate_kbit if spec.up_rate_kbit is None else spec.up_rate_kbit
            if up > 0:
                _tbf(ns, "eth0", up, spec.burst_bytes, spec.queue_ms)
            self.links[spec.name] = LinkInfo(spec.name, spec.role or spec.name.rsplit("-", 1)[0], ns, c_if, "eth0",
                                             c_addr, n_addr, 0.0, up, far_netns=self.router_ns, kind="cable",
                                             peer="cable")
        if self.cell_kbit > 0:
            self._build_cells(radios)
            return self
        for i, spec in enumerate(radios):
            ns, ap = self.tag + spec.name, self.home[spec.name]
            ap_ns = self.tag + ap
            w_if, w_addr, n_addr = f"w{i}", str(self._base + 256 * (i + 1) + 1), str(self._base + 256 * (i + 1) + 2)
            self._veth(ap_ns, w_if, w_addr, ns, "eth0", n_addr)
            _run(["ip", "-n", ns, "route", "add", "default", "via", w_addr])
            # the cable reaches this radio subnet through its AP's site
            _run(["ip", "-n", self.router_ns, "route", "add", f"{self._base + 256 * (i + 1)}/24",
                  "via", self.links[ap].node_addr])  # fmt: skip
            up = spec.rate_kbit if spec.up_rate_kbit is None else spec.up_rate_kbit
            if spec.rate_kbit > 0:
                _tbf(ap_ns, w_if, spec.rate_kbit, spec.burst_bytes, spec.queue_ms)
            if up > 0:
                _tbf(ns, "eth0", up, spec.burst_bytes, spec.queue_ms)
            self.links[spec.name] = LinkInfo(spec.name, spec.role or spec.name.rsplit("-", 1)[0], ns, w_if, "eth0",
                                             w_addr, n_addr, spec.rate_kbit, up, far_netns=ap_ns, kind="radio",
                                             peer=ap)
        return self

    def _build_cells(self, radios: Sequence[NodeSpec]) -> None:
        aps = sorted({self.home[s.name] for s in radios}, key=lambda n: [s.name for s in self.specs].index(n))
        cell_addr: dict[str, str] = {}
        for a, ap in enumerate(aps):
            if a >= 254:
                raise NetnsError("at most 254 cells")
            cell_ns, ap_ns = self.tag + f"cell-{ap}", self.tag + ap
            self._add_ns(cell_ns)
            self.cells[ap] = cell_ns
            net = self.cell_base + 256 * (a + 1)
            cell_addr[ap] = str(net + 1)
            _run(["ip", "-n", cell_ns, "link", "add", "br0", "type", "bridge"])
            _run(["ip", "-n", cell_ns, "link", "set", "br0", "up"])
            _run(["ip", "link", "add", "toap", "netns", cell_ns, "type", "veth", "peer", "name", "wc", "netns", ap_ns])
            _run(["ip", "-n", cell_ns, "link", "set", "toap", "master", "br0"])
            _run(["ip", "-n", cell_ns, "link", "set", "toap", "up"])
            _run(["ip", "-n", ap_ns, "addr", "add", f"{net + 1}/24", "dev", "wc"])
            _run(["ip", "-n", ap_ns, "link", "set", "wc", "up"])
            # The AP acknowledges every segment from the cell at once (no delayed ACK, as 802.11 acknowledges
            # every frame): a robot that keeps about one chunk in flight (robot.model_upload) is not held
            # 40 ms for an ACK, so the cell stays full with a short queue.
            _run(["ip", "-n", ap_ns, "route", "replace", f"{net}/24", "dev", "wc", "proto", "kernel", "scope",
                  "link", "src", str(net + 1), "quickack", "1"])
            # the cell's channel, one tbf per direction on its link to the AP
            _tbf(cell_ns, "toap", self.cell_kbit, 0, self.cell_queue_ms)
            _tbf(ap_ns, "wc", self.cell_kbit, 0, self.cell_queue_ms)
            _run(["ip", "-n", self.router_ns, "route", "add", f"{net}/24", "via", self.links[ap].node_addr])
        for i, spec in enumerate(radios):
            if i >= 253:
                raise NetnsError("at most 253 robots in cells")
            ns, ap = self.tag + spec.name, self.home[spec.name]
            cell_ns = self.cells[ap]
            port, n_addr = f"r{i}", str(self.cell_base + 256 * (aps.index(ap) + 1) + i + 2)
            _run(["ip", "link", "add", port, "netns", cell_ns, "type", "veth", "peer", "name", "eth0", "netns", ns])
            _run(["ip", "-n", cell_ns, "link", "set", port, "master", "br0"])
            _run(["ip", "-n", cell_ns, "link", "set", port, "up"])
            _run(["ip", "-n", ns, "addr", "add", f"{n_addr}/24", "dev", "eth0"])
            _run(["ip", "-n", ns, "link", "set", "eth0", "up"])
            _run(["ip", "-n", ns, "link", "set", "dev", "eth0", "gso_max_segs", "1"])  # frames, not 64 KB bursts
            _run(["ip", "-n", ns, "route", "add", "default", "via", cell_addr[ap]])
            up = spec.rate_kbit if spec.up_rate_kbit is None else spec.up_rate_kbit
            if spec.rate_kbit > 0:
                _tbf(cell_ns, port, spec.rate_kbit, spec.burst_bytes, spec.queue_ms)
            if up > 0:
                _tbf(ns, "eth0", up, spec.burst_bytes, spec.queue_ms)
            self.links[spec.name] = LinkInfo(spec.name, spec.role or spec.name.rsplit("-", 1)[0], ns, port, "eth0",
                                             cell_addr[ap], n_addr, spec.rate_kbit, up, far_netns=cell_ns,
                                             kind="radio", peer=ap)

    def cell_counters(self) -> dict[str, dict[str, Any]]:
        """Per cell (by AP node): bytes, packets and tbf drops on its link to the AP, up (robots -> AP, ``toap``)
        and down (AP -> robots, ``wc``); {} without cells."""
        out: dict[str, dict[str, Any]] = {}
        for ap, cell_ns in self.cells.items():
            up, down = _link_stats(cell_ns, "toap")["tx"], _link_stats(self.tag + ap, "wc")["tx"]
            out[ap] = {"cell_kbit": self.cell_kbit,
                       "robots": sorted(n for n, a in self.home.items() if a == ap),
                       "up": {"bytes": up["bytes"], "packets": up["packets"],
                              "tbf_drops": _qdisc_drops(cell_ns, "toap")},
                       "down": {"bytes": down["bytes"], "packets": down["packets"],
                                "tbf_drops": _qdisc_drops(self.tag + ap, "wc")}}
        return out

    def close(self, deadline_s: float = 5.0) -> None:
        if not self.closed and self.cells:
            with contextlib.suppress(NetnsError):
                self.final_cells = self.cell_counters()
        super().close(deadline_s)

    def _veth(self, far_ns: str, far_if: str, far_addr: str, ns: str, node_if: str, node_addr: str) -> None:
        _run(["ip", "link", "add", far_if, "netns", far_ns, "type", "veth", "peer", "name", node_if, "netns", ns])
        _run(["ip", "-n", far_ns, "addr", "add", f"{far_addr}/24", "dev", far_if])
        _run(["ip", "-n", ns, "addr", "add", f"{node_addr}/24", "dev", node_if])
        _run(["ip", "-n", far_ns, "link", "set", far_if, "up"])
        _run(["ip", "-n", ns, "link", "set", node_if, "up"])

    def ap_socket(self, ap: str) -> Path:
        """The Unix socket AP node `ap`'s router listens on for the launcher."""
        return self.socket_dir / f"{ap}.sock"

    def ap_listen(self, ap: str, port: int = 7447) -> list[str]:
        """What AP node `ap`'s router listens on: every address of its namespace, and the launcher's socket."""
        return [f"tcp/0.0.0.0:{port}", f"unixsock-stream/{self.ap_socket(ap)}"]

    def ap_endpoint(self, node: str, ap: str, port: int = 7447) -> str:
        """The endpoint `node` dials to reach AP node `ap`'s router: over its radio if `ap` is its AP, else
        the AP's cable address."""
        if self.home.get(node) == ap:
            return f"tcp/{self.links[node].router_addr}:{port}"
        return f"tcp/{self.links[ap].node_addr}:{port}"


def _link_stats(ns: str, dev: str) -> dict[str, dict[str, int]]:
    out = _run(["ip", "-n", ns, "-s", "-j", "link", "show", "dev", dev]).stdout
    try:
        stats = json.loads(out)[0]["stats64"]
        return {"rx": dict(stats["rx"]), "tx": dict(stats["tx"])}
    except (ValueError, KeyError, IndexError, TypeError) as e:
        raise NetnsError(f"ip -n {ns} -s -j link show dev {dev}: unexpected output {out[:120]!r}") from e


def _qdisc_drops(ns: str, dev: str) -> int:
    out = _run(["tc", "-n", ns, "-s", "-j", "qdisc", "show", "dev", dev], check=False).stdout
    try:
        return sum(int(q.get("drops", 0)) for q in json.loads(out) if q.get("kind") == "tbf")
    except (ValueError, TypeError, AttributeError):
        return 0


@contextlib.contextmanager
def run_in_netns(
    nodes: Sequence[NodeSpec | str],
    *,
    subnet: str = "10.213.0.0/16",
    socket_dir: str | Path | None = None,
    handle_sigterm: bool = True,
    home: Mapping[str, str] | None = None,
    cell_kbit: float = 0.0,
) -> Iterator[NetnsTopology]:
    """Build the namespaces for `nodes`, yield the topology, and always tear it down. With `home` (radio
    node -> its AP node) the edge topology (`EdgeNetnsTopology`), else the star around a router namespace.

    Removes namespaces of dead earlier runs first (`cleanup_stale`). With `handle_sigterm` (main
    thread only) a SIGTERM raises SystemExit inside the block, so teardown runs then too.
    """
    ok, why = netns_available()
    if not ok:
        raise NetnsError(why)
    cleanup_stale()
    topo = NetnsTopology(nodes, subnet=subnet, socket_dir=socket_dir) if home is None else \
        EdgeNetnsTopology(nodes, home, socket_dir=socket_dir, cell_kbit=cell_kbit)
    previous: Any = None
    installed = False
    if handle_sigterm:
        with contextlib.suppress(ValueError):  # not the main thread
            previous = signal.signal(signal.SIGTERM, _raise_system_exit)
            installed = True
    try:
        topo.build()
        yield topo
    finally:
        try:
            topo.close()
        finally:
            if installed:
                signal.signal(signal.SIGTERM, previous)


def _raise_system_exit(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


@dataclass
class NetnsPlan:
    """What `bjot up --netns` runs: the nodes to build and the config its children get."""

    nodes: list[NodeSpec]
    child_config: MissionConfig
    """the mission config with kernel-enforced bandwidths zeroed in the emulator, shared memory off"""
    kernel_links: dict[str, float]
    """link name -> rate (kbit/s) now enforced by tc tbf instead of the emulator"""
    home: dict[str, str] | None = None
    """edge topology: robot node -> its AP node (its radio veth ends there); None: the star"""
    cell_kbit: float = 0.0
    """links.wireless.cell_kbps: each AP's robots share one cell of this rate (edge only); 0: private radios"""


def plan_netns(cfg: MissionConfig, topology: str = DEFAULT_TOPOLOGY) -> NetnsPlan:
    """Map the mission's link profiles onto veths: robots get the robot<->ap link's bandwidth, the
    scanner and the APs the scanner->ap link's. Bandwidth moves from the emulator to tbf (docs/contract.md §6);
    latency, jitter, loss and outages stay in the emulator (this kernel has no netem)."""
    wireless = cfg.link_for("robot", "ap")
    link_of = {spec.name: cfg.link_for(*spec.link) for spec in ROLES}
    shaped = {wireless, *link_of.values()}
    rates = {name: cfg.links[name].bandwidth_kbps for name in shaped if cfg.links[name].enabled}
    burst = cfg.links[wireless].burst_bytes if wireless in rates else 0
    # Every message between an AP and a robot crosses the robot's veth, so shaping that veth at the wireless
    # rate (both directions) is the AP <-> robot wireless link; the scanner and the APs sit on the cable.
    nodes = [NodeSpec(node_name(role, pid), rates.get(link_of[role], 0.0), burst_bytes=burst, role=role)
             for role, pid in mission_roles(cfg)]
    child = cfg.model_copy(deep=True)
    for name in rates:
        # The kernel shapes it now; senders still pace model uploads to it (robot.model_upload), so tbf's queue
        # stays short and a dropped segment does not stall the stream (docs/deploy.md).
        child.links[name].kernel_kbps = rates[name]
        child.links[name].bandwidth_kbps = 0.0
    cell = cfg.links[wireless].cell_kbps if cfg.links[wireless].enabled else 0.0
    if cell > 0:
        if topology == "star":
            raise NetnsError("links.wireless.cell_kbps in --netns needs the edge topology (a cell per AP)")
        # The cell's tbf is the kernel's; a robot cannot see the cell's queue, so it paces to its share of the
        # cell when every robot of the fullest cell uploads at once (docs/deploy.md).
        per_cell = max(sum(1 for r in range(cfg.robots) if home_ap(r, cfg.aps) == a) for a in range(cfg.aps))
        share = cell / max(1, per_cell)
        own = child.links[wireless].kernel_kbps
        child.links[wireless].kernel_kbps = min(own, share) if own > 0 else share
        # ... unless it sees its own TCP send queue: then it paces up to the whole cell and keeps that queue to a
        # few segments (robot.model_upload), so the robots that upload fill the cell between them.
        child.links[wireless].kernel_cell_kbps = min(own, cell) if own > 0 else cell
        child.links[wireless].cell_kbps = 0.0
    child.zenoh.shared_memory = False
    if topology != "star":
        # Model transfers on a link of their own, marked BULK_TOS, which every shaped veth queues behind the rest
        # (`_strict_priority`); the edge's routers are APs, which read this config and accept the second link.
        child.zenoh.bulk_tos = BULK_TOS
    home = None if topology == "star" else \
        {node_name("robot", r): node_name("ap", home_ap(r, cfg.aps)) for r in range(cfg.robots)}
    return NetnsPlan(nodes=nodes, child_config=child, kernel_links={k: v for k, v in rates.items() if v > 0},
                     home=home, cell_kbit=cell)


def link_report(
    counters: Mapping[str, LinkCounters],
    app_tx_bytes: Mapping[str, int] | None = None,
    app_rx_bytes: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The ``netns`` section of report.json: per veth link its counters and, where the application's
    own count for that node is given, ``wire_over_app`` = veth bytes / application bytes, per direction."""
    links: dict[str, Any] = {}
    for name, c in counters.items():
        entry: dict[str, Any] = asdict(c)
        for direction, app, wire in (("tx", app_tx_bytes, c.tx_bytes), ("rx", app_rx_bytes, c.rx_bytes)):
            if app is not None and name in app:
                entry[f"app_{direction}_bytes"] = int(app[name])
                entry[f"{direction}_wire_over_app"] = round(wire / app[name], 4) if app[name] else None
        links[name] = entry
    return {"links": links, "note": "veth counters: Ethernet+IP+TCP+Zenoh framing; tx = node -> its peer (the router "
                                    "in the star; a robot's AP over the radio, or the cable, in the edge)"}


def cells_section(cfg: MissionConfig, report: Mapping[str, Any]) -> dict[str, Any] | None:
    """report.json's ``cells``: per AP cell (``links.wireless.cell_kbps`` > 0) and direction, what the shared
    channel carried (the emulator's cell files: bytes, messages, busy seconds, utilisation over the span it was
    used), and per robot of the cell the bytes its application sent and received. None without cells."""
    link = cfg.link_for("robot", "ap")
    profile = cfg.links.get(link)
    if profile is None or profile.cell_kbps <= 0:
        return None
    files = read_cells(cell_dir(cfg.output_dir, cfg.mission))
    app = {int(p["id"]): p.get("app_bytes", {}) for p in report.get("processes", []) if p.get("role") == "robot"}
    cells: dict[str, Any] = {}
    for ap in range(cfg.aps):
        robots = [r for r in range(cfg.robots) if home_ap(r, cfg.aps) == ap]
        cells[node_name("ap", ap)] = {
            "cell_kbps": profile.cell_kbps,
            "robots": {node_name("robot", r): {"app_tx_bytes": app.get(r, {}).get("sent"),
                                              "app_rx_bytes": app.get(r, {}).get("received")} for r in robots},
            "emulator": {d: files.get(f"{link}-ap{ap}-{d}") for d in ("up", "down")},
        }
    return {"link": link, "cells": cells,
            "note": "emulator: what each cell's shared bucket carried (bytes at the application level); "
                    "utilisation = busy seconds / span from the first message to the last one's end"}


# --------------------------------------------------------------------------- cell load over time

#: How often a cell's carried bytes are sampled while a mission runs (its utilisation while uploads overlap).
CELL_SAMPLE_S = 0.1


class CounterSampler:
    """Samples byte counters every `period_s` on a thread of its own: per name a list of (monotonic time, bytes).

    `read()` returns {name: bytes} (a counter that cannot be read now is left out of that sample). The times are
    this host's monotonic clock, the clock the APs time their model streams on, so the two line up."""

    def __init__(self, read: Callable[[], Mapping[str, int]], period_s: float = CELL_SAMPLE_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if period_s <= 0:
            raise ValueError(f"sample period must be > 0 s, got {period_s}")
        self.read, self.period_s, self.clock = read, float(period_s), clock
        self.samples: dict[str, list[tuple[float, int]]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def sample(self) -> None:
        """Take one sample now."""
        try:
            values = self.read()
        except (OSError, ValueError, NetnsError):
            return
        t = self.clock()
        for name, nbytes in values.items():
            self.samples.setdefault(name, []).append((round(t, 4), int(nbytes)))

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def start(self) -> CounterSampler:
        self.sample()
        self._thread = threading.Thread(target=self._run, name="cell-sampler", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> dict[str, list[tuple[float, int]]]:
        """Stop (one last sample) and return the samples."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
            self.sample()
        return self.samples


def emulator_cell_reader(cfg: MissionConfig) -> Callable[[], dict[str, int]] | None:
    """For a mission with emulated cells (links.wireless.cell_kbps > 0): a reader of the bytes each cell's
    uplink has carried (its file's count, `ap-<A>`); None without cells. The count moves when a message takes
    its turn on the channel, at most about a chunk per robot ahead of the channel itself."""
    link = cfg.link_for("robot", "ap")
    profile = cfg.links.get(link)
    if profile is None or profile.cell_kbps <= 0 or not profile.enabled:
        return None
    folder = cell_dir(cfg.output_dir, cfg.mission)
    files = {node_name("ap", a): folder / f"{link}-ap{a}-up.cell" for a in range(cfg.aps)}

    def read() -> dict[str, int]:
        out = {}
        for name, path in files.items():
            with contextlib.suppress(OSError, ValueError):
                out[name] = read_cell(path)["bytes"]
        return out

    return read


class NetnsCellReader:
    """The bytes each kernel cell's uplink (``toap``, the robots to the AP) has sent: one long-lived shell in each
    cell's namespace reads the veth's sysfs counter on request (no process started per sample)."""

    def __init__(self, cells: Mapping[str, str]) -> None:
        script = "while read _; do read b < /sys/class/net/toap/statistics/tx_bytes; echo \"$b\"; done"
        self._procs = {ap: subprocess.Popen(["ip", "netns", "exec", ns, "sh", "-c", script], stdin=subprocess.PIPE,
                                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)
                       for ap, ns in cells.items()}

    def __call__(self) -> dict[str, int]:
        out = {}
        for ap, proc in self._procs.items():
            if proc.poll() is not None or proc.stdin is None or proc.stdout is None:
                continue
            proc.stdin.write("\n")
            proc.stdin.flush()
            line = proc.stdout.readline().strip()
            if line.isdigit():
                out[ap] = int(line)
        return out

    def close(self) -> None:
        for proc in self._procs.values():
            with contextlib.suppress(OSError, ValueError):
                if proc.stdin is not None:
                    proc.stdin.close()
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=2.0)


def write_cell_samples(run_dir: Path, samples: Mapping[str, Sequence[tuple[float, int]]], source: str) -> list[str]:
    """Write each cell's samples to ``RUN_DIR/cells/<ap>-up-<source>.csv`` (t_mono_s, bytes); the file names."""
    folder = Path(run_dir) / "cells"
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for ap, rows in samples.items():
        path = folder / f"{ap}-up-{source}.csv"
        path.write_text("t_mono_s,bytes\n" + "".join(f"{t:.4f},{b}\n" for t, b in rows))
        names.append(path.name)
    return names


# --------------------------------------------------------------------------- `bjot up --netns`


def app_bytes_by_node(metrics: Mapping[tuple[str, int], Mapping[str, Any]]) -> tuple[dict[str, int], dict[str, int]]:
    """(bytes each node's application handed to Zenoh, bytes it received) from the roles' metrics."""
    tx: dict[str, int] = {}
    rx: dict[str, int] = {}
    for (role, rid), m in metrics.items():
        name = node_name(role, rid)
        t = totals(m.get("bytes", {}))
        tx[name], rx[name] = t["sent"], t["received"]
    return tx, rx


def wait_for_unix_socket(path: Path, timeout: float, proc: subprocess.Popen[Any]) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise NetnsError(f"the router exited with code {proc.returncode} before listening on {path}")
        if path.exists():
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                if s.connect_ex(str(path)) == 0:
                    return
        time.sleep(0.05)
    raise NetnsError(f"the router did not listen on {path} within {timeout:.0f} s")


def format_netns_table(section: Mapping[str, Any]) -> str:
    """A plain-text table of the veth counters against the application's counts."""
    rows = [f"{'node':<12}{'rate kbit/s':>12}{'veth tx B':>12}{'app tx B':>12}{'tx wire/app':>12}"
            f"{'veth rx B':>12}{'app rx B':>12}{'rx wire/app':>12}"]
    def num(link: Mapping[str, Any], key: str) -> str:
        v = link.get(key)
        return "-" if v is None else f"{v:g}" if isinstance(v, float) else str(v)

    for name, link in section.get("links", {}).items():
        rows.append(f"{name:<12}{link['up_rate_kbit'] or 0:>12g}{num(link, 'tx_bytes'):>12}"
                    f"{num(link, 'app_tx_bytes'):>12}{num(link, 'tx_wire_over_app'):>12}{num(link, 'rx_bytes'):>12}"
                    f"{num(link, 'app_rx_bytes'):>12}{num(link, 'rx_wire_over_app'):>12}")
    return "veth links (tx = node -> peer: router, its AP's radio, or the cable)\n" + "\n".join(rows)
