"""One owner per name: common.names drives config validation, CLI choices and the registries; the robot state
file has one model for its writer and its reader."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import build_parser
from common.config import load_config
from common.errors import ConfigError
from common.names import ALLOCATORS, MAP_KINDS, PATHFINDERS, RECOVERY_METHODS
from common.run_folder import robot_state_path
from common.state import LegRecord, RobotState
from edge.allocation import make_allocator


@pytest.mark.parametrize("name", ALLOCATORS)
def test_every_allocator_name_is_a_config_value_and_a_registry_entry(name: str) -> None:
    cfg = load_config(overrides=[f'allocation.algorithm="{name}"'])
    assert cfg.allocation.algorithm == name
    assert make_allocator(name) is not None


def test_config_takes_exactly_the_listed_names() -> None:
    for path, names in (("allocation.algorithm", ALLOCATORS), ("robot.pathfinder", PATHFINDERS),
                        ("world.kind", MAP_KINDS)):
        for name in names:
            load_config(overrides=[f'{path}="{name}"'])
        with pytest.raises(ConfigError):
            load_config(overrides=[f'{path}="no-such-name"'])
    assert load_config().model.recovery == list(RECOVERY_METHODS)


def test_cli_map_kind_choices_are_the_map_kinds() -> None:
    up = build_parser()._subparsers._group_actions[0].choices["up"]  # noqa: SLF001 - argparse has no public API
    action = next(a for a in up._actions if a.dest == "map_kind")
    assert tuple(action.choices) == MAP_KINDS


def test_robot_state_round_trip(tmp_path: Path) -> None:
    state = RobotState(position=(3, 4), battery=71.5, steps=12, distance=13.4, energy_used=28.5, rescued=[2, 5],
                       charges=1, legs=[LegRecord(target_id=2, start=(0, 0), goal=(3, 4), steps=5, length=5.8,
                                                  reached=True)])
    path = robot_state_path(tmp_path, 3)
    state.save(path)
    assert path == tmp_path / "state" / "robot-3.json" and not path.with_suffix(".tmp").exists()
    assert RobotState.load(path) == state
    path.write_text("{not json")
    with pytest.raises(ValueError):
        RobotState.load(path)
