"""The bus conformance suite (common.testing.bus_conformance) against both buses: `FakeBus`, and `ZenohBus` on a
real Zenoh router in this process (127.0.0.1, multicast scouting off); and FakeBus's key matcher against
zenoh.KeyExpr over every pair of the suite's key expressions and keys."""

from __future__ import annotations

from typing import Any

import pytest

from common.config import MissionConfig
from common.testing import bus_conformance as conformance
from common.testing.fakebus import FakeNetwork, key_intersects
from common.transport import ZenohBus
from common.zenoh_cli import ZenohOptions

CHECKS = [pytest.param(check, id=check.__name__.removeprefix("check_")) for check in conformance.CHECKS]


@pytest.mark.parametrize("check", CHECKS)
def test_fake_bus(check: Any) -> None:
    network = FakeNetwork()
    check(lambda cfg, role, pid: network.bus(cfg, role, pid))


@pytest.mark.integration
@pytest.mark.parametrize("check", CHECKS)
def test_zenoh_bus(check: Any, endpoint: str) -> None:
    options = ZenohOptions(connect=[endpoint])

    def make_bus(cfg: MissionConfig, role: str, pid: int) -> ZenohBus:
        return ZenohBus(cfg, role, pid, options)

    check(make_bus)


def test_fake_key_matching_is_zenohs() -> None:
    """Every pair of expressions and keys of the suite (wildcards on both sides): key_intersects says what
    zenoh.KeyExpr.intersects says."""
    exprs = [f"bjot/m/{e}" for e in (*conformance.KEY_EXPRESSIONS, *conformance.KEYS)]
    wrong = [(a, b) for a in exprs for b in exprs if key_intersects(a, b) != conformance.zenoh_intersects(a, b)]
    assert not wrong, wrong
    assert sum(conformance.zenoh_intersects(a, b) for a in exprs for b in exprs) > len(exprs)  # not all disjoint
