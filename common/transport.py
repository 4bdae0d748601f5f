"""The transport every role uses: the `Bus` interface, and `ZenohBus`, its Zenoh session with the link emulator
on every send, the byte meter, BLOCK congestion control, liveliness, and an inbox the role's loop reads.

Callbacks only decode and queue (zenoh-python guidance); role logic runs in the role's thread. A malformed message
is counted per type and dropped; the process carries on. `common.testing.fakebus.FakeBus` is the in-memory `Bus`,
and `common.testing.bus_conformance` checks both against Zenoh's own rules.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import zenoh

from common import wire
from common.config import MissionConfig
from common.keys import Keys
from common.meter import ByteMeter
from common.netem import LinkEmulator, Verdict, cell_dir, cell_file
from common.zenoh_cli import ZenohOptions, open_session

log = logging.getLogger("bjot.transport")

#: How often a session's routers are looked at (`ZenohBus.router_history`): the resolution of a failover time.
ROUTER_POLL_S = 0.02

#: Key suffix → (receiver role) for byte accounting of puts. The sender role is the process's own.
RECEIVER_BY_KEY = {
    "poi": "ap",
    "status": "ap",
    "event": "ap",
    "knowledge": "ap",
    "tasks": "robot",
    "manifest": "ap",
    "chunk": "ap",
    "plan": "ap",
    "metrics": "launcher",
    "control": "any",
}


@dataclass
class Inbound:
    """A decoded message as the role's loop sees it."""

    key: str
    message: Any


@dataclass
class Presence:
    """A liveliness change: a role's process appeared (alive=True) or vanished."""

    role: str
    pid: int
    alive: bool


class Congestion(enum.Enum):
    """What a put does when the session's queue is full: BLOCK waits (bjot's choice everywhere: the emulator, not
    Zenoh, decides what is lost, docs/contract.md §11), DROP drops the message."""

    BLOCK = "block"
    DROP = "drop"


class Priority(enum.Enum):
    """Zenoh's priorities, highest first. bjot sends at DATA (Zenoh's default) and a model's messages at DATA_LOW:
    in a session's queue a small message overtakes a model upload (docs/wire.md)."""

    REAL_TIME = "real_time"
    INTERACTIVE_HIGH = "interactive_high"
    INTERACTIVE_LOW = "interactive_low"
    DATA_HIGH = "data_high"
    DATA = "data"
    DATA_LOW = "data_low"
    BACKGROUND = "background"


#: The priority of every model message (robot.model_upload puts its chunks at it).
MODEL_PRIORITY = Priority.DATA_LOW


class Query(Protocol):
    """One get, as a deferred queryable (`Bus.serve_deferred`) holds it: `reply` any number of times, from any
    thread, then `drop` it; the querier's `query` returns then (or at its timeout). A reply raises after the drop
    and on a key that does not intersect the query's (Zenoh's rule)."""

    key: str
    payload: bytes | None

    def reply(self, key: str, data: bytes) -> None: ...

    def drop(self) -> None: ...


class Declared(Protocol):
    """A declaration on a bus that can be taken back before the bus closes (a queryable)."""

    def undeclare(self) -> None: ...


class Bus(Protocol):
    """The transport interface role logic depends on: `ZenohBus` here, `common.testing.fakebus.FakeBus` in tests."""

    cfg: MissionConfig
    role: str
    pid: int
    keys: Keys
    meter: ByteMeter
    inbox: queue.Queue
    hosts_router: bool
    """the session is a Zenoh router other processes may depend on (an AP of the edge topology)"""

    def publish(self, key: str, message: Any, receiver: str | None = None, retransmit: bool = False) -> bool: ...

    def publish_direct(self, key: str, message: Any) -> None: ...

    def put(self, key: str, data: bytes, *, congestion: Congestion = Congestion.BLOCK, priority: Priority | None = None,
            remote_only: bool = False) -> None:
        """Bytes on `key` as they are, neither emulated nor counted: what an emulated link delivers at its delivery
        time (`emulator(link).submit(data, partial(bus.put, key, ...), ...)`). `priority`: by default the key's
        (`priority_of`); `remote_only`: never to this session's own subscribers."""
        ...

    def serve_deferred(self, key_expr: str, handler: Callable[[Query], None]) -> Declared:
        """A queryable whose `handler(query)` may keep the query and reply later, from any thread (it must drop
        it in the end); the handler itself runs on the transport's thread and must be quick."""
        ...

    def subscribe(self, key_expr: str, handler: Callable[[str, Any], None] | None = None,
                  fast: Callable[[str, bytes], bool] | None = None) -> None: ...

    def serve(self, key_expr: str, handler: Callable[[str, bytes | None], list[tuple[str, Any]]],
              receiver: str = "ap", retransmit_replies: bool = False) -> None: ...

    def query(self, key: str, payload: Any | None = None, timeout: float = 2.0) -> list[Inbound]: ...

    def confirmed(self, key: str, timeout: float) -> bool: ...

    def declare_alive(self) -> None: ...

    def watch_presence(self, role: str = "*") -> None: ...

    def emulator(self, link: str) -> Any: ...

    def flush(self, timeout: float = 30.0) -> None: ...

    def router_history(self) -> list[dict[str, Any]]: ...

    def close(self) -> None: ...


def priority_of(key: str) -> Priority:
    """The priority of a message on `key`: a model's messages (manifest, chunks, repair queries and so their
    replies) at DATA_LOW, below status, events, tasks and plans (DATA), so that in a session's queue a small
    message overtakes a model upload (docs/wire.md)."""
    return MODEL_PRIORITY if "/model/" in key else Priority.DATA


_ZENOH_PRIORITY = {p: getattr(zenoh.Priority, p.name) for p in Priority}
_ZENOH_CONGESTION = {Congestion.BLOCK: zenoh.CongestionControl.BLOCK, Congestion.DROP: zenoh.CongestionControl.DROP}
_LOCALITY = {False: zenoh.Locality.ANY, True: zenoh.Locality.REMOTE}


def serve_replies(bus: Bus, key_expr: str, handler: Callable[[str, bytes | None], list[tuple[str, Any]]],
                  receiver: str, retransmit_replies: bool) -> Declared:
    """`Bus.serve` on top of `serve_deferred`, for every bus alike: the handler's (key, message) replies go through
    the emulator of the link to `receiver`, and the query is dropped once each was delivered or dropped."""
    link = bus.cfg.link_for(bus.role, receiver)

    def on_query(query: Query) -> None:
        try:
            replies = handler(query.key, query.payload)
        except wire.WireError as e:
            bus.meter.count_malformed("query", len(query.payload or b""))
            log.warning("bad query on %s: %s", query.key, e)
            drop_query(query)
            return
        if not replies:
            drop_query(query)
            return
        pending = QueryReplies(query, len(replies))
        emulator = bus.emulator(link)
        for key, message in replies:

            def deliver(d: bytes, k: str = key) -> None:
                try:
                    query.reply(k, d)
                finally:
                    pending.one_done()

            try:
                verdict = emulator.submit(wire.encode(message), deliver, wire.message_type_name(message),
                                          retransmit=retransmit_replies)
            except Exception:  # a reply the transport refused (counted by the emulator); the query still ends
                log.exception("reply on %s to the query on %s failed", key, query.key)
                continue
            if verdict is not Verdict.ACCEPTED:
                pending.one_done()

    return bus.serve_deferred(key_expr, on_query)


class _ZenohQuery:
    """A `Query` over a zenoh.Query."""

    __slots__ = ("_query", "key", "payload")

    def __init__(self, query: zenoh.Query) -> None:
        self._query = query
        self.key = str(query.key_expr)
        self.payload = query.payload.to_bytes() if query.payload is not None else None

    def reply(self, key: str, data: bytes) -> None:
        self._query.reply(key, data)  # at the query's priority (the AP asks for a model's chunks at DATA_LOW)

    def drop(self) -> None:
        self._query.drop()


def send_cell(cfg: MissionConfig, role: str, pid: int, link: str) -> Path | None:
    """The AP cell process (role, pid) sends in on `link`, when the link has a cell_kbps: a robot's is its home AP's
    (robot mod aps, app.topology.home_ap), up; an AP's its own, down (docs/deploy.md)."""
    if cfg.links[link].cell_kbps <= 0 or role not in ("robot", "ap"):
        return None
    peer = "ap" if role == "robot" else "robot"
    if link != cfg.link_for(role, peer):
        return None
    ap = pid % max(1, cfg.aps) if role == "robot" else pid
    return cell_file(cell_dir(cfg.output_dir, cfg.mission), ap, "up" if role == "robot" else "down", link)


def clock_origin(cfg: MissionConfig) -> float | None:
    """The mission start on this process's monotonic clock, so outage windows line up across processes."""
    if cfg.clock_origin_unix is None:
        return None
    return time.monotonic() - (time.time() - cfg.clock_origin_unix)


class ZenohBus:
    """A role's Zenoh session with emulated, metered sends and a decoding inbox."""

    def __init__(self, cfg: MissionConfig, role: str, pid: int, options: ZenohOptions,
                 meter: ByteMeter | None = None, inbox_limit: int = 10_000) -> None:
        self.cfg = cfg
        self.role = role
        self.pid = pid
        self.keys = Keys(cfg.mission)
        self.meter = meter or ByteMeter()
        # Bounded: a flood cannot grow memory without limit; overflow is counted and dropped.
        self.inbox: queue.Queue[Inbound | Presence] = queue.Queue(maxsize=inbox_limit)
        self.session = open_session(options)
        self.hosts_router = options.mode == "router"
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._emulators: dict[str, LinkEmulator] = {}
        self._lock = threading.Lock()
        self._handles: list[Any] = []
        self._closed = False
        self._malformed_logged_at = 0.0
        self._malformed_since_log = 0
        self._routers: list[dict[str, Any]] = []
        self._router_watch = threading.Thread(target=self._watch_routers, name="router-watch", daemon=True)
        self._router_watch.start()

    # ----------------------------------------------------------------- sending

    def link_name(self, key: str, receiver: str | None = None) -> str:
        leaf = key.rsplit("/", 1)[-1]
        if receiver is None:
            receiver = RECEIVER_BY_KEY.get(leaf, "ap" if "/model/" in key else "any")
        return self.cfg.link_for(self.role, receiver)

    def emulator(self, link: str) -> LinkEmulator:
        with self._lock:
            if link not in self._emulators:
                profile = self.cfg.links[link]
                seed = zlib.crc32(f"{self.cfg.seed}/{self.role}/{self.pid}/{link}".encode())
                self._emulators[link] = LinkEmulator(profile, seed=seed, name=link, meter=self.meter,
                                                     origin=clock_origin(self.cfg),
                                                     cell=send_cell(self.cfg, self.role, self.pid, link))
            return self._emulators[link]

    def _publisher(self, key: str) -> zenoh.Publisher:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                # BLOCK: the emulator, not Zenoh, decides what is lost (docs/contract.md §11).
                pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                     priority=_ZENOH_PRIORITY[priority_of(key)])
                self._publishers[key] = pub
            return pub

    def publish(self, key: str, message: Any, receiver: str | None = None, retransmit: bool = False) -> bool:
        """Encode and send through the link's emulator; returns False if the emulator dropped it."""
        payload = wire.encode(message)
        link = self.link_name(key, receiver)
        pub = self._publisher(key)
        verdict = self.emulator(link).submit(payload, pub.put, wire.message_type_name(message),
                                             retransmit=retransmit)
        return verdict is Verdict.ACCEPTED

    def publish_direct(self, key: str, message: Any) -> None:
        """Send without emulation or counting: only for the final metrics report, taken after the last count."""
        self._publisher(key).put(wire.encode(message))

    def put(self, key: str, data: bytes, *, congestion: Congestion = Congestion.BLOCK, priority: Priority | None = None,
            remote_only: bool = False) -> None:
        """As `Bus.put`: `session.put`, not a declared publisher (a model's chunk keys are many and one-off, and a
        declared publisher is costly to declare and stays in the session)."""
        self.session.put(key, data, congestion_control=_ZENOH_CONGESTION[congestion],
                         priority=_ZENOH_PRIORITY[priority or priority_of(key)],
                         allowed_destination=_LOCALITY[remote_only])

    def publish_raw(self, key: str, payload: bytes, msg_type: str, receiver: str | None = None) -> bool:
        """Send bytes as they are (tests use it to put malformed messages on the wire)."""
        link = self.link_name(key, receiver)
        return self.emulator(link).submit(payload, self._publisher(key).put, msg_type) is Verdict.ACCEPTED

    # ----------------------------------------------------------------- receiving

    def _to_inbox(self, key: str, message: Any) -> None:
        self._enqueue(Inbound(key, message))

    def _callback(self, handler: Callable[[str, Any], None],
                  fast: Callable[[str, bytes], bool] | None = None) -> Callable[[zenoh.Sample], None]:
        """A subscription's callback: offer each sample's bytes to `fast(key, data)` first, if given (True: it
        took, decoded and counted the message itself); otherwise decode it, count it (received, or malformed: a
        chunk damaged in transit is handed on as its `ChunkCrcError`, since it says which chunk to ask again;
        anything else malformed is dropped and logged), and hand it to `handler(key, message)`. Written out, no
        helper calls: it runs per model chunk, where each call counts."""
        decode, meter, chunk_crc_error, wire_error = wire.decode, self.meter, wire.ChunkCrcError, wire.WireError

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            data = sample.payload.to_bytes()
            if fast is not None:
                try:
                    if fast(key, data):
                        return
                except Exception:  # as for a handler below; the general path still gets the message
                    log.exception("fast path of %s failed", key)
            try:
                message: Any = decode(data)
            except chunk_crc_error as e:
                meter.count_malformed(_type_from_key(key), len(data))
                message = e
            except wire_error as e:
                meter.count_malformed(_type_from_key(key), len(data))
                self._warn_malformed(f"dropped malformed message on {key} ({len(data)} bytes): {e}")
                return
            else:
                meter.count_received(message.TYPE_NAME, len(data))
            try:
                handler(key, message)
            except Exception:  # a bug in a handler must not kill Zenoh's callback thread: logged, the message lost
                log.exception("handler of %s failed on a %s", key, type(message).__name__)

        return on_sample

    def _warn_malformed(self, text: str) -> None:
        """Log malformed input at most once a second (a flood must not flood the log); all are counted."""
        now = time.monotonic()
        self._malformed_since_log += 1
        if now - self._malformed_logged_at >= 1.0:
            more = f" (+{self._malformed_since_log - 1} more since the last report)" if self._malformed_since_log > 1 \
                else ""
            log.warning("%s%s", text, more)
            self._malformed_logged_at, self._malformed_since_log = now, 0

    def _enqueue(self, item: Inbound | Presence) -> None:
        try:
            self.inbox.put_nowait(item)
        except queue.Full:
            self.meter.count_malformed("inbox_overflow", 0)

    def subscribe(self, key_expr: str, handler: Callable[[str, Any], None] | None = None,
                  fast: Callable[[str, bytes], bool] | None = None) -> None:
        """Decoded messages on `key_expr` go to the inbox, or with `handler`, to `handler(key, message)` on
        Zenoh's callback threads (a chunk that failed its CRC as its `ChunkCrcError`). A handler must be quick
        and thread-safe (Zenoh may call it from more than one thread): it is for traffic
        where the hand-off to the role's thread costs more than the work itself (model chunks: a queue hand-off
        per chunk doubled the AP's CPU time per chunk). `fast(key, data)`, on the same threads, sees each
        message's bytes before they are decoded: True when it took the message, decoded and counted it in this
        process's meter itself (the model receiver's chunks, filed from their bytes); False for the usual path."""
        callback = self._callback(self._to_inbox if handler is None else handler, fast)
        self._handles.append(self.session.declare_subscriber(key_expr, callback))

    def serve(self, key_expr: str, handler: Callable[[str, bytes | None], list[tuple[str, Any]]],
              receiver: str = "ap", retransmit_replies: bool = False) -> None:
        """A queryable: `handler(key, payload)` returns (key, message) replies, sent through the emulator; the
        query ends (the querier's get returns) once every reply was delivered or dropped.

        `retransmit_replies` counts the replies as retransmissions (model chunk repair)."""
        serve_replies(self, key_expr, handler, receiver, retransmit_replies)

    def serve_deferred(self, key_expr: str, handler: Callable[[Query], None]) -> Declared:
        """As `Bus.serve_deferred`; the queryable is undeclared with the bus, or before by its handle."""

        def on_query(query: zenoh.Query) -> None:
            handler(_ZenohQuery(query))

        queryable = self.session.declare_queryable(key_expr, on_query)
        self._handles.append(queryable)
        return queryable

    def query(self, key: str, payload: Any | None = None, timeout: float = 2.0) -> list[Inbound]:
        """A Zenoh get; decoded replies (malformed ones counted and dropped)."""
        data = wire.encode(payload) if payload is not None else None
        out: list[Inbound] = []
        # A model's repair query and so its replies (a reply goes at its query's priority) go below status,
        # events and tasks, as the model's own chunks do (robot.model_upload.CHUNK_PRIORITY).
        priority = _ZENOH_PRIORITY[priority_of(key)]
        replies = self.session.get(key, payload=data, timeout=timeout, priority=priority,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is None:
                continue
            raw = reply.ok.payload.to_bytes()
            try:
                msg = wire.decode(raw)
            except wire.WireError as e:
                self.meter.count_malformed(_type_from_key(str(reply.ok.key_expr)), len(raw))
                self._warn_malformed(f"dropped malformed reply on {reply.ok.key_expr}: {e}")
                continue
            self.meter.count_received(wire.message_type_name(msg), len(raw))
            out.append(Inbound(str(reply.ok.key_expr), msg))
        return out

    def confirmed(self, key: str, timeout: float) -> bool:
        """Whether a get on `key` gets any reply within `timeout` (a plain acknowledgement, no payload)."""
        try:
            return any(r.ok is not None for r in self.session.get(key, timeout=timeout))
        except Exception:  # the session is going away: no confirmation
            return False

    def acknowledge(self, key_expr: str, answer: Callable[[str], bool]) -> None:
        """Answer gets on `key_expr` with an empty reply when `answer(key)` holds."""

        def on_query(query: zenoh.Query) -> None:
            key = str(query.key_expr)
            if answer(key):
                query.reply(key, b"")

        self._handles.append(self.session.declare_queryable(key_expr, on_query))

    # ----------------------------------------------------------------- presence

    def declare_alive(self) -> None:
        self._handles.append(self.session.liveliness().declare_token(self.keys.alive(self.role, self.pid)))

    def watch_presence(self, role: str = "*") -> None:
        def on_change(sample: zenoh.Sample) -> None:
            parts = str(sample.key_expr).split("/")
            try:
                presence = Presence(parts[-2], int(parts[-1]), sample.kind == zenoh.SampleKind.PUT)
            except (ValueError, IndexError):
                return
            self._enqueue(presence)

        expr = self.keys.alive(role)
        self._handles.append(self.session.liveliness().declare_subscriber(expr, on_change, history=True))

    # ----------------------------------------------------------------- routers

    def _watch_routers(self) -> None:
        """Note every change of the routers this session is connected to (Zenoh tells no event of it):
        a client failing over from a dead AP's router to another shows as [A] -> [] -> [B] or [A] -> [B]."""
        last: list[str] | None = None
        while not self._closed:
            try:
                now = [str(z) for z in self.session.info.routers_zid()]
            except Exception:  # the session is closing
                return
            if now != last:
                with self._lock:
                    self._routers.append({"t_mono": round(time.monotonic(), 4), "routers": now})
                last = now
            time.sleep(ROUTER_POLL_S)

    def router_history(self) -> list[dict[str, Any]]:
        """Every change of this session's routers: [{t_mono (time.monotonic(), one clock per host), routers}]."""
        with self._lock:
            return list(self._routers)

    # ----------------------------------------------------------------- shutdown

    def flush(self, timeout: float = 30.0) -> None:
        for emu in list(self._emulators.values()):
            emu.close(flush=True, timeout=timeout)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for emu in list(self._emulators.values()):
            emu.close(flush=False, timeout=1.0)
        for h in self._handles:
            try:
                h.undeclare()
            except Exception:  # already gone with the session; nothing to do
                pass
        self.session.close()


class QueryReplies:
    """Finalises one query once each of its replies was delivered or dropped."""

    def __init__(self, query: Query, n: int) -> None:
        self.query = query
        self._left = n
        self._lock = threading.Lock()

    def one_done(self) -> None:
        with self._lock:
            self._left -= 1
            last = self._left == 0
        if last:
            drop_query(self.query)


def drop_query(query: Query) -> None:
    try:
        query.drop()
    except Exception:  # already finalised, or the session is gone: nothing left to tell the querier
        pass


def _type_from_key(key: str) -> str:
    leaf = key.rsplit("/", 1)[-1]
    if "/model/" in key:
        return "model_manifest" if leaf == "manifest" else "model_chunk"
    return leaf if leaf in RECEIVER_BY_KEY else "unknown"
