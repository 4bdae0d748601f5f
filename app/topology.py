"""Who listens and who dials whom, per topology: the one rule `bjot up`, `--netns` and the deploy files follow.

``edge`` (the default, as the paper draws it): every AP process opens its Zenoh session in router mode
and listens; AP routers peer with each other (AP ``a`` dials every AP below it, so each pair has one
link and any AP can die without splitting the others); a robot dials its *home* AP first (robot ``i``
-> AP ``i mod aps``) and every other AP after it in ring order, so when its AP dies its Zenoh client
reconnects to the next AP's router; the scanner and the launcher dial AP 0 first, then the others.
Robots learn their group only after grouping, so the home AP is a fixed rule of the ids, known before
any process starts; the group a robot gets may be another AP's, and Zenoh's routing between the AP
routers carries that traffic (one cable hop). There is no central router.

Secured (``bjot up --secure``, the secured compose and Kubernetes files): each site's router is a process of
its own (``bjot router``, with that site's router certificate), and the AP is a client of it, dialling its own
site's router first and the others after it in ring order (`ap_client_dial`), under the AP's access rules: an
AP's credentials are an AP client's, never a router's (docs/security.md).

``star``: one router (``bjot router``), every role a client of it (simple; a single point of failure).
"""

from __future__ import annotations

from typing import Literal

from common.errors import ConfigError

Topology = Literal["edge", "star"]
TOPOLOGIES: tuple[Topology, ...] = ("edge", "star")
DEFAULT_TOPOLOGY: Topology = "edge"


def check_topology(name: str) -> Topology:
    """`name` as a Topology; ConfigError naming the choices otherwise."""
    if name not in TOPOLOGIES:
        raise ConfigError(f"unknown topology {name!r}: choose one of {', '.join(TOPOLOGIES)}")
    return name  # type: ignore[return-value]


def home_ap(robot: int, aps: int) -> int:
    """The AP whose router robot `robot` dials first (its radio's AP): `robot mod aps`."""
    return robot % aps


def edge_dial(role: str, pid: int, aps: int) -> list[int]:
    """The AP ids whose routers process (`role`, `pid`) dials in the edge topology, first preferred.

    An AP dials the APs below it (router peering); a robot its home AP, then the rest in ring order; any
    other process (scanner, launcher) AP 0, then the rest."""
    if aps < 1:
        raise ConfigError(f"the edge topology needs at least one AP, got {aps}")
    if role == "ap":
        return list(range(pid))
    first = home_ap(pid, aps) if role == "robot" else 0
    return [(first + k) % aps for k in range(aps)]


def ap_client_dial(ap: int, aps: int) -> list[int]:
    """The site routers an AP dials where its site's router is a process of its own (the secured edge): its own
    site's first, then the rest in ring order."""
    if aps < 1:
        raise ConfigError(f"the edge topology needs at least one AP, got {aps}")
    return [(ap + k) % aps for k in range(aps)]


def servers(topology: Topology, aps: int) -> list[tuple[str, int]]:
    """The processes that listen, started (and waited for) before any other: the router, or every AP."""
    return [("router", 0)] if topology == "star" else [("ap", a) for a in range(aps)]
