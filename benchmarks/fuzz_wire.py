"""A long fuzz run over everything that reads network bytes: `common.wire.decode` and the model-chunk paths
(`ModelAssembler.add_bytes` / `add_chunk` / `add_manifest`, `recover`). Outside CI; prints JSON.

    .venv/bin/python benchmarks/fuzz_wire.py --seconds 600                # atheris (coverage-guided) if it imports
    .venv/bin/python benchmarks/fuzz_wire.py --seconds 600 --engine random --seed 1   # seeded mutation fuzzer

An input is two routing bytes and a candidate message M = input[2:]. M goes two ways:
1. `decode(M)`: a message (then `common.testing.fuzzing.check_accepted`: every limit of docs/wire.md holds and it
   re-encodes to the same content), or `WireError`; anything else is a finding;
2. a model upload: input[0] picks one of 8 reference uploads (codec, dtypes, chunk size, FEC vary) and the
   recovery order, input[1] the message of that upload that M replaces (the others go in decoded, through
   `add_manifest` / `add_chunk`; M through `add_bytes`); then `recover`, with retransmission, FEC, a peer
   (`common.testing.fuzzing.check_upload`): every input counted, only `ModelRecoveryError` raised, a hash-verified
   model bit-identical to the one sent.
Seeds: random valid messages of every type and every message of every reference upload.

Output: inputs tried, how many decoded (per type), how many raised WireError (per reason), the upload
outcomes, known design gaps hit (docs/reliability.md), and every other exception or broken invariant as a
finding with its input in hex (the first --max-findings distinct ones; `findings_total` counts them all).
Exit code 1 if there was a finding.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import msgpack  # noqa: E402, F401  (imported before instrumentation: only bjot's own code is instrumented)
import numpy as np  # noqa: E402
import zfec  # noqa: E402, F401


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="how long to fuzz")
    p.add_argument("--engine", choices=["auto", "atheris", "random"], default="auto",
                   help="auto: atheris when it imports, else the seeded mutation fuzzer")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--max-findings", type=int, default=20, help="distinct findings kept with their input")
    p.add_argument("--out", metavar="FILE", help="also write the JSON here")
    return p


try:
    import atheris
except ImportError:  # no atheris for this Python: the seeded mutation engine still runs
    atheris = None
_ENGINE = build_parser().parse_known_args()[0].engine if __name__ == "__main__" else "random"
if atheris is not None and _ENGINE != "random":  # instrument bjot's own modules for coverage guidance
    with atheris.instrument_imports(include=["common.wire", "common.chunks"]):
        from common import chunks, wire
        from common.testing import fuzzing
else:
    from common import chunks, wire
    from common.testing import fuzzing

#: Numbers and quoted values, stripped from a WireError's text to count errors by reason.
_NUMBERS = re.compile(r"-?\d+(\.\d+)?(e[+-]?\d+)?|'[^']*'|\"[^\"]*\"")
ORDERS: tuple[tuple[str, ...], ...] = (("fec",), ("retransmit", "fec"), chunks.RECOVERY_METHODS, ("peer_mean",))


class Campaign:
    """Counters and findings of one run; `one(data)` is the fuzz target."""

    def __init__(self, seed: int, max_findings: int) -> None:
        rnd = random.Random(seed)
        self.uploads = [fuzzing.random_upload(rnd, robot_id=1, model_version=1) for _ in range(8)]
        # the clean part of each upload goes in decoded (add_manifest / add_chunk); the fuzzed one as bytes
        self.messages: list[list[bytes | wire.ModelManifest | wire.ModelChunk]] = [
            [u.manifest, *u.chunks] for u in self.uploads
        ]
        self.peers = [[fuzzing.flatten_tensors(u.expected, u.manifest) + 0.25] for u in self.uploads]
        self.seeds = fuzzing.seed_corpus(rnd, per_type=4)
        self.seeds = [bytes([rnd.randrange(256), rnd.randrange(256)]) + m for m in self.seeds]
        for k, up in enumerate(self.uploads):
            self.seeds += [bytes([k + 8 * rnd.randrange(len(ORDERS)), i]) + m for i, m in enumerate(up.messages)]
        self.max_findings = max_findings
        self.counts: Counter[str] = Counter()
        self.decoded: Counter[str] = Counter()
        self.wire_errors: Counter[str] = Counter()
        self.uploads_seen: Counter[str] = Counter()
        self.outcomes: Counter[str] = Counter()
        self.gaps: Counter[str] = Counter()
        self.gap_examples: dict[str, str] = {}
        self.findings: list[dict[str, Any]] = []
        self.finding_keys: set[str] = set()
        self.started = time.monotonic()

    # ----------------------------------------------------------------- the target

    def one(self, data: bytes) -> None:
        self.counts["inputs"] += 1
        candidate = data[2:]
        try:
            msg = wire.decode(candidate)
            fuzzing.check_accepted(candidate, msg)
        except wire.WireError as e:
            self.counts["wire_errors"] += 1
            self.wire_errors[_NUMBERS.sub("N", str(e))[:90]] += 1
        except Exception as e:  # a finding: anything but WireError, or an accepted message that is not valid
            self._finding("decode", data, e)
        else:
            self.counts["decoded"] += 1
            self.decoded[msg.TYPE_NAME] += 1
        self._upload(data)

    def _upload(self, data: bytes) -> None:
        route = data[:2].ljust(2, b"\x00")
        k = route[0] % len(self.uploads)
        up = self.uploads[k]
        order = ORDERS[(route[0] // len(self.uploads)) % len(ORDERS)]
        messages = list(self.messages[k])
        messages[route[1] % len(messages)] = data[2:]
        self.counts["upload_streams"] += 1
        try:
            result = fuzzing.check_upload(up, messages, order=order, repair=up.chunks, peers=self.peers[k])
        except fuzzing.InvariantViolation as e:
            if e.gap:
                self._gap(e.gap, data)
            else:
                self._finding("upload", data, e)
            return
        except Exception as e:
            self._finding("upload", data, e)
            return
        self.uploads_seen[result.result] += 1
        for o in result.outcomes:
            self.outcomes[o.value] += 1
        if result.result == "approximate" and not fuzzing.kept_chunks_intact(up, result):
            # A kept chunk is checked by its CRC (ids included) and dropped on a conflict; only a changed manifest
            # can still misplace it: an approximated blob has no hash to check, so neither has its manifest.
            if _is_other_manifest(data[2:], up.manifest):
                self._gap("approximate-manifest-unverified", data)
            else:
                self._finding("upload", data, fuzzing.InvariantViolation("approximate: a kept chunk is wrong"))

    def _gap(self, gap: str, data: bytes) -> None:
        self.gaps[gap] += 1
        self.gap_examples.setdefault(gap, data.hex())

    def _finding(self, where: str, data: bytes, e: BaseException) -> None:
        self.counts["findings"] += 1
        key = f"{where}:{type(e).__name__}:{str(e)[:120]}"
        if key in self.finding_keys or len(self.findings) >= self.max_findings:
            return
        self.finding_keys.add(key)
        self.findings.append({
            "where": where, "exception": type(e).__name__, "message": str(e)[:500],
            "traceback": "".join(traceback.format_exception(e, limit=-4))[-1500:], "input_hex": data.hex(),
        })  # fmt: skip

    # ----------------------------------------------------------------- output

    def summary(self, engine: str) -> dict[str, Any]:
        return {
            "engine": engine,
            "seconds": round(time.monotonic() - self.started, 1),
            "inputs": self.counts["inputs"],
            "decoded": self.counts["decoded"],
            "wire_errors": self.counts["wire_errors"],
            "other_exceptions": self.counts["findings"],
            "decoded_by_type": dict(self.decoded.most_common()),
            "wire_errors_by_reason": dict(self.wire_errors.most_common(25)),
            "upload_streams": self.counts["upload_streams"],
            "upload_results": dict(self.uploads_seen),
            "assembler_outcomes": dict(self.outcomes.most_common()),
            "known_gaps": dict(self.gaps),
            "known_gap_examples_hex": self.gap_examples,
            "findings_total": self.counts["findings"],
            "findings": self.findings,
        }


def _is_other_manifest(data: bytes, manifest: wire.ModelManifest) -> bool:
    try:
        msg = wire.decode(data)
    except wire.WireError:
        return False
    return isinstance(msg, wire.ModelManifest) and wire.encode(msg) != wire.encode(manifest)


# --------------------------------------------------------------------------- engines


def run_random(c: Campaign, seconds: float, seed: int) -> None:
    """Seeded mutation fuzzing: seeds and inputs that decoded (a bounded, growing pool), mutated at byte and
    field level, plus some raw random bytes."""
    rnd = random.Random(seed)
    pool = list(c.seeds)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for _ in range(200):
            pick = rnd.random()
            base = rnd.choice(pool)
            route, body = base[:2], base[2:]
            if pick < 0.05:
                data = rnd.randbytes(rnd.randint(0, 64))
            elif pick < 0.5:
                data = route + fuzzing.mutate_bytes(body, rnd, rnd.choice(pool)[2:])
            elif pick < 0.9:
                data = route + fuzzing.mutate_fields(body, rnd)
            else:
                data = rnd.randbytes(2) + fuzzing.mutate_bytes(body, rnd)
            before = c.counts["decoded"]
            c.one(data)
            if c.counts["decoded"] > before and len(pool) < 5000 and rnd.random() < 0.1:
                pool.append(data)


def run_atheris(c: Campaign, seconds: float, seed: int, report: Any) -> None:
    """Coverage-guided fuzzing (libFuzzer through atheris) over the instrumented wire and chunks modules."""
    corpus = Path(tempfile.mkdtemp(prefix="bjot-fuzz-corpus-"))
    for i, s in enumerate(c.seeds):
        (corpus / f"seed{i:04d}").write_bytes(s)
    end = time.monotonic() + seconds

    def target(data: bytes) -> None:
        c.one(data)
        if time.monotonic() >= end:
            report()
            os._exit(1 if c.counts["findings"] else 0)

    atheris.Setup([sys.argv[0], f"-seed={seed or 1}", "-max_len=4096", f"-max_total_time={int(seconds) + 60}",
                   "-rss_limit_mb=4096", "-print_final_stats=0", str(corpus)], target)
    atheris.Fuzz()


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    engine = args.engine if args.engine != "auto" else ("atheris" if atheris is not None else "random")
    if engine == "atheris" and atheris is None:
        p.error("atheris does not import in this Python; use --engine random")
    np.seterr(all="ignore")
    c = Campaign(args.seed, args.max_findings)

    def report() -> None:
        text = json.dumps(c.summary(engine), indent=2)
        print(text, flush=True)
        if args.out:
            Path(args.out).write_text(text + "\n")

    if engine == "atheris":
        run_atheris(c, args.seconds, args.seed, report)  # exits the process itself
    run_random(c, args.seconds, args.seed)
    report()
    return 1 if c.counts["findings"] else 0


if __name__ == "__main__":
    sys.exit(main())
