"""AP side of model transfer (docs/contract.md §5): reassemble robots' CCQ models, repair them, report how.

Chunks are filed as they arrive, on the transport's callback thread (from their bytes where they can be); a
`ModelReady` in the inbox wakes the role loop when a model is complete, and `poll(now, peers_of)` repairs and
finishes models. How it files, repairs, recovers and counts: docs/model-transfer.md.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from common import wire
from common.chunks import (
    ChunkOutcome,
    ModelAssembler,
    ModelRecoveryError,
    RecoveryReport,
    chunk_byte_length,
    flatten_tensors,
    recover,
    weight_rmse,
)
from common.config import ModelConfig
from common.netem import link_rate_kbps
from common.repair import RepairPlanner
from common.run_folder import load_original
from common.signing import MissionSigning
from common.transport import MODEL_PRIORITY, Bus, Congestion, Inbound
from edge.model_checks import check_model_message, check_weights

log = logging.getLogger("bjot.model_receiver")

#: Without a manifest (nothing to expect chunks by), how long a model's chunks may stay quiet before the AP
#: fetches the manifest and finishes it; with one, the cap of every wait the repair planner derives.
DEFAULT_SETTLE_S = 30.0
#: The floor of the waits the repair planner derives (s): below a loaded machine's scheduling noise.
REPAIR_FLOOR_S = 0.25

PeersOf = Callable[[int], Sequence[np.ndarray]]
_MODEL_MESSAGES = (wire.ModelManifest, wire.ModelChunk, wire.ChunkCrcError)
_parse_fixed, _HEAD_BYTES = wire.parse_fixed_data_chunk, wire.CHUNK_HEAD_BYTES


@dataclass
class ReceivedModel:
    """One finished model: its tensors, the report.json `models` entry, and timings (seconds)."""

    robot_id: int
    version: int
    tensors: dict[str, np.ndarray]
    report: dict[str, Any]
    timings: dict[str, float]
    flat: np.ndarray  # float64, manifest order: what peer_mean and fallback use for later models

    @property
    def exact(self) -> bool:
        """Byte-identical to what the robot sent (hash verified)."""
        return bool(self.report.get("hash_verified"))


@dataclass(frozen=True)
class ModelReady:
    """Put into the role's inbox when the last data chunk of a model was filed on Zenoh's callback thread, so
    the role loop wakes and finishes it (`poll`) at once; `at` is when (time.monotonic)."""

    robot_id: int
    version: int
    at: float


@dataclass
class _Slot:
    assembler: ModelAssembler
    opened_at: float
    first_at: float | None = None
    last_at: float | None = None
    superseded: bool = False
    announced: bool = False  # ModelReady was sent
    key_prefix: str = ""  # "<root>/robot/<rid>/model/<ver>/": a chunk's key as ours are spelt, but its index
    planner: RepairPlanner | None = None  # from the manifest on: when to ask again for which chunk
    asking: bool = False  # a repair (or manifest) query of this model is on the way (one at a time)
    manifest_asks: int = 0  # manifest queries sent while it was open (its chunks came, their manifest did not)
    manifest_next: float = 0.0  # not asked again before then


@dataclass
class _Held:
    version: int
    flat: np.ndarray
    names: tuple[str, ...] = field(default_factory=tuple)


def _key_identity(key: str) -> tuple[int, int, str] | None:
    """(robot, version, leaf) from ``.../robot/<rid>/model/<ver>/<leaf>``, or None for another shape."""
    parts = key.split("/")
    if len(parts) < 5 or parts[-5] != "robot" or parts[-3] != "model":
        return None
    try:
        return int(parts[-4]), int(parts[-2]), parts[-1]
    except ValueError:
        return None


def _key_matches(key: str, msg: wire.ModelManifest | wire.ModelChunk) -> bool:
    """Whether a message's key names what its fields say: robot, version, and the leaf (``manifest``, or the
    chunk's own ``chunk_index``), so that a chunk cannot be filed under an index its key does not carry."""
    leaf = "manifest" if isinstance(msg, wire.ModelManifest) else msg.chunk_index
    if key.endswith(f"/robot/{msg.robot_id}/model/{msg.model_version}/{leaf}"):  # the usual spelling, per chunk
        return True
    ident = _key_identity(key)
    if ident is None or ident[:2] != (msg.robot_id, msg.model_version):
        return False
    return ident[2] == ("manifest" if isinstance(msg, wire.ModelManifest) else str(msg.chunk_index))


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
        #: the link the chunks come over (recovered bytes are counted on it) and the one queries go over
        self.link = bus.cfg.link_for(sender_role, bus.role)
        self.query_link = bus.cfg.link_for(bus.role, sender_role)
        self.counts: Counter[str] = Counter()
        self.models: list[ReceivedModel] = []
        self.failures: list[dict[str, Any]] = []
        self._slots: dict[tuple[int, int], _Slot] = {}
        self._newest: dict[int, int] = {}  # robot -> newest version seen (open or finished)
        self._held: dict[int, _Held] = {}  # robot -> last finished model
        self._subscribed = False
        # [messages, bytes] of the chunks _file_bytes files (counted under the lock; the meter sums it in)
        self._fast_received = bus.meter.received_counter(wire.ModelChunk.TYPE_NAME)
        # Guards robots, counts, _slots (and their assemblers while open) and _newest: Zenoh's callback thread
        # files chunks while the role thread polls. Never held while a model is finished.
        self._lock = threading.Lock()
        #: a secured mission's keys: a manifest counts only with its robot's signature (require_signatures)
        self._signing: MissionSigning | None = None

    # ----------------------------------------------------------------- configuration

    def require_signatures(self, signing: MissionSigning) -> None:
        """A secured mission: take a model for robot r only with a manifest robot r signed (common/signing.py),
        and keep it only if its blob matched the signed hash byte for byte. Routers forward, but an AP's or a
        router's credentials are not a robot's: what they publish on a robot's model keys is refused."""
        self._signing = signing

    def _manifest_refusal(self, msg: wire.ModelManifest) -> str | None:
        """Why a manifest is refused in a secured mission (a counter name: `unsigned`, `bad_signature`,
        `no_robot_key`), or None (a plain mission: nothing to check)."""
        return None if self._signing is None else self._signing.manifest_refusal(msg)

    def _unvouched(self, report: RecoveryReport) -> str | None:
        """Why a secured mission's rebuilt model is quarantined although its manifest was signed: parts of it were
        filled by peer mean or fallback, so its hash, the one thing the signature vouches for, was not checked."""
        if self._signing is None or report.hash_verified:
            return None
        return "quarantined: blob hash not checked (chunks filled by approximation), so the robot's signature " \
               "does not vouch for it"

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
                slot.planner.arrived(index, n + _HEAD_BYTES, now)
            counter = self._fast_received
            counter[0] += 1
            counter[1] += n + _HEAD_BYTES
            if filed == 1 or slot.announced:
                return True
            slot.announced = True
        self._announce(rid, ver, now)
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
            self._announce(msg.robot_id, msg.model_version, self.clock())

    def _announce(self, robot_id: int, model_version: int, now: float) -> None:
        """Wake the role loop: a model is complete (outside the lock)."""
        try:
            self.bus.inbox.put_nowait(ModelReady(robot_id, model_version, now))
        except queue.Full:  # the role loop is behind anyway: its next poll finds the model complete
            pass

    def _take(self, key: str | None, msg: wire.ModelManifest | wire.ModelChunk | wire.ChunkCrcError,
              now: float | None) -> _Slot | None:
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
                    slot.planner.arrived(msg.chunk_index, _HEAD_BYTES + len(msg.payload), now)
                return slot
        if key is not None and not _key_matches(key, msg):
            self.counts["key_mismatch"] += 1  # fields and key disagree: trust neither
            return None
        refused = check_model_message(msg, self.initial)  # edge/model_checks.py: before anything is allocated
        if refused is None and type(msg) is wire.ModelManifest:
            refused = self._manifest_refusal(msg)
        if refused is not None:
            self.counts[refused] += 1
            return None
        if slot is None or rid not in self.robots:
            slot = self._slot_for(rid, ver, now, vouched=self._signing is None or type(msg) is wire.ModelManifest)
            if slot is None:
                return None
        elif type(msg) is wire.ModelManifest and self._signing is not None:
            self._vouch(rid, ver)
        if type(msg) is wire.ModelChunk:
            slot.assembler.add_chunk(msg)
            if slot.first_at is None:
                slot.first_at = now
            if slot.planner is not None:
                slot.planner.arrived(msg.chunk_index, _HEAD_BYTES + len(msg.payload), now)
        else:
            slot.assembler.add_manifest(msg)
            if slot.planner is None and slot.assembler.manifest is not None:
                slot.planner = self._planner(slot, now)
        slot.last_at = now
        return slot

    def _planner(self, slot: _Slot, now: float) -> RepairPlanner:
        """The repair planner of a model whose manifest just came (the lock is held). The chunks that came before
        it count as stream arrivals at `now`."""
        asm = slot.assembler
        m = asm.manifest
        assert m is not None
        sizes = [_HEAD_BYTES + chunk_byte_length(m, i) for i in range(m.chunk_count)]
        sizes += [_HEAD_BYTES + m.chunk_size] * m.parity_count
        kbps = link_rate_kbps(self.bus.cfg.links[self.link]) if self.link in self.bus.cfg.links else 0.0
        attempts = max(0, self.cfg.retransmit_attempts) if "retransmit" in self.cfg.recovery else 0
        # Only the robot's home AP asks at once (and forwards what it repairs to the other APs, over the cable): a
        # lost chunk is lost for every AP, and one re-send on the radio serves them all. The others ask only what
        # is still missing well after (their home AP may be gone).
        defer = 0.0 if self._is_home(asm.robot_id) else 2.0 * self.cfg.retransmit_timeout_s
        planner = RepairPlanner(sizes, m.chunk_count, opened_at=now, prior_rate=kbps * 125.0 if kbps > 0 else None,
                                attempts=attempts, floor_s=min(REPAIR_FLOOR_S, self.settle_s), cap_s=self.settle_s,
                                reply_cap_s=self.cfg.retransmit_timeout_s, defer_s=min(defer, self.settle_s))
        for i in sorted(asm.data.keys()):
            planner.arrived(i, sizes[i], now)
        for i in sorted(asm.parity):
            planner.arrived(i, sizes[i], now)
        return planner

    def expect(self, robot_id: int, version: int, now: float | None = None) -> bool:
        """Open a model the robot says it sent (e.g. on its model_sent event), so that even a model whose
        every message was lost is fetched by query when it settles. False if it is not one to wait for."""
        with self._lock:
            return self._slot_for(int(robot_id), int(version), self.clock() if now is None else now,
                                  quiet=True, vouched=self._signing is None) is not None

    def _vouch(self, rid: int, ver: int) -> None:
        """A signed manifest of (rid, ver) came (the lock is held): that version is the robot's own, so it now
        supersedes the robot's older open models and makes older ones stale, as any model does in a plain
        mission."""
        if ver <= self._newest.get(rid, -1):
            return
        for (r, v), other in self._slots.items():
            if r == rid and v != ver:
                other.superseded = True
        self._newest[rid] = ver

    def _slot_for(self, rid: int, ver: int, now: float, quiet: bool = False, vouched: bool = True) -> _Slot | None:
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
        slot = _Slot(ModelAssembler(rid, ver), opened_at=now, last_at=now,
                     key_prefix=self.keys.model_chunk(rid, ver, ""))
        self._slots[(rid, ver)] = slot
        return slot

    def _bump(self, name: str, n: int = 1) -> None:
        """Count outside the lock's sections (the finishing path)."""
        with self._lock:
            self.counts[name] += n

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
        """Finish every model that is complete, quiet for settle_s, or superseded; returns those rebuilt.

        `peers_of(robot)` gives the flattened weights of the same group's other robots' received models
        (default: the last model held of every other robot this receiver takes). Failures go to
        `self.failures`."""
        now = self.clock() if now is None else now
        asks: list[tuple[_Slot, list[int]]] = []
        with self._lock:  # taken out of _slots: from here on no filing touches them (a later chunk is "late")
            ready = [self._slots.pop(key) for key, s in sorted(self._slots.items()) if self._ready(s, now)]
            fetch = []
            for s in self._slots.values():
                if s.planner is not None and not s.asking:
                    due = s.planner.due(now)
                    if due:
                        asks.append((s, due))
                elif self._manifest_due(s, now):
                    fetch.append(s)
        for slot, due in asks:
            self._ask(slot, due, now)
        for slot in fetch:
            self._fetch_manifest_early(slot, now)
        out = []
        for slot in ready:
            try:
                model = self._finish(slot, peers_of)
            finally:
                slot.assembler.release()  # the chunks it held: let go now, not when the slot is
            if model is not None:
                out.append(model)
        return out

    def _ready(self, s: _Slot, now: float) -> bool:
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

    def _is_home(self, robot_id: int) -> bool:
        """Whether this AP is the robot's home AP (robot mod aps, app.topology.home_ap), which repairs its models
        first; True for a receiver that is no AP (a test, a benchmark)."""
        aps = max(1, int(self.bus.cfg.aps))
        return self.bus.role != "ap" or aps == 1 or int(robot_id) % aps == int(self.bus.pid) % aps

    def _forward(self, chunks: list[wire.ModelChunk]) -> None:
        """The home AP's repaired chunks, published to the other APs on their keys, over the cable (never to this
        session's own subscription): they lost them too, and need not ask the robot's radio again."""
        aps = int(self.bus.cfg.aps)
        if aps <= 1 or not chunks:
            return
        link = self.bus.cfg.link_for("ap", "ap")
        emu = self.bus.emulator(link)
        for c in chunks:
            key = self.keys.model_chunk(c.robot_id, c.model_version, c.chunk_index)
            put = partial(self.bus.put, key, congestion=Congestion.BLOCK, priority=MODEL_PRIORITY, remote_only=True)
            try:
                emu.submit(wire.encode(c), put, "model_chunk", retransmit=True)
            except Exception:  # the session closed under us (shutdown)
                log.debug("forwarding chunk %s failed", key, exc_info=True)
                return
        self._bump("repairs_forwarded", len(chunks))

    def _manifest_due(self, s: _Slot, now: float) -> bool:
        """Whether to ask for an open model's manifest now (the lock is held): its chunks came and it did not. The
        manifest goes first on the FIFO stream, so it was lost: asked for once `REPAIR_FLOOR_S` passed, again
        after the reply timeout, up to retransmit_attempts times."""
        if s.planner is not None or s.asking or s.first_at is None or s.assembler.manifest is not None:
            return False
        attempts = max(1, self.cfg.retransmit_attempts)
        return s.manifest_asks < attempts and now >= max(s.manifest_next, s.first_at + min(REPAIR_FLOOR_S,
                                                                                           self.settle_s))

    def _fetch_manifest_early(self, slot: _Slot, now: float) -> None:
        """Ask for a lost manifest on a thread of its own; once it is in, the model has a planner like any other."""
        if not self.bus.emulator(self.query_link).is_up():
            return
        with self._lock:
            if slot.asking:
                return
            slot.asking = True
            slot.manifest_asks += 1
            slot.manifest_next = now + self.cfg.retransmit_timeout_s
            self.counts["manifest_queries"] += 1
        asm = slot.assembler
        key = self.keys.model_manifest(asm.robot_id, asm.model_version)

        def fetch() -> None:
            try:
                replies = self.bus.query(key, None, timeout=self.cfg.retransmit_timeout_s)
            except Exception:  # the session closed under us (shutdown)
                log.debug("manifest query on %s failed", key, exc_info=True)
                replies = []
            with self._lock:
                for reply in replies:
                    if isinstance(reply.message, wire.ModelManifest):
                        if not _key_matches(reply.key, reply.message):
                            self.counts["key_mismatch"] += 1
                            continue
                        refused = self._manifest_refusal(reply.message)  # a queryable on robot keys: anyone's
                        if refused is not None:
                            self.counts[refused] += 1
                            continue
                        asm.add_manifest(reply.message)
                        if self._signing is not None:
                            self._vouch(asm.robot_id, asm.model_version)
                if slot.planner is None and asm.manifest is not None:
                    slot.planner = self._planner(slot, self.clock())
                slot.asking = False

        threading.Thread(target=fetch, name=f"manifest-{asm.robot_id}", daemon=True).start()

    def _ask(self, slot: _Slot, due: list[int], now: float) -> None:
        """Ask the robot again for `due` chunks of an open model, on a thread of its own: the role loop goes on,
        and the replies are filed as they come back (the planner learns the round trip from them)."""
        emu = self.bus.emulator(self.query_link)
        if not emu.is_up():
            return  # the link is down: nothing asked, no attempt spent
        asm = slot.assembler
        with self._lock:
            planner = slot.planner
            if planner is None or slot.asking:
                return
            planner.asked(due, now)
            slot.asking = True
            wait = max(planner.asks[i].deadline for i in due) - now
            self.counts["repair_queries"] += 1
        req = wire.RepairRequest(robot_id=asm.robot_id, model_version=asm.model_version,
                                 missing=np.array(sorted(due), dtype=np.uint16))
        key = self.keys.model_chunk(asm.robot_id, asm.model_version, "*")
        threading.Thread(target=self._repair_query, args=(slot, key, req, max(wait, REPAIR_FLOOR_S)),
                         name=f"repair-{asm.robot_id}", daemon=True).start()

    def _repair_query(self, slot: _Slot, key: str, req: wire.RepairRequest, timeout: float) -> None:
        try:
            replies = self.bus.query(key, req, timeout=timeout)
        except Exception:  # the session closed under us (shutdown): the planner will give the chunks up
            log.debug("repair query on %s failed", key, exc_info=True)
            replies = []
        now = self.clock()
        forward = []
        with self._lock:
            items = []
            for reply in replies:
                if not isinstance(reply.message, wire.ModelChunk):
                    continue
                self.counts["repair_replies"] += 1
                if not _key_matches(reply.key, reply.message):  # the reply's key, as for published chunks
                    self.counts["key_mismatch"] += 1
                    continue
                c = reply.message
                before = c.chunk_index in slot.assembler.data
                if slot.assembler.add_chunk(c) is ChunkOutcome.accepted and not before:
                    items.append((c.chunk_index, _HEAD_BYTES + len(c.payload)))
                    forward.append(c)
            if slot.planner is not None:
                slot.planner.replied(items, now)
            slot.asking = False
            complete = slot.assembler.complete and not slot.announced
            if complete:
                slot.announced = True
        if self._is_home(slot.assembler.robot_id):
            self._forward(forward)
        if complete:
            self._announce(slot.assembler.robot_id, slot.assembler.model_version, now)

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

    def _finish(self, slot: _Slot, peers_of: PeersOf | None) -> ReceivedModel | None:
        asm = slot.assembler
        rid, ver = asm.robot_id, asm.model_version
        t0 = self.clock()
        if asm.manifest is None:
            self._fetch_manifest(asm)
        m = asm.manifest
        if m is None:
            return self._fail(asm, "the manifest never arrived and could not be fetched")
        peers = list(peers_of(rid)) if peers_of is not None else self.peers(rid)
        fallback = self._fallback(rid, m)
        # With a planner the repairs were asked while the model came in (and given up by it): none again here.
        planner = slot.planner
        repair = self._repairer(asm) if "retransmit" in self.cfg.recovery and planner is None else None
        try:
            tensors, report = recover(asm, self.cfg.recovery, peers=peers, fallback=fallback, repair=repair)
        except ModelRecoveryError as e:
            if planner is not None:
                self._count_early_repairs(e.report, planner)
            return self._fail(asm, str(e), e.report)
        if planner is not None:
            self._count_early_repairs(report, planner)
        quarantined = check_weights(tensors, self.initial)  # edge/model_checks.py: never held nor trained with
        quarantined = quarantined or self._unvouched(report)
        if quarantined is not None:
            with self._lock:  # nor does its version make the robot's next genuine upload stale
                if self._newest.get(rid) == ver:
                    self._newest[rid] = self._held[rid].version if rid in self._held else -1
            return self._fail(asm, quarantined, report)
        t1 = self.clock()
        original = load_original(self.output_dir, rid, ver)
        if original is not None:
            try:
                report.weight_rmse = weight_rmse(tensors, original)
            except (KeyError, ValueError) as e:
                log.warning("robot %d v%d: original weights do not match the model: %s", rid, ver, e)
        self._count_recovered(report, m)
        flat = flatten_tensors(tensors, m)
        with self._lock:
            self._held[rid] = _Held(ver, flat, tuple(t.name for t in m.tensors))
        timings = {
            "transfer_s": (slot.last_at or t0) - (slot.first_at or slot.opened_at),
            "wait_s": t0 - (slot.last_at or slot.opened_at),
            "recovery_s": t1 - t0,
            "age_s": max(0.0, time.time() - m.source_time),
        }
        entry = report.to_dict()
        if planner is not None:
            with self._lock:
                entry["repair"] = planner.summary()
        model = ReceivedModel(rid, ver, tensors, entry, {k: round(v, 6) for k, v in timings.items()}, flat)
        self.models.append(model)
        self._bump("models")
        self._bump("models_exact", int(report.hash_verified))
        log.info("AP: model of robot %d v%d: %d/%d chunks lost, filled %s, rmse %s", rid, ver, report.lost,
                 report.chunks, {k: v for k, v in report.filled.items() if v}, report.weight_rmse)
        return model

    @staticmethod
    def _count_early_repairs(report: RecoveryReport | None, planner: RepairPlanner) -> None:
        """Chunks repaired while the model came in were lost on the link, filled by retransmission: count them so
        (recover() saw them held already)."""
        if report is None:
            return
        early = [i for i in sorted(planner.repaired) if i not in report.filled_by]
        report.lost += len(early)
        report.filled["retransmit"] = report.filled.get("retransmit", 0) + len(early)
        for i in early:
            report.filled_by[i] = "retransmit"

    def _fail(self, asm: ModelAssembler, reason: str, report: RecoveryReport | None = None) -> None:
        self._bump("models_failed")
        entry: dict[str, Any] = {"robot": asm.robot_id, "version": asm.model_version, "error": reason,
                                 "counts": dict(asm.counts)}
        if report is not None:
            entry["report"] = report.to_dict()
        self.failures.append(entry)
        log.warning("AP: model of robot %d v%d not rebuilt: %s", asm.robot_id, asm.model_version, reason)

    def _fallback(self, rid: int, m: wire.ModelManifest) -> np.ndarray | None:
        names = tuple(t.name for t in m.tensors)
        held = self._held.get(rid)
        if held is not None and held.names == names and held.flat.size == m.n_elements:
            return held.flat
        if self.initial is not None:
            try:
                flat = flatten_tensors(self.initial, m)
            except KeyError:
                return None
            return flat if flat.size == m.n_elements else None
        return None

    def _count_recovered(self, report: RecoveryReport, m: wire.ModelManifest) -> None:
        # One recovered message per filled chunk, with the payload bytes it stands for.
        for index, method in sorted(report.filled_by.items()):
            self.bus.meter.count_recovered(self.link, "model_chunk", chunk_byte_length(m, index), method)

    # ----------------------------------------------------------------- queries

    def _budget(self) -> tuple[int, float]:
        attempts = max(0, self.cfg.retransmit_attempts)
        return attempts, attempts * self.cfg.retransmit_timeout_s

    def _link_up(self, deadline: float) -> bool:
        """Whether the link is up now, waiting for it until `deadline` at most."""
        emu = self.bus.emulator(self.query_link)
        if emu.is_up():
            return True
        return emu.wait_until_up(max(0.0, deadline - self.clock()))

    def _fetch_manifest(self, asm: ModelAssembler) -> None:
        attempts, budget = self._budget()
        deadline = self.clock() + max(budget, self.cfg.retransmit_timeout_s)
        key = self.keys.model_manifest(asm.robot_id, asm.model_version)
        for _ in range(max(1, attempts)):
            left = deadline - self.clock()
            if left <= 0 or not self._link_up(deadline):
                return
            self._bump("manifest_queries")
            for reply in self.bus.query(key, None, timeout=min(self.cfg.retransmit_timeout_s, left)):
                if isinstance(reply.message, wire.ModelManifest):
                    if not _key_matches(reply.key, reply.message):
                        self._bump("key_mismatch")
                        continue
                    refused = self._manifest_refusal(reply.message)  # a queryable on robot keys: anyone's
                    if refused is not None:
                        self._bump(refused)
                        continue
                    asm.add_manifest(reply.message)
                    if self._signing is not None:
                        with self._lock:  # robot r's own version now: older ones stale, this one late
                            self._vouch(asm.robot_id, asm.model_version)
            if asm.manifest is not None:
                return

    def _repairer(self, asm: ModelAssembler) -> Callable[[list[int]], list[wire.ModelChunk]]:
        def repair(missing: list[int]) -> list[wire.ModelChunk]:
            attempts, budget = self._budget()
            deadline = self.clock() + budget
            key = self.keys.model_chunk(asm.robot_id, asm.model_version, "*")
            want = set(missing)
            for _ in range(attempts):
                want -= asm.data.keys()
                left = deadline - self.clock()
                if not want or left <= 0 or not self._link_up(deadline):
                    break
                req = wire.RepairRequest(robot_id=asm.robot_id, model_version=asm.model_version,
                                         missing=np.array(sorted(want), dtype=np.uint16))
                self._bump("repair_queries")
                replies = self.bus.query(key, req, timeout=min(self.cfg.retransmit_timeout_s, left))
                for reply in replies:
                    if isinstance(reply.message, wire.ModelChunk):
                        self._bump("repair_replies")
                        if not _key_matches(reply.key, reply.message):  # the reply's key, as for published chunks
                            self._bump("key_mismatch")
                            continue
                        asm.add_chunk(reply.message)  # the assembler checks identity, range, length
            return []  # added to the assembler already; recover() sees them there

        return repair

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
