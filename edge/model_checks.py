"""Limits on the model path (issue 24): what an AP refuses of robots' models before it allocates, decodes or trains
with anything. Pure logic, no I/O; `edge.model_receiver.ModelReceiver` calls `check_model_message` before a
manifest or chunk opens a model, and `check_weights` before a rebuilt model is held or handed to joint training.

- **Version.** Robots number their models by wall-clock seconds (robot/process.py `_upload_model`), so a version
  far ahead of the AP's clock is a forgery: taken, it would make every later genuine upload "stale".
- **Shape.** Every robot runs the CCQ network the AP was given (`reference`, the shared pre-trained model): a
  manifest must name exactly its tensors, with their shapes. That also caps the declared size and the chunk count
  at the network's real size, before anything is allocated (a manifest declaring 4 GB opens nothing). Without a
  reference (an A* mission's AP has no CCQ network) a hard cap, `MAX_MODEL_BYTES`, holds instead.
- **Weights.** A rebuilt model whose weights are not finite or lie far outside what trained CCQ networks hold
  (the reference's range per tensor, with room for fine-tuning) is quarantined: never held (no peer mean or
  fallback from it), never used in joint training, and listed in the AP's `model_failures` with the reason.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping

import numpy as np

from common import wire

__all__ = ["MAX_MODEL_BYTES", "MODEL_VERSION_AHEAD_S", "POLL_WAIT_S", "SIGNATURE_REFUSALS", "WEIGHT_HEADROOM",
           "OffLoop", "check_model_message", "check_weights", "weight_limit"]

#: A model version may be at most this many seconds ahead of the AP's wall clock (clock skew between machines).
MODEL_VERSION_AHEAD_S = 3600
#: The largest blob any manifest may declare where the AP has no reference network (16 MiB: a 4M-weight fp32 net).
MAX_MODEL_BYTES = 16 * 2**20
#: A fine-tuned tensor's largest |weight| may be this many times the reference's, plus WEIGHT_SLACK (the trained
#: CCQ networks' largest |weight| is 0.54; fine-tuning on a robot moves weights by far less).
WEIGHT_HEADROOM = 4.0
WEIGHT_SLACK = 0.5
#: Why a secured mission's AP refuses a manifest (common/signing.py `manifest_refusal`): not robot r's signature,
#: or no digests of its chunks.
SIGNATURE_REFUSALS = ("unsigned", "bad_signature", "no_robot_key", "no_chunk_digests")


def _shape(shape: object) -> tuple[int, ...]:
    return tuple(int(d) for d in np.asarray(shape, dtype=np.int64).ravel())


def check_model_message(msg: wire.ModelManifest | wire.ModelChunk, reference: Mapping[str, np.ndarray] | None,
                        now_unix: float | None = None) -> str | None:
    """Why a manifest or chunk is refused before it opens or fills a model (a short counter name), or None."""
    now_unix = time.time() if now_unix is None else now_unix
    if msg.model_version > now_unix + MODEL_VERSION_AHEAD_S:
        return "version_ahead"
    if not isinstance(msg, wire.ModelManifest):
        return None
    if reference is None:
        return "too_large" if msg.total_bytes > MAX_MODEL_BYTES else None
    names = [t.name for t in msg.tensors]
    if sorted(names) != sorted(reference):
        return "tensors_mismatch"
    for t in msg.tensors:
        if _shape(t.shape) != tuple(reference[t.name].shape):
            return "shape_mismatch"
    # the wire already ties total_bytes and chunk_count to the shapes; said again here, where it matters
    elements = sum(int(np.prod(ref.shape)) for ref in reference.values())
    if msg.total_bytes > elements * 4 or msg.chunk_count > math.ceil(msg.total_bytes / max(msg.chunk_size, 1)):
        return "too_large"
    return None


def weight_limit(ref: np.ndarray) -> float:
    """The largest |weight| a model may hold in the tensor whose reference is `ref`."""
    top = float(np.max(np.abs(ref))) if ref.size else 0.0
    return WEIGHT_HEADROOM * top + WEIGHT_SLACK


def check_weights(tensors: Mapping[str, np.ndarray], reference: Mapping[str, np.ndarray] | None) -> str | None:
    """Why a rebuilt model is quarantined (a sentence for the report), or None to use it."""
    for name, w in tensors.items():
        arr = np.asarray(w, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            return f"quarantined: tensor {name!r} holds non-finite weights"
        if reference is None or name not in reference:
            continue
        limit = weight_limit(np.asarray(reference[name]))
        top = float(np.max(np.abs(arr))) if arr.size else 0.0
        if top > limit:
            return (f"quarantined: tensor {name!r} has |weight| {top:.3g}, beyond {limit:.3g} "
                    "(trained CCQ networks stay far below)")
    return None


#: The longest the AP's loop waits for the model receiver's poll in one tick; the rest runs on after it.
POLL_WAIT_S = 0.5


class OffLoop:
    """Run one call at a time on a daemon thread of its own and wait for it at most a bound per tick: finishing a
    model may block on queries (a manifest or repair query to a robot whose queryable never answers: up to the
    retransmission budget, 15 s by default), which must not stall the AP's loop. The result (or the exception) is
    handed back, on the caller's thread, by the `take` that finds the call done."""

    def __init__(self, name: str) -> None:
        import threading

        self._threading = threading
        self.name = name
        self._thread: threading.Thread | None = None
        self._done = threading.Event()
        self._result: object = None
        self._error: BaseException | None = None
        self.stalls = 0  # ticks that found the call still running after the wait

    def take(self, call: Callable[[], object], wait_s: float = POLL_WAIT_S) -> object | None:
        """Start `call` if none runs; wait up to `wait_s` for the one running; its result once done, else None."""
        if self._thread is None:
            self._done.clear()

            def run() -> None:
                try:
                    self._result = call()
                except BaseException as e:  # noqa: BLE001 - handed back to the caller's thread
                    self._error = e
                finally:
                    self._done.set()

            self._thread = self._threading.Thread(target=run, name=self.name, daemon=True)
            self._thread.start()
        if not self._done.wait(wait_s):
            self.stalls += 1
            return None
        self._thread = None
        error, result = self._error, self._result
        self._error = self._result = None
        if error is not None:
            raise error
        return result
