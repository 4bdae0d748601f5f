"""Checks that any `common.transport.Bus` behaves as Zenoh does, in the style of PettingZoo's API tests:
`bus_conformance(make_bus)` runs every check in `CHECKS` (key expressions against zenoh.KeyExpr, order, query
replies, deferred replies, liveliness history) on buses that `make_bus(cfg, role, pid)` opens on one network, and
raises AssertionError naming what differs. What each check covers, and why no check depends on timing:
docs/testing.md, "The bus conformance suite".
"""

from __future__ import annotations

import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import zenoh

from common import wire
from common.config import MissionConfig, load_config
from common.transport import Bus, Inbound, Presence, Query

__all__ = ["KEYS", "KEY_EXPRESSIONS", "BusMaker", "bus_conformance", "check_deferred_replies",
           "check_key_expressions", "check_liveliness_history", "check_order", "check_query_replies",
           "zenoh_intersects"]

#: Opens one bus of the network under test for (config, role, pid).
BusMaker = Callable[[MissionConfig, str, int], Bus]

#: Key expressions under the mission root (canonical, as Zenoh requires): bjot's own shapes and the corner cases
#: of `*` (exactly one chunk) and `**` (zero or more).
KEY_EXPRESSIONS = (
    "robot/*/status", "robot/*/model/**", "robot/3/model/*/manifest", "robot/**", "**/status", "**", "*",
    "*/3/**", "robot/*", "robot/**/5", "alive/*/0", "ap/0/plan", "robot/3/status/**", "**/model/*/*",
)
#: Concrete keys under the mission root that a sender puts on.
KEYS = (
    "robot/3/status", "robot/3/event", "robot/12/status", "robot/3/model/7/manifest", "robot/12/model/7/5",
    "ap/0/plan", "alive/robot/0", "robot/3", "robot/3/status/extra", "robot", "poi",
)
TIMEOUT_S = 20.0


def zenoh_intersects(a: str, b: str) -> bool:
    """Zenoh's own answer: whether some key is in both key expressions."""
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def _message(seq: int, note: str = "") -> wire.ControlMessage:
    """A small message that carries a sequence number (and a note) to tell messages apart."""
    return wire.ControlMessage(kind=wire.ControlKind.phase, victims_rescued=0, victims_total=0, reason=note,
                               sender_role="robot", sender_id=0, seq=seq)


@contextmanager
def _mission(make_bus: BusMaker, *members: tuple[str, int]) -> Iterator[list[Bus]]:
    """Buses for `members` (role, pid) in a mission of their own (a fresh id), closed at the end."""
    cfg = load_config(overrides=[f"mission='c{uuid.uuid4().hex[:10]}'", "robots=4", "aps=2"])
    buses: list[Bus] = []
    try:
        for role, pid in members:
            buses.append(make_bus(cfg, role, pid))
        yield buses
    finally:
        for bus in buses:
            bus.close()


class _Heard:
    """What a handler heard, in arrival order, with a wait for a condition on it."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._cond = threading.Condition()

    def add(self, item: Any) -> None:
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def wait_for(self, done: Callable[[list[Any]], bool], what: str, timeout: float = TIMEOUT_S) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: done(self.items), timeout), f"{what}: not within {timeout:.0f} s"


def _until_heard(sender: Bus, receiver: Bus, key: str, what: str) -> None:
    """Subscribe `receiver` to `key` (after everything it subscribed to so far) and publish on it until that
    subscription hears it: the receiver's earlier subscriptions are live then too (declarations go in order)."""
    heard = _Heard()
    receiver.subscribe(key, handler=lambda k, m: heard.add(k))
    deadline = time.monotonic() + TIMEOUT_S
    while not heard.items:
        assert time.monotonic() < deadline, f"{what}: the receiver never heard the sender"
        sender.publish(key, _message(1, "ready"))
        with heard._cond:
            heard._cond.wait(0.05)


def _until_answered(querier: Bus, key: str, what: str) -> list[Inbound]:
    """Query `key` until some reply comes: the queryables declared before it are known to the network."""
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        replies = querier.query(key, timeout=1.0)
        if replies:
            return replies
        assert time.monotonic() < deadline, f"{what}: no queryable ever answered {key}"


def _queryables_ready(server: Bus, querier: Bus, key: str) -> None:
    """Serve `key` (after everything `server` serves so far) and query it until it answers: the server's earlier
    queryables are known to the network then too."""
    server.serve(key, lambda k, payload: [(k, _message(1, "ready"))], receiver="robot")
    _until_answered(querier, key, f"the queryables of {server.role} {server.pid}")


def _fence(sender: Bus, receiver: Bus, root: str) -> Callable[[], None]:
    """A receiver-side fence: call the returned function after the sends; it returns once a fence message at each
    priority the sends used (DATA, and DATA_LOW on a model key) has come, so everything sent before has too."""
    heard = _Heard()
    keys = (f"{root}/fence/data", f"{root}/fence/model/low")
    for key in keys:
        receiver.subscribe(key, handler=lambda k, m: heard.add(k))
    _until_heard(sender, receiver, f"{root}/fence/ready", "fence")

    def wait() -> None:
        for key in keys:
            sender.publish(key, _message(2, "fence"))
        heard.wait_for(lambda items: all(k in items for k in keys), "the fence after the sends")

    return wait


# --------------------------------------------------------------------------- the checks


def check_key_expressions(make_bus: BusMaker) -> None:
    """A put on each of KEYS reaches a subscription on each of KEY_EXPRESSIONS exactly when Zenoh's KeyExpr says
    they intersect; a get on each of KEYS reaches a queryable on each expression likewise.

    The puts go in rounds until every pair Zenoh says intersects was heard (or TIMEOUT_S): a new subscription
    reaches a sender's publishers in its own time (a loaded machine showed whole subscriptions missing the first
    round after a fence), and this check is about which keys match, not about when a declaration arrives."""
    with _mission(make_bus, ("robot", 0), ("ap", 0)) as (sender, receiver):
        root = sender.keys.root
        heard = _Heard()
        for i, expr in enumerate(KEY_EXPRESSIONS):
            receiver.subscribe(f"{root}/{expr}", handler=lambda key, msg, i=i: heard.add((i, key)))
        fence = _fence(sender, receiver, f"{root}/zz")  # the fence's own messages are told apart by "/zz/"
        want = {(i, f"{root}/{key}") for i, expr in enumerate(KEY_EXPRESSIONS) for key in KEYS
                if zenoh_intersects(f"{root}/{expr}", f"{root}/{key}")}

        def got() -> set[tuple[int, str]]:
            return {(i, key) for i, key in list(heard.items) if "/zz/" not in key}

        deadline = time.monotonic() + TIMEOUT_S
        while not want <= got() and time.monotonic() < deadline:
            for key in KEYS:
                sender.publish(f"{root}/{key}", _message(1))
            fence()
        missing = sorted((KEY_EXPRESSIONS[i], k) for i, k in want - got())
        extra = sorted((KEY_EXPRESSIONS[i], k) for i, k in got() - want)
        assert not missing and not extra, f"subscriptions: missed (expr, key) {missing}; heard beyond Zenoh {extra}"

        for i, expr in enumerate(KEY_EXPRESSIONS):
            receiver.serve(f"{root}/q/{expr}", lambda key, payload, i=i: [(key, _message(i + 1))], receiver="robot")
        _queryables_ready(receiver, sender, f"{root}/q-ready")
        for key in KEYS:
            got_q = {r.message.seq - 1 for r in sender.query(f"{root}/q/{key}", timeout=TIMEOUT_S)}
            want_q = {i for i, expr in enumerate(KEY_EXPRESSIONS) if zenoh_intersects(f"{root}/q/{expr}",
                                                                                     f"{root}/q/{key}")}
            assert got_q == want_q, (f"a get on {key} reached {sorted(KEY_EXPRESSIONS[i] for i in got_q)}, Zenoh: "
                                     f"{sorted(KEY_EXPRESSIONS[i] for i in want_q)}")


def check_order(make_bus: BusMaker, n: int = 200) -> None:
    """One sender's messages arrive in the order it sent them: on one key, and alternating over three keys."""
    with _mission(make_bus, ("robot", 0), ("ap", 0)) as (sender, receiver):
        root = sender.keys.root
        heard = _Heard()
        receiver.subscribe(f"{root}/order/**", handler=lambda key, msg: heard.add((key, msg.seq)))
        _until_heard(sender, receiver, f"{root}/order-ready", "order")
        keys = [f"{root}/order/a", f"{root}/order/b", f"{root}/order/c/d"]
        sent = [(keys[0] if s <= n else keys[s % 3], s) for s in range(1, 2 * n + 1)]
        for key, seq in sent:
            sender.publish(key, _message(seq))
        heard.wait_for(lambda items: len(items) >= len(sent), f"{len(sent)} ordered messages")
        assert heard.items == sent, "messages arrived out of the order they were sent in"


def check_query_replies(make_bus: BusMaker) -> None:
    """A get collects every reply of every queryable it intersects (several per queryable, in order) and none of
    the others; a get nobody serves returns no reply; the key a reply names comes with it."""
    with _mission(make_bus, ("robot", 0), ("ap", 0), ("scanner", 0)) as (querier, a, b):
        root = querier.keys.root
        a.serve(f"{root}/ask/*", lambda key, payload: [(f"{root}/ask/x/r{i}", _message(10 + i)) for i in range(3)],
                receiver="robot")
        b.serve(f"{root}/ask/x/**", lambda key, payload: [(f"{root}/ask/x", _message(20))], receiver="robot")
        b.serve(f"{root}/other/*", lambda key, payload: [(key, _message(30))], receiver="robot")
        b.serve(f"{root}/stray/*", lambda key, payload: [(f"{root}/elsewhere", _message(40)), (key, _message(41))],
                receiver="robot")
        _queryables_ready(a, querier, f"{root}/ready/a")
        _queryables_ready(b, querier, f"{root}/ready/b")
        replies = querier.query(f"{root}/ask/x/**", timeout=TIMEOUT_S)  # a's replies name keys below ask/x
        by_seq = sorted((r.message.seq, r.key) for r in replies)
        assert by_seq == [(10, f"{root}/ask/x/r0"), (11, f"{root}/ask/x/r1"), (12, f"{root}/ask/x/r2"),
                          (20, f"{root}/ask/x")], f"replies to ask/x/**: {by_seq}"
        assert [r.message.seq for r in replies if r.message.seq < 20] == [10, 11, 12], "one queryable's replies " \
            "arrived out of order"
        assert querier.query(f"{root}/nobody/here", timeout=TIMEOUT_S) == [], "a get nobody serves got replies"
        t0 = time.monotonic()
        stray = [r.message.seq for r in querier.query(f"{root}/stray/x", timeout=TIMEOUT_S)]
        assert stray == [41], f"a reply outside the get's key was not refused, or the next one lost: {stray}"
        assert time.monotonic() - t0 < TIMEOUT_S / 2, "a refused reply left its get open until the timeout"


def check_deferred_replies(make_bus: BusMaker) -> None:
    """A deferred queryable keeps the query and replies from another thread after its handler returned; its drop
    ends the get well before the get's timeout. A query it never drops ends at the get's timeout, with replies
    it had. Undeclared, it answers no more."""
    with _mission(make_bus, ("robot", 0), ("ap", 0)) as (server, querier):
        root = server.keys.root
        held: queue.Queue[Query] = queue.Queue()

        def answer_later() -> None:
            while (query := held.get()) is not None:  # type: ignore[comparison-overlap]
                if query.key.endswith("/ping"):
                    query.reply(query.key, wire.encode(_message(1, "ping")))
                    query.drop()
                    continue
                below = query.key.removesuffix("/**")
                for i in range(3):
                    query.reply(f"{below}/{i}", wire.encode(_message(i + 1, "later")))
                if not below.endswith("/hold"):
                    query.drop()

        worker = threading.Thread(target=answer_later, daemon=True)
        worker.start()
        handle = server.serve_deferred(f"{root}/deferred/**", held.put)
        try:
            _until_answered(querier, f"{root}/deferred/ping", "the deferred queryable")
            t0 = time.monotonic()
            replies = querier.query(f"{root}/deferred/x/**", timeout=TIMEOUT_S)
            elapsed = time.monotonic() - t0
            assert sorted((r.key, r.message.seq) for r in replies) == [
                (f"{root}/deferred/x/{i}", i + 1) for i in range(3)], f"deferred replies: {replies}"
            assert elapsed < TIMEOUT_S / 2, f"the get took {elapsed:.1f} s: the drop did not end it"
            # Never dropped: the get ends at its timeout, with what came before it (all three on a quick machine;
            # which ones is the machine's business, that they are right is the bus's).
            kept = querier.query(f"{root}/deferred/hold/**", timeout=1.0)
            assert all((r.key, r.message.seq) == (f"{root}/deferred/hold/{r.message.seq - 1}", r.message.seq)
                       for r in kept) and len(kept) <= 3, f"replies before the timeout: {kept}"
        finally:
            handle.undeclare()
            held.put(None)  # type: ignore[arg-type]
            worker.join(timeout=TIMEOUT_S)
        assert querier.query(f"{root}/deferred/x/**", timeout=2.0) == [], "an undeclared queryable still answered"


def check_liveliness_history(make_bus: BusMaker) -> None:
    """A presence watcher hears a token declared before it (history) and one declared after it, each once, and
    hears a bus that closes as gone."""
    with _mission(make_bus, ("ap", 0), ("robot", 1), ("robot", 2), ("scanner", 0)) as (watcher, early, late, probe):
        early.declare_alive()
        # Once a first watcher hears the early token, the network holds it: a watcher declared now must get it
        # from the history, not from a declaration still on its way.
        probe.watch_presence("robot")
        _presences(probe, lambda seen: ("robot", 1, True) in seen, "the probe watcher")
        watcher.watch_presence("robot")
        _presences(watcher, lambda seen: ("robot", 1, True) in seen, "history: a token declared before the watch")
        late.declare_alive()
        seen = _presences(watcher, lambda seen: ("robot", 2, True) in seen, "a token declared after the watch")
        late.close()
        seen += _presences(watcher, lambda seen: ("robot", 2, False) in seen, "a bus that closed")
        assert seen.count(("robot", 1, True)) == 0 and seen.count(("robot", 2, True)) == 1, \
            f"presences heard more than once: {seen}"


def _presences(bus: Bus, done: Callable[[list[tuple[str, int, bool]]], bool], what: str) -> list[tuple[str, int, bool]]:
    """Presences from `bus`'s inbox until `done(seen)`; everything else in the inbox is a failure."""
    seen: list[tuple[str, int, bool]] = []
    deadline = time.monotonic() + TIMEOUT_S
    while not done(seen):
        left = deadline - time.monotonic()
        assert left > 0, f"{what}: heard only {seen} within {TIMEOUT_S:.0f} s"
        try:
            item = bus.inbox.get(timeout=min(left, 0.2))
        except queue.Empty:
            continue
        assert isinstance(item, Presence), f"{what}: {item!r} in the inbox"
        seen.append((item.role, item.pid, item.alive))
    return seen


CHECKS = (check_key_expressions, check_order, check_query_replies, check_deferred_replies, check_liveliness_history)


def bus_conformance(make_bus: BusMaker) -> None:
    """Every check, in turn, against the network `make_bus` opens buses on."""
    for check in CHECKS:
        check(make_bus)
