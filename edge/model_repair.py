"""Repair while a model comes in (edge/model_receiver.py's part): the repair planner of each open model, the
repair and manifest queries it asks for on threads of their own, and the home AP's forwarding of what it repaired
to the other APs. docs/model-transfer.md says when and why."""

from __future__ import annotations

import logging
import threading
from functools import partial

import numpy as np

from common import wire
from common.chunks import ChunkOutcome, chunk_byte_length
from common.netem import link_rate_kbps
from common.repair import RepairPlanner
from common.transport import MODEL_PRIORITY, Congestion
from edge.model_slots import HEAD_BYTES, REPAIR_FLOOR_S, ReceiverBooks, Slot, key_matches

log = logging.getLogger("bjot.model_receiver")


class OpenRepairs:
    """Asks again, while a model is still open, for the chunks (or the manifest) its planner says are lost."""

    def __init__(self, books: ReceiverBooks) -> None:
        self.books = books

    def planner(self, slot: Slot, now: float) -> RepairPlanner:
        """The repair planner of a model whose manifest just came (the lock is held). The chunks that came before
        it count as stream arrivals at `now`."""
        b = self.books
        asm = slot.assembler
        m = asm.manifest
        assert m is not None
        sizes = [HEAD_BYTES + chunk_byte_length(m, i) for i in range(m.chunk_count)]
        sizes += [HEAD_BYTES + m.chunk_size] * m.parity_count
        kbps = link_rate_kbps(b.bus.cfg.links[b.link]) if b.link in b.bus.cfg.links else 0.0
        attempts = max(0, b.cfg.retransmit_attempts) if "retransmit" in b.cfg.recovery else 0
        # Only the robot's home AP asks at once (and forwards what it repairs to the other APs, over the cable): a
        # lost chunk is lost for every AP, and one re-send on the radio serves them all. The others ask only what
        # is still missing well after (their home AP may be gone).
        defer = 0.0 if b.is_home(asm.robot_id) else 2.0 * b.cfg.retransmit_timeout_s
        planner = RepairPlanner(sizes, m.chunk_count, opened_at=now, prior_rate=kbps * 125.0 if kbps > 0 else None,
                                attempts=attempts, floor_s=min(REPAIR_FLOOR_S, b.settle_s), cap_s=b.settle_s,
                                reply_cap_s=b.cfg.retransmit_timeout_s, defer_s=min(defer, b.settle_s))
        for i in sorted(asm.data.keys()):
            planner.arrived(i, sizes[i], now)
        for i in sorted(asm.parity):
            planner.arrived(i, sizes[i], now)
        return planner

    def manifest_due(self, s: Slot, now: float) -> bool:
        """Whether to ask for an open model's manifest now (the lock is held): its chunks came and it did not. The
        manifest goes first on the FIFO stream, so it was lost: asked for once `REPAIR_FLOOR_S` passed, again
        after the reply timeout, up to retransmit_attempts times."""
        if s.planner is not None or s.asking or s.first_at is None or s.assembler.manifest is not None:
            return False
        b = self.books
        attempts = max(1, b.cfg.retransmit_attempts)
        return s.manifest_asks < attempts and now >= max(s.manifest_next, s.first_at + min(REPAIR_FLOOR_S, b.settle_s)
                                                         + self.manifest_defer(s.assembler.robot_id))

    def manifest_defer(self, robot_id: int) -> float:
        """How much later than the robot's home AP another AP asks for a lost manifest: the home AP forwards the one
        it fetched over the cable (`fetch_manifest`), so one re-send on the radio serves every AP, as for chunks.
        Half the quiet time at most: a model whose chunks stopped is finished after settle_s without a manifest."""
        b = self.books
        return 0.0 if b.is_home(robot_id) else min(2.0 * b.cfg.retransmit_timeout_s, 0.5 * b.settle_s)

    def fetch_manifest(self, slot: Slot, now: float) -> None:
        """Ask for a lost manifest on a thread of its own; once it is in, the model has a planner like any other."""
        b = self.books
        if not b.bus.emulator(b.query_link).is_up():
            return
        with b.lock:
            if slot.asking:
                return
            slot.asking = True
            slot.manifest_asks += 1
            slot.manifest_next = now + b.cfg.retransmit_timeout_s
            b.counts["manifest_queries"] += 1
        asm = slot.assembler
        key = b.keys.model_manifest(asm.robot_id, asm.model_version)

        def fetch() -> None:
            try:
                replies = b.bus.query(key, None, timeout=b.cfg.retransmit_timeout_s)
            except Exception:  # the session closed under us (shutdown)
                log.debug("manifest query on %s failed", key, exc_info=True)
                replies = []
            with b.lock:
                fetched = asm.manifest is None
                for reply in replies:
                    if isinstance(reply.message, wire.ModelManifest):
                        b.take_manifest(reply.key, reply.message, asm)
                fetched = fetched and asm.manifest is not None
                if slot.planner is None and asm.manifest is not None:
                    slot.planner = self.planner(slot, b.clock())
                slot.asking = False
            if fetched and b.is_home(asm.robot_id) and asm.manifest is not None:
                self._forward_manifest(key, asm.manifest)

        threading.Thread(target=fetch, name=f"manifest-{asm.robot_id}", daemon=True).start()

    def ask(self, slot: Slot, due: list[int], now: float) -> None:
        """Ask the robot again for `due` chunks of an open model, on a thread of its own: the role loop goes on,
        and the replies are filed as they come back (the planner learns the round trip from them)."""
        b = self.books
        emu = b.bus.emulator(b.query_link)
        if not emu.is_up():
            return  # the link is down: nothing asked, no attempt spent
        asm = slot.assembler
        with b.lock:
            planner = slot.planner
            if planner is None or slot.asking:
                return
            planner.asked(due, now)
            slot.asking = True
            wait = max(planner.asks[i].deadline for i in due) - now
            b.counts["repair_queries"] += 1
        req = wire.RepairRequest(robot_id=asm.robot_id, model_version=asm.model_version,
                                 missing=np.array(sorted(due), dtype=np.uint16))
        key = b.keys.model_chunk(asm.robot_id, asm.model_version, "*")
        threading.Thread(target=self._query, args=(slot, key, req, max(wait, REPAIR_FLOOR_S)),
                         name=f"repair-{asm.robot_id}", daemon=True).start()

    def _query(self, slot: Slot, key: str, req: wire.RepairRequest, timeout: float) -> None:
        b = self.books
        try:
            replies = b.bus.query(key, req, timeout=timeout)
        except Exception:  # the session closed under us (shutdown): the planner will give the chunks up
            log.debug("repair query on %s failed", key, exc_info=True)
            replies = []
        now = b.clock()
        forward = []
        with b.lock:
            items = []
            for reply in replies:
                if not isinstance(reply.message, wire.ModelChunk):
                    continue
                b.counts["repair_replies"] += 1
                if not key_matches(reply.key, reply.message):  # the reply's key, as for published chunks
                    b.counts["key_mismatch"] += 1
                    continue
                c = reply.message
                before = c.chunk_index in slot.assembler.data
                if slot.assembler.add_chunk(c) is ChunkOutcome.accepted and not before:
                    items.append((c.chunk_index, HEAD_BYTES + len(c.payload)))
                    forward.append(c)
            if slot.planner is not None:
                slot.planner.replied(items, now)
            slot.asking = False
            complete = slot.assembler.complete and not slot.announced
            if complete:
                slot.announced = True
        if b.is_home(slot.assembler.robot_id):
            self._forward(forward)
        if complete:
            b.announce(slot.assembler.robot_id, slot.assembler.model_version, now)

    def _forward_manifest(self, key: str, manifest: wire.ModelManifest) -> None:
        """The home AP's fetched manifest, published to the other APs on its key over the cable (never to this
        session's own subscription): the radio lost it for them too. They take it as any manifest (a secured
        mission's is the robot's signed one, checked again there)."""
        b = self.books
        if int(b.bus.cfg.aps) > 1 and self._forward_one(key, manifest, "model_manifest"):
            b.bump("manifests_forwarded", 1)

    def _forward_one(self, key: str, msg: wire.ModelManifest | wire.ModelChunk, kind: str) -> bool:
        """One message to the other APs on `key`, over the cable; False when the session closed under us."""
        b = self.books
        emu = b.bus.emulator(b.bus.cfg.link_for("ap", "ap"))
        put = partial(b.bus.put, key, congestion=Congestion.BLOCK, priority=MODEL_PRIORITY, remote_only=True)
        try:
            emu.submit(wire.encode(msg), put, kind, retransmit=True)
        except Exception:  # the session closed under us (shutdown)
            log.debug("forwarding %s %s failed", kind, key, exc_info=True)
            return False
        return True

    def _forward(self, chunks: list[wire.ModelChunk]) -> None:
        """The home AP's repaired chunks, published to the other APs on their keys, over the cable (never to this
        session's own subscription): they lost them too, and need not ask the robot's radio again."""
        b = self.books
        if int(b.bus.cfg.aps) <= 1 or not chunks:
            return
        for c in chunks:
            if not self._forward_one(b.keys.model_chunk(c.robot_id, c.model_version, c.chunk_index), c, "model_chunk"):
                return
        b.bump("repairs_forwarded", len(chunks))
