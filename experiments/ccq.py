"""CCQ experiments of the paper (Fig. 5a, 5b, 5c, 6): each writes DIR/NAME.csv, DIR/NAME.png and DIR/NAME.json.

- fig5a: CCQ reward per step vs episode during training from scratch, N_r = 4, 6, 8 robots
  learning together, with the 63.2 straight-line bound (paper §IV-C).
- fig5b: CCQ / A* path length on maps never used in training (several kinds and sizes, or the
  user's --map files), for ccq, ccq-memory and A* replanning; success rates beside them.
- fig5c: exploration steps: steps walked by CCQ against A* executed by a robot that must walk to
  every cell A* expands (no teleportation) and against A* replanning on the sensed map.
- fig6: trajectories of robots to their targets over one map.

The JSON beside each CSV holds the summary numbers quoted in docs/ccq.md. Computation is pure;
only the `_write_*` helpers and the `run_*` entry points touch files. Every `run_*` takes
`corner_cutting` (the move rule, default False: no diagonal between two obstacles; True: the
paper's rule), and A*, the optimal lengths, the pathfinders and the simulated moves all obey it.
"""

from __future__ import annotations

import heapq
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.maps import ScenTask, benchmark_kind, find_scen, read_scen, scen_map_path
from common.names import MAP_KINDS, PATHFINDERS
from common.pathfinding import astar
from common.world import (
    MOVE_COSTS,
    MOVES,
    distance_field,
    generate_map,
    largest_free_component,
    load_map,
    move_allowed,
    octile,
    place_pois,
)
from experiments.output import plt, save_figure, write_csv, write_json
from policy.ccq_pathfinder import DEFAULT_CHECKPOINTS, Episode, default_step_budget, make_pathfinder, simulate
from policy.envs import MapBank, sample_task
from policy.train_ccq import EVAL_SEED_OFFSET, CCQTrainConfig, train

PATHFINDER_NAMES = PATHFINDERS
#: fig5b's series: (pathfinder, fine-tuned online over the map's tasks); "+ft" in labels.
FIG5B_SERIES = (("ccq", False), ("ccq", True), ("ccq-memory", False), ("ccq-memory", True), ("astar-replan", False))
#: fig5b's battery per task: a task whose optimal length exceeds it cannot be made by anyone ("feasible": not).
FIG5B_BATTERY = 100.0
#: The paper's bound on the mean reward per step of a straight-line approach: 100 (1 - 1/e).
STRAIGHT_LINE_BOUND = 100.0 * (1.0 - math.exp(-1.0))


# --------------------------------------------------------------------------- A* executed by a walking robot


@dataclass
class AStarWalk:
    """Full-map A* as a map-less robot would have to run it: it walks to every cell it expands."""

    optimal_length: float
    expanded: int
    walked_steps: int
    walked_length: float


def astar_walk(grid: np.ndarray, start: tuple[int, int], goal: tuple[int, int], *, corner_cutting: bool = False
               ) -> AStarWalk:
    """Run A* (octile, the move rule `corner_cutting`) and add up the moves a robot needs to visit its expanded
    cells in order.

    Between two consecutive expansions the robot walks through the search tree (up to the common
    ancestor, then down), the only cells it is known to be able to cross: the paper's "A*
    exploration steps without teleportation". Unreachable goals give inf lengths.
    """
    h, w = grid.shape
    start, goal = (int(start[0]), int(start[1])), (int(goal[0]), int(goal[1]))
    g = {start: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    depth = {start: 0}
    heap = [(octile(start, goal), 0.0, start)]
    closed: set[tuple[int, int]] = set()
    order: list[tuple[int, int]] = []
    while heap:
        _, gc, cur = heapq.heappop(heap)
        if cur in closed:
            continue
        closed.add(cur)
        order.append(cur)
        if cur == goal:
            break
        x, y = cur
        for k, (dx, dy) in enumerate(MOVES):
            nx, ny = x + dx, y + dy
            if (nx, ny) not in closed and move_allowed(grid, x, y, k, corner_cutting):
                ng = gc + MOVE_COSTS[k]
                if ng < g.get((nx, ny), math.inf):
                    g[(nx, ny)] = ng
                    parent[(nx, ny)] = cur
                    depth[(nx, ny)] = depth[cur] + 1
                    heapq.heappush(heap, (ng + octile((nx, ny), goal), ng, (nx, ny)))
    if goal not in closed:
        return AStarWalk(math.inf, len(closed), 0, math.inf)
    steps, length = 0, 0.0
    here = start
    for nxt in order[1:]:
        a, b = here, nxt
        # Climb the deeper one until both meet at their lowest common ancestor.
        while a != b:
            if depth[a] >= depth[b]:
                pa = parent[a]
                length += g[a] - g[pa]
                a = pa
            else:
                pb = parent[b]
                length += g[b] - g[pb]
                b = pb
            steps += 1
        here = nxt
    return AStarWalk(optimal_length=g[goal], expanded=len(closed), walked_steps=steps, walked_length=length)


# --------------------------------------------------------------------------- held-out maps and tasks


@dataclass
class TaskSet:
    """Evaluation tasks: which map (name and grid), start, target and the optimal path length."""

    map_names: list[str]
    grids: list[np.ndarray]
    task_map: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    optimal: np.ndarray
    #: the benchmark's own optimal length of a task taken from a Moving AI .scen (nan for a sampled task)
    scen_optimal: np.ndarray | None = None


def fig5b_map_kind(name: str) -> str:
    """A map's kind for fig5b's per-kind figures: 'bjot-<kind>' for a generated map ('rubble48-0'), else the
    Moving AI benchmark kind of its name (maze, room, warehouse, random, empty, city, game; 'other')."""
    generated = re.fullmatch(r"(" + "|".join(MAP_KINDS) + r")\d+-\d+", name)
    return f"bjot-{generated.group(1)}" if generated else benchmark_kind(name)


def user_maps(maps: Sequence[str | Path]) -> tuple[list[str], list[np.ndarray], list[list[ScenTask] | None]]:
    """The user's map files as (names, grids, scenario tasks): a .scen gives the map it names (beside it) and
    its tasks; a .map with a scenario beside it (NAME.scen, NAME.map.scen, NAME-random-N.scen) gives that
    scenario's tasks; any other map has none (its tasks are sampled). Names are unique: a repeated one gets
    '#2', '#3'."""
    names: list[str] = []
    grids: list[np.ndarray] = []
    scens: list[list[ScenTask] | None] = []
    for m in maps:
        p = Path(m)
        if p.suffix.lower() == ".scen":
            map_path = scen_map_path(p, read_scen(p))
            scen_path: Path | None = p
        else:
            map_path = p
            scen_path = find_scen(p) if p.suffix.lower() == ".map" else None
        grid = load_map(map_path)
        scens.append(read_scen(scen_path, grid) if scen_path is not None else None)
        name, n = map_path.name, 2
        while name in names:
            name, n = f"{map_path.name}#{n}", n + 1
        names.append(name)
        grids.append(grid)
    return names, grids, scens


def held_out_maps(quick: bool, seed: int, maps: Sequence[str | Path] | None = None
                  ) -> tuple[list[str], list[np.ndarray]]:
    """User maps if given, else generated maps of every kind at sizes 24, 48 and 64 from unseen seeds.

    Training uses sides up to 48 from other seeds, so 64 is an unseen size as well as unseen maps.
    """
    if maps:
        names, grids, _ = user_maps(maps)
        return names, grids
    sizes = (24, 48) if quick else (24, 48, 64)
    per = 1 if quick else 2
    names, grids = [], []
    for kind in MAP_KINDS:
        for size in sizes:
            for j in range(per):
                s = EVAL_SEED_OFFSET * 7 + seed * 1000 + size * 10 + j
                names.append(f"{kind}{size}-{j}")
                grids.append(generate_map(kind, size, seed=s, density=0.2))
    return names, grids


def make_tasks(names: list[str], grids: list[np.ndarray], tasks_per_map: int, seed: int,
               max_goal_distance: float = 40.0, *, corner_cutting: bool = False,
               scens: Sequence[list[ScenTask] | None] | None = None) -> TaskSet:
    """`tasks_per_map` start/target pairs in each map's largest free component, with optimal lengths (both under
    the move rule `corner_cutting`). A map with scenario tasks (`scens[m]`) takes `tasks_per_map` of them
    instead, drawn from those whose benchmark optimal length is at most `max_goal_distance` (the bound of
    the sampled tasks, so that a full battery can make them); their optimal lengths are bjot's A* under the
    move rule, and `scen_optimal` keeps the benchmark's beside them."""
    bank = MapBank.from_grids(grids, corner_cutting=corner_cutting)
    rng = np.random.default_rng([int(seed), 0xF15])
    task_map, starts, goals, optimal, scen_opt = [], [], [], [], []
    for m in range(len(grids)):
        scen = scens[m] if scens is not None else None
        if scen:
            eligible = [t for t in scen if 0 < t.optimal <= max_goal_distance and t.start != t.goal]
            if not eligible:  # a scenario of long tasks only: its shortest ones
                eligible = sorted((t for t in scen if t.start != t.goal), key=lambda t: t.optimal)[:tasks_per_map]
            picked = sorted(rng.choice(len(eligible), size=min(tasks_per_map, len(eligible)), replace=False))
            for k in picked:
                t = eligible[int(k)]
                task_map.append(m)
                starts.append(np.array(t.start))
                goals.append(np.array(t.goal))
                optimal.append(astar(grids[m], t.start, t.goal, corner_cutting=corner_cutting).length)
                scen_opt.append(t.optimal)
            continue
        for _ in range(tasks_per_map):
            s, t = sample_task(bank, m, rng, max_goal_distance)
            task_map.append(m)
            starts.append(s)
            goals.append(t)
            optimal.append(distance_field(grids[m], [(int(s[0]), int(s[1]))],
                                          corner_cutting=corner_cutting)[t[1], t[0]])
            scen_opt.append(math.nan)
    return TaskSet(map_names=names, grids=grids, task_map=np.array(task_map), starts=np.array(starts),
                   goals=np.array(goals), optimal=np.array(optimal), scen_optimal=np.array(scen_opt))


def run_pathfinder(name: str, tasks: TaskSet, seed: int, battery: float = 100.0, fine_tune: bool = False,
                   checkpoint: str | Path | None = None, *, corner_cutting: bool = False) -> list[Episode]:
    """Without fine-tuning, a fresh pathfinder per task; with it, one per map that walks that map's tasks
    in order and learns online as a robot does during a mission."""
    episodes = []
    current: tuple[int, object] | None = None
    for i in range(len(tasks.task_map)):
        m = int(tasks.task_map[i])
        grid = tasks.grids[m]
        h, w = grid.shape
        if not fine_tune or current is None or current[0] != m:
            current = (m, make_pathfinder(name, w, h, seed=seed, checkpoint=checkpoint, fine_tune=fine_tune,
                                          corner_cutting=corner_cutting))
        pf = current[1]
        episodes.append(simulate(pf, grid, tuple(int(v) for v in tasks.starts[i]),  # type: ignore[arg-type]
                                 tuple(int(v) for v in tasks.goals[i]), battery))
    return episodes


def summarise(episodes: list[Episode], optimal: np.ndarray) -> dict[str, float]:
    reached = np.array([e.reached for e in episodes])
    lengths = np.array([e.length for e in episodes])
    ratios = lengths[reached] / np.maximum(optimal[reached], 1e-9)
    return {
        "tasks": float(len(episodes)),
        "success": float(reached.mean()) if len(reached) else float("nan"),
        "ratio_median": float(np.median(ratios)) if len(ratios) else float("nan"),
        "ratio_p90": float(np.percentile(ratios, 90)) if len(ratios) else float("nan"),
        "ratio_mean": float(ratios.mean()) if len(ratios) else float("nan"),
        "steps_median": float(np.median([e.steps for e in episodes])) if episodes else float("nan"),
    }


def unreachable_check(names: list[str], grids: list[np.ndarray], per_map: int, seed: int = 0, *,
                      corner_cutting: bool = False) -> dict[str, dict[str, object]]:
    """Targets that cannot be reached (an obstacle cell, or a cell outside the start's component):
    every pathfinder must end them as a failure within its step budget. Returns moves and end reasons."""
    rng = np.random.default_rng([seed, 0xDEAD])
    out: dict[str, dict[str, object]] = {}
    for name in PATHFINDER_NAMES:
        steps, reasons, budget_ok = [], {}, True
        for grid in grids:
            h, w = grid.shape
            comp = largest_free_component(grid, corner_cutting=corner_cutting)
            inside = np.argwhere(comp)[:, ::-1]
            outside = np.argwhere(~comp)[:, ::-1]  # obstacles and free cells cut off from the component
            if not len(outside):
                continue  # an obstacle-free map in one piece has no unreachable target to try
            for _ in range(per_map):
                start = tuple(int(v) for v in inside[rng.integers(len(inside))])
                goal = tuple(int(v) for v in outside[rng.integers(len(outside))])
                pf = make_pathfinder(name, w, h, seed=seed, fine_tune=False, corner_cutting=corner_cutting)
                ep = simulate(pf, grid, start, goal, battery=1e9)  # energy never ends it: only the budget may
                assert not ep.reached
                steps.append(ep.steps)
                reasons[ep.reason] = reasons.get(ep.reason, 0) + 1
                budget_ok &= ep.steps <= default_step_budget(w, h)
        if not steps:
            out[name] = {"tasks": 0, "within_budget": True, "reasons": {},
                         "note": "no map has an unreachable cell (every map obstacle-free and in one piece)"}
            continue
        out[name] = {"tasks": len(steps), "steps_median": float(np.median(steps)), "steps_max": int(max(steps)),
                     "within_budget": bool(budget_ok), "reasons": reasons}
    return out


# --------------------------------------------------------------------------- output helpers (I/O)


def _save_outputs(out: Path, name: str, fig: Any, rows: list[dict[str, object]],
                  summary: dict[str, Any] | None) -> Path:
    """Write NAME.png (and close the figure), NAME.csv and, when given, NAME.json; returns the CSV's path."""
    save_figure(fig, out / f"{name}.png", dpi=120)
    if summary is not None:
        write_json(out / f"{name}.json", summary)
    return write_csv(out / f"{name}.csv", rows)


# --------------------------------------------------------------------------- fig5a


def fig5a_config(quick: bool, n_robots: int, seed: int) -> CCQTrainConfig:
    """From-scratch training of the paper's CCQ: N_r robots step together and feed one learner with
    SB3's 32 replayed samples per env step (one batch-512 update per 16 robot moves)."""
    steps = 20_000 if quick else 120_000
    return CCQTrainConfig(features="paper", seed=seed, n_envs=n_robots, updates_per_vector_step=n_robots / 16,
                       n_maps=32 if quick else 128, total_steps=steps, eps_decay_steps=steps // 3,
                       eval_every_steps=steps, eval_tasks=60, keep_best=False)


def run_fig5a(out_dir: str | Path, quick: bool = False, seeds: int = 1, maps: Sequence[str | Path] | None = None,
              *, corner_cutting: bool = False) -> Path:
    """Reward per robot per step vs episode for N_r = 4, 6, 8 (from scratch), with the 63.2 bound."""
    out = Path(out_dir)
    rows: list[dict[str, object]] = []
    summary: dict[str, object] = {"bound": STRAIGHT_LINE_BOUND}
    user_bank = MapBank.from_grids([load_map(m) for m in maps], corner_cutting=corner_cutting) if maps else None
    window = 50 if quick else 200
    fig, ax = plt.subplots(figsize=(7, 4))
    for n_robots in (4, 6, 8):
        curves = []
        for seed in range(seeds):
            cfg = fig5a_config(quick, n_robots, seed).model_copy(update={"corner_cutting": corner_cutting})
            if user_bank is not None:
                cfg = cfg.model_copy(update={"n_maps": len(user_bank)})
            result = train(cfg, np.random.default_rng(seed), bank=user_bank)
            rps = result.episode_reward_per_step
            # Episodes of the N_r robots interleave; an "episode" on the x axis is one per robot.
            per_robot = np.arange(len(rps)) / cfg.n_envs
            for i in range(0, len(rps), max(1, len(rps) // 400)):
                rows.append({"robots": n_robots, "seed": seed, "episode_per_robot": round(float(per_robot[i]), 3),
                             "reward_per_step": round(float(rps[i]), 4)})
            kernel = np.ones(window) / window
            smooth = np.convolve(rps, kernel, mode="valid") if len(rps) >= window else rps
            curves.append((per_robot[: len(smooth)] + window / cfg.n_envs / 2, smooth))
            summary[f"robots{n_robots}_seed{seed}"] = {
                "episodes": len(rps), "final_reward_per_step": float(np.mean(rps[-window:])) if len(rps) else None,
                "wall_s": result.wall_s, "env_steps": result.env_steps,
            }
        x, y = curves[0]
        ax.plot(x, y, label=f"N_r = {n_robots}")
    ax.axhline(STRAIGHT_LINE_BOUND, color="k", ls="--", lw=1, label="straight-line bound 63.2")
    ax.set_xlabel("episodes per robot")
    ax.set_ylabel("reward per step")
    ax.set_title("Fig. 5a: CCQ reward per step (from scratch)")
    ax.legend()
    fig.tight_layout()
    return _save_outputs(out, "fig5a", fig, rows, summary)


# --------------------------------------------------------------------------- fig5b


def run_fig5b(out_dir: str | Path, quick: bool = False, seeds: int = 1, maps: Sequence[str | Path] | None = None,
              *, corner_cutting: bool = False) -> Path:
    """CCQ / A* path length on unseen maps: ccq, ccq-memory (each also fine-tuned online) and A* replanning.

    `maps` may be any map files; a Moving AI .scen (or a .map with its .scen beside it) gives the benchmark's
    tasks and optimal lengths (`scen_check` in the JSON: bjot's A* against them). Success and the length
    ratio are also given per map (its full name) and per map kind (`fig5b_map_kind`)."""
    out = Path(out_dir)
    rows: list[dict[str, object]] = []
    labels = [n + ("+ft" if ft else "") for n, ft in FIG5B_SERIES]
    per_label: dict[str, list[float]] = {lab: [] for lab in labels}
    all_eps: dict[str, list[Episode]] = {lab: [] for lab in labels}
    all_opt: list[np.ndarray] = []
    all_scen: list[np.ndarray] = []
    names: list[str] = []
    grids: list[np.ndarray] = []
    for seed in range(seeds):
        if maps:
            names, grids, scens = user_maps(maps)
        else:
            names, grids = held_out_maps(quick, seed)
            scens = [None] * len(names)
        tasks = make_tasks(names, grids, 10 if quick else 40, seed, corner_cutting=corner_cutting, scens=scens)
        all_opt.append(tasks.optimal)
        assert tasks.scen_optimal is not None
        all_scen.append(tasks.scen_optimal)
        for (name, ft), label in zip(FIG5B_SERIES, labels, strict=True):
            eps = run_pathfinder(name, tasks, seed, battery=FIG5B_BATTERY, fine_tune=ft,
                                 corner_cutting=corner_cutting)
            all_eps[label].extend(eps)
            for i, ep in enumerate(eps):
                ratio = ep.length / tasks.optimal[i] if ep.reached else float("nan")
                if ep.reached:
                    per_label[label].append(ratio)
                map_name = names[int(tasks.task_map[i])]
                rows.append({
                    "seed": seed, "pathfinder": label, "map": map_name, "kind": fig5b_map_kind(map_name),
                    "start_x": int(tasks.starts[i][0]), "start_y": int(tasks.starts[i][1]),
                    "goal_x": int(tasks.goals[i][0]), "goal_y": int(tasks.goals[i][1]),
                    "optimal": round(float(tasks.optimal[i]), 8), "scen_optimal": float(tasks.scen_optimal[i]),
                    "feasible": int(tasks.optimal[i] <= FIG5B_BATTERY),
                    "length": round(ep.length, 4), "reached": int(ep.reached), "ratio": round(ratio, 4),
                    "steps": ep.steps, "expanded": ep.expanded, "reason": ep.reason,
                })
    optimal = np.concatenate(all_opt)
    scen_optimal = np.concatenate(all_scen)
    summary: dict[str, Any] = {"unreachable": unreachable_check(names, grids, 3 if quick else 10,
                                                                corner_cutting=corner_cutting),
                               "move_rule": "corner cutting" if corner_cutting else "no corner cutting",
                               "scen_check": scen_check(optimal, scen_optimal)}
    kinds = sorted({str(r["kind"]) for r in rows})
    for label in labels:
        summary[label] = dict(summarise(all_eps[label], optimal))
        mine = [r for r in rows if r["pathfinder"] == label]
        summary[label]["success_by_map"] = _group_mean(mine, "map", "reached")
        summary[label]["success_by_kind"] = _group_mean(mine, "kind", "reached")
        summary[label]["ratio_median_by_kind"] = {
            k: float(np.median(v)) for k, v in _group(
                [r for r in mine if r["reached"]], "kind", "ratio").items()}
        summary[label]["tasks_by_kind"] = {k: len(v) for k, v in _group(mine, "kind", "reached").items()}
        # A task longer than the battery fails for every pathfinder (out of energy): success among the others.
        feasible = [r for r in mine if r["feasible"]]
        summary[label]["feasible_tasks"] = len(feasible)
        summary[label]["success_feasible"] = (float(np.mean([r["reached"] for r in feasible])) if feasible
                                              else float("nan"))
        summary[label]["success_feasible_by_kind"] = _group_mean(feasible, "kind", "reached")
    fig, (ax, ax_kind) = plt.subplots(1, 2, figsize=(14, 4.5), gridspec_kw={"width_ratios": [3, 2]})
    ax.boxplot([per_label[lab] or [float("nan")] for lab in labels], showfliers=False)
    ax.set_xticks(range(1, len(labels) + 1))
    ax.set_xticklabels([f"{lab}\nsuccess {summary[lab]['success']:.1%}" for lab in labels], fontsize=8)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_ylabel("path length / A* (full map)")
    ax.set_title("path length ratio on unseen maps (reached tasks; +ft = fine-tuned online)", fontsize=9)
    width = 0.8 / len(labels)
    for j, label in enumerate(labels):
        ax_kind.bar(np.arange(len(kinds)) + (j - (len(labels) - 1) / 2) * width,
                    [summary[label]["success_by_kind"].get(k, float("nan")) for k in kinds], width, label=label)
    ax_kind.set_xticks(range(len(kinds)))
    ax_kind.set_xticklabels(kinds, fontsize=8, rotation=30)
    ax_kind.set_ylim(0, 1.05)
    ax_kind.set_ylabel("success")
    ax_kind.set_title("success per map kind", fontsize=9)
    ax_kind.legend(fontsize=7)
    fig.suptitle("Fig. 5b")
    fig.tight_layout()
    return _save_outputs(out, "fig5b", fig, rows, summary)


def _group(rows: list[dict[str, object]], key: str, value: str) -> dict[str, list[float]]:
    groups: dict[str, list[float]] = {}
    for r in rows:
        groups.setdefault(str(r[key]), []).append(float(r[value]))  # type: ignore[arg-type]
    return groups


def _group_mean(rows: list[dict[str, object]], key: str, value: str) -> dict[str, float]:
    return {k: float(np.mean(v)) for k, v in _group(rows, key, value).items()}


def scen_check(optimal: np.ndarray, scen_optimal: np.ndarray) -> dict[str, object]:
    """bjot's optimal lengths against the benchmark's (.scen) on the tasks that came from a scenario file; a
    scenario rounds to 8 decimals, so equal means within 1e-6."""
    has = ~np.isnan(scen_optimal)
    if not has.any():
        return {"tasks": 0}
    diff = np.abs(optimal[has] - scen_optimal[has])
    return {"tasks": int(has.sum()), "max_abs_diff": float(diff.max()), "differ": int((diff > 1e-6).sum()),
            "equal": bool((diff <= 1e-6).all())}


# --------------------------------------------------------------------------- fig5c


def run_fig5c(out_dir: str | Path, quick: bool = False, seeds: int = 1, maps: Sequence[str | Path] | None = None,
              *, corner_cutting: bool = False) -> Path:
    """Exploration steps: CCQ walked steps vs A* walked to every expanded cell vs A* replanning."""
    out = Path(out_dir)
    rows: list[dict[str, object]] = []
    series: dict[str, list[float]] = {"ccq": [], "ccq-memory": [], "astar-walk": [], "astar-replan": []}
    ratios: dict[str, list[float]] = {"ccq/astar-walk": [], "ccq-memory/astar-walk": [],
                                      "ccq-memory/astar-replan": [], "astar-replan/astar-walk": []}
    expanded: dict[str, list[float]] = {k: [] for k in series}
    for seed in range(seeds):
        names, grids = held_out_maps(quick, seed, maps)
        tasks = make_tasks(names, grids, 6 if quick else 20, seed, corner_cutting=corner_cutting)
        eps = {n: run_pathfinder(n, tasks, seed, corner_cutting=corner_cutting)
               for n in ("ccq", "ccq-memory", "astar-replan")}
        for i in range(len(tasks.task_map)):
            grid = tasks.grids[int(tasks.task_map[i])]
            walk = astar_walk(grid, tuple(tasks.starts[i]), tuple(tasks.goals[i]), corner_cutting=corner_cutting)
            row: dict[str, object] = {"seed": seed, "map": names[int(tasks.task_map[i])],
                                      "optimal": round(float(tasks.optimal[i]), 4),
                                      "astar_walk_steps": walk.walked_steps, "astar_expanded": walk.expanded}
            series["astar-walk"].append(walk.walked_steps)
            expanded["astar-walk"].append(walk.expanded)
            for n, e in eps.items():
                row[f"{n}_steps"] = e[i].steps
                row[f"{n}_reached"] = int(e[i].reached)
                row[f"{n}_expanded"] = e[i].expanded
                series[n].append(e[i].steps)
                expanded[n].append(float(e[i].expanded))
            rows.append(row)
            aw = max(walk.walked_steps, 1)
            if eps["ccq"][i].reached:
                ratios["ccq/astar-walk"].append(eps["ccq"][i].steps / aw)
            mem = eps["ccq-memory"][i]
            if mem.reached:
                ratios["ccq-memory/astar-walk"].append(mem.steps / aw)
                ratios["ccq-memory/astar-replan"].append(mem.steps / max(eps["astar-replan"][i].steps, 1))
            if eps["astar-replan"][i].reached:
                ratios["astar-replan/astar-walk"].append(eps["astar-replan"][i].steps / aw)
    summary: dict[str, object] = {
        "steps_median": {k: float(np.median(v)) for k, v in series.items() if v},
        "expanded_median": {k: float(np.median(v)) for k, v in expanded.items() if v},
        "ratio_median": {k: float(np.median(v)) for k, v in ratios.items() if v},
        "note": "ratios over tasks the numerator reached; steps = moves walked, no teleportation",
    }
    fig, ax = plt.subplots(figsize=(7, 4))
    keys = list(series)
    ax.bar(range(len(keys)), [float(np.median(series[k])) if series[k] else 0.0 for k in keys],
           color=["tab:blue", "tab:green", "tab:red", "tab:orange"])
    ax.set_xticks(range(len(keys)))
    ax.set_xticklabels(keys)
    ax.set_yscale("log")
    ax.set_ylabel("median moves walked per task (log)")
    ax.set_title("Fig. 5c: exploration steps (A* walks to each expanded cell)")
    fig.tight_layout()
    return _save_outputs(out, "fig5c", fig, rows, summary)


# --------------------------------------------------------------------------- fig6


def run_fig6(out_dir: str | Path, quick: bool = False, seeds: int = 1, maps: Sequence[str | Path] | None = None,
             *, corner_cutting: bool = False) -> Path:
    """Trajectories of robots from their starts (green) to allocated targets (red), ccq and ccq-memory."""
    out = Path(out_dir)
    grid = load_map(maps[0]) if maps else generate_map("rubble", 48, seed=EVAL_SEED_OFFSET + 6, density=0.2)
    n_robots = 4 if quick else 6
    world = place_pois(grid, n_victims=n_robots, n_stations=1, n_robots=n_robots, seed=seeds,
                       corner_cutting=corner_cutting)
    rows: list[dict[str, object]] = []
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    for ax, name in zip(axes, ("ccq", "ccq-memory"), strict=True):
        ax.imshow(grid, cmap="Greys", origin="upper", interpolation="nearest")
        for r in range(n_robots):
            start = tuple(int(v) for v in world.robot_starts[r])
            goal = tuple(int(v) for v in world.victims[r])
            pf = make_pathfinder(name, grid.shape[1], grid.shape[0], seed=r, fine_tune=False,
                                 corner_cutting=corner_cutting)
            ep = simulate(pf, grid, start, goal, 100.0)
            xs = [p[0] for p in ep.path]
            ys = [p[1] for p in ep.path]
            ax.plot(xs, ys, lw=1.5)
            ax.plot(*start, "o", color="limegreen", ms=7)
            ax.plot(*goal, "o", color="red", ms=7)
            for k, (x, y) in enumerate(ep.path):
                rows.append({"pathfinder": name, "robot": r, "step": k, "x": x, "y": y, "reached": int(ep.reached)})
        ax.set_title(f"{name}")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Fig. 6: trajectories (green: start, red: target)")
    fig.tight_layout()
    return _save_outputs(out, "fig6", fig, rows, None)


EXPERIMENTS = {"fig5a": run_fig5a, "fig5b": run_fig5b, "fig5c": run_fig5c, "fig6": run_fig6}
__all__ = ["EXPERIMENTS", "run_fig5a", "run_fig5b", "run_fig5c", "run_fig6", "astar_walk", "DEFAULT_CHECKPOINTS"]
