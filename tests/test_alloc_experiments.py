"""The allocation experiments: map path lengths, plan execution, statistics, and (slow) the CSV/PNG outputs."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from common.world import distance_field
from edge.allocation import Allocation, make_allocator, problem_from_world
from experiments import alloc as E


@pytest.fixture(scope="module")
def world():
    return E.make_world(0, 16, 3)


def test_map_paths_match_distance_fields(world) -> None:
    paths = E.MapPaths(world.grid)
    a, b = world.robot_starts[0], world.victims[3]
    length, moves, ok = paths.leg(a, b)
    assert ok and moves >= 1
    assert length == pytest.approx(distance_field(world.grid, [tuple(a)])[b[1], b[0]])
    cost = paths.cost_model(E.world_points(world))
    assert cost.cost(a, b) == pytest.approx(length)


def test_travel_and_execution(world) -> None:
    paths = E.MapPaths(world.grid)
    p = E._path_problem(world, paths)
    alloc = make_allocator("greedy").allocate(p)
    assert E.travel_on_map(paths, p, alloc) == pytest.approx(alloc.total_cost)
    ex = E.execute_on_map(paths, world, p, alloc)
    assert ex.failed == 0 and ex.reached == sum(len(s) for s in alloc.sequences)
    # A plan that ignores the battery fails, and the walk goes on (no hang).
    eu = problem_from_world(world)
    bad = Allocation("x", [list(range(16)), [], []], [0.0, 0.0, 0.0])
    ex2 = E.execute_on_map(paths, world, eu, bad)
    assert ex2.failed > 0 and ex2.reached + ex2.failed == 16 and 0 < ex2.success_rate < 1


def test_confidence_interval() -> None:
    m, hw = E.confidence_interval([1.0, 2.0, 3.0])
    assert m == 2.0 and hw == pytest.approx(4.303 * 1.0 / np.sqrt(3))
    assert E.confidence_interval([5.0]) == (5.0, 0.0)


def test_fig4b_rows_for_the_classical_baselines() -> None:
    rows = E.fig4b_rows(True, 2, (12,), n_robots=3, algorithms=("auction", "behavior", "nn2opt"))
    assert len(rows) == 6 and all(r["feasible"] for r in rows)
    summary = E._ci_table(rows, "victims", "algorithm", "travel")
    assert set(summary) == {"auction", "behavior", "nn2opt"}


@pytest.mark.slow
def test_experiment_outputs(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    # What is checked is the files each experiment writes, not how well MHDQN learns (test_alloc_mhdqn.py): each
    # allocation trains its own net on 2,000 decisions instead of --quick's 16,000.
    monkeypatch.setattr(E, "allocation_steps", lambda quick: 2_000)
    p = E.run_fig4b(tmp_path, quick=True, seeds=2, victim_counts=(24,))
    rows = list(csv.DictReader(p.open()))
    assert {r["algorithm"] for r in rows} == set(E.FIG4B_ALGORITHMS)
    assert (tmp_path / "fig4b.png").stat().st_size > 0
    assert "gap_to_ortools" in json.loads((tmp_path / "fig4b.json").read_text())
    t = E.run_table1(tmp_path, quick=True, seeds=1, b_values=(0.2,))
    assert (tmp_path / "table1.png").exists() and list(csv.DictReader(t.open()))
    a = E.run_fig4a(tmp_path, quick=True, seeds=1, victim_counts=(12, 24), robot_counts=(3,))
    assert (tmp_path / "fig4a.png").exists() and len(list(csv.DictReader(a.open()))) == 2
    f = E.fig3_rows(True, 1, robot_counts=(2,), n_victims=8, total=3000)
    assert f[1]["mhdqn_n2"]["plateau_reward"] == f[1]["mhdqn_n2"]["plateau_reward"]  # not NaN
