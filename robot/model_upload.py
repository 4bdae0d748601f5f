"""Robot side of model transfer (docs/contract.md §4, §5): send the CCQ evaluation network to the AP, answer repairs.

`ModelUploader.upload(tensors, version)` encodes the weights (common.chunks: codec, fixed-range chunks,
CRC32, optional zfec parity), keeps the encoded chunks of the last few versions, and sends the manifest
then every chunk over the robot->ap link through that link's emulator (bandwidth, loss, outages) and
the byte meter. `serve_repairs()` declares one queryable on ``bjot/<m>/robot/<rid>/model/**``:

- a get whose payload is a `RepairRequest` is answered with the requested chunks (data or parity);
- a plain get of ``.../model/<ver>/manifest`` (``*`` for the newest version) with that manifest.

Replies go through the same emulator and count as retransmitted. Each query is finalised (``drop``) as
soon as its last reply has been delivered or dropped, so the AP's `get` returns then instead of waiting
for its timeout; replies are submitted from a worker thread because the emulator's "block" policy may
hold the sender, and a Zenoh callback thread must not be held.

On a link with a rate (`common.netem.link_rate_kbps`: its bandwidth, the rate tbf enforces under --netns,
its cell's) the manifest, chunks and repair replies leave from a pacer thread at `pace_fraction` of that
rate, repair replies first, and only while the emulated link holds at most PACE_QUEUE_BYTES: the link's
queue stays short, so a status or a repair reply waits at most about two chunks behind a model, and under
--netns tbf never overflows (a dropped segment stalled TCP for ~2 s, which the AP took for loss;
docs/deploy.md). In the emulator's shared cell it also waits while the cell's backlog (every robot's) exceeds
about a chunk; in a kernel-shaped cell (--netns, `kernel_cell_kbps`) it paces up to the whole cell while its own
TCP send queue (`common.sendq.TcpSendQueue`) holds at most a few segments, so the robots that upload fill the
cell between them and its queue stays short. Every model message goes at Zenoh priority DATA_LOW
(`common.transport.MODEL_PRIORITY`), below status, events and tasks.

With a bulk link (`ZenohConfig.bulk_tos`, the edge under --netns) those priorities travel on a TCP link of their own
that the kernel's queues hold behind every small message (docs/deploy.md, "Small messages ahead of models"): there
the cell's delay pace targets a longer queue up to the whole cell, and on a kernel-shaped link an upload's chunks
are `model.kernel_chunk_bytes` (4 KiB) instead of `model.chunk_bytes`, as the manifest of each upload says.

"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from common import wire
from common.chunks import encode_model
from common.config import ModelConfig
from common.errors import ConfigError
from common.netem import TokenBucket, Verdict, link_rate_kbps
from common.sendq import DelayPacer, QueueLimits, TcpSendQueue, queue_wait
from common.signing import MissionSigning
from common.transport import MODEL_PRIORITY, Bus, Congestion, Query, QueryReplies, drop_query

log = logging.getLogger("bjot.model_upload")

#: Versions whose chunks stay in memory for repair (an int8 CCQ net is ~140 KB a version).
DEFAULT_KEEP_VERSIONS = 3
#: Repair queries waiting for the worker; beyond this a query gets no replies (the AP asks again).
REPAIR_QUEUE_LIMIT = 32
#: Model chunks and repair replies go below status, events, tasks and plans (Zenoh's default, DATA): in the
#: session's queue a small message overtakes a model.
CHUNK_PRIORITY = MODEL_PRIORITY
#: How many bytes a paced upload lets the emulated link hold beyond what is being sent (its own queue stays
#: this short, so a repair reply or a status message waits at most this long behind a model).
PACE_QUEUE_BYTES = 2_200
#: How long close() lets the pacer send what it still holds (the emulator's close flushes for 10 s too).
CLOSE_FLUSH_S = 10.0
#: The pacer's token bucket depth: two 1 KiB chunks go back to back, no more.
PACE_BURST_BYTES = 2_200
#: The delay a kernel cell's queue may hold ahead of a chunk (`common.sendq.DelayPacer`'s target) when the model
#: shares its TCP link with small messages: they wait as long.
SHARED_QUEUE_TARGET_S = 0.02
#: ... and when it has a bulk link of its own, which the cell's queue holds behind small messages: only repair
#: replies and other robots' chunks wait that long, and a longer queue keeps the cell busy (measured in
#: docs/deploy.md: 20 ms left the cell's wire 0.94 busy, 80 ms 0.998, with status latency 1.2-1.5x idle both).
BULK_QUEUE_TARGET_S = 0.08


@dataclass
class _Upload:
    """One version as sent: the messages and their encoded bytes (kept so repairs are not re-encoded)."""

    manifest: wire.ModelManifest
    manifest_bytes: bytes
    chunks: list[wire.ModelChunk]
    encoded: list[bytes]
    keys: list[str]  # each chunk's key


class _Reply:
    """Delivers one repair reply on its query (called by the emulator at its delivery time), and ends its share
    of the query when it was dropped instead (`verdict`): a query is finalised once each reply is done."""

    __slots__ = ("query", "key", "tracker", "called")

    def __init__(self, query: Query, key: str, tracker: QueryReplies) -> None:
        self.query, self.key, self.tracker, self.called = query, key, tracker, False

    def __call__(self, data: bytes) -> None:
        self.called = True
        try:
            self.query.reply(self.key, data)  # at the query's priority (the AP asks at CHUNK_PRIORITY)
        finally:
            self.tracker.one_done()

    def verdict(self, verdict: Verdict) -> None:
        # A reply lost in the air after acceptance never calls deliver: that query ends at the AP's timeout.
        if verdict is not Verdict.ACCEPTED and not self.called:
            self.called = True
            self.tracker.one_done()


class ModelUploader:
    """Sends one robot's model versions to its AP and answers the AP's repair queries."""

    def __init__(self, bus: Bus, robot_id: int, cfg: ModelConfig, *, keep_versions: int = DEFAULT_KEEP_VERSIONS,
                 receiver: str = "ap") -> None:
        if keep_versions < 1:
            raise ValueError(f"keep_versions must be >= 1, got {keep_versions}")
        self.bus = bus
        self.robot_id = int(robot_id)
        self.cfg = cfg
        self.keys = bus.keys
        self.link = bus.cfg.link_for(bus.role, receiver)
        self.keep_versions = keep_versions
        self.counters: Counter[str] = Counter()
        self.summaries: list[dict[str, Any]] = []
        self._store: OrderedDict[int, _Upload] = OrderedDict()
        self._lock = threading.Lock()  # guards _store and counters: upload (role thread) vs queries (Zenoh)
        self._jobs: queue.Queue[tuple[Query, list[tuple[str, bytes, str]]] | None] = queue.Queue(
            REPAIR_QUEUE_LIMIT)
        self._worker: threading.Thread | None = None
        self._queryable: Any = None
        self._closed = False
        # Pacing (docs/deploy.md "Repair that tells late from lost"): on a link with a rate, chunks leave at
        # pace_fraction of it from a thread of their own, repair replies ahead of the upload's own chunks.
        profile = bus.cfg.links.get(self.link)
        kbps = link_rate_kbps(profile) if profile else 0.0
        self.pace_bytes_per_s = kbps * 125.0 * profile.pace_fraction if profile is not None and kbps > 0 else 0.0
        # A kernel-shaped cell (--netns): the robot paces up to the whole cell while it can see its own TCP send
        # queue and keeps that queue to a few segments, so whoever uploads fills the cell; without that view it
        # keeps to its share (kernel_kbps). In the emulator's cell it waits on the cell's backlog instead.
        cell_kbps = profile.kernel_cell_kbps if profile is not None and profile.enabled else 0.0
        # A bulk link of its own (bjot up --netns: `ZenohConfig.bulk_tos`), which the kernel's queues hold behind
        # every small message (app.netns): then a model may keep more queued in the cell, so the cell never idles
        # while someone uploads, and bigger chunks cost no small message a wait (the kernel cuts a chunk into
        # frames; a status does not wait for the rest of a chunk) but carry less framing per model byte.
        self.bulk_link = bool(bus.cfg.zenoh.bulk_tos)
        kernel_shaped = profile is not None and profile.enabled and (profile.kernel_kbps > 0 or cell_kbps > 0)
        self.chunk_bytes = max(cfg.chunk_bytes, cfg.kernel_chunk_bytes) \
            if kernel_shaped and self.bulk_link and cfg.kernel_chunk_bytes else cfg.chunk_bytes
        """the data chunk size of this robot's uploads (the manifest says it: docs/wire.md §2.7)"""
        cell_fraction = 1.0 if self.bulk_link else (profile.pace_fraction if profile is not None else 1.0)
        self.cell_pace_bytes_per_s = cell_kbps * 125.0 * cell_fraction if cell_kbps > 0 else 0.0
        self.tcp_queue: TcpSendQueue | None = TcpSendQueue() if self.cell_pace_bytes_per_s > 0 else None
        # the kernel cell: a pace from the cell's queue delay, up to the whole cell, from the share at first
        target = BULK_QUEUE_TARGET_S if self.bulk_link else SHARED_QUEUE_TARGET_S
        self.delay_pacer = DelayPacer(self.cell_pace_bytes_per_s, self.pace_bytes_per_s, target_s=target) \
            if self.cell_pace_bytes_per_s > 0 and self.pace_bytes_per_s > 0 else None
        # the TCP queue bound (a few segments) stays as it is with a bulk link: measured in the 1 Mbit/s cell, two
        # 4 KiB chunks let the cell's wire idle more (0.92-0.96 busy against 0.998), the delay pace reading a queue
        # of the robot's own as the cell's
        self.queue_limits = QueueLimits(own_bytes=PACE_QUEUE_BYTES)
        self._pace_cond = threading.Condition()
        self._urgent: deque[tuple[str, bytes, str, Any]] = deque()  # (key, data, msg type, deliver) repair replies
        self._bulk: deque[tuple[str, bytes, str, Any]] = deque()  # an upload's manifest and chunks
        self._sending = 0  # items taken by the pacer and not submitted yet
        self._pacer: threading.Thread | None = None
        self._drops: dict[str, tuple[list[int], int]] = {}  # chunk key -> (its upload's summary "dropped", index)
        self._manifest_drops: dict[str, dict[str, Any]] = {}  # manifest key -> its upload's summary
        # Keys whose last copy the link dropped, and how often each key was re-sent: whether a re-sent chunk's
        # earlier copy was really lost here (`_count_sent`). Only lost or re-sent keys are held: a few hundred.
        self._last_dropped: set[str] = set()
        self._resends: Counter[str] = Counter()
        self._signing: MissionSigning | None = None  # a secured mission: this robot signs its manifests

    # ----------------------------------------------------------------- signing (secured missions)

    def sign_manifests(self, signing: MissionSigning) -> None:
        """Sign every manifest from now on with this robot's own key (common/signing.py): an AP of a secured
        mission takes this robot's models only so signed. ConfigError if the key is not this robot's."""
        if signing.private is None or not 0 <= self.robot_id < len(signing.robot_public):
            raise ConfigError(f"robot {self.robot_id}: its config holds no model signing key of its own")
        self._signing = signing

    def _signed(self, manifest: wire.ModelManifest, chunks: list[wire.ModelChunk]) -> wire.ModelManifest:
        # signed with every chunk's digest (issue 24): an AP files only the chunks the robot's signature lists
        return manifest if self._signing is None else self._signing.sign_manifest(manifest, chunks)

    # ----------------------------------------------------------------- sending

    @property
    def versions(self) -> list[int]:
        """Versions held for repair, oldest first."""
        with self._lock:
            return list(self._store)

    def _send(self, key: str, data: bytes, msg_type: str, deliver: Any = None, retransmit: bool = False) -> Verdict:
        # BLOCK: only the emulator loses chunks.
        put = partial(self.bus.put, key, congestion=Congestion.BLOCK, priority=CHUNK_PRIORITY)
        return self.bus.emulator(self.link).submit(data, deliver or put, msg_type, retransmit=retransmit)

    # ----------------------------------------------------------------- pacing

    @property
    def paced(self) -> bool:
        """Whether uploads and repair replies leave through the pacer (the link has a rate)."""
        return self.pace_bytes_per_s > 0

    def _enqueue(self, items: list[tuple[str, bytes, str, Any]], urgent: bool) -> None:
        with self._pace_cond:
            if not urgent and self._bulk:
                # A new version supersedes what is left of the last one: the AP finishes that one at once, so
                # its chunks still waiting would only take the radio from this one.
                with self._lock:
                    self.counters["superseded_unsent"] += len(self._bulk)
                self._bulk.clear()
            if self._pacer is None:
                self._pacer = threading.Thread(target=self._pace_loop, name=f"model-pacer-{self.robot_id}",
                                               daemon=True)
                self._pacer.start()
            (self._urgent if urgent else self._bulk).extend(items)
            self._pace_cond.notify_all()

    def _queue_wait(self, emu: Any) -> tuple[float, bool]:
        """(seconds to wait before the next message, whether the robot sees the kernel's TCP queue now)."""
        backlog_s, cell_rate = emu.cell_backlog()
        tcp = self._held(emu)  # the TCP send queue and what the emulator still holds (its latency) for it
        wait = queue_wait(self.queue_limits, own_bytes=emu.queue_bytes(), cell_backlog_s=backlog_s,
                          cell_rate=cell_rate, tcp_bytes=tcp)
        if tcp is not None and self.delay_pacer is not None:
            self.delay_pacer.observe(time.monotonic(), tcp)
        return wait, tcp is not None

    def _held(self, emu: Any) -> int | None:
        tcp = self.tcp_queue.bytes() if self.tcp_queue is not None else None
        return None if tcp is None else tcp + emu.pending_bytes()

    def _pace_loop(self) -> None:
        bucket = TokenBucket(self.pace_bytes_per_s, PACE_BURST_BYTES, time.monotonic())
        cell_bucket = TokenBucket(self.cell_pace_bytes_per_s or 1.0, PACE_BURST_BYTES, time.monotonic())
        emu = self.bus.emulator(self.link)
        while True:
            with self._pace_cond:
                while not self._urgent and not self._bulk and not self._closed:
                    self._pace_cond.wait()
                if self._closed and not self._urgent and not self._bulk:
                    return
                key, data, msg_type, deliver = (self._urgent or self._bulk).popleft()
                self._sending += 1
            try:
                # Its queues short: wait while the emulated link holds more than PACE_QUEUE_BYTES, the emulator's
                # cell more than about a chunk of every robot's, or the TCP socket more than a few segments (a
                # cell shared with other robots drains slower than the pace), then for the pace's token bucket.
                deadline = time.monotonic() + 30.0
                while True:
                    wait, sees_tcp = self._queue_wait(emu)
                    if wait <= 0 or time.monotonic() >= deadline or self._closed:
                        break
                    time.sleep(min(wait, 0.05))
                dp = self.delay_pacer if sees_tcp else None
                if dp is not None:
                    cell_bucket.rate = dp.rate
                    go = cell_bucket.consume(len(data), time.monotonic())
                    with self._lock:
                        self.counters["paced_on_tcp_queue"] += 1
                    # wait for the pace in short steps, timing the chunks as they are acknowledged
                    while (now := time.monotonic()) < go and not self._closed:
                        held = self._held(emu)
                        if held is not None:
                            dp.observe(now, held)
                        time.sleep(min(0.003, go - now))
                else:
                    wait = bucket.consume(len(data), time.monotonic()) - time.monotonic()
                    if wait > 0 and not self._closed:
                        time.sleep(wait)
                if dp is not None:
                    dp.sent(time.monotonic(), len(data))
                retransmit = deliver is not None
                try:
                    verdict = self._send(key, data, msg_type, deliver=deliver, retransmit=retransmit)
                except Exception:  # the session closed under us
                    log.debug("robot %d: paced send on %s failed", self.robot_id, key, exc_info=True)
                    verdict = Verdict.CLOSED
                self._count_sent(msg_type, deliver is not None, verdict, key)
                if deliver is not None:
                    deliver.verdict(verdict)
                elif verdict is not Verdict.ACCEPTED:
                    self._dropped(key)
            finally:
                with self._pace_cond:
                    self._sending -= 1
                    self._pace_cond.notify_all()

    def _count_sent(self, msg_type: str, resent: bool, verdict: Verdict, key: str) -> None:
        """Per message type, what this robot handed its radio: first copies (`sent_*`) and repair replies
        (`resent_*`), and of each how many the link dropped at once (`*_dropped`): e.g. resent_model_chunk
        apart from resent_model_manifest (a lost manifest's query brings one back). Of the re-sent, those whose
        last copy the link had delivered (`*_after_delivered`: the AP asked for one that was late, or lost past
        the emulator) and those re-sent more than once (`*_again`)."""
        name = f"{'resent' if resent else 'sent'}_{msg_type}"
        dropped = verdict is not Verdict.ACCEPTED
        with self._lock:
            self.counters[name] += 1
            if dropped:
                self.counters[f"{name}_dropped"] += 1
            if resent:
                self._resends[key] += 1
                if self._resends[key] > 1:
                    self.counters[f"{name}_again"] += 1
                if key not in self._last_dropped:
                    self.counters[f"{name}_after_delivered"] += 1
            if dropped:
                self._last_dropped.add(key)
            else:
                self._last_dropped.discard(key)

    def _dropped(self, key: str) -> None:
        # A paced message the link dropped: recorded in its upload's summary, which is filled in as they go.
        with self._lock:
            if key in self._drops:
                dropped, index = self._drops.pop(key)
                dropped.append(index)
            elif key in self._manifest_drops:
                self._manifest_drops.pop(key)["manifest_dropped"] = True

    def paced_pending(self) -> int:
        """Messages waiting in the pacer (not handed to the link yet)."""
        with self._pace_cond:
            return len(self._urgent) + len(self._bulk) + self._sending

    def upload(self, tensors: Mapping[str, np.ndarray], version: int, *, wait: bool = False,
               timeout: float = 120.0) -> dict[str, Any]:
        """Send model `version` (strictly above the last one sent): the manifest, then every chunk.

        Returns once every message was handed to the link (the emulator queues them) or, on a paced link, to
        the pacer; with `wait`, once the link has delivered what it holds, up to `timeout` s. The summary:
        robot, version, codec, bytes (blob), wire_bytes (every message), manifest_bytes, chunks,
        parity_chunks, dropped (indices lost at submit; on a paced link filled in as the pacer submits them,
        complete once drained), manifest_dropped, encode_s (encoding, and storing the version for repair:
        everything before the first send; an old version's memory is freed there), encode_cpu_s (this
        thread's CPU time for that), seconds (encoding included), paced_Bps (the pace; 0: not paced)."""
        version = int(version)
        with self._lock:
            if self._store and version <= next(reversed(self._store)):
                raise ValueError(f"robot {self.robot_id}: model version {version} is not above the last one sent "
                                 f"({next(reversed(self._store))}); the AP would take it as stale")
        t0, cpu0 = time.monotonic(), time.thread_time()
        manifest, chunks = encode_model(tensors, self.cfg.codec, self.chunk_bytes, self.robot_id, version,
                                        self.cfg.fec_k, self.cfg.fec_m)
        manifest = self._signed(manifest, chunks)
        chunk_key = self.keys.model_chunk
        entry = _Upload(manifest, wire.encode(manifest), chunks, [wire.encode(c) for c in chunks],
                        [chunk_key(self.robot_id, version, c.chunk_index) for c in chunks])
        with self._lock:
            # Stored before the first send: a repair query may come while the rest is still going out.
            self._store[version] = entry
            while len(self._store) > self.keep_versions:
                self._store.popitem(last=False)
            self.counters["uploads"] += 1
        t_send, cpu_send = time.monotonic(), time.thread_time()
        manifest_key = self.keys.model_manifest(self.robot_id, version)
        dropped: list[int] = []
        summary: dict[str, Any] = {}
        if self.paced:
            # The pacer sends them (this returns at once): `dropped` and `manifest_dropped` of the summary are
            # filled in as the link drops them (complete once `wait_drained`).
            with self._lock:
                self._drops = {k: (dropped, c.chunk_index) for k, c in zip(entry.keys, chunks, strict=True)}
                self._manifest_drops = {manifest_key: summary}
            self._enqueue([(manifest_key, entry.manifest_bytes, "model_manifest", None)]
                          + [(k, d, "model_chunk", None) for k, d in zip(entry.keys, entry.encoded, strict=True)],
                          urgent=False)
            manifest_ok = True
        else:
            manifest_ok = self._send(manifest_key, entry.manifest_bytes, "model_manifest") is Verdict.ACCEPTED
            # One burst: on a pass-through link the chunks are counted once, not one by one (the emulator's timing,
            # where it has any, still applies per chunk).
            put = partial(self.bus.put, congestion=Congestion.BLOCK, priority=CHUNK_PRIORITY)
            verdicts = self.bus.emulator(self.link).submit_all(entry.encoded, put, "model_chunk", tags=entry.keys)
            dropped = [] if verdicts.count(Verdict.ACCEPTED) == len(verdicts) else [
                c.chunk_index for c, v in zip(chunks, verdicts, strict=True) if v is not Verdict.ACCEPTED]
            self._count_sent("model_manifest", False, Verdict.ACCEPTED if manifest_ok else Verdict.LOSS, manifest_key)
            with self._lock:
                self.counters["sent_model_chunk"] += len(verdicts)
                self.counters["sent_model_chunk_dropped"] += len(dropped)
                self._last_dropped.update(entry.keys[i] for i in dropped)
        drained = self.wait_drained(timeout) if wait else None
        summary.update({
            "robot": self.robot_id,
            "version": version,
            "codec": manifest.codec.name,
            "bytes": manifest.total_bytes,
            "wire_bytes": len(entry.manifest_bytes) + sum(len(d) for d in entry.encoded),
            "manifest_bytes": len(entry.manifest_bytes),
            "chunks": manifest.chunk_count,
            "chunk_bytes": manifest.chunk_size,
            "parity_chunks": manifest.parity_count,
            "dropped": dropped,
            "manifest_dropped": summary.get("manifest_dropped", False) or not manifest_ok,
            "encode_s": round(t_send - t0, 6),
            "encode_cpu_s": round(cpu_send - cpu0, 6),
            "seconds": round(time.monotonic() - t0, 6),
            "paced_Bps": round(self.pace_bytes_per_s, 1),  # 0: not paced
            "cell_paced_Bps": round(self.cell_pace_bytes_per_s, 1),  # 0: no kernel cell to fill
        })
        if drained is not None:
            summary["drained"] = drained
        log.info("robot %d: model v%d sent: %d B %s in %d+%d chunks, %d dropped on the link", self.robot_id, version,
                 manifest.total_bytes, manifest.codec.name, manifest.chunk_count, manifest.parity_count, len(dropped))
        self.summaries.append(summary)
        return summary

    def wait_drained(self, timeout: float) -> bool:
        """Wait until the link has delivered (or dropped) everything it holds; False on timeout."""
        emu = self.bus.emulator(self.link)
        deadline = time.monotonic() + timeout
        while self.paced_pending() or emu.pending():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    # ----------------------------------------------------------------- repairs

    def serve_repairs(self) -> None:
        """Declare the queryable on this robot's model keys (idempotent)."""
        if self._queryable is not None:
            return
        self._worker = threading.Thread(target=self._repair_loop, name=f"model-repair-{self.robot_id}", daemon=True)
        self._worker.start()
        expr = self.keys.models(self.robot_id)
        self._queryable = self.bus.serve_deferred(expr, self._on_query)

    def answer(self, key: str, payload: bytes | None) -> list[tuple[str, wire.Message]]:
        """The (key, message) replies to one query; raises WireError on a malformed payload.

        Same shape as a `ZenohBus.serve` handler."""
        return [(k, wire.decode(data)) for k, data, _ in self._replies(key, payload)]

    def _replies(self, key: str, payload: bytes | None) -> list[tuple[str, bytes, str]]:
        if payload:
            req = wire.decode(payload, wire.RepairRequest)
            with self._lock:
                entry = self._store.get(req.model_version) if req.robot_id == self.robot_id else None
                if entry is None:
                    self.counters["repair_unknown"] += 1
                    return []
                self.counters["repair_queries"] += 1
                wanted = [int(i) for i in req.missing if int(i) < len(entry.chunks)]
                self.counters["repair_chunks"] += len(wanted)
            return [(entry.keys[i], entry.encoded[i], "model_chunk") for i in wanted]
        parts = key.split("/")
        if len(parts) < 2 or parts[-1] != "manifest":
            return []
        with self._lock:
            if parts[-2].isdigit():
                entry = self._store.get(int(parts[-2]))
            else:  # "*" or "**": the newest version held
                entry = self._store[next(reversed(self._store))] if self._store else None
            if entry is None:
                self.counters["manifest_unknown"] += 1
                return []
            self.counters["manifest_queries"] += 1
        m = entry.manifest
        return [(self.keys.model_manifest(self.robot_id, m.model_version), entry.manifest_bytes, "model_manifest")]

    def _on_query(self, query: Query) -> None:
        # The transport's callback thread: decide the replies (cheap), hand the sending to the worker.
        payload = query.payload
        try:
            replies = self._replies(query.key, payload)
        except wire.WireError as e:
            self.bus.meter.count_malformed("repair_request", len(payload or b""))
            log.warning("robot %d: bad repair query on %s: %s", self.robot_id, query.key, e)
            drop_query(query)
            return
        if not replies or self._closed:
            drop_query(query)
            return
        if self.paced:  # ahead of the upload's own chunks, at the pace: no worker needed, nothing blocks here
            tracker = QueryReplies(query, len(replies))
            self._enqueue([(k, d, t, _Reply(query, k, tracker)) for k, d, t in replies], urgent=True)
            return
        try:
            self._jobs.put_nowait((query, replies))
        except queue.Full:
            with self._lock:
                self.counters["repair_busy"] += 1
            drop_query(query)

    def _repair_loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            query, replies = job
            tracker = QueryReplies(query, len(replies))
            for key, data, msg_type in replies:
                deliver = _Reply(query, key, tracker)
                try:
                    verdict = self._send(key, data, msg_type, deliver=deliver, retransmit=True)
                except Exception:  # the session closed under us: the reply is lost, the query must still end
                    log.debug("robot %d: repair reply on %s failed", self.robot_id, key, exc_info=True)
                    verdict = Verdict.CLOSED
                self._count_sent(msg_type, True, verdict, key)
                deliver.verdict(verdict)

    def close(self, flush_s: float = CLOSE_FLUSH_S) -> None:
        """Undeclare the queryable and stop the worker and the pacer (the bus stays open). What the pacer still
        holds is sent first, for up to `flush_s` seconds (as the emulator flushes its queue on close)."""
        if self.paced and not self._closed:
            deadline = time.monotonic() + flush_s
            while self.paced_pending() and time.monotonic() < deadline:
                time.sleep(0.01)
        self._closed = True
        with self._pace_cond:
            urgent, self._urgent, self._bulk = list(self._urgent), deque(), deque()
            self._pace_cond.notify_all()
            pacer = self._pacer
        for _, _, _, reply in urgent:  # replies never sent: their queries must still end
            reply.verdict(Verdict.CLOSED)
        if pacer is not None:
            pacer.join(timeout=5.0)
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except Exception:  # gone with the session already
                pass
            self._queryable = None
        if self._worker is not None:
            while True:  # pending queries get no replies; dropping them lets the APs' gets return
                try:
                    job = self._jobs.get_nowait()
                except queue.Empty:
                    break
                if job is not None:
                    drop_query(job[0])
            self._jobs.put(None)
            self._worker.join(timeout=5.0)
            self._worker = None
