"""`common.transport.send_cell`: the shared radio cell a process sends in (links.wireless.cell_kbps): a robot in its
home AP's cell, up; an AP in its own, down; nobody on a link without a cell, nor on a link that is not the radio."""

from __future__ import annotations

from pathlib import Path

from common.config import load_config
from common.transport import send_cell


def test_a_robot_sends_up_in_its_home_aps_cell_and_an_ap_down_in_its_own(tmp_path: Path) -> None:
    cfg = load_config(overrides=["aps=2", "robots=5", "links.wireless.cell_kbps=1000"]).model_copy(
        update={"output_dir": str(tmp_path)})
    radio = cfg.link_for("robot", "ap")
    assert send_cell(cfg, "robot", 3, radio) == tmp_path / "cells" / f"{radio}-ap1-up.cell"  # 3 mod 2 aps
    assert send_cell(cfg, "robot", 4, radio) == tmp_path / "cells" / f"{radio}-ap0-up.cell"
    assert send_cell(cfg, "ap", 1, cfg.link_for("ap", "robot")) == tmp_path / "cells" / f"{radio}-ap1-down.cell"
    assert send_cell(cfg, "ap", 1, cfg.link_for("ap", "ap")) is None  # the cable between APs is no cell
    assert send_cell(cfg, "scanner", 0, radio) is None


def test_no_cell_without_cell_kbps() -> None:
    cfg = load_config(overrides=["aps=2", "links.wireless.cell_kbps=0"])
    assert send_cell(cfg, "robot", 1, cfg.link_for("robot", "ap")) is None
