"""One table of keys: common/keys.py is the contract, docs/wire.md says the same, the code spells no key itself,
and the sizes docs/wire.md gives for model messages are the bytes the codec writes."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from common import wire
from common.chunks import encode_model
from common.keys import KEY_TABLE, Keys

ROOT = Path(__file__).resolve().parents[1]
WIRE_MD = (ROOT / "docs" / "wire.md").read_text()
PLACEHOLDER = re.compile(r"<(\w+)>")


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _names(cell: str) -> tuple[str, ...]:
    return () if cell == "—" else tuple(n.strip() for n in cell.split(","))


def documented_keys() -> list[tuple[str, str, tuple[str, ...], tuple[str, ...], tuple[str, ...], tuple[str, ...]]]:
    section = WIRE_MD.split("### Key expressions", 1)[1].split("\n### ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    out = []
    for line in rows:
        key, message, put, sub, get, declare, _note = _cells(line)
        out.append((key.strip("`"), message.strip("`").replace("—", "-"), _names(put), _names(sub), _names(get),
                    _names(declare)))
    return out


def test_docs_key_table_is_the_code_table() -> None:
    table = [(k.pattern, k.message, k.publishers, k.subscribers, k.queriers, k.declarers) for k in KEY_TABLE]
    assert documented_keys() == table


def test_every_key_of_the_message_table_is_in_the_key_table() -> None:
    patterns = {f"bjot/<mission>/{k.pattern}" for k in KEY_TABLE}
    patterns.add("bjot/<mission>/robot/<rid>/model/<ver>/*")  # the repair get, on model_chunk's keys
    documented = set(re.findall(r"`(bjot/<mission>/[^`]*)`", WIRE_MD.split("### Key expressions", 1)[0]))
    assert documented and documented <= patterns, documented - patterns


@pytest.mark.parametrize("spec", KEY_TABLE, ids=lambda s: s.name)
def test_keys_builds_the_table_patterns(spec) -> None:  # noqa: ANN001
    keys = Keys("m1")
    values = {"rid": 3, "aid": 1, "ver": 17, "chunk": 5, "role": "robot", "id": 3}
    expected = "bjot/m1/" + PLACEHOLDER.sub(lambda m: str(values[m.group(1)]), spec.pattern)
    built = {
        "poi": keys.poi(), "status": keys.status(3), "tasks": keys.tasks(3), "event": keys.event(3),
        "knowledge": keys.knowledge(3), "model_manifest": keys.model_manifest(3, 17),
        "model_chunk": keys.model_chunk(3, 17, 5), "plan": keys.plan(1), "control": keys.control(1),
        "stop": keys.stop(),
        "metrics": keys.metrics("robot", 3), "collected": keys.collected("robot", 3), "alive": keys.alive("robot", 3),
    }[spec.name]
    assert built == expected
    assert spec.message == "-" or spec.message in {cls.TYPE_NAME for cls in wire.MESSAGE_TYPES}


def test_no_module_spells_a_key_itself() -> None:
    """Keys come from common.keys.Keys; an f-string on `keys.root` elsewhere is a second owner of a key."""
    offenders = []
    for package in ("app", "common", "edge", "robot", "scanner"):
        for path in (ROOT / package).rglob("*.py"):
            if path.name == "keys.py" and path.parent.name == "common":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if "keys.root}/" in line or '"bjot/' in line:
                    offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_documented_model_message_sizes() -> None:
    """docs/wire.md §3: manifest 271 B (302 with int8 scales) with a wall-clock version, chunk envelope 23 B."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from model_transfer import ccq_shaped

    tensors, version = ccq_shaped(), 1_765_900_000  # a robot numbers its models by wall-clock seconds
    sizes = {}
    for codec in ("fp32", "int8"):
        manifest, chunks = encode_model(tensors, codec, 1024, 3, version, source_time=float(version))
        envelopes = [len(wire.encode(c)) - len(c.payload) for c in chunks]
        sizes[codec] = (len(wire.encode(manifest)), min(envelopes), max(envelopes))
    assert sizes == {"fp32": (271, 23, 23), "int8": (302, 23, 23)}
    assert "manifest is 271 bytes (302 with int8 scales)" in " ".join(WIRE_MD.split())
    assert "Each chunk costs 23 bytes of msgpack envelope" in " ".join(WIRE_MD.split())
