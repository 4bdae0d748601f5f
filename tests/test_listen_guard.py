"""Issue 24, one loopback guard for every door: `--listen`, `--cfg listen/...`, a Zenoh config file, `--mode peer`
or `router` for any role all end in one built config, and that config's endpoints are what is checked and what
"ready on" names. The checks run on the options (pure); three real `bjot` processes check the doors the issue found
open (each refused with exit 2 before any session is opened)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import warm_cli

from app.cli import router_listen_checked
from common.errors import ConfigError
from common.ports import free_port
from common.zenoh_cli import ZenohOptions

ROOT = Path(__file__).resolve().parents[1]


def opts(mode: str, listen: list[str] = (), extra: list[str] = (), config_file: str | None = None) -> ZenohOptions:
    o = ZenohOptions(mode=mode)
    o.listen, o.extra, o.config_file = list(listen), list(extra), config_file
    return o


def test_nothing_set_is_loopback_for_routers_and_peers() -> None:
    assert router_listen_checked(opts("router"), False) == ["tcp/127.0.0.1:7447"]  # Zenoh's own: every address
    assert router_listen_checked(opts("peer"), False) == ["tcp/127.0.0.1:0"]
    assert router_listen_checked(opts("client"), False) == []  # a client listens on nothing


@pytest.mark.parametrize("mode", ["router", "peer"])
def test_a_cfg_listen_is_checked_like_listen(mode: str) -> None:
    for extra in (['listen/endpoints:["tcp/0.0.0.0:7999"]'], ['listen:{endpoints:["tcp/0.0.0.0:7999"]}'],
                  ['listen/endpoints:{router:["tcp/0.0.0.0:7999"],peer:["tcp/0.0.0.0:7999"]}']):
        with pytest.raises(ConfigError, match="refusing to listen on tcp/0.0.0.0:7999"):
            router_listen_checked(opts(mode, extra=extra), False)
    # a --cfg listen beats --listen in Zenoh's config: it is what is checked, and what is then listened on
    o = opts(mode, listen=["tcp/127.0.0.1:7001"], extra=['listen/endpoints:["tcp/0.0.0.0:7999"]'])
    with pytest.raises(ConfigError):
        router_listen_checked(o, False)
    o = opts(mode, extra=['listen/endpoints:["tcp/0.0.0.0:7999"]', "scouting/gossip/enabled:false"])
    assert router_listen_checked(o, True) == ["tcp/0.0.0.0:7999"]  # --insecure said out loud
    assert o.listen == ["tcp/0.0.0.0:7999"] and o.extra == ["scouting/gossip/enabled:false"]  # folded in once


def test_a_config_file_listen_is_checked(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{listen: {endpoints: ["tcp/0.0.0.0:7998"]}}')
    with pytest.raises(ConfigError, match="tcp/0.0.0.0:7998"):
        router_listen_checked(opts("peer", config_file=str(f)), False)


def bjot(*args: str) -> subprocess.CompletedProcess:
    return warm_cli.bjot(*args, timeout=90, cwd=ROOT)  # a process of its own, forked from a warm interpreter


def test_the_issues_side_doors_are_shut_in_real_processes() -> None:
    mission = ["--mission", "lg1", "--robots", "2", "--aps", "1", "--victims", "4", "--map-size", "16"]
    cfg = f'listen/endpoints:["tcp/0.0.0.0:{free_port()}"]'
    for args in (["router", "--cfg", cfg],
                 ["ap", "--id", "0", *mission, "--mode", "router", "--cfg", cfg],
                 ["robot", "--id", "0", *mission, "--mode", "peer", "--listen", f"tcp/0.0.0.0:{free_port()}"]):
        done = bjot(*args)
        out = done.stdout + done.stderr
        assert done.returncode == 2 and "refusing to listen on tcp/0.0.0.0" in out, (args, out)
        assert "Traceback" not in out and "ready on" not in out
