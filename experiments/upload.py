"""One model upload over a lossy link, simulated in-process: the chunks an AP's assembler receives and a
repair callback whose replies cross the same link. Used by the recovery experiment and the joint-training
simulation. (`common.testing.fuzzing.check_upload` is another thing: it feeds chosen, possibly malformed
inputs to a receiver and checks the invariants, with no link.)"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from common.chunks import ModelAssembler
from common.netem import LossModel
from common.wire import ModelChunk, ModelManifest

__all__ = ["LossyUpload"]


@dataclass
class LossyUpload:
    """A robot's encoded model sent once through `loss` (data chunks, then parity: one loss draw each)."""

    manifest: ModelManifest
    chunks: list[ModelChunk]
    loss: LossModel
    assembler: ModelAssembler

    @classmethod
    def send(cls, manifest: ModelManifest, chunks: list[ModelChunk], loss: LossModel) -> LossyUpload:
        """The AP's assembler after one pass of every chunk over the link; the manifest counts as received
        (a lost one is fetched by query)."""
        asm = ModelAssembler(manifest.robot_id, manifest.model_version, manifest)
        for chunk in chunks:
            if not loss.lost():
                asm.add_chunk(chunk)
        return cls(manifest, chunks, loss, asm)

    def repairer(self, attempts: int = 3) -> Callable[[list[int]], list[ModelChunk]]:
        """A `recover` repair callback: asks up to `attempts` times for what is still missing, each reply
        drawn from the same loss process; what arrives goes into the assembler directly."""

        def repair(missing: list[int]) -> list[ModelChunk]:
            want = list(missing)
            for _ in range(attempts):
                want = [i for i in want if i not in self.assembler.data]
                for i in want:
                    if not self.loss.lost():
                        self.assembler.add_chunk(self.chunks[i])
            return []  # added to the assembler already; recover() sees them there

        return repair
