"""AP side of model transfer (docs/contract.md §5): reassemble robots' CCQ models, repair them, report how.

Chunks are filed as they arrive, on the transport's callback thread (from their bytes where they can be); a
`ModelReady` in the inbox wakes the role loop when a model is complete, and `poll(now, peers_of)` repairs and
finishes models. `ModelReceiver` files; its parts repair while a model is open (edge/model_repair.py) and finish
it (edge/model_assembly.py), over the books they share (edge/model_slots.py). How it files, repairs, recovers and
counts: docs/model-transfer.md.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from common import wire
from common.chunks import ModelAssembler
from common.config import ModelConfig
from common.signing import MissionSigning
from common.transport import Bus, Inbound
from edge.model_assembly import ModelFinisher
from edge.model_checks import check_model_message
from edge.model_repair import OpenRepairs
from edge.model_slots import (
    DEFAULT_SETTLE_S,
    HEAD_BYTES,
    REPAIR_FLOOR_S,
    ModelReady,
    PeersOf,
    ReceivedModel,
    ReceiverBooks,
    Slot,
    key_matches,
)

log = logging.getLogger("bjot.model_receiver")

__all__ = ["DEFAULT_SETTLE_S", "REPAIR_FLOOR_S", "ModelReady", "ModelReceiver", "PeersOf", "ReceivedModel"]

_MODEL_MESSAGES = (wire.ModelManifest, wire.ModelChunk, wire.ChunkCrcError)
_parse_fixed = wire.parse_fixed_data_chunk


class ModelReceiver:
    """Reassembles, repairs and reports the models robots upload to this AP."""

    def __init__(self, bus: Bus, cfg: ModelConfig, robots: Iterable[int] | None = None, *,
                 initial: Mapping[str, np.ndarray] | None = None, output_dir: str | Path | None = None,
                 settle_s: float | None = None, sender_role: str = "robot",
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.cfg = cfg
        self.keys = bus.keys
        self.robots: set[int] = set(range(bus.cfg.robots) if robots is None else robots)
        self.initial = dict(initial) if initial is not None else None
        self.output_dir = output_dir
        #: the cap of every derived wait (and the quiet time of a model without a manifest)
        self.settle_s = DEFAULT_SETTLE_S if settle_s is None else max(0.0, float(settle_s))
        self.clock = clock
        # What the parts share (edge/model_slots.py); the names below are the same objects, never rebound.
        self.books = ReceiverBooks(bus, cfg, self.settle_s, sender_role, clock)
        self.repairs = OpenRepairs(self.books)  # edge/model_repair.py: asks again while a model is open
        self.finisher = ModelFinisher(self.books, self.initial, output_dir)  # edge/model_assembly.py
        self.link, self.query_link = self.books.link, self.books.query_link
        self.counts = self.books.counts
        self.models = self.books.models
        self.failures = self.books.failures
        self._slots = self.books.slots
        self._newest = self.books.newest
        self._held = self.books.held
        # Guards robots, counts, _slots (and their assemblers while open) and _newest: Zenoh's callback thread
        # files chunks while the role thread polls. Never held while a model is finished.
        self._lock = self.books.lock
        self._subscribed = False
        # [messages, bytes] of the chunks _file_bytes files (counted under the lock; the meter sums it in)
        self._fast_received = bus.meter.received_counter(wire.ModelChunk.TYPE_NAME)

    # ----------------------------------------------------------------- configuration

    def require_signatures(self, signing: MissionSigning) -> None:
        """A secured mission: take a model for robot r only with a manifest robot r signed (common/signing.py),
        and keep it only if its blob matched the signed hash byte for byte. Routers forward, but an AP's or a
        router's credentials are not a robot's: what they publish on a robot's model keys is refused."""
        self.books.signing = signing

    def set_robots(self, robots: Iterable[int]) -> None:
        """The robots whose models this AP takes (its group); others count as unknown_robot."""
        with self._lock:
            self.robots = {int(r) for r in robots}

    def forget_versions(self, robot_id: int) -> None:
        """A robot restarted (its liveliness came back): its version numbers may start again, so the ones seen
        so far no longer make its new uploads stale. Its open models are dropped; the last one held stays the
        fallback."""
        with self._lock:
            self._newest.pop(int(robot_id), None)
            for key in [k for k in self._slots if k[0] == int(robot_id)]:
                self._slots.pop(key).assembler.release()
                self.counts["dropped_on_restart"] += 1

    def subscribe(self) -> None:
        """Subscribe the bus to every robot's model keys: manifests, chunks and damaged chunks (ChunkCrcError)
        are filed as they arrive, on Zenoh's callback thread; a `ModelReady` in the inbox tells of a complete
        model."""
        if not self._subscribed:
            self.bus.subscribe(self.keys.models(), handler=self._file, fast=self._file_bytes)
            self._subscribed = True

    # ----------------------------------------------------------------- inbound

    def handle(self, item: Any, now: float | None = None) -> bool:
        """Take a manifest, a chunk or a ChunkCrcError (an `Inbound` or the bare message), or a `ModelReady`
        (nothing to do: the caller polls); False for anything else."""
        if isinstance(item, ModelReady):
            return True
        key, msg = (item.key, item.message) if isinstance(item, Inbound) else (None, item)
        if not isinstance(msg, _MODEL_MESSAGES):
            return False
        with self._lock:
            self._take(key, msg, now)
        return True

    def _file_bytes(self, key: str, data: bytes) -> bool:
        """The subscription's fast path, on Zenoh's callback thread, before anything is decoded: a data chunk in
        wire's fixed layout (docs/wire.md §2.8), of a model open here with its manifest, on the key ours are spelt
        with, new, of its right length and whose CRC matches, is filed straight from its bytes
        (`ModelAssembler.file_fixed`: no message object, no copy of the payload) and counted as
        received; True then. Anything else, False, takes the general path: the transport decodes and counts it
        and hands it to `_file`, which says what is wrong with it. Per chunk this is what the AP does most: at
        1 KiB chunks, 4,000 times a 4 MB model."""
        head = _parse_fixed(data)
        if head is None:
            return False
        rid, ver, index, crc, n = head
        with self._lock:
            slot = self._slots.get((rid, ver))
            if slot is None or rid not in self.robots or key != f"{slot.key_prefix}{index}":
                return False
            filed = slot.assembler.file_fixed(index, crc, data, n)
            if not filed:
                return False
            slot.last_at = now = self.clock()
            if slot.first_at is None:
                slot.first_at = now
            if slot.planner is not None:
                slot.planner.arrived(index, n + HEAD_BYTES, now)
            counter = self._fast_received
            counter[0] += 1
            counter[1] += n + HEAD_BYTES
            if filed == 1 or slot.announced:
                return True
            slot.announced = True
        self.books.announce(rid, ver, now)
        return True

    def _file(self, key: str, msg: Any) -> None:
        """The subscription's handler, on Zenoh's callback thread: file the message; announce a complete model."""
        if type(msg) is not wire.ModelChunk and not isinstance(msg, _MODEL_MESSAGES):
            return
        with self._lock:
            slot = self._take(key, msg, None)
            ready = slot is not None and not slot.announced and slot.assembler.complete
            if ready:
                slot.announced = True
        if ready:
            self.books.announce(msg.robot_id, msg.model_version, self.clock())

    def _take(self, key: str | None, msg: wire.ModelManifest | wire.ModelChunk | wire.ChunkCrcError,
              now: float | None) -> Slot | None:
        # The lock is held. Returns the open model the message was filed in, if any. `key`: the key it came on
        # (None for a bare message, which has none to check).
        if type(msg) is wire.ChunkCrcError:
            self._on_crc(msg)
            return None
        now = self.clock() if now is None else now
        rid, ver = msg.robot_id, msg.model_version
        slot = self._slots.get((rid, ver))
        if slot is not None and type(msg) is wire.ModelChunk and key is not None:
            # Per chunk, the usual case: its model is open and its key is spelt as ours are; anything else takes
            # the general path below.
            if key == f"{slot.key_prefix}{msg.chunk_index}" and rid in self.robots:
                slot.assembler.add_chunk(msg)
                if slot.first_at is None:
                    slot.first_at = now
                slot.last_at = now
                if slot.planner is not None:
                    slot.planner.arrived(msg.chunk_index, HEAD_BYTES + len(msg.payload), now)
                return slot
        if key is not None and not key_matches(key, msg):
            self.counts["key_mismatch"] += 1  # fields and key disagree: trust neither
            return None
        refused = check_model_message(msg, self.initial)  # edge/model_checks.py: before anything is allocated
        if refused is None and type(msg) is wire.ModelManifest:
            refused = self.books.manifest_refusal(msg)
        if refused is not None:
            self.counts[refused] += 1
            return None
        if slot is None or rid not in self.robots:
            slot = self._slot_for(rid, ver, now, vouched=self.books.signing is None or type(msg) is wire.ModelManifest)
            if slot is None:
                return None
        elif type(msg) is wire.ModelManifest and self.books.signing is not None:
            self.books.vouch(rid, ver)
        if type(msg) is wire.ModelChunk:
            slot.assembler.add_chunk(msg)
            if slot.first_at is None:
                slot.first_at = now
            if slot.planner is not None:
                slot.planner.arrived(msg.chunk_index, HEAD_BYTES + len(msg.payload), now)
        else:
            slot.assembler.add_manifest(msg)
            if slot.planner is None and slot.assembler.manifest is not None:
                slot.planner = self.repairs.planner(slot, now)
        slot.last_at = now
        return slot

    def expect(self, robot_id: int, version: int, now: float | None = None) -> bool:
        """Open a model the robot says it sent (e.g. on its model_sent event), so that even a model whose
        every message was lost is fetched by query when it settles. False if it is not one to wait for."""
        with self._lock:
            return self._slot_for(int(robot_id), int(version), self.clock() if now is None else now,
                                  quiet=True, vouched=self.books.signing is None) is not None

    def _slot_for(self, rid: int, ver: int, now: float, quiet: bool = False, vouched: bool = True) -> Slot | None:
        # The lock is held. `vouched`: what opens it is the robot's own word (a plain mission, or a signed manifest
        # in a secured one); chunks or a model_sent event alone in a secured mission open a model but do not make
        # the robot's other models superseded or stale: anyone's credentials on the mesh can send those.
        if rid not in self.robots:
            if not quiet:
                self.counts["unknown_robot"] += 1
            return None
        slot = self._slots.get((rid, ver))
        if slot is not None:
            return slot
        newest = self._newest.get(rid, -1)
        if ver < newest:
            if not quiet:
                self.counts["stale"] += 1
            return None
        if ver == newest:  # seen before and no longer open: it was finished
            if not quiet:
                self.counts["late"] += 1
            return None
        if vouched:
            for (r, _), other in self._slots.items():
                if r == rid:
                    other.superseded = True  # finish it at the next poll: the robot moved on
            self._newest[rid] = ver
        # a secured mission's manifest lists its chunks' digests: until it comes, every distinct copy is kept
        slot = Slot(ModelAssembler(rid, ver, keep_candidates=self.books.signing is not None), opened_at=now,
                    last_at=now, key_prefix=self.keys.model_chunk(rid, ver, ""))
        self._slots[(rid, ver)] = slot
        return slot

    def _on_crc(self, err: wire.ChunkCrcError) -> None:
        # The lock is held.
        self.counts["crc_failure"] += 1
        slot = self._slots.get((err.robot_id, err.model_version))
        if slot is not None:  # the ids are untrusted: count it on the model, never open one for it
            slot.assembler.count_crc_failure(err)

    # ----------------------------------------------------------------- finishing

    def is_complete(self, robot_id: int, version: int) -> bool:
        """Whether every data chunk of an open model has arrived (it finishes at the next poll)."""
        with self._lock:
            slot = self._slots.get((robot_id, version))
            return slot is not None and slot.assembler.complete

    @property
    def open_models(self) -> list[tuple[int, int]]:
        """(robot, version) of the models still being received."""
        with self._lock:
            return sorted(self._slots)

    def poll(self, now: float | None = None, peers_of: PeersOf | None = None) -> list[ReceivedModel]:
        """Finish every model that is complete, quiet for settle_s, or superseded (an incomplete superseded one is
        dropped: the newer version counts); returns those rebuilt.

        `peers_of(robot)` gives the flattened weights of the same group's other robots' received models
        (default: the last model held of every other robot this receiver takes). Failures go to
        `self.failures`."""
        now = self.clock() if now is None else now
        asks: list[tuple[Slot, list[int]]] = []
        with self._lock:  # taken out of _slots: from here on no filing touches them (a later chunk is "late")
            ready = [self._slots.pop(key) for key, s in sorted(self._slots.items()) if self._ready(s, now)]
            fetch = []
            for s in self._slots.values():
                if s.planner is not None and not s.asking:
                    due = s.planner.due(now)
                    if due:
                        asks.append((s, due))
                elif self.repairs.manifest_due(s, now):
                    fetch.append(s)
        for slot, due in asks:
            self.repairs.ask(slot, due, now)
        for slot in fetch:
            self.repairs.fetch_manifest(slot, now)
        out = []
        for slot in ready:
            if slot.superseded and not slot.assembler.complete:
                # The robot moved on to a newer version and stopped sending (and repairing) this one: rebuilt, it
                # would be mostly filled without the robot's bytes, and taken for its model. The newer one counts.
                asm = slot.assembler
                self.counts["superseded"] += 1
                log.info("model of robot %d v%d superseded by a newer version before it was complete: dropped",
                         asm.robot_id, asm.model_version)
                asm.release()
                continue
            try:
                model = self.finisher.finish(slot, peers_of or self.peers)
            finally:
                slot.assembler.release()  # the chunks it held: let go now, not when the slot is
            if model is not None:
                out.append(model)
        return out

    def _ready(self, s: Slot, now: float) -> bool:
        """Whether an open model is to be finished now (the lock is held): complete, superseded, settled by its
        planner (every missing chunk given up), or, without a manifest, quiet for settle_s."""
        if s.superseded or s.assembler.complete:
            return True
        if s.planner is not None:
            return not s.asking and s.planner.settled(now)
        if s.asking:
            return False
        if s.manifest_asks >= max(1, self.cfg.retransmit_attempts) and now >= s.manifest_next:
            return True  # its manifest was asked for in vain: finish it (it fails, unless a last fetch brings it)
        return now - (s.last_at or s.opened_at) >= self.settle_s

    def peers(self, robot_id: int, group: Iterable[int] | None = None) -> list[np.ndarray]:
        """Flattened weights of the last model held of each robot in `group` (default: all taken) but `robot_id`."""
        with self._lock:
            members = set(self.robots) if group is None else set(group)
            return [h.flat for r, h in sorted(self._held.items()) if r != robot_id and r in members]

    def held(self, robot_id: int) -> ReceivedModel | None:
        """The last finished model of a robot."""
        for m in reversed(self.models):
            if m.robot_id == robot_id:
                return m
        return None

    # ----------------------------------------------------------------- report

    def report_entries(self) -> list[dict[str, Any]]:
        """The report.json `models` list (models rebuilt; failures are in `self.failures`)."""
        return [m.report for m in self.models]

    def counters(self) -> dict[str, Any]:
        """Receiver counts plus every finished model's assembler counts, for the AP's counters()."""
        chunks: Counter[str] = Counter()
        for m in self.models:
            chunks.update(m.report.get("counts", {}))
        for f in self.failures:
            chunks.update(f.get("counts", {}))
        with self._lock:
            receiver, n_open = dict(self.counts), len(self._slots)
        return {"receiver": receiver, "chunks": dict(chunks), "open": n_open, "failures": self.failures}
