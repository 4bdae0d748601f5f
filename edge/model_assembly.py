"""Finishing a model (edge/model_receiver.py's part): fetch a lost manifest, repair what is still missing, recover
the rest (FEC, peer mean, fallback), check it, hold it and report it. docs/model-transfer.md says how."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from common import wire
from common.chunks import (
    ModelAssembler,
    ModelRecoveryError,
    RecoveryReport,
    chunk_byte_length,
    flatten_tensors,
    recover,
    weight_rmse,
)
from common.repair import RepairPlanner
from common.run_folder import load_original
from edge.model_checks import check_weights
from edge.model_slots import Held, PeersOf, ReceivedModel, ReceiverBooks, Slot, key_matches

log = logging.getLogger("bjot.model_receiver")


class ModelFinisher:
    """Rebuilds an open model taken out of the books (complete, settled or superseded), or records why not."""

    def __init__(self, books: ReceiverBooks, initial: Mapping[str, np.ndarray] | None,
                 output_dir: str | Path | None) -> None:
        self.books = books
        self.initial = initial
        self.output_dir = output_dir

    def finish(self, slot: Slot, peers_of: PeersOf) -> ReceivedModel | None:
        """The model rebuilt from `slot` (held and reported), or None (its failure is in the books)."""
        b = self.books
        asm = slot.assembler
        rid, ver = asm.robot_id, asm.model_version
        t0 = b.clock()
        if asm.manifest is None:
            self._fetch_manifest(asm)
        m = asm.manifest
        if m is None:
            return self._fail(asm, "the manifest never arrived and could not be fetched")
        peers = list(peers_of(rid))
        fallback = self._fallback(rid, m)
        # With a planner the repairs were asked while the model came in (and given up by it): none again here.
        planner = slot.planner
        repair = self._repairer(asm) if "retransmit" in b.cfg.recovery and planner is None else None
        try:
            tensors, report = recover(asm, b.cfg.recovery, peers=peers, fallback=fallback, repair=repair)
        except ModelRecoveryError as e:
            if planner is not None:
                self._count_early_repairs(e.report, planner)
            return self._fail(asm, str(e), e.report)
        if planner is not None:
            self._count_early_repairs(report, planner)
        quarantined = check_weights(tensors, self.initial)  # edge/model_checks.py: never held nor trained with
        quarantined = quarantined or b.unvouched(report)
        if quarantined is not None:
            with b.lock:  # nor does its version make the robot's next genuine upload stale
                if b.newest.get(rid) == ver:
                    b.newest[rid] = b.held[rid].version if rid in b.held else -1
            return self._fail(asm, quarantined, report)
        t1 = b.clock()
        original = load_original(self.output_dir, rid, ver)
        if original is not None:
            try:
                report.weight_rmse = weight_rmse(tensors, original)
            except (KeyError, ValueError) as e:
                log.warning("robot %d v%d: original weights do not match the model: %s", rid, ver, e)
        self._count_recovered(report, m)
        flat = flatten_tensors(tensors, m)
        with b.lock:
            b.held[rid] = Held(ver, flat, tuple(t.name for t in m.tensors))
        timings = {
            "transfer_s": (slot.last_at or t0) - (slot.first_at or slot.opened_at),
            "wait_s": t0 - (slot.last_at or slot.opened_at),
            "recovery_s": t1 - t0,
            "age_s": max(0.0, time.time() - m.source_time),
        }
        entry = report.to_dict()
        if planner is not None:
            with b.lock:
                entry["repair"] = planner.summary()
        model = ReceivedModel(rid, ver, tensors, entry, {k: round(v, 6) for k, v in timings.items()}, flat)
        b.models.append(model)
        b.bump("models")
        b.bump("models_exact", int(report.hash_verified))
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
        self.books.bump("models_failed")
        entry: dict[str, Any] = {"robot": asm.robot_id, "version": asm.model_version, "error": reason,
                                 "counts": dict(asm.counts)}
        if report is not None:
            entry["report"] = report.to_dict()
        self.books.failures.append(entry)
        log.warning("AP: model of robot %d v%d not rebuilt: %s", asm.robot_id, asm.model_version, reason)

    def _fallback(self, rid: int, m: wire.ModelManifest) -> np.ndarray | None:
        names = tuple(t.name for t in m.tensors)
        held = self.books.held.get(rid)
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
            self.books.bus.meter.count_recovered(self.books.link, "model_chunk", chunk_byte_length(m, index), method)

    # ----------------------------------------------------------------- queries

    def _budget(self) -> tuple[int, float]:
        attempts = max(0, self.books.cfg.retransmit_attempts)
        return attempts, attempts * self.books.cfg.retransmit_timeout_s

    def _link_up(self, deadline: float) -> bool:
        """Whether the link is up now, waiting for it until `deadline` at most."""
        emu = self.books.bus.emulator(self.books.query_link)
        if emu.is_up():
            return True
        return emu.wait_until_up(max(0.0, deadline - self.books.clock()))

    def _fetch_manifest(self, asm: ModelAssembler) -> None:
        b = self.books
        attempts, budget = self._budget()
        deadline = b.clock() + max(budget, b.cfg.retransmit_timeout_s)
        key = b.keys.model_manifest(asm.robot_id, asm.model_version)
        for _ in range(max(1, attempts)):
            left = deadline - b.clock()
            if left <= 0 or not self._link_up(deadline):
                return
            b.bump("manifest_queries")
            for reply in b.bus.query(key, None, timeout=min(b.cfg.retransmit_timeout_s, left)):
                if isinstance(reply.message, wire.ModelManifest):
                    with b.lock:  # robot r's own version now, if signed: older ones stale, this one late
                        b.take_manifest(reply.key, reply.message, asm)
            if asm.manifest is not None:
                return

    def _repairer(self, asm: ModelAssembler) -> Callable[[list[int]], list[wire.ModelChunk]]:
        b = self.books

        def repair(missing: list[int]) -> list[wire.ModelChunk]:
            attempts, budget = self._budget()
            deadline = b.clock() + budget
            key = b.keys.model_chunk(asm.robot_id, asm.model_version, "*")
            want = set(missing)
            for _ in range(attempts):
                want -= asm.data.keys()
                left = deadline - b.clock()
                if not want or left <= 0 or not self._link_up(deadline):
                    break
                req = wire.RepairRequest(robot_id=asm.robot_id, model_version=asm.model_version,
                                         missing=np.array(sorted(want), dtype=np.uint16))
                b.bump("repair_queries")
                replies = b.bus.query(key, req, timeout=min(b.cfg.retransmit_timeout_s, left))
                for reply in replies:
                    if isinstance(reply.message, wire.ModelChunk):
                        b.bump("repair_replies")
                        if not key_matches(reply.key, reply.message):  # the reply's key, as for published chunks
                            b.bump("key_mismatch")
                            continue
                        asm.add_chunk(reply.message)  # the assembler checks identity, range, length
            return []  # added to the assembler already; recover() sees them there

        return repair
