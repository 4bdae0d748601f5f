"""Who listens and who dials whom (app.topology), and the command lines `bjot up` builds from it, checked
without starting any process."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import build_parser, mission_config, role_options
from app.launcher import Launcher
from app.report import failover_section
from app.topology import DEFAULT_TOPOLOGY, check_topology, edge_dial, home_ap, servers
from common.config import load_config
from common.errors import ConfigError


def test_edge_is_the_default_and_names_are_checked() -> None:
    assert DEFAULT_TOPOLOGY == "edge"
    assert build_parser().parse_args(["up"]).topology == "edge"
    assert build_parser().parse_args(["up", "--topology", "star"]).topology == "star"
    with pytest.raises(ConfigError, match="unknown topology 'mesh'"):
        check_topology("mesh")


def test_edge_dial_rule() -> None:
    # robot i: its home AP (i mod aps) first, then every other AP in ring order
    assert [home_ap(r, 3) for r in range(7)] == [0, 1, 2, 0, 1, 2, 0]
    assert edge_dial("robot", 4, 3) == [1, 2, 0]
    assert edge_dial("robot", 5, 3) == [2, 0, 1]
    # APs peer: each dials every AP below it, so every pair has exactly one link
    assert [edge_dial("ap", a, 4) for a in range(4)] == [[], [0], [0, 1], [0, 1, 2]]
    # scanner and launcher: AP 0 first, then the others
    assert edge_dial("scanner", 0, 3) == edge_dial("launcher", 0, 3) == [0, 1, 2]
    assert servers("edge", 2) == [("ap", 0), ("ap", 1)] and servers("star", 2) == [("router", 0)]
    with pytest.raises(ConfigError):
        edge_dial("robot", 0, 0)


def _cfg():  # noqa: ANN202
    return load_config(overrides=["robots=3", "aps=2", "victims=4", "world.size=16"])


def test_launcher_command_lines_edge(tmp_path: Path) -> None:
    la = Launcher(_cfg(), tmp_path, port=17000, live=False)
    assert la.topology == "edge"
    ap0, ap1 = "tcp/127.0.0.1:17000", "tcp/127.0.0.1:17001"
    assert la._role_args("ap", 0)[-4:] == ["--mode", "router", "--listen", ap0]
    assert la._role_args("ap", 1)[-6:] == ["--mode", "router", "--listen", ap1, "--connect", ap0]
    assert la._role_args("robot", 1)[-4:] == ["--connect", ap1, "--connect", ap0]
    assert la._role_args("robot", 2)[-4:] == ["--connect", ap0, "--connect", ap1]
    assert la._role_args("scanner", 0)[-4:] == ["--connect", ap0, "--connect", ap1]
    assert la.endpoints == [ap0, ap1]


def test_launcher_command_lines_star(tmp_path: Path) -> None:
    la = Launcher(_cfg(), tmp_path, port=17010, live=False, topology="star")
    star = "tcp/127.0.0.1:17010"
    for role, pid in (("ap", 0), ("robot", 2), ("scanner", 0)):
        args = la._role_args(role, pid)
        assert "--mode" not in args and args[-2:] == ["--connect", star]
    assert la.endpoints == [star]


def test_a_router_role_dials_only_what_its_command_line_names() -> None:
    """AP 0 of the edge dials nobody: the mission's default client endpoint must not become its connect."""
    parser = build_parser()
    args = parser.parse_args(["ap", "--id", "0", "--mode", "router", "--listen", "tcp/127.0.0.1:17020"])
    cfg = mission_config(args)
    opts = role_options(args, cfg)
    assert opts.mode == "router" and opts.connect == [] and opts.listen == ["tcp/127.0.0.1:17020"]
    client = parser.parse_args(["robot", "--id", "0"])
    assert role_options(client, mission_config(client)).connect == list(cfg.zenoh.connect)


def test_failover_section_from_router_histories() -> None:
    a, b = "aaaa", "bbbb"
    metrics = {
        ("robot", 0): {"routers": [{"t_mono": 1.0, "routers": [a]}, {"t_mono": 10.2, "routers": []},
                                   {"t_mono": 10.35, "routers": [b]}]},
        ("robot", 1): {"routers": [{"t_mono": 1.0, "routers": [b]}]},  # never lost its router
        ("ap", 1): {"routers": [{"t_mono": 1.0, "routers": [a]}, {"t_mono": 10.1, "routers": []}]},  # lost a peer
    }
    faults = [{"t": 9.0, "t_mono": 10.0, "fault": "kill ap 0"}, {"t": 12.0, "fault": "restart ap 0"}]
    (section,) = failover_section(metrics, faults, launcher_routers=[{"t_mono": 0.5, "routers": [a]},
                                                                      {"t_mono": 10.05, "routers": [b]}])
    assert section["fault"] == "kill ap 0"
    assert [(m["role"], m["id"], m["reconnected_s"]) for m in section["failed_over"]] == \
        [("launcher", 0, 0.05), ("robot", 0, 0.35)]
    assert section["max_reconnected_s"] == 0.35


def test_edge_flag_applies_the_rule_and_rejects_bad_patterns() -> None:
    parser = build_parser()
    args = parser.parse_args(["robot", "--id", "4", "--aps", "3", "--edge", "tcp/ap-{}:7447"])
    opts = role_options(args, mission_config(args), "robot", 4)
    assert (opts.mode, opts.connect) == ("client", ["tcp/ap-1:7447", "tcp/ap-2:7447", "tcp/ap-0:7447"])
    args = parser.parse_args(["ap", "--id", "2", "--aps", "3", "--edge", "tcp/ap-{}:7447"])
    opts = role_options(args, mission_config(args), "ap", 2)
    assert (opts.mode, opts.listen, opts.connect) == ("router", ["tcp/0.0.0.0:7447"],
                                                      ["tcp/ap-0:7447", "tcp/ap-1:7447"])
    for bad in ("tcp/ap-0:7447", "tcp/ap-{}"):
        args = parser.parse_args(["robot", "--id", "0", "--edge", bad])
        with pytest.raises(ConfigError, match="--edge"):
            role_options(args, mission_config(args), "robot", 0)
    args = parser.parse_args(["robot", "--id", "0", "--edge", "tcp/ap-{}:7447", "--connect", "tcp/x:1"])
    with pytest.raises(ConfigError, match="drop --connect"):
        role_options(args, mission_config(args), "robot", 0)
