"""An in-process fake of the transport, for unit tests of role logic without Zenoh.

`FakeNetwork` is the router: every `FakeBus` joined to it hears the puts on keys it subscribed to (Zenoh key
expression rules: `*` one chunk, `**` any), answers gets with its queryables and sees the others' liveliness.
Every message is encoded and decoded on the way (the wire codec stays in the loop); nothing is emulated or
lost, and delivery is synchronous: a put is in every subscriber's inbox (or through its handler) when `publish`
returns.
"""

from __future__ import annotations

import queue
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common import wire
from common.config import MissionConfig
from common.keys import Keys
from common.meter import ByteMeter
from common.transport import Inbound, Presence

__all__ = ["FakeBus", "FakeNetwork", "key_matches"]


def key_matches(expr: str, key: str) -> bool:
    """Whether the concrete `key` is in the key expression `expr` (`*`: one chunk, `**`: zero or more)."""

    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])

    return match(expr.split("/"), key.split("/"))


class _AlwaysUp:
    """The link state a fake bus reports: always up, nothing to wait for."""

    def is_up(self) -> bool:
        return True

    def wait_until_up(self, timeout: float) -> bool:
        return True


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
        self._queryables: list[tuple[str, Callable[[str, bytes | None], list[tuple[str, Any]]]]] = []
        self._acknowledgers: list[tuple[str, Callable[[str], bool]]] = []
        self._presence_watches: list[str] = []
        self.closed = False
        self.hosts_router = False

    # ----------------------------------------------------------------- sending

    def publish(self, key: str, message: Any, receiver: str | None = None, retransmit: bool = False) -> bool:
        """Put `message` on `key`: every subscribed bus of the network (this one too) gets it decoded."""
        data = wire.encode(message)
        self.published.append((key, message))
        drop = self.network.drop
        for bus in list(self.network.buses):
            if bus.closed or (drop is not None and drop(self, bus, key)):
                continue
            to_inbox = False
            for expr, handler, fast in bus._subscriptions:
                if not key_matches(expr, key) or (fast is not None and fast(key, data)):
                    continue
                if handler is not None:
                    handler(key, wire.decode(data))
                else:
                    to_inbox = True
            if to_inbox:
                bus.inbox.put_nowait(Inbound(key, wire.decode(data)))
        return True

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
        self._queryables.append((key_expr, handler))

    def query(self, key: str, payload: Any | None = None, timeout: float = 2.0) -> list[Inbound]:
        data = wire.encode(payload) if payload is not None else None
        out: list[Inbound] = []
        for bus in list(self.network.buses):
            for expr, handler in bus._queryables if not bus.closed else []:
                if key_matches(expr, key) or key_matches(key, expr):
                    out += [Inbound(k, wire.decode(wire.encode(m))) for k, m in handler(key, data)]
        return out

    def acknowledge(self, key_expr: str, answer: Callable[[str], bool]) -> None:
        self._acknowledgers.append((key_expr, answer))

    def confirmed(self, key: str, timeout: float) -> bool:
        return any(key_matches(expr, key) and answer(key) for bus in self.network.buses
                   for expr, answer in bus._acknowledgers)

    # ----------------------------------------------------------------- presence

    def declare_alive(self) -> None:
        self.network.tokens.add((self.role, self.pid))
        self._tell_watchers(Presence(self.role, self.pid, True))

    def watch_presence(self, role: str = "*") -> None:
        self._presence_watches.append(self.keys.alive(role))
        for token_role, token_pid in sorted(self.network.tokens):  # like Zenoh's history=True
            if key_matches(self.keys.alive(role), self.keys.alive(token_role, token_pid)):
                self.inbox.put_nowait(Presence(token_role, token_pid, True))

    def _tell_watchers(self, presence: Presence) -> None:
        key = self.keys.alive(presence.role, presence.pid)
        for bus in self.network.buses:
            if any(key_matches(expr, key) for expr in bus._presence_watches):
                bus.inbox.put_nowait(presence)

    # ----------------------------------------------------------------- links and shutdown

    def emulator(self, link: str) -> _AlwaysUp:
        return _AlwaysUp()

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
