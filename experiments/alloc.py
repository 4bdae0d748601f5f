"""Allocation experiments of the paper: Fig. 3, Fig. 4(a), Fig. 4(b) and Table I.

Each `run_*(out_dir, quick=False, seeds=N)` writes ``DIR/NAME.csv``, ``DIR/NAME.png`` and a
``DIR/NAME.json`` summary, and returns the CSV path.

- fig3: average reward per agent (per step, per episode) vs training episodes, MHDQN vs the
  single-head DQN, N_r = 4, 6, 8, 48 victims, n_cs = N_r, b_re = 20 %.
- fig4a: targets (victims + stations) per robot in MHDQN's allocation vs victims 24…120, N_r 4/6/8.
- fig4b: total travel distance vs victims for MHDQN ("mhdqn": rollout with Q-ties broken by travel and
  a 2-opt polish of each robot's victims; "mhdqn-raw": the plain argmax rollout of the same net), auction,
  behavior-based, NN + 2-opt and OR-Tools, N_r = 6, mean and 95 % confidence interval over seeds.
- table1: b_re 10…40 %: MHDQN allocates on Euclidean costs with that buffer; the robots then
  walk the plan on the map (true path lengths, true U[10, 20] rescue costs): success rate of
  reaching the PoIs and total steps (Fail when a PoI was not reached).

Travel on the map comes from a pathfinder (`MapPaths`): A* on the true map by default; "ccq"
rolls a CCQ checkpoint out instead (`policy.ccq_pathfinder.rollout_path`), the paper's setting.
Allocators that train on path lengths ("after further training", Fig. 4) get a `MatrixCost` of
the same pathfinder's lengths. Computation is pure; only `_write_*` and `run_*` touch files.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.pathfinding import astar
from common.world import FULL_ENERGY, World, generate_map, load_map, place_pois
from edge.allocation import (
    Allocation,
    AllocationProblem,
    MatrixCost,
    check_feasible,
    make_allocator,
    problem_from_world,
)
from edge.allocation.env import AllocationEnv, EnvConfig
from edge.allocation.mhdqn import DQNAllocator, MHDQNTrainConfig, Trainer, plateau, rollout, smooth
from experiments.output import plt, save_figure, write_csv, write_json
from policy.ccq import load_checkpoint
from policy.ccq_pathfinder import DEFAULT_CHECKPOINTS, rollout_path

MAP_SIZE = 48
MAP_KIND = "rubble"
VICTIM_COUNTS = (24, 48, 72, 96, 120)
ROBOT_COUNTS = (4, 6, 8)
B_RE_VALUES = (0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40)
FIG4B_ALGORITHMS = ("mhdqn", "mhdqn-raw", "mhdqn-travel", "auction", "behavior", "nn2opt", "ortools")


# --------------------------------------------------------------------------- worlds and paths


def make_world(seed: int, n_victims: int, n_robots: int, n_stations: int | None = None,
               size: int = MAP_SIZE, kind: str = MAP_KIND, grid: np.ndarray | None = None,
               maps: Sequence[str] | None = None, corner_cutting: bool = False) -> World:
    """A seeded map with PoIs (n_cs = N_r unless given); with `maps`, the user's map `maps[seed % len]`; the World
    keeps the move rule `corner_cutting`."""
    if grid is None and maps:
        grid = load_map(maps[seed % len(maps)])
    g = generate_map(kind, size, seed) if grid is None else grid
    return place_pois(g, n_victims, n_robots if n_stations is None else n_stations, n_robots, seed,
                      corner_cutting=corner_cutting)


@dataclass
class MapPaths:
    """Path lengths on a map from a pathfinder: "astar" (full-map A*) or "ccq" (a CCQ rollout), under the move rule
    `corner_cutting`."""

    grid: np.ndarray
    pathfinder: str = "astar"
    checkpoint: str | None = None
    corner_cutting: bool = False
    _cache: dict[tuple[tuple[int, int], tuple[int, int]], tuple[float, int, bool]] = field(default_factory=dict)
    _weights: Any = None

    def leg(self, a: Sequence[float], b: Sequence[float]) -> tuple[float, int, bool]:
        """(length, moves, reached) from a to b."""
        ka = (int(round(a[0])), int(round(a[1])))
        kb = (int(round(b[0])), int(round(b[1])))
        key = (ka, kb)
        if key not in self._cache:
            self._cache[key] = self._compute(ka, kb)
        return self._cache[key]

    def _compute(self, a: tuple[int, int], b: tuple[int, int]) -> tuple[float, int, bool]:
        if a == b:
            return 0.0, 0, True
        if self.pathfinder == "astar":
            res = astar(self.grid, a, b, corner_cutting=self.corner_cutting)
            return (res.length, len(res.path) - 1, True) if res.found else (math.inf, 0, False)
        if self.pathfinder == "ccq":
            if self._weights is None:
                self._weights, _ = load_checkpoint(self.checkpoint or DEFAULT_CHECKPOINTS["ccq"])
            h, w = self.grid.shape
            path, length, reached = rollout_path(self._weights, self.grid, a, b, 10 * FULL_ENERGY, 4 * (w + h),
                                                 corner_cutting=self.corner_cutting)
            return (length, len(path) - 1, reached) if reached else (math.inf, len(path) - 1, False)
        raise ValueError(f"unknown pathfinder {self.pathfinder!r} (astar or ccq)")

    def cost_model(self, points: np.ndarray) -> MatrixCost:
        """A `MatrixCost` of this pathfinder's lengths between `points` (for training on path lengths)."""
        if self.pathfinder == "astar":  # identical to A* lengths, one Dijkstra field per point
            return MatrixCost.from_grid(self.grid, points, corner_cutting=self.corner_cutting)
        return MatrixCost.from_function(points, lambda a, b: self.leg(a, b)[0], symmetric=False)


def world_points(world: World) -> np.ndarray:
    return np.concatenate([world.victims, world.stations, world.robot_starts])


def robot_travel_on_map(paths: MapPaths, problem: AllocationProblem, allocation: Allocation) -> list[float]:
    """Each robot's path length walking its sequence from its position."""
    targets = problem.targets()
    out = []
    for r, seq in enumerate(allocation.sequences):
        here, total = problem.robot_positions[r], 0.0
        for t in seq:
            total += paths.leg(here, targets[t])[0]
            here = targets[t]
        out.append(total)
    return out


def travel_on_map(paths: MapPaths, problem: AllocationProblem, allocation: Allocation) -> float:
    """Total path length of every robot walking its sequence from its position."""
    return sum(robot_travel_on_map(paths, problem, allocation))


def makespan_on_map(paths: MapPaths, problem: AllocationProblem, allocation: Allocation) -> float:
    """When the last victim is reached: the longest robot's path length plus its rescues (one unit of rescue
    energy = one step of time; charging counts as instant, as in the allocation environment)."""
    walks = robot_travel_on_map(paths, problem, allocation)
    return max((walk + sum(problem.rescue_of(t) for t in seq if t < problem.n_victims)
                for walk, seq in zip(walks, allocation.sequences, strict=True)), default=0.0)


@dataclass
class Execution:
    reached: int = 0
    failed: int = 0
    steps: int = 0

    @property
    def success_rate(self) -> float:
        n = self.reached + self.failed
        return self.reached / n if n else 1.0


def execute_on_map(paths: MapPaths, world: World, problem: AllocationProblem, allocation: Allocation) -> Execution:
    """Walk each plan on the map with true path lengths and true rescue costs (paper, Table I).

    A PoI is reached if the battery covers the path (and, for a victim, the rescue); if not, it is a
    failure and the robot goes on with the battery the allocator predicted there (the paper's rule).
    """
    out = Execution()
    targets = problem.targets()
    dist = problem.distances()
    v = problem.n_victims
    for r, seq in enumerate(allocation.sequences):
        here, row = problem.robot_positions[r], problem.robot_row(r)
        real = predicted = float(problem.robot_energy[r])
        for t in seq:
            length, moves, ok = paths.leg(here, targets[t])
            need = length + (world.rescue_cost(t) if t < v else 0.0)
            predicted = problem.full_energy if t >= v else predicted - float(dist[row, t]) - problem.rescue_of(t)
            if ok and real - need >= 0.0:
                out.reached += 1
                real = problem.full_energy if t >= v else real - need
            else:
                out.failed += 1
                real = predicted
            out.steps += moves
            here, row = targets[t], t
    return out


# --------------------------------------------------------------------------- training presets


def train_config(quick: bool, total: int | None = None) -> MHDQNTrainConfig:
    """The paper's schedule (ε over 100k decisions) in full runs; a shorter one with --quick."""
    if quick:
        return MHDQNTrainConfig(total_steps=total or 24_000, eps_decay_steps=int(0.8 * (total or 24_000)))
    return MHDQNTrainConfig(total_steps=total or 120_000, eps_decay_steps=min(100_000, int(0.85 * (total or 120_000))))


def allocation_steps(quick: bool) -> int:
    """Decisions per MHDQN training inside fig4/table1 (each allocation trains its own net)."""
    return 16_000 if quick else 48_000


def make_named(name: str, quick: bool, seed: int) -> Any:
    if name in ("mhdqn", "mhdqn-raw", "dqn"):
        cfg = train_config(quick, allocation_steps(quick))
        return DQNAllocator(multi_head=name != "dqn", config=cfg, polish=name == "mhdqn", seed=seed)
    if name == "mhdqn-travel":
        cfg = train_config(quick, allocation_steps(quick))
        return make_allocator(name, config=cfg, seed=seed, search_seconds=2.0 if quick else 10.0)
    if name == "ortools":
        return make_allocator("ortools", time_limit_s=2.0 if quick else 5.0)
    if name == "nn2opt":
        return make_allocator("nn2opt", time_limit_s=2.0 if quick else 10.0)
    return make_allocator(name)


# --------------------------------------------------------------------------- fig3


def fig3_rows(quick: bool, seeds: int, robot_counts: Sequence[int] = ROBOT_COUNTS, n_victims: int = 48,
              total: int | None = None, mask: str | None = None, maps: Sequence[str] | None = None,
              corner_cutting: bool = False) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    summary: dict[str, Any] = {}
    cfg = train_config(quick, total)
    if mask is not None:
        cfg = MHDQNTrainConfig(**{**cfg.__dict__, "mask": mask})
    for n in robot_counts:
        for alg, multi in (("mhdqn", True), ("dqn", False)):
            plateaus = []
            for seed in range(seeds):
                world = make_world(seed, n_victims, n, maps=maps, corner_cutting=corner_cutting)
                env = AllocationEnv(world.victims, world.stations, n, n_envs=cfg.n_envs,
                                    config=EnvConfig(b_re=0.2, rescue="uniform"),
                                    extent=(world.width, world.height), seed=seed)
                trainer = Trainer(env, multi_head=multi, config=cfg, seed=seed)
                res = trainer.train()
                hist = res.history
                sm = smooth(np.array([h["reward"] for h in hist]), 100)
                for h, s in zip(hist, sm, strict=True):
                    rows.append({"n_robots": n, "algorithm": alg, "seed": seed, "episode": h["episode"],
                                 "decisions": h["decisions"], "wall_s": round(h["wall_s"], 3),
                                 "reward": round(h["reward"], 3), "reward_smooth": round(float(s), 3),
                                 "epsilon": round(h["epsilon"], 4)})
                pl = plateau(hist, window=100)
                pl["greedy_reward"] = trainer.greedy_reward(32)
                pl["train_s"] = res.wall_s
                pl["updates"] = res.updates
                plateaus.append(pl)
            summary[f"{alg}_n{n}"] = {
                "plateau_reward": float(np.mean([p["final"] for p in plateaus])),
                "greedy_reward": float(np.mean([p["greedy_reward"] for p in plateaus])),
                "plateau_episode": float(np.mean([p["episode"] for p in plateaus])),
                "plateau_wall_s": float(np.mean([p["wall_s"] for p in plateaus])),
                "train_s": float(np.mean([p["train_s"] for p in plateaus])),
                "updates": int(np.mean([p["updates"] for p in plateaus])),
                "seeds": seeds,
            }
    return rows, summary


def run_fig3(out_dir: str | Path, quick: bool = False, seeds: int = 1, robot_counts: Sequence[int] = ROBOT_COUNTS,
             mask: str | None = None, maps: Sequence[str] | None = None, corner_cutting: bool = False, **_: Any
             ) -> Path:
    rows, summary = fig3_rows(quick, seeds, robot_counts, mask=mask, maps=maps, corner_cutting=corner_cutting)
    out = Path(out_dir)
    path = write_csv(out / "fig3.csv", rows)
    write_json(out / "fig3.json", summary)
    _plot_fig3(out / "fig3.png", rows)
    return path


# --------------------------------------------------------------------------- fig4a / fig4b


def _path_problem(world: World, paths: MapPaths, b_re: float = 0.2) -> AllocationProblem:
    return problem_from_world(world, b_re=b_re, cost=paths.cost_model(world_points(world)))


def fig4a_rows(quick: bool, seeds: int, victim_counts: Sequence[int] = VICTIM_COUNTS,
               robot_counts: Sequence[int] = ROBOT_COUNTS, pathfinder: str = "astar",
               maps: Sequence[str] | None = None, corner_cutting: bool = False) -> list[dict[str, Any]]:
    rows = []
    for n in robot_counts:
        for v in victim_counts:
            for seed in range(seeds):
                world = make_world(seed, v, n, maps=maps, corner_cutting=corner_cutting)
                paths = MapPaths(world.grid, pathfinder, corner_cutting=world.corner_cutting)
                problem = _path_problem(world, paths)
                alloc = make_named("mhdqn", quick, seed).allocate(problem, seed=seed)
                per_robot = alloc.tasks_per_robot()
                victims = alloc.tasks_per_robot(v)
                rows.append({"n_robots": n, "victims": v, "seed": seed,
                             "tasks_per_robot": float(np.mean(per_robot)),
                             "victims_per_robot": float(np.mean(victims)),
                             "stations_per_robot": float(np.mean(per_robot) - np.mean(victims)),
                             "unassigned": len(alloc.unassigned), "feasible": not check_feasible(problem, alloc),
                             "train_s": round(alloc.info.get("train_s", 0.0), 2)})
    return rows


def run_fig4a(out_dir: str | Path, quick: bool = False, seeds: int = 1, victim_counts: Sequence[int] | None = None,
              robot_counts: Sequence[int] = ROBOT_COUNTS, pathfinder: str = "astar",
              maps: Sequence[str] | None = None, corner_cutting: bool = False, **_: Any) -> Path:
    counts = victim_counts or ((24, 72, 120) if quick else VICTIM_COUNTS)
    rows = fig4a_rows(quick, seeds, counts, robot_counts, pathfinder, maps, corner_cutting=corner_cutting)
    out = Path(out_dir)
    path = write_csv(out / "fig4a.csv", rows)
    write_json(out / "fig4a.json", _linear_fits(rows))
    _plot_fig4a(out / "fig4a.png", rows)
    return path


def fig4b_rows(quick: bool, seeds: int, victim_counts: Sequence[int] = VICTIM_COUNTS, n_robots: int = 6,
               algorithms: Sequence[str] = FIG4B_ALGORITHMS, pathfinder: str = "astar",
               maps: Sequence[str] | None = None, corner_cutting: bool = False) -> list[dict[str, Any]]:
    rows = []
    for v in victim_counts:
        for seed in range(seeds):
            world = make_world(seed, v, n_robots, maps=maps, corner_cutting=corner_cutting)
            paths = MapPaths(world.grid, pathfinder, corner_cutting=world.corner_cutting)
            problem = _path_problem(world, paths)
            mh: DQNAllocator | None = None
            for name in algorithms:
                t0 = time.perf_counter()
                if name == "mhdqn-raw" and mh is not None:
                    # The same trained net, plain argmax rollout: no tie-break by travel, no 2-opt polish.
                    alloc = rollout(mh.trainer, problem)
                    alloc.algorithm = "mhdqn-raw"
                    took = 0.0
                else:
                    allocator = make_named(name, quick, seed)
                    alloc = allocator.allocate(problem, seed=seed)
                    took = time.perf_counter() - t0
                    if name == "mhdqn":
                        mh = allocator
                problems = check_feasible(problem, alloc)
                rows.append({"victims": v, "seed": seed, "algorithm": name,
                             "travel": round(travel_on_map(paths, problem, alloc), 2),
                             "makespan": round(makespan_on_map(paths, problem, alloc), 2),
                             "unassigned": len(alloc.unassigned), "feasible": not problems,
                             "duplicates": int(alloc.info.get("duplicates", 0)), "seconds": round(took, 2)})
    return rows


def run_fig4b(out_dir: str | Path, quick: bool = False, seeds: int = 3, victim_counts: Sequence[int] | None = None,
              algorithms: Sequence[str] = FIG4B_ALGORITHMS, pathfinder: str = "astar",
              maps: Sequence[str] | None = None, corner_cutting: bool = False, **_: Any) -> Path:
    counts = victim_counts or ((24, 72, 120) if quick else VICTIM_COUNTS)
    rows = fig4b_rows(quick, max(2, seeds), counts, algorithms=algorithms, pathfinder=pathfinder, maps=maps,
                      corner_cutting=corner_cutting)
    return write_fig4b(out_dir, rows)


def write_fig4b(out_dir: str | Path, rows: list[dict[str, Any]]) -> Path:
    """CSV, JSON (mean, 95 % CI per algorithm and victim count; gap to OR-Tools) and PNG of fig4b rows."""
    out = Path(out_dir)
    path = write_csv(out / "fig4b.csv", rows)
    summary = _ci_table(rows, "victims", "algorithm", "travel")
    curves = dict(summary)
    has_makespan = all("makespan" in r for r in rows)
    spans = _ci_table(rows, "victims", "algorithm", "makespan") if has_makespan else {}
    if "ortools" in summary:
        summary["gap_to_ortools"] = {
            g: {x: series[x]["mean"] / summary["ortools"][x]["mean"] - 1.0 for x in series if x in summary["ortools"]}
            for g, series in curves.items() if g != "ortools"}
        summary["gap_to_ortools_ci"] = _gap_table(rows, "travel")
        if has_makespan:
            summary["makespan_gap_to_ortools_ci"] = _gap_table(rows, "makespan")
    if has_makespan:
        summary["makespan"] = spans
    write_json(out / "fig4b.json", summary)
    _plot_ci(out / "fig4b.png", curves, "victims", "total travel distance (A* path length)",
             "Fig. 4(b): total travel distance, N_r = 6, b_re = 20 %")
    if has_makespan:
        _plot_ci(out / "fig4b_makespan.png", spans, "victims", "makespan (longest robot: path length + rescues)",
                 "Fig. 4(b), beside it: makespan, N_r = 6, b_re = 20 %")
    return path


def _gap_table(rows: list[dict[str, Any]], y: str) -> dict[str, Any]:
    """Per algorithm and victim count: mean ± 95 % CI of (value / OR-Tools' on the same map) − 1, over seeds."""
    ref = {(r["victims"], r["seed"]): float(r[y]) for r in rows if r["algorithm"] == "ortools"}
    gaps = [{**r, "gap": float(r[y]) / ref[(r["victims"], r["seed"])] - 1.0} for r in rows
            if r["algorithm"] != "ortools" and ref.get((r["victims"], r["seed"]))]
    return _ci_table(gaps, "victims", "algorithm", "gap")


# --------------------------------------------------------------------------- table1


def table1_rows(quick: bool, seeds: int, b_values: Sequence[float] = B_RE_VALUES, n_robots: int = 6,
                n_victims: int = 48, pathfinder: str = "astar", rescue_budget: float | None = None,
                maps: Sequence[str] | None = None, corner_cutting: bool = False) -> list[dict[str, Any]]:
    """MHDQN pre-trained on Euclidean costs with each b_re, its plan walked on the map.

    The allocator budgets each victim's true rescue cost (`World.rescue_cost`, U[10, 20]), so the plan
    and the walk differ only in the travel model, Euclidean vs the pathfinder's paths: the cause of
    failures the paper names. `rescue_budget` = a fixed budget per rescue instead (e.g. 15, the mean).
    """
    rows = []
    for b in b_values:
        ex_all = Execution()
        for seed in range(seeds):
            world = make_world(seed, n_victims, n_robots, maps=maps, corner_cutting=corner_cutting)
            paths = MapPaths(world.grid, pathfinder, corner_cutting=world.corner_cutting)
            problem = problem_from_world(world, b_re=b, rescue_cost=rescue_budget or 20.0,
                                         true_rescue_costs=rescue_budget is None)
            alloc = make_named("mhdqn", quick, seed).allocate(problem, seed=seed)
            ex = execute_on_map(paths, world, problem, alloc)
            ex_all.reached += ex.reached
            ex_all.failed += ex.failed
            ex_all.steps += ex.steps
        rows.append({"b_re": b, "success_rate": round(ex_all.success_rate, 4), "reached": ex_all.reached,
                     "failed": ex_all.failed, "steps": ex_all.steps / seeds if ex_all.failed == 0 else "Fail",
                     "steps_even_if_failed": ex_all.steps / seeds, "seeds": seeds})
    return rows


def run_table1(out_dir: str | Path, quick: bool = False, seeds: int = 1, b_values: Sequence[float] | None = None,
               pathfinder: str = "astar", maps: Sequence[str] | None = None, corner_cutting: bool = False,
               **_: Any) -> Path:
    values = b_values or ((0.10, 0.20, 0.30, 0.40) if quick else B_RE_VALUES)
    rows = table1_rows(quick, seeds, values, pathfinder=pathfinder, maps=maps, corner_cutting=corner_cutting)
    out = Path(out_dir)
    path = write_csv(out / "table1.csv", rows)
    write_json(out / "table1.json", {"rows": rows})
    _plot_table1(out / "table1.png", rows)
    return path


# --------------------------------------------------------------------------- statistics


#: Two-sided 95 % Student-t quantiles by degrees of freedom (1..30); beyond 30 the normal 1.96.
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)


def confidence_interval(values: Sequence[float]) -> tuple[float, float]:
    """(mean, half-width) of the 95 % Student-t interval; half-width 0 for a single value."""
    x = np.asarray(values, dtype=np.float64)
    if len(x) == 0:
        return math.nan, 0.0
    if len(x) < 2:
        return float(x.mean()), 0.0
    t = _T95[len(x) - 2] if len(x) - 1 <= len(_T95) else 1.96
    return float(x.mean()), t * float(x.std(ddof=1)) / math.sqrt(len(x))


def _ci_table(rows: list[dict[str, Any]], x: str, group: str, y: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for g in dict.fromkeys(r[group] for r in rows):
        series = {}
        for xv in sorted({r[x] for r in rows if r[group] == g}):
            vals = [float(r[y]) for r in rows if r[group] == g and r[x] == xv]
            m, hw = confidence_interval(vals)
            series[str(xv)] = {"mean": m, "ci95": hw, "n": len(vals)}
        out[str(g)] = series
    return out


def _linear_fits(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for n in sorted({r["n_robots"] for r in rows}):
        xs = np.array([r["victims"] for r in rows if r["n_robots"] == n], dtype=float)
        ys = np.array([r["tasks_per_robot"] for r in rows if r["n_robots"] == n], dtype=float)
        if len(set(xs.tolist())) >= 2:
            slope, icpt = np.polyfit(xs, ys, 1)
            r2 = 1.0 - float(((ys - (slope * xs + icpt)) ** 2).sum()) / max(1e-12, float(((ys - ys.mean()) ** 2).sum()))
            out[f"n{n}"] = {"slope": float(slope), "intercept": float(icpt), "r2": r2}
    return out


# --------------------------------------------------------------------------- output


def _plot_fig3(path: Path, rows: list[dict[str, Any]]) -> None:
    ns = sorted({r["n_robots"] for r in rows})
    fig, axes = plt.subplots(1, len(ns), figsize=(4.5 * len(ns), 3.6), squeeze=False)
    for ax, n in zip(axes[0], ns, strict=True):
        for alg, color in (("mhdqn", "tab:blue"), ("dqn", "tab:orange")):
            sub = [r for r in rows if r["n_robots"] == n and r["algorithm"] == alg and r["seed"] == 0]
            ax.plot([r["episode"] for r in sub], [r["reward_smooth"] for r in sub], color=color,
                    label=alg.upper())
        ax.axhline(30, color="gray", ls=":", lw=1)
        ax.set_title(f"N_r = {n}, 48 victims, n_cs = {n}")
        ax.set_xlabel("episode")
        ax.set_ylabel("average reward per agent")
        ax.legend()
    save_figure(fig, path, dpi=110, tight=True)


def _plot_fig4a(path: Path, rows: list[dict[str, Any]]) -> None:
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for n in sorted({r["n_robots"] for r in rows}):
        xs = sorted({r["victims"] for r in rows if r["n_robots"] == n})
        ys = [np.mean([r["tasks_per_robot"] for r in rows if r["n_robots"] == n and r["victims"] == x]) for x in xs]
        ax.plot(xs, ys, marker="o", label=f"N_r = {n}")
    ax.set_xlabel("number of victims")
    ax.set_ylabel("tasks (victims + stations) per robot")
    ax.set_title("Fig. 4(a): MHDQN allocations, b_re = 20 %")
    ax.legend()
    save_figure(fig, path, dpi=110, tight=True)


def _plot_ci(path: Path, summary: dict[str, Any], xlabel: str, ylabel: str, title: str) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for g, series in summary.items():
        xs = [float(k) for k in series]
        ms = np.array([series[k]["mean"] for k in series])
        hw = np.array([series[k]["ci95"] for k in series])
        ax.plot(xs, ms, marker="o", label=g, ls="--" if g == "mhdqn-raw" else "-")
        ax.fill_between(xs, ms - hw, ms + hw, alpha=0.15)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    save_figure(fig, path, dpi=110, tight=True)


def _plot_table1(path: Path, rows: list[dict[str, Any]]) -> None:
    fig, ax = plt.subplots(figsize=(7.5, 2.2))
    ax.axis("off")
    cells = [[f"{100 * r['b_re']:.0f}%" for r in rows],
             [f"{100 * r['success_rate']:.1f}%" for r in rows],
             [str(r["steps"]) if r["steps"] == "Fail" else f"{float(r['steps']):.0f}" for r in rows]]
    table = ax.table(cellText=cells, rowLabels=["b_re", "success rate", "steps"], loc="center")
    table.scale(1, 1.6)
    ax.set_title("Table I: b_re (MHDQN on Euclidean costs, walked on the map)", fontsize=10)
    save_figure(fig, path, dpi=110, tight=True)


__all__ = [
    "Execution",
    "MapPaths",
    "confidence_interval",
    "execute_on_map",
    "fig3_rows",
    "fig4a_rows",
    "fig4b_rows",
    "make_world",
    "run_fig3",
    "run_fig4a",
    "run_fig4b",
    "run_table1",
    "table1_rows",
    "travel_on_map",
]
