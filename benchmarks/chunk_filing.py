"""The AP's Python work per model chunk alone, without the network, printed as JSON: what the subscription's
callback does with a chunk once its bytes are out of Zenoh (`to_bytes`) and its key read.

    .venv/bin/python benchmarks/chunk_filing.py [--tree PATH] [--chunk-sizes 1024,16384]

A 4 MB fp32 model's real chunks (1,000,000 weights, as `model_transfer.py --quick`), each as fresh bytes and a
fresh key string, go through a `ModelReceiver` on the in-process `FakeBus`: its fast path (`_file_bytes`) where
the tree has one, else what the callback did before it (decode, count in the meter, file). CPU time per chunk,
the making of the fresh bytes taken out, best of 11 models; every model is finished and checked to be exact.
`--tree` runs another checkout's code (a base commit exported with `git archive`) in this environment.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any


def per_chunk_us(chunk_bytes: int, models: int = 11) -> float:
    import numpy as np

    from common import wire
    from common.chunks import encode_model
    from common.config import load_config
    from common.testing.fakebus import FakeNetwork
    from edge.model_receiver import ModelReceiver

    cfg = load_config(overrides=["mission='filing'", "robots=1", "model.codec='fp32'",
                                 f"model.chunk_bytes={chunk_bytes}"])
    ap = FakeNetwork().bus(cfg, "ap")
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    fast = getattr(rx, "_file_bytes", None)
    meter, decode = ap.meter, wire.decode
    tensors = {"w": np.random.default_rng(1).normal(0, 0.1, 1_000_000).astype(np.float32)}
    best = float("inf")
    for version in range(1, models + 1):
        manifest, chunks = encode_model(tensors, "fp32", chunk_bytes, 0, version)
        messages = [wire.encode(c) for c in chunks]
        keys = [ap.keys.model_chunk(0, version, c.chunk_index) for c in chunks]
        rx._file(ap.keys.model_manifest(0, version), manifest)
        t0 = time.thread_time_ns()
        for key, data in zip(keys, messages, strict=True):  # the fresh objects alone
            data, key = bytes(bytearray(data)), key.encode().decode()
        fresh = time.thread_time_ns() - t0
        t0 = time.thread_time_ns()
        if fast is not None:
            for key, data in zip(keys, messages, strict=True):
                data, key = bytes(bytearray(data)), key.encode().decode()
                fast(key, data)
        else:
            for key, data in zip(keys, messages, strict=True):
                data, key = bytes(bytearray(data)), key.encode().decode()
                msg = decode(data)
                meter.count_received(msg.TYPE_NAME, len(data))
                rx._file(key, msg)
        spent = time.thread_time_ns() - t0 - fresh
        finished = rx.poll()
        if not finished or not finished[0].exact:
            raise RuntimeError(f"model v{version} was not rebuilt exactly: {rx.failures}")
        rx.models.clear()
        best = min(best, spent / len(messages) / 1e3)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tree", default=None, help="a checkout whose code to run (default: this one)")
    ap.add_argument("--chunk-sizes", default="1024,16384")
    args = ap.parse_args(argv)
    if args.tree:
        sys.path.insert(0, args.tree)
    out: dict[str, Any] = {"tree": args.tree or "here", "fast_path": None, "us_per_chunk": {}}
    for size in (int(s) for s in args.chunk_sizes.split(",")):
        out["us_per_chunk"][str(size)] = round(per_chunk_us(size), 2)
    from edge.model_receiver import ModelReceiver

    out["fast_path"] = hasattr(ModelReceiver, "_file_bytes")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
