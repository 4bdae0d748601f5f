"""The scanner process: owns the ground-truth map, 'scans' it, publishes the PoI message, and
answers late joiners from a queryable on the same key."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from common import wire
from common.config import MissionConfig
from common.errors import ConfigError
from common.role import RoleProcess
from common.signing import MissionSigning
from common.transport import Bus
from common.world import build_world, scan_pois

log = logging.getLogger("bjot.scanner")


class ScannerProcess(RoleProcess):
    role = "scanner"

    def __init__(self, cfg: MissionConfig, pid: int, bus: Bus, republish_s: float = 2.0,
                 clock: Callable[[], float] | None = None) -> None:
        super().__init__(cfg, pid, bus, clock=clock)
        self.world = build_world(cfg)
        self.poi = scan_pois(self.world)
        self.republish_s = republish_s
        self.published = 0
        self.queries_answered = 0
        self._next_publish = 0.0

    def use_signing(self, signing: MissionSigning | None) -> None:
        """As a role, and in a secured mission the PoI set goes out signed with the scanner's key (published and
        served alike): the APs and robots take no other."""
        super().use_signing(signing)
        if signing is None or signing.scanner_public is None:
            return  # plain, or a config written before the PoI set was signed
        if signing.private is None:
            raise ConfigError("the scanner's config holds no signing key of its own (a secured mission's APs and "
                              "robots take only its signed PoI set)")
        self.poi = signing.sign_poi(self.poi, self.keys.poi())

    def setup(self) -> None:
        self.bus.serve(self.keys.poi(), self._answer, receiver="robot")
        log.info("scanned %dx%d map: %d victims, %d stations", self.world.width, self.world.height,
                 len(self.world.victims), len(self.world.stations))

    def _answer(self, key: str, payload: bytes | None) -> list[tuple[str, Any]]:
        self.queries_answered += 1
        return [(self.keys.poi(), self.poi)]

    def tick(self) -> bool:
        # A few repeats cover a subscriber that joined a moment late; the queryable covers the rest.
        now = self.clock()
        if self.published < 3 and now >= self._next_publish:
            self.bus.publish(self.keys.poi(), self.poi, receiver="ap")
            self.published += 1
            self._next_publish = now + self.republish_s
        return False

    def counters(self) -> dict[str, Any]:
        return {"poi_bytes": len(wire.encode(self.poi)), "published": self.published,
                "queries_answered": self.queries_answered}
