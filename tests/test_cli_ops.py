"""The CLI as an operator meets it: defaults in --help, `bjot report --json` and full-width tables when piped,
one clock named in the report, refused input leaving no run folder, `bjot experiment` listing what it wrote."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from warm_cli import bjot, fresh_bjot

import app.cli as cli
from app.report import model_rounds
from experiments.output import save_figure, write_csv, write_json

# `bjot` forks each call from a warm interpreter (tests/warm_cli.py); the whole mission runs in a fresh one.


def test_help_shows_defaults_and_exit_codes() -> None:
    up = bjot("up", "--help").stdout
    for needle in ("(default 6)", "(default 48)", "default 0: free ones", "(default mhdqn)", "143 SIGTERM",
                   "129 SIGHUP", "--view-port"):
        assert needle in " ".join(up.split()), needle
    experiment = " ".join(bjot("experiment", "--help").stdout.split())
    assert "(default: out)" in experiment
    top = " ".join(bjot("--help").stdout.split())
    assert "(default: INFO)" in top
    view = bjot("view", "--help").stdout
    assert "--view-port" in view and "--port" not in view.replace("--view-port", "")


def test_refused_map_leaves_no_run_folder(tmp_path: Path) -> None:
    (tmp_path / "bad.npy").write_bytes(b"garbage")
    run = tmp_path / "run"
    out = bjot("up", "--map", str(tmp_path / "bad.npy"), "--no-live", "--no-view", "--run-dir", str(run))
    assert out.returncode == 2 and "corrupt" in out.stderr, out.stderr
    assert not run.exists()
    out = bjot("up", "--map", str(tmp_path / "bad.npy"), "--no-live", "--no-view", cwd=tmp_path)
    assert out.returncode == 2 and not (tmp_path / "runs").exists(), "no default runs/<time>-<mission> either"
    np.save(tmp_path / "walls.npy", np.ones((16, 16), dtype=np.uint8))
    out = bjot("collect", "--map", str(tmp_path / "walls.npy"), "--no-live", "--no-view", "--run-dir", str(run),
               "--connect", "tcp/127.0.0.1:1")
    assert out.returncode == 2 and not run.exists(), out.stderr


def test_model_versions_read_as_rounds_per_robot() -> None:
    models = [{"robot": 3, "version": 1_798_080_700}, {"robot": 3, "version": 1_798_080_594},
              {"robot": 0, "version": 1_798_080_600}]
    assert model_rounds(models) == {(3, 1_798_080_594): 1, (3, 1_798_080_700): 2, (0, 1_798_080_600): 1}


def test_experiment_lists_every_file_it_wrote(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """Through the writers (CSV, JSON, PNG) and beside them (any other file new in the folder)."""
    def tiny(out: Path, quick: bool = False) -> Path:
        from experiments.output import plt

        write_csv(out / "t.csv", [{"a": 1}])
        write_json(out / "t.json", {"a": 1})
        fig, ax = plt.subplots()
        ax.plot([0, 1])
        save_figure(fig, out / "t.png")
        (out / "extra.txt").write_text("written without the helpers")
        return out / "t.csv"

    module = type(sys)("tiny_experiment")
    module.run = tiny  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "tiny_experiment", module)
    monkeypatch.setitem(cli.EXPERIMENTS, "tiny", ("tiny_experiment", "run"))
    (tmp_path / "old.csv").write_text("from an earlier run")
    assert cli.main(["experiment", "tiny", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr()
    listed = [Path(line.strip()) for line in out.out.splitlines() if line.startswith("  ")]
    assert sorted(p.name for p in listed) == ["extra.txt", "t.csv", "t.json", "t.png"], out.out
    assert all(p.is_absolute() and p.exists() for p in listed)
    assert "wrote 4 files" in out.out and "running, output in" in out.err


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("ops") / "run"
    out = fresh_bjot("up", "--robots", "2", "--aps", "1", "--victims", "6", "--map-size", "20", "--allocator", "greedy",
               "--pathfinder", "astar-replan", "--set", "timeout_s=300", "--no-live", "--no-view",
               "--run-dir", str(run), timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    return run


@pytest.mark.integration
@pytest.mark.slow  # a whole mission (finished_run)
def test_report_json_and_full_width_when_piped(finished_run: Path) -> None:
    out = bjot("report", str(finished_run), "--json")
    assert out.returncode == 0
    assert json.loads(out.stdout) == json.loads((finished_run / "report.json").read_text())
    tables = bjot("report", str(finished_run)).stdout  # piped: no terminal width to cut to
    assert "…" not in tables, [line for line in tables.splitlines() if "…" in line]
    assert "rescued" in tables and "made at (s since launch)" in tables


@pytest.mark.integration
@pytest.mark.slow  # a whole mission (finished_run)
def test_plan_times_are_seconds_since_launch(finished_run: Path) -> None:
    """The AP's own clock starts when its process does, after the launcher's: the report gives both, and the
    since-launch one is the page's (timeline.jsonl `t`) clock."""
    report = json.loads((finished_run / "report.json").read_text())
    plan = report["allocation"]["plans"][0]
    assert plan["made_since_launch_s"] >= plan["made_at_s"] >= 0
    records = [json.loads(line) for line in (finished_run / "timeline.jsonl").read_text().splitlines()]
    heard = next(r["t"] for r in records if r["k"] == "plan" and r["v"] == plan["version"])
    # the launcher hears the plan after it is made, on the same clock: never before, and not long after
    assert plan["made_since_launch_s"] - 0.5 <= heard <= plan["made_since_launch_s"] + 30
