"""`bjot up` preparation, with and without --netns, checked without starting any process."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import app.launcher as launcher_mod
import app.netns as netns_mod
from common.config import load_config
from common.errors import InfeasibleError


def small_cfg():  # noqa: ANN201
    return load_config(overrides=["robots=2", "aps=1", "victims=4", "world.size=16", "seed=2",
                                  "allocation.algorithm=greedy", "links.wireless.bandwidth_kbps=250"])


def test_run_mission_prints_the_folder_it_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(launcher_mod.Launcher, "run", lambda self: {"mission": {}})
    monkeypatch.setattr(launcher_mod, "print_report", lambda report: None)
    launcher_mod.run_mission(small_cfg(), live=False)
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("run folder: ") and "None" not in line
    folder = Path(line.removeprefix("run folder: "))
    assert folder.is_absolute() and folder.parent == tmp_path / "runs" and (folder / "config.json").exists()


class _Stop(Exception):
    pass


def test_netns_mission_gets_the_same_preparation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """World check, run folder as output_dir, shared clock origin and config.json, also with --netns; the
    children's config (bandwidths moved to the kernel) carries the same origin and folder."""
    monkeypatch.setattr(netns_mod, "netns_available", lambda: (True, ""))
    seen: dict[str, Any] = {}

    @contextlib.contextmanager
    def fake_netns(nodes: Any, **kwargs: Any) -> Iterator[Any]:
        seen["nodes"] = [n.name for n in nodes]
        raise _Stop  # stop before any namespace or process; the preparation is done by now
        yield

    monkeypatch.setattr(netns_mod, "run_in_netns", fake_netns)
    run = tmp_path / "run"
    with pytest.raises(_Stop):
        launcher_mod.run_mission_netns(small_cfg(), run, quiet=True)
    saved = json.loads((run / "config.json").read_text())
    children = json.loads((run / "config.netns-children.json").read_text())
    assert saved["output_dir"] == str(run.resolve()) == children["output_dir"]
    assert saved["clock_origin_unix"] is not None and children["clock_origin_unix"] == saved["clock_origin_unix"]
    assert saved["links"]["wireless"]["bandwidth_kbps"] == 250 and children["links"]["wireless"]["bandwidth_kbps"] == 0
    assert seen["nodes"] == ["scanner", "ap-0", "robot-0", "robot-1"]


def test_netns_checks_the_world_before_any_namespace(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(netns_mod, "netns_available", lambda: (True, ""))
    monkeypatch.setattr(netns_mod, "run_in_netns", lambda nodes, **kw: pytest.fail("a namespace was built"))
    cfg = small_cfg().model_copy(update={"victims": 400})  # more victims than a 16 × 16 map's free cells
    with pytest.raises(InfeasibleError, match="fewer than"):
        launcher_mod.run_mission_netns(cfg, tmp_path / "run", quiet=True)


def test_up_netns_keeps_the_port_and_the_run_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[Any, ...]] = []

    def fake(cfg: Any, run_dir: Any, live: bool = False, port: int = 7447, quiet: bool = False,
             topology: str = "edge", view_sock: Any = None, spawner: str = "fork") -> dict[str, Any]:
        calls.append((run_dir, port, topology, spawner))
        return {}

    monkeypatch.setattr(launcher_mod, "run_mission_netns", fake)
    launcher_mod.run_mission(small_cfg(), run_dir=tmp_path / "r", live=False, netns=True, port=7555, quiet=True)
    launcher_mod.run_mission(small_cfg(), live=False, netns=True, quiet=True, topology="star", spawner="exec")
    assert calls == [(tmp_path / "r", 7555, "edge", "fork"), (None, 0, "star", "exec")]
