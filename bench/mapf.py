"""MAPF benchmark: space-time prioritized planning (SIPP, the default) against the former planner
(time-expanded A*, the baseline) and the paper's method, on MovingAI maps.

    python bench/mapf.py --suite [--map FILE] [--scen FILE ...] [--agents 200] [--agents-high 400]
                         [--instances 10] [--instances-high 20] [--baseline-high 2] [--repeat 3]
                         [--baseline-repeat 1] [--weight 1.0] [--json]
    python bench/mapf.py --map FILE [--scen FILE] --agents N [--method spacetime|baseline|paper]
                         [--json] [--paths-out FILE] [--seed S] [--repeat R] [--instances K]

``--suite`` (the scale issue's figures): on each instance, at ``--agents`` both the new planner and
the baseline run (``--repeat`` and ``--baseline-repeat`` times, interleaved; the median wall and CPU
time per instance),
at ``--agents-high`` the new planner on ``--instances-high`` instances and the baseline on the first
``--baseline-high`` of them (it takes about a minute each). Printed: per method the medians over the
instances of the wall time, CPU time and sum-of-costs ratio, and the success rates; then the ratios
new / baseline. The default map is ``warehouse-10-20-10-2-1`` from the shared bench data.

Instances: the k-th ``--scen`` file gives the first N agents of instance k (MovingAI scenario files;
the bench data has none for the warehouse map); instances beyond the files are random: distinct
starts and distinct goals drawn uniformly (seed = instance number + ``--seed``) from the map's
largest 4-connected region, as MovingAI's "random" scenarios are made.

Metrics: success (every agent has a path and the validator finds no vertex, swap or cross
conflict), wall time (distance fields included), CPU time of the process, sum of costs, the lower
bound (the sum of 4-connected BFS distances, computed on the map), their ratio (successful runs
only), agents failed, attempts (full restarts) and repairs.

Without ``--suite``: one instance (or ``--instances K`` random ones), the methods side by side.
``--paths-out`` writes the solution of the first method run: one list of [x, y] cells per agent,
one per time step (padded to the makespan; ``null`` for an agent without a path).
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from agents.robot.navigation.astar import AStarParams
from agents.robot.navigation.distfield import BatchDistanceFields
from agents.robot.navigation.grid import Cell, DistanceFields, GridMap
from agents.robot.navigation.mapf import (
    MapfResult,
    PaperParams,
    PrioritizedParams,
    SpaceTimeParams,
    plan_all,
    plan_paper,
)
from agents.robot.navigation.movingai import load_map, load_scen
from agents.robot.navigation.validate import count_conflicts

METHODS = ("spacetime", "baseline", "paper")
DEFAULT_MAP = Path("/work/shared/bench-data/mapf/warehouse-10-20-10-2-1.map")


@dataclass(frozen=True, kw_only=True)
class BenchSettings:
    map_path: Path
    scen_paths: tuple[Path, ...]
    agents: int
    methods: tuple[str, ...]
    seed: int = 0
    repeat: int = 1
    restarts: int = 10
    order: str = "shortest_first"
    instances: int = 1
    as_json: bool = False
    paths_out: Path | None = None
    suite: bool = False
    agents_high: int = 400
    instances_high: int = 20
    baseline_high: int = 2
    baseline_repeat: int = 1
    weight: float = 1.0


@dataclass(frozen=True)
class Run:
    """One planning run on one instance."""

    method: str
    agents: int
    instance: int
    success: bool
    wall_s: float
    cpu_s: float
    sum_of_costs: int
    lower_bound: int
    failed: int
    conflicts: int
    attempts: int
    repairs: int

    @property
    def ratio(self) -> float:
        return self.sum_of_costs / self.lower_bound if self.lower_bound else float("nan")


def instance(grid: GridMap, agents: int, k: int, settings: BenchSettings) -> tuple[list[Cell], list[Cell], str]:
    """Starts and goals of instance k: the k-th scenario file's first agents, else random (seeded)."""
    if k < len(settings.scen_paths):
        path = settings.scen_paths[k]
        scen = load_scen(path)
        if len(scen) < agents:
            raise SystemExit(f"{path} has only {len(scen)} agents")
        chosen = scen[:agents]
        return [a.start for a in chosen], [a.goal for a in chosen], path.name
    labels = grid.components(4)
    counts: dict[int, int] = {}
    for lab in labels:
        if lab >= 0:
            counts[lab] = counts.get(lab, 0) + 1
    main = max(counts, key=lambda lab: counts[lab])
    cells = [grid.cell_of(i) for i, lab in enumerate(labels) if lab == main]
    if len(cells) < agents:
        raise SystemExit(f"the map has only {len(cells)} connected free cells")
    seed = settings.seed + k
    rng = random.Random(seed)
    return rng.sample(cells, agents), rng.sample(cells, agents), f"random(seed={seed})"


def lower_bound(grid: GridMap, starts: Sequence[Cell], goals: Sequence[Cell]) -> int:
    """Sum of the 4-connected BFS distances (reachable agents only)."""
    dist = BatchDistanceFields(grid, 4)
    dist.prefetch(goals)
    return sum(max(0, dist.steps(s, g)) for s, g in zip(starts, goals, strict=True))


def plan(method: str, grid: GridMap, starts: list[Cell], goals: list[Cell], settings: BenchSettings,
         seed: int) -> MapfResult:
    """Plan once with fresh distance fields."""
    if method == "spacetime":  # SIPP, batched distance fields, repairs
        params = PrioritizedParams(spacetime=SpaceTimeParams(connectivity=4, dt_s=1.0, search="sipp",
                                                             weight=settings.weight),
                                   restarts=settings.restarts, seed=seed, order=settings.order,  # type: ignore[arg-type]
                                   strategy="repair")
        return plan_all(grid, starts, goals, params=params, distances=BatchDistanceFields(grid, 4))
    if method == "baseline":  # the former planner: time-expanded A*, plain BFS fields, full restarts
        params = PrioritizedParams(spacetime=SpaceTimeParams(connectivity=4, dt_s=1.0, search="time_expanded"),
                                   restarts=settings.restarts, seed=seed, order=settings.order,  # type: ignore[arg-type]
                                   strategy="restart")
        return plan_all(grid, starts, goals, params=params, distances=DistanceFields(grid, 4))
    if method == "paper":
        params_p = PaperParams(astar=AStarParams(connectivity=4, dt_s=1.0), seed=seed)
        return plan_paper(grid, starts, goals, params=params_p, distances=DistanceFields(grid, 4))
    raise ValueError(f"unknown method {method!r}")


def timed(method: str, grid: GridMap, starts: list[Cell], goals: list[Cell], settings: BenchSettings,
          seed: int) -> tuple[MapfResult, float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    result = plan(method, grid, starts, goals, settings, seed)
    return result, time.perf_counter() - t0, time.process_time() - c0


def to_run(result: MapfResult, method: str, k: int, wall_s: float, cpu_s: float, lb: int) -> Run:
    counts = count_conflicts(result.paths)
    repairs = next((int(n.split()[0]) for n in result.notes if n.endswith(" repairs")), 0)
    return Run(method=method, agents=len(result.paths), instance=k,
               success=not result.failed and counts["total"] == 0, wall_s=wall_s, cpu_s=cpu_s,
               sum_of_costs=result.sum_of_costs, lower_bound=lb, failed=len(result.failed),
               conflicts=counts["total"], attempts=result.attempts, repairs=repairs)


def measure(methods: Sequence[str], grid: GridMap, agents: int, k: int, settings: BenchSettings,
            repeat: int, baseline_repeat: int | None = None) -> list[Run]:
    """Each method on instance k, ``repeat`` times interleaved (the baseline ``baseline_repeat``
    times if given); medians of wall and CPU time."""
    starts, goals, _ = instance(grid, agents, k, settings)
    lb = lower_bound(grid, starts, goals)
    walls: dict[str, list[float]] = {m: [] for m in methods}
    cpus: dict[str, list[float]] = {m: [] for m in methods}
    last: dict[str, MapfResult] = {}
    for rep in range(repeat):
        for m in methods:
            if m == "baseline" and baseline_repeat is not None and rep >= baseline_repeat:
                continue
            result, wall, cpu = timed(m, grid, starts, goals, settings, settings.seed + k)
            walls[m].append(wall)
            cpus[m].append(cpu)
            last[m] = result
    return [to_run(last[m], m, k, statistics.median(walls[m]), statistics.median(cpus[m]), lb)
            for m in methods]


def summarise(runs: Sequence[Run]) -> dict[str, Any]:
    ok = [r for r in runs if r.success]
    return {
        "instances": len(runs),
        "success_rate": len(ok) / len(runs) if runs else float("nan"),
        "wall_s_median": statistics.median(r.wall_s for r in runs) if runs else float("nan"),
        "wall_s_max": max((r.wall_s for r in runs), default=float("nan")),
        "cpu_s_median": statistics.median(r.cpu_s for r in runs) if runs else float("nan"),
        "ratio_median": statistics.median(r.ratio for r in ok) if ok else float("nan"),
        "ratio_max": max((r.ratio for r in ok), default=float("nan")),
        "failed_agents_median": statistics.median(r.failed for r in runs) if runs else float("nan"),
    }


def suite(settings: BenchSettings) -> int:
    """The scale issue's planner figures: new vs baseline at ``agents`` and ``agents_high``."""
    grid = load_map(settings.map_path)
    pair = ("spacetime", "baseline")
    low: list[Run] = []
    for k in range(settings.instances):
        low += measure(pair, grid, settings.agents, k, settings, settings.repeat, settings.baseline_repeat)
    high: list[Run] = []
    for k in range(settings.instances_high):
        methods = pair if k < settings.baseline_high else ("spacetime",)
        high += measure(methods, grid, settings.agents_high, k, settings, 1)
    table = {
        f"{m}@{n}": summarise([r for r in runs if r.method == m])
        for n, runs in ((settings.agents, low), (settings.agents_high, high)) for m in pair
    }
    lo_new, lo_old = table[f"spacetime@{settings.agents}"], table[f"baseline@{settings.agents}"]
    hi_new, hi_old = table[f"spacetime@{settings.agents_high}"], table[f"baseline@{settings.agents_high}"]
    # per-instance ratios new / baseline (same instance, same run), then their median
    speed = [o.wall_s / nw.wall_s for nw, o in zip(low[0::2], low[1::2], strict=True)]
    speed_cpu = [o.cpu_s / nw.cpu_s for nw, o in zip(low[0::2], low[1::2], strict=True)]
    soc = [nw.ratio / o.ratio for nw, o in zip(low[0::2], low[1::2], strict=True) if nw.success and o.success]
    versus = {"speedup_wall_median": statistics.median(speed), "speedup_cpu_median": statistics.median(speed_cpu),
              "soc_ratio_new_over_baseline_median": statistics.median(soc) if soc else float("nan")}
    if settings.as_json:
        print(json.dumps({"map": settings.map_path.name, "summary": table, "versus": versus,
                          "runs": [r.__dict__ | {"ratio": r.ratio} for r in low + high]}, indent=2))
        return 0
    print(f"map {settings.map_path.name}, 4-connected; instances: "
          f"{', '.join(p.name for p in settings.scen_paths) or 'random'} "
          f"(seeds from {settings.seed}); medians over instances")
    cols = [(f"new@{settings.agents}", lo_new), (f"base@{settings.agents}", lo_old),
            (f"new@{settings.agents_high}", hi_new), (f"base@{settings.agents_high}", hi_old)]
    print(f"{'':22s}" + "".join(f"{c:>12s}" for c, _ in cols))
    for key in ("instances", "success_rate", "wall_s_median", "wall_s_max", "cpu_s_median", "ratio_median",
                "ratio_max", "failed_agents_median"):
        print(f"{key:22s}" + "".join(f"{_fmt(v[key]):>12s}" for _, v in cols))
    print(f"baseline / new at {settings.agents} agents, median per instance: "
          f"wall {versus['speedup_wall_median']:.1f}x, CPU {versus['speedup_cpu_median']:.1f}x; "
          f"sum-of-costs ratio new / baseline {versus['soc_ratio_new_over_baseline_median']:.3f}")
    print(f"success at {settings.agents_high}: new {hi_new['success_rate']:.0%} of {hi_new['instances']}, "
          f"baseline {hi_old['success_rate']:.0%} of {hi_old['instances']}")
    print(f"{'':22s}per instance at {settings.agents}: wall_s new/base, repairs new, attempts base")
    for nw, o in zip(low[0::2], low[1::2], strict=True):
        print(f"{'':22s}  #{nw.instance}: {nw.wall_s:.3f} / {o.wall_s:.3f} s, {nw.repairs}, {o.attempts}")
    return 0


def _fmt(v: float | int) -> str:
    if isinstance(v, int):
        return str(v)
    return f"{v:.3f}"


def sweep(settings: BenchSettings) -> int:
    """Success rate over ``instances`` random instances."""
    grid = load_map(settings.map_path)
    one = replace(settings, scen_paths=())
    runs: list[Run] = []
    for k in range(settings.instances):
        runs += measure(settings.methods, grid, settings.agents, k, one, 1)
    summary = {m: summarise([r for r in runs if r.method == m]) for m in settings.methods}
    if settings.as_json:
        print(json.dumps({"map": settings.map_path.name, "agents": settings.agents, "summary": summary,
                          "runs": [r.__dict__ | {"ratio": r.ratio} for r in runs]}, indent=2))
        return 0
    print(f"map {settings.map_path.name}  agents {settings.agents}  {settings.instances} random instances "
          f"(seeds {settings.seed}..{settings.seed + settings.instances - 1}, 4-connected)")
    print(f"{'':22s}" + "".join(f"{m:>12s}" for m in summary))
    for key in ("success_rate", "wall_s_median", "wall_s_max", "cpu_s_median", "ratio_median", "ratio_max"):
        print(f"{key:22s}" + "".join(f"{_fmt(summary[m][key]):>12s}" for m in summary))
    return 0


def main(settings: BenchSettings) -> int:
    if settings.suite:
        return suite(settings)
    if settings.instances > 1:
        return sweep(settings)
    grid = load_map(settings.map_path)
    starts, goals, name = instance(grid, settings.agents, 0, settings)
    runs = measure(settings.methods, grid, settings.agents, 0, settings, settings.repeat)
    if settings.paths_out is not None:
        chosen = plan(settings.methods[0], grid, starts, goals, settings, settings.seed)
        makespan = max((len(p.cells) for p in chosen.paths if p is not None), default=1)
        data = [None if p is None else [list(p.at(k)) for k in range(makespan)] for p in chosen.paths]
        settings.paths_out.write_text(json.dumps(data))
    if settings.as_json:
        print(json.dumps({"map": settings.map_path.name, "scen": name, "agents": settings.agents,
                          "results": {r.method: r.__dict__ | {"ratio": r.ratio} for r in runs}}, indent=2))
        return 0
    print(f"map {settings.map_path.name}  scen {name}  agents {settings.agents}  "
          f"(4-connected, median of {settings.repeat} run(s))")
    fmt: dict[str, Callable[[Run], str]] = {
        "success": lambda r: "yes" if r.success else "no",
        "wall_s": lambda r: f"{r.wall_s:.3f}",
        "cpu_s": lambda r: f"{r.cpu_s:.3f}",
        "sum_of_costs": lambda r: str(r.sum_of_costs),
        "lower_bound": lambda r: str(r.lower_bound),
        "ratio": lambda r: f"{r.ratio:.3f}",
        "conflicts_left": lambda r: str(r.conflicts),
        "failed": lambda r: str(r.failed),
        "attempts": lambda r: str(r.attempts),
        "repairs": lambda r: str(r.repairs),
    }
    print(f"{'':16s}" + "".join(f"{r.method:>12s}" for r in runs))
    for key, f in fmt.items():
        print(f"{key:16s}" + "".join(f"{f(r):>12s}" for r in runs))
    return 0


def _parse(argv: list[str]) -> BenchSettings:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--suite", action="store_true", help="new planner vs baseline at --agents and --agents-high")
    ap.add_argument("--map", type=Path, default=None, help=f"default (with --suite): {DEFAULT_MAP}")
    ap.add_argument("--scen", type=Path, action="append", default=[], help="scenario file (repeatable)")
    ap.add_argument("--agents", type=int, default=None, help="default with --suite: 200")
    ap.add_argument("--agents-high", type=int, default=400)
    ap.add_argument("--instances", type=int, default=None,
                    help="instances (with --suite, default 10); else random instances for a success-rate sweep")
    ap.add_argument("--instances-high", type=int, default=20)
    ap.add_argument("--baseline-high", type=int, default=2,
                    help="instances at --agents-high on which the baseline runs too")
    ap.add_argument("--baseline-repeat", type=int, default=1,
                    help="with --suite: runs of the baseline per instance at --agents (it is slow)")
    ap.add_argument("--weight", type=float, default=1.0,
                    help="the new planner's SIPP weight (1: each robot's earliest arrival)")
    ap.add_argument("--method", choices=METHODS, action="append", default=None,
                    help="repeatable; default: all (with --suite: spacetime and baseline)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--paths-out", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=None, help="runs per instance (default 3 with --suite, else 1)")
    ap.add_argument("--restarts", type=int, default=10)
    ap.add_argument("--order", choices=("shortest_first", "given", "random", "longest_first"),
                    default="shortest_first",
                    help="space-time priority order (all agents start together, so this is the tie-break)")
    a = ap.parse_args(argv)
    if a.map is None and not a.suite:
        ap.error("--map is required without --suite")
    if a.agents is None and not a.suite:
        ap.error("--agents is required without --suite")
    return BenchSettings(map_path=a.map or DEFAULT_MAP, scen_paths=tuple(a.scen),
                         agents=a.agents or 200, methods=tuple(a.method or METHODS), seed=a.seed,
                         repeat=max(1, a.repeat or (3 if a.suite else 1)), restarts=a.restarts, order=a.order,
                         instances=max(1, a.instances or (10 if a.suite else 1)), as_json=a.json,
                         paths_out=a.paths_out, suite=a.suite, agents_high=a.agents_high,
                         instances_high=max(1, a.instances_high), baseline_high=max(0, a.baseline_high),
                         baseline_repeat=max(1, a.baseline_repeat), weight=a.weight)


if __name__ == "__main__":
    sys.exit(main(_parse(sys.argv[1:])))
