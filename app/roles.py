"""The role registry: one row per role process. The CLI (a subcommand per row), the launcher (what to start,
in order, and with which arguments), `--netns` (one namespace per process, its veth shaped by the row's link)
and the report (which processes a mission has) all read this table, so a new role is its own module plus
one row here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from common.config import MissionConfig
from common.role import RoleProcess
from edge.ap import APProcess
from robot.process import RobotProcess
from scanner.process import ScannerProcess

__all__ = ["ROLES", "RoleSpec", "mission_roles", "node_name", "role_spec"]


@dataclass(frozen=True)
class RoleSpec:
    """One role: its process class, how many a mission runs, and how its process is addressed."""

    name: str
    process: type[RoleProcess]
    """built as `process(cfg, id, zenoh_options)`; it declares its liveliness token alive/<name>/<id>"""
    help: str
    count: Callable[[MissionConfig], int]
    """how many processes of this role a mission of this config has"""
    has_id: bool = True
    """several per mission, told apart by `--id I`; a single role runs as id 0 without the flag"""
    link: tuple[str, str] = ("scanner", "ap")
    """(sender, receiver) roles of the link profile that shapes this role's veth under `bjot up --netns`"""


ROLES: tuple[RoleSpec, ...] = (
    RoleSpec("scanner", ScannerProcess, "scan the map and publish the PoIs", lambda cfg: 1, has_id=False),
    RoleSpec("ap", APProcess, "run an edge access point (grouping, allocation, dispatch, model recovery)",
             lambda cfg: cfg.aps),
    RoleSpec("robot", RobotProcess, "run a rescue robot", lambda cfg: cfg.robots, link=("robot", "ap")),
)
"""In start order: the scanner, then the APs, then the robots."""


def role_spec(name: str, roles: tuple[RoleSpec, ...] = ROLES) -> RoleSpec:
    """The row of role `name`; KeyError if there is none."""
    for spec in roles:
        if spec.name == name:
            return spec
    raise KeyError(name)


def mission_roles(cfg: MissionConfig, roles: tuple[RoleSpec, ...] = ROLES) -> list[tuple[str, int]]:
    """Every (role, id) a mission of this config runs, in start order."""
    return [(spec.name, i) for spec in roles for i in range(spec.count(cfg))]


def node_name(role: str, pid: int, roles: tuple[RoleSpec, ...] = ROLES) -> str:
    """A process's name in logs and namespaces: `router`, `scanner`, `ap-0`, `robot-3`."""
    single = role == "router" or any(spec.name == role and not spec.has_id for spec in roles)
    return role if single else f"{role}-{pid}"
