"""An in-process fake of the transport, for unit tests of role logic without Zenoh.

`FakeNetwork` is the router: every `FakeBus` joined to it hears the puts on keys it subscribed to (Zenoh's key
expression rules for `*` and `**`, checked against zenoh.KeyExpr by common.testing.bus_conformance), answers gets
with its queryables (deferred ones too) and sees the others' liveliness. Every message is encoded and decoded on
the way (the wire codec stays in the loop); nothing is emulated or lost (each link is a pass-through emulator), and
delivery is synchronous: a put is in every subscriber's inbox (or through its handler) when `publish` returns.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common import wire
from common.config import LinkProfile, MissionConfig
from common.keys import Keys
from common.meter import ByteMeter
from common.netem import LinkEmulator
from common.transport import Congestion, Declared, Inbound, Presence, Priority, Query, serve_replies

__all__ = ["FakeBus", "FakeNetwork", "key_intersects"]


def key_intersects(a: str, b: str) -> bool:
    """Whether some concrete key is in both key expressions (zenoh.KeyExpr.intersects, for `*` and `**`): what
    decides whether a put reaches a subscriber and a get a queryable."""

    def inter(x: tuple[str, ...], y: tuple[str, ...]) -> bool:
        if not x or not y:
            return all(c == "**" for c in x + y)
        if x[0] == "**":
            return inter(x[1:], y) or inter(x, y[1:])
        if y[0] == "**":
            return inter(x, y[1:]) or inter(x[1:], y)
        return (x[0] == y[0] or x[0] == "*" or y[0] == "*") and inter(x[1:], y[1:])

    return inter(tuple(a.split("/")), tuple(b.split("/")))


class _FakeQuery:
    """One get as a fake queryable holds it (`common.transport.Query`): replies collected until it is dropped or
    the querier stops waiting."""

    def __init__(self, key: str, payload: bytes | None) -> None:
        self.key, self.payload = key, payload
        self._replies: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._waited = False

    def reply(self, key: str, data: bytes) -> None:
        with self._lock:
            if self._done.is_set():
                raise RuntimeError(f"reply on {key} to a query that was dropped")
            if not key_intersects(key, self.key):  # Zenoh refuses these too
                raise ValueError(f"reply on {key}, which does not intersect the query {self.key}")
            if not self._waited:  # after the querier's timeout a reply goes nowhere, as in Zenoh
                self._replies.append((key, bytes(data)))

    def drop(self) -> None:
        self._done.set()

    def collect(self, deadline: float) -> list[tuple[str, bytes]]:
        """Wait until the query is dropped or `deadline` (time.monotonic()); the replies it had by then."""
        self._done.wait(max(0.0, deadline - time.monotonic()))
        with self._lock:
            self._waited = True
            return list(self._replies)


class _Queryable:
    """A fake queryable's handle: `undeclare` takes it off its bus."""

    def __init__(self, bus: FakeBus, entry: tuple[str, Callable[[Query], None]]) -> None:
        self.bus, self.entry = bus, entry

    def undeclare(self) -> None:
        if self.entry in self.bus._queryables:
            self.bus._queryables.remove(self.entry)


@dataclass
class FakeNetwork:
    """What the buses of one test share: who subscribes, serves, acknowledges and is alive."""

    buses: list[FakeBus] = field(default_factory=list)
    tokens: set[tuple[str, int]] = field(default_factory=set)
    #: A test's link conditions: (sending bus, receiving bus, key) -> whether the put is lost (an outage, a router
    #: down); None: nothing is lost.
    drop: Callable[[FakeBus, FakeBus, str], bool] | None = None

    def bus(self, cfg: MissionConfig, role: str, pid: int = 0) -> FakeBus:
        """A new bus for one role process, joined to this network."""
        return FakeBus(cfg, role, pid, network=self)


class FakeBus:
    """Implements the `common.transport.Bus` protocol in memory; `published` records every put it made."""

    def __init__(self, cfg: MissionConfig, role: str, pid: int = 0, network: FakeNetwork | None = None) -> None:
        self.cfg = cfg
        self.role = role
        self.pid = pid
        self.keys = Keys(cfg.mission)
        self.meter = ByteMeter()
        self.inbox: queue.Queue[Inbound | Presence] = queue.Queue()
        self.network = network or FakeNetwork()
        self.network.buses.append(self)
        self.published: list[tuple[str, Any]] = []
        # (key expression, handler or None for the inbox, fast path or None)
        self._subscriptions: list[tuple[str, Callable[[str, Any], None] | None,
                                        Callable[[str, bytes], bool] | None]] = []
        self._queryables: list[tuple[str, Callable[[Query], None]]] = []
        self._links: dict[str, LinkEmulator] = {}
        self.raw_puts: list[tuple[str, bytes]] = []
        self._acknowledgers: list[tuple[str, Callable[[str], bool]]] = []
        self._presence_watches: list[str] = []
        self.closed = False
        self.hosts_router = False

    # ----------------------------------------------------------------- sending

    def publish(self, key: str, message: Any, receiver: str | None = None, retransmit: bool = False) -> bool:
        """Put `message` on `key`: every subscribed bus of the network (this one too) gets it decoded."""
        self.published.append((key, message))
        self._deliver(key, wire.encode(message), remote_only=False)
        return True

    def put(self, key: str, data: bytes, *, congestion: Congestion = Congestion.BLOCK, priority: Priority | None = None,
            remote_only: bool = False) -> None:
        """As `Bus.put` (recorded in `raw_puts`); congestion and priority change nothing where nothing queues."""
        self.raw_puts.append((key, bytes(data)))
        self._deliver(key, bytes(data), remote_only=remote_only)

    def _deliver(self, key: str, data: bytes, remote_only: bool) -> None:
        """Bytes on `key` to every subscription that intersects it, decoded as ZenohBus decodes them: a chunk that
        fails its CRC as its ChunkCrcError, anything else malformed counted in the receiver's meter and dropped."""
        drop = self.network.drop
        for bus in list(self.network.buses):
            if bus.closed or (remote_only and bus is self) or (drop is not None and drop(self, bus, key)):
                continue
            to_inbox = False
            for expr, handler, fast in bus._subscriptions:
                if not key_intersects(expr, key) or (fast is not None and fast(key, data)):
                    continue
                try:
                    message: Any = wire.decode(data)
                except wire.ChunkCrcError as e:
                    message = e
                except wire.WireError:
                    bus.meter.count_malformed("unknown", len(data))
                    continue
                if handler is not None:
                    handler(key, message)
                else:
                    to_inbox = True
            if to_inbox:
                bus.inbox.put_nowait(Inbound(key, wire.decode(data)))

    def publish_direct(self, key: str, message: Any) -> None:
        self.publish(key, message)

    def subscribe(self, key_expr: str, handler: Callable[[str, Any], None] | None = None,
                  fast: Callable[[str, bytes], bool] | None = None) -> None:
        """As `ZenohBus.subscribe`; `fast` and a handler are called in the publisher's thread, before `publish`
        returns."""
        self._subscriptions.append((key_expr, handler, fast))

    # ----------------------------------------------------------------- queries

    def serve(self, key_expr: str, handler: Callable[[str, bytes | None], list[tuple[str, Any]]],
              receiver: str = "ap", retransmit_replies: bool = False) -> None:
        serve_replies(self, key_expr, handler, receiver, retransmit_replies)

    def serve_deferred(self, key_expr: str, handler: Callable[[Query], None]) -> Declared:
        """As `Bus.serve_deferred`: the handler runs in the querier's thread, inside its `query` call."""
        entry = (key_expr, handler)
        self._queryables.append(entry)
        return _Queryable(self, entry)

    def query(self, key: str, payload: Any | None = None, timeout: float = 2.0) -> list[Inbound]:
        """Every queryable of the network whose expression intersects `key` is asked; the replies each gave before
        it dropped the query (or before `timeout`), decoded (malformed ones counted and dropped)."""
        data = wire.encode(payload) if payload is not None else None
        asked: list[_FakeQuery] = []
        for bus in list(self.network.buses):
            for expr, handler in list(bus._queryables) if not bus.closed else []:
                if key_intersects(expr, key):
                    q = _FakeQuery(key, data)
                    asked.append(q)
                    handler(q)
        deadline = time.monotonic() + timeout
        out: list[Inbound] = []
        for q in asked:
            for k, reply in q.collect(deadline):
                try:
                    out.append(Inbound(k, wire.decode(reply)))
                except wire.WireError:
                    self.meter.count_malformed("unknown", len(reply))
        return out

    def acknowledge(self, key_expr: str, answer: Callable[[str], bool]) -> None:
        self._acknowledgers.append((key_expr, answer))

    def confirmed(self, key: str, timeout: float) -> bool:
        return any(key_intersects(expr, key) and answer(key) for bus in self.network.buses
                   for expr, answer in bus._acknowledgers)

    # ----------------------------------------------------------------- presence

    def declare_alive(self) -> None:
        self.network.tokens.add((self.role, self.pid))
        self._tell_watchers(Presence(self.role, self.pid, True))

    def watch_presence(self, role: str = "*") -> None:
        self._presence_watches.append(self.keys.alive(role))
        for token_role, token_pid in sorted(self.network.tokens):  # like Zenoh's history=True
            if key_intersects(self.keys.alive(role), self.keys.alive(token_role, token_pid)):
                self.inbox.put_nowait(Presence(token_role, token_pid, True))

    def _tell_watchers(self, presence: Presence) -> None:
        key = self.keys.alive(presence.role, presence.pid)
        for bus in self.network.buses:
            if any(key_intersects(expr, key) for expr in bus._presence_watches):
                bus.inbox.put_nowait(presence)

    # ----------------------------------------------------------------- links and shutdown

    def emulator(self, link: str) -> LinkEmulator:
        """A pass-through link (delivers at once, always up, drops nothing), counted in a meter of its own so that
        this bus's `meter` holds only what it received malformed."""
        if link not in self._links:
            self._links[link] = LinkEmulator(LinkProfile(enabled=False), seed=0, name=link,
                                             meter=ByteMeter(process=f"fake-{self.role}-{self.pid}"))
        return self._links[link]

    def flush(self, timeout: float = 30.0) -> None:
        """Nothing is ever queued."""

    def router_history(self) -> list[dict[str, Any]]:
        """No routers in memory: nothing ever changes."""
        return []

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if (self.role, self.pid) in self.network.tokens:
            self.network.tokens.discard((self.role, self.pid))
            self._tell_watchers(Presence(self.role, self.pid, False))
