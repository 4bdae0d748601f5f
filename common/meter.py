"""Byte accounting (docs/contract.md §7): what each process offered, dropped, delivered, retransmitted, received.

One `ByteMeter` per process, shared by all its links; the link emulator counts every verdict itself, the receiving
side counts what it received, found malformed or recovered. Counter layout and who counts what: docs/contract.md,
"The meter" (after §11).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping
from typing import Any

from common.names import RECOVERY_METHODS

SNAPSHOT_FORMAT = "bjot.bytes/1"
DROP_REASONS = ("loss", "outage", "queue", "closed", "error")
# Counters of one (link, message type) on the sending side, and of one message type on the receiving side.
_SEND_COUNTERS = ("offered", "retransmitted", "delivered")
_RECV_COUNTERS = ("received", "malformed")
UNKNOWN_LINK = "unknown"


def _pair() -> list[int]:
    return [0, 0]  # [messages, bytes]


class ByteMeter:
    """Thread-safe per-link, per-message-type counters of one process."""

    def __init__(self, process: str = "") -> None:
        self.process = process
        self._lock = threading.Lock()
        # link -> type -> counter -> [messages, bytes]; dropped/recovered carry a reason/method level.
        self._send: dict[str, dict[str, dict[str, Any]]] = {}
        # link (or UNKNOWN_LINK) -> type -> counter -> [messages, bytes]; "received" is kept in _cells instead
        self._recv: dict[str, dict[str, dict[str, list[int]]]] = {}
        # count_received's cells: (link, type, [messages, bytes]), each written by one thread only (its own, in
        # _local), summed by snapshot(): received messages are counted without a lock.
        self._cells: list[tuple[str, str, list[int]]] = []
        self._local = threading.local()

    # ------------------------------------------------------------------ sending side

    def _send_entry(self, link: str, msg_type: str) -> dict[str, Any]:
        by_type = self._send.get(link)
        if by_type is None:  # not setdefault: its default dict would be built on every count
            by_type = self._send[link] = {}
        entry = by_type.get(msg_type)
        if entry is None:
            entry = {name: _pair() for name in _SEND_COUNTERS}
            entry["dropped"] = {}
            entry["recovered"] = {}
            by_type[msg_type] = entry
        return entry

    def count_offered(self, link: str, msg_type: str, nbytes: int, *, retransmit: bool = False) -> None:
        """A message was handed to the link (retransmissions too: they are offered again)."""
        with self._lock:
            entry = self._send_entry(link, msg_type)
            _add(entry["offered"], nbytes)
            if retransmit:
                _add(entry["retransmitted"], nbytes)

    def count_passed(self, link: str, msg_type: str, nbytes: int, *, messages: int = 1,
                     retransmit: bool = False) -> None:
        """`messages` messages of `nbytes` bytes in all were offered and delivered at once (a pass-through
        link): both counts under one lock."""
        with self._lock:
            entry = self._send_entry(link, msg_type)
            for name in ("offered", "delivered", "retransmitted") if retransmit else ("offered", "delivered"):
                pair = entry[name]
                pair[0] += messages
                pair[1] += nbytes

    def count_dropped(self, link: str, msg_type: str, nbytes: int, reason: str) -> None:
        """An offered message was dropped; `reason` is one of DROP_REASONS."""
        if reason not in DROP_REASONS:
            raise ValueError(f"unknown drop reason {reason!r}; expected one of {DROP_REASONS}")
        with self._lock:
            entry = self._send_entry(link, msg_type)
            _add(entry["dropped"].setdefault(reason, _pair()), nbytes)

    def count_delivered(self, link: str, msg_type: str, nbytes: int) -> None:
        """An offered message left the emulator and was handed to the transport."""
        with self._lock:
            _add(self._send_entry(link, msg_type)["delivered"], nbytes)

    def count_recovered(self, link: str, msg_type: str, nbytes: int, method: str) -> None:
        """The receiver filled a lost message (e.g. a model chunk) by `method` (one of RECOVERY_METHODS)."""
        if method not in RECOVERY_METHODS:
            raise ValueError(f"unknown recovery method {method!r}; expected one of {RECOVERY_METHODS}")
        with self._lock:
            entry = self._send_entry(link, msg_type)
            _add(entry["recovered"].setdefault(method, _pair()), nbytes)

    # ------------------------------------------------------------------ receiving side

    def _recv_entry(self, link: str | None, msg_type: str) -> dict[str, list[int]]:
        link = link or UNKNOWN_LINK
        by_type = self._recv.get(link)
        if by_type is None:
            by_type = self._recv[link] = {}
        entry = by_type.get(msg_type)
        if entry is None:
            entry = by_type[msg_type] = {name: _pair() for name in _RECV_COUNTERS}
        return entry

    def count_received(self, msg_type: str, nbytes: int, link: str | None = None) -> None:
        """A message arrived and decoded. Counted once per message on Zenoh's callback threads, so without a
        lock: into a cell of the calling thread's own (GIL: a thread's `+=` on its own list cannot race)."""
        try:
            cell = self._local.cells[link, msg_type]
        except (AttributeError, KeyError):
            cell = self._new_cell(link, msg_type)
        cell[0] += 1
        cell[1] += nbytes

    def _new_cell(self, link: str | None, msg_type: str) -> list[int]:
        cells = getattr(self._local, "cells", None)
        if cells is None:
            cells = self._local.cells = {}
        cell = cells[link, msg_type] = self.received_counter(msg_type, link)  # this thread's own
        return cell

    def received_counter(self, msg_type: str, link: str | None = None) -> list[int]:
        """A [messages, bytes] cell of received `msg_type` messages that the caller adds to itself, instead of a
        `count_received` call per message: for a receiver that counts under a lock of its own (the model
        receiver, the chunks it files under the lock it files them with), so that no two threads add to the cell
        at once. Snapshots sum it in with the rest."""
        cell = [0, 0]
        with self._lock:
            self._recv_entry(link, msg_type)  # the type shows in snapshots from now on
            self._cells.append((link or UNKNOWN_LINK, msg_type, cell))
        return cell

    def count_malformed(self, msg_type: str, nbytes: int, link: str | None = None) -> None:
        """A message arrived and was dropped because it did not decode (`msg_type` may be 'unknown')."""
        with self._lock:
            _add(self._recv_entry(link, msg_type)["malformed"], nbytes)

    # ------------------------------------------------------------------ export

    def snapshot(self) -> dict[str, Any]:
        """A JSON-ready copy of every counter; `merge` sums snapshots of many processes."""
        with self._lock:
            send = {
                link: {t: _export_send(e) for t, e in sorted(by_type.items())}
                for link, by_type in sorted(self._send.items())
            }
            received: dict[tuple[str, str], list[int]] = {}
            for link, t, cell in self._cells:  # a cell read while its thread counts is at most a message behind
                pair = received.setdefault((link, t), [0, 0])
                pair[0] += cell[0]
                pair[1] += cell[1]
            recv = {
                link: {t: {k: _export(received.get((link, t), v) if k == "received" else v) for k, v in e.items()}
                       for t, e in sorted(by_type.items())}
                for link, by_type in sorted(self._recv.items())
            }
        return {"format": SNAPSHOT_FORMAT, "process": self.process, "send": send, "recv": recv}


def _add(pair: list[int], nbytes: int) -> None:
    pair[0] += 1
    pair[1] += int(nbytes)


def _export(pair: list[int]) -> dict[str, int]:
    return {"messages": pair[0], "bytes": pair[1]}


def _export_send(entry: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {name: _export(entry[name]) for name in _SEND_COUNTERS}
    out["dropped"] = {r: _export(p) for r, p in sorted(entry["dropped"].items())}
    out["recovered"] = {m: _export(p) for m, p in sorted(entry["recovered"].items())}
    return out


def totals(snap: Mapping[str, Any]) -> dict[str, int]:
    """One process's snapshot summed: bytes its emulators delivered to Zenoh (``sent``) and bytes it received,
    malformed included (``received``), over every link and type."""
    sent = sum(int(e.get("delivered", {}).get("bytes", 0))
               for by_type in snap.get("send", {}).values() for e in by_type.values())
    received = sum(int(e.get(k, {}).get("bytes", 0)) for by_type in snap.get("recv", {}).values()
                   for e in by_type.values() for k in ("received", "malformed"))
    return {"sent": sent, "received": received}


# --------------------------------------------------------------------------- merging


def _zero() -> dict[str, int]:
    return {"messages": 0, "bytes": 0}


def _acc(into: dict[str, int], add: Mapping[str, Any]) -> None:
    into["messages"] += int(add.get("messages", 0))
    into["bytes"] += int(add.get("bytes", 0))


def combine(snapshots: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Sum snapshots into one snapshot of the same shape (so partial merges can be merged again)."""
    send: dict[str, dict[str, dict[str, Any]]] = {}
    recv: dict[str, dict[str, dict[str, dict[str, int]]]] = {}
    processes: list[str] = []
    for snap in snapshots:
        fmt = snap.get("format")
        if fmt != SNAPSHOT_FORMAT:
            raise ValueError(f"not a byte-meter snapshot: format {fmt!r}, expected {SNAPSHOT_FORMAT!r}")
        processes.extend(snap.get("processes", [snap.get("process", "")]))
        for link, by_type in snap.get("send", {}).items():
            for t, e in by_type.items():
                dst = send.setdefault(link, {}).setdefault(t, {})
                for name in _SEND_COUNTERS:
                    _acc(dst.setdefault(name, _zero()), e.get(name, {}))
                for level in ("dropped", "recovered"):
                    d = dst.setdefault(level, {})
                    for key, pair in e.get(level, {}).items():
                        _acc(d.setdefault(key, _zero()), pair)
        for link, by_type in snap.get("recv", {}).items():
            for t, e in by_type.items():
                dst = recv.setdefault(link, {}).setdefault(t, {})
                for name in _RECV_COUNTERS:
                    _acc(dst.setdefault(name, _zero()), e.get(name, {}))
    return {"format": SNAPSHOT_FORMAT, "process": "", "processes": processes, "send": send, "recv": recv}


def _sum_levels(level: Mapping[str, Mapping[str, int]]) -> dict[str, int]:
    total = _zero()
    for pair in level.values():
        _acc(total, pair)
    return total


def merge(snapshots: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Sum the snapshots of many processes into report.json's `bytes` section (docs/contract.md §10).

    `by_link.{LINK}`: messages (= messages offered), offered, dropped, delivered, retransmitted, recovered,
    in_flight (bytes), `messages_*` counts of each, and `dropped_by_reason` (bytes per reason).
    `by_link_type.{LINK}.{TYPE}`: that link's messages and bytes offered, messages_delivered, messages_dropped and
    dropped (bytes), messages_retransmitted and retransmitted (bytes) of each message type.
    `by_type.{TYPE}`: messages, bytes (offered), the same byte fields, messages_dropped, messages_retransmitted
    (over every link), and what receivers counted
    (received_messages, received_bytes, malformed_messages, malformed_bytes).
    Invariant once every emulator is closed: per link, offered == delivered + dropped (in_flight == 0).
    """
    total = combine(snapshots)
    by_link: dict[str, dict[str, Any]] = {}
    by_type: dict[str, dict[str, Any]] = {}
    by_link_type: dict[str, dict[str, dict[str, int]]] = {}

    def type_entry(t: str) -> dict[str, Any]:
        if t not in by_type:
            by_type[t] = {
                "messages": 0, "bytes": 0, "delivered": 0, "dropped": 0, "retransmitted": 0, "recovered": 0,
                "messages_dropped": 0, "messages_retransmitted": 0,
                "received_messages": 0, "received_bytes": 0, "malformed_messages": 0, "malformed_bytes": 0,
            }  # fmt: skip
        return by_type[t]

    for link, types in sorted(total["send"].items()):
        agg = {name: _zero() for name in ("offered", "delivered", "dropped", "retransmitted", "recovered")}
        reasons = {r: _zero() for r in DROP_REASONS}
        link_types: dict[str, dict[str, int]] = {}
        for t, e in types.items():
            dropped = _sum_levels(e["dropped"])
            recovered = _sum_levels(e["recovered"])
            for name, pair in (
                ("offered", e["offered"]), ("delivered", e["delivered"]), ("dropped", dropped),
                ("retransmitted", e["retransmitted"]), ("recovered", recovered),
            ):  # fmt: skip
                _acc(agg[name], pair)
            for r, pair in e["dropped"].items():
                _acc(reasons.setdefault(r, _zero()), pair)
            # per link and type, in messages too: e.g. the model chunks the radio lost and re-sent, apart from
            # the manifests re-sent with them and the chunks the APs forwarded over the cable
            link_types[t] = {
                "messages": e["offered"]["messages"], "bytes": e["offered"]["bytes"],
                "messages_delivered": e["delivered"]["messages"], "messages_dropped": dropped["messages"],
                "messages_retransmitted": e["retransmitted"]["messages"], "dropped": dropped["bytes"],
                "retransmitted": e["retransmitted"]["bytes"],
            }  # fmt: skip
            te = type_entry(t)
            te["messages"] += e["offered"]["messages"]
            te["messages_dropped"] += dropped["messages"]
            te["messages_retransmitted"] += e["retransmitted"]["messages"]
            te["bytes"] += e["offered"]["bytes"]
            te["delivered"] += e["delivered"]["bytes"]
            te["dropped"] += dropped["bytes"]
            te["retransmitted"] += e["retransmitted"]["bytes"]
            te["recovered"] += recovered["bytes"]
        by_link[link] = {
            "messages": agg["offered"]["messages"],
            "offered": agg["offered"]["bytes"],
            "dropped": agg["dropped"]["bytes"],
            "delivered": agg["delivered"]["bytes"],
            "retransmitted": agg["retransmitted"]["bytes"],
            "recovered": agg["recovered"]["bytes"],
            "in_flight": agg["offered"]["bytes"] - agg["delivered"]["bytes"] - agg["dropped"]["bytes"],
            "messages_delivered": agg["delivered"]["messages"],
            "messages_dropped": agg["dropped"]["messages"],
            "messages_retransmitted": agg["retransmitted"]["messages"],
            "messages_in_flight": agg["offered"]["messages"]
            - agg["delivered"]["messages"]
            - agg["dropped"]["messages"],
            "dropped_by_reason": {r: p["bytes"] for r, p in reasons.items()},
            "messages_dropped_by_reason": {r: p["messages"] for r, p in reasons.items()},
        }
        by_link_type[link] = dict(sorted(link_types.items()))
    for _link, types in total["recv"].items():
        for t, e in types.items():
            te = type_entry(t)
            te["received_messages"] += e["received"]["messages"]
            te["received_bytes"] += e["received"]["bytes"]
            te["malformed_messages"] += e["malformed"]["messages"]
            te["malformed_bytes"] += e["malformed"]["bytes"]
    return {
        "by_link": by_link,
        "by_type": dict(sorted(by_type.items())),
        "by_link_type": by_link_type,
        "snapshots": len(total["processes"]),
    }


def check_balance(merged: Mapping[str, Any]) -> list[str]:
    """The links of a `merge` result whose bytes do not add up (offered != delivered + dropped), as messages."""
    problems = []
    for link, c in merged.get("by_link", {}).items():
        if c["offered"] != c["delivered"] + c["dropped"]:
            problems.append(
                f"link {link!r}: offered {c['offered']} != delivered {c['delivered']} + dropped {c['dropped']}"
                f" ({c.get('in_flight', '?')} bytes still in flight: close every LinkEmulator before snapshot())"
            )
    return problems


def format_table(merged: Mapping[str, Any]) -> str:
    """A plain-text table of a `merge` result, for logs and `bjot report`."""
    lines = []
    head = f"{'link':<12}{'messages':>10}{'offered':>12}{'delivered':>12}{'dropped':>12}{'retransm.':>12}"
    lines.append(head)
    for link, c in merged.get("by_link", {}).items():
        lines.append(
            f"{link:<12}{c['messages']:>10}{c['offered']:>12}{c['delivered']:>12}{c['dropped']:>12}"
            f"{c['retransmitted']:>12}"
        )
    lines.append("")
    lines.append(f"{'type':<16}{'messages':>10}{'bytes':>12}{'delivered':>12}{'dropped':>12}{'received':>12}")
    for t, c in merged.get("by_type", {}).items():
        lines.append(
            f"{t:<16}{c['messages']:>10}{c['bytes']:>12}{c.get('delivered', 0):>12}{c.get('dropped', 0):>12}"
            f"{c.get('received_bytes', 0):>12}"
        )
    return "\n".join(lines)
