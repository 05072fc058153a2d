"""MAPF benchmark: the paper's method and space-time prioritized planning on MovingAI maps.

    python bench/mapf.py --map FILE [--scen FILE] --agents N [--method paper|spacetime] [--json]
                         [--paths-out FILE] [--seed S] [--repeat R] [--instances K]

Without ``--method`` both methods run and are printed side by side. Without ``--scen`` the agents
get random distinct starts and goals (seeded by ``--seed``) in the map's largest 4-connected
region. Metrics: success (every agent has a path and the validator finds no conflict), wall time
(median over ``--repeat`` runs, distance fields included), sum of costs, the 4-connected BFS
lower bound, their ratio, conflicts left, agents failed. ``--paths-out`` writes the solution of
``--method`` (space-time if both ran): one list of [x, y] cells per agent, one per time step
(padded to the makespan: parked agents repeat their goal; ``null`` for an agent without a path).
``--instances K`` runs K seeded random instances instead and prints success rates.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from agents.robot.navigation.astar import AStarParams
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

METHODS = ("spacetime", "paper")


@dataclass(frozen=True, kw_only=True)
class BenchSettings:
    map_path: Path
    scen_path: Path | None
    agents: int
    methods: tuple[str, ...]
    seed: int = 0
    repeat: int = 1
    restarts: int = 10
    order: str = "shortest_first"
    instances: int = 1
    as_json: bool = False
    paths_out: Path | None = None


def instance(grid: GridMap, settings: BenchSettings) -> tuple[list[Cell], list[Cell]]:
    """Starts and goals of the first N agents of the scenario, or random ones (seeded)."""
    if settings.scen_path is not None:
        agents = load_scen(settings.scen_path)
        if len(agents) < settings.agents:
            raise SystemExit(f"{settings.scen_path} has only {len(agents)} agents")
        chosen = agents[: settings.agents]
        return [a.start for a in chosen], [a.goal for a in chosen]
    labels = grid.components(4)
    counts: dict[int, int] = {}
    for lab in labels:
        if lab >= 0:
            counts[lab] = counts.get(lab, 0) + 1
    main = max(counts, key=lambda lab: counts[lab])
    cells = [grid.cell_of(i) for i, lab in enumerate(labels) if lab == main]
    if len(cells) < settings.agents:
        raise SystemExit(f"the map has only {len(cells)} connected free cells")
    rng = random.Random(settings.seed)
    return rng.sample(cells, settings.agents), rng.sample(cells, settings.agents)


def run_method(method: str, grid: GridMap, starts: list[Cell], goals: list[Cell],
               settings: BenchSettings) -> tuple[MapfResult, float]:
    """Plan once with fresh distance fields; returns the result and the wall time in seconds."""
    t0 = time.perf_counter()
    if method == "spacetime":
        params = PrioritizedParams(spacetime=SpaceTimeParams(connectivity=4, dt_s=1.0),
                                   restarts=settings.restarts, seed=settings.seed,
                                   order=settings.order)  # type: ignore[arg-type]
        result = plan_all(grid, starts, goals, params=params, distances=DistanceFields(grid, 4))
    else:
        params_p = PaperParams(astar=AStarParams(connectivity=4, dt_s=1.0), seed=settings.seed)
        result = plan_paper(grid, starts, goals, params=params_p, distances=DistanceFields(grid, 4))
    return result, time.perf_counter() - t0


def evaluate(result: MapfResult, wall_s: list[float], lower_bound: int) -> dict[str, Any]:
    counts = count_conflicts(result.paths)
    soc = result.sum_of_costs
    ok = not result.failed and counts["total"] == 0
    return {
        "method": result.method,
        "success": ok,
        "wall_s": statistics.median(wall_s),
        "wall_s_runs": wall_s,
        "sum_of_costs": soc,
        "lower_bound": lower_bound,
        "ratio": soc / lower_bound if lower_bound else float("nan"),
        "conflicts_left": counts["total"],
        "conflicts": counts,
        "failed": len(result.failed),
        "attempts": result.attempts,
    }


def sweep(settings: BenchSettings) -> int:
    """Success rate over ``instances`` random instances (seeds seed, seed+1, ...)."""
    grid = load_map(settings.map_path)
    rows: dict[str, list[dict[str, Any]]] = {m: [] for m in settings.methods}
    for k in range(settings.instances):
        one = replace(settings, seed=settings.seed + k, scen_path=None)
        starts, goals = instance(grid, one)
        dist = DistanceFields(grid, 4)
        lower_bound = sum(dist.steps(s, g) for s, g in zip(starts, goals, strict=True))
        for method in settings.methods:
            result, wall = run_method(method, grid, starts, goals, one)
            rows[method].append(evaluate(result, [wall], lower_bound))
    summary = {m: {"instances": len(r), "success_rate": sum(x["success"] for x in r) / len(r),
                   "wall_s_median": statistics.median(x["wall_s"] for x in r),
                   "wall_s_max": max(x["wall_s"] for x in r),
                   "ratio_median": statistics.median(x["ratio"] for x in r),
                   "ratio_max": max(x["ratio"] for x in r)} for m, r in rows.items()}
    if settings.as_json:
        print(json.dumps({"map": settings.map_path.name, "agents": settings.agents, "summary": summary,
                          "runs": rows}, indent=2))
        return 0
    print(f"map {settings.map_path.name}  agents {settings.agents}  {settings.instances} random instances "
          f"(seeds {settings.seed}..{settings.seed + settings.instances - 1}, 4-connected)")
    methods = list(summary)
    print(f"{'':16s}" + "".join(f"{m:>12s}" for m in methods))
    for key in ("success_rate", "wall_s_median", "wall_s_max", "ratio_median", "ratio_max"):
        print(f"{key:16s}" + "".join(f"{summary[m][key]:>12.3f}" for m in methods))
    return 0


def main(settings: BenchSettings) -> int:
    if settings.instances > 1:
        return sweep(settings)
    grid = load_map(settings.map_path)
    starts, goals = instance(grid, settings)
    rows: dict[str, dict[str, Any]] = {}
    solutions: dict[str, MapfResult] = {}
    for method in settings.methods:
        times: list[float] = []
        result: MapfResult | None = None
        for _ in range(settings.repeat):
            result, wall = run_method(method, grid, starts, goals, settings)
            times.append(wall)
        assert result is not None
        dist = DistanceFields(grid, 4)
        lb_each = [dist.steps(s, g) for s, g in zip(starts, goals, strict=True)]
        lower_bound = sum(d for d in lb_each if d > 0)
        rows[method] = evaluate(result, times, lower_bound)
        solutions[method] = result
    if settings.paths_out is not None:
        chosen = solutions.get("spacetime") or next(iter(solutions.values()))
        makespan = max((len(p.cells) for p in chosen.paths if p is not None), default=1)
        data = [None if p is None else [list(p.at(k)) for k in range(makespan)] for p in chosen.paths]
        settings.paths_out.write_text(json.dumps(data))
    header = {"map": settings.map_path.name,
              "scen": settings.scen_path.name if settings.scen_path else f"random(seed={settings.seed})",
              "agents": settings.agents}
    if settings.as_json:
        print(json.dumps({**header, "results": rows}, indent=2))
        return 0
    print(f"map {header['map']}  scen {header['scen']}  agents {settings.agents}  "
          f"(4-connected, median of {settings.repeat} run(s))")
    fmt: dict[str, Callable[[Any], str]] = {
        "success": lambda v: "yes" if v else "no",
        "wall_s": lambda v: f"{v:.3f}",
        "sum_of_costs": str,
        "lower_bound": str,
        "ratio": lambda v: f"{v:.3f}",
        "conflicts_left": str,
        "failed": str,
        "attempts": str,
    }
    methods = list(rows)
    print(f"{'':16s}" + "".join(f"{m:>12s}" for m in methods))
    for key, f in fmt.items():
        print(f"{key:16s}" + "".join(f"{f(rows[m][key]):>12s}" for m in methods))
    return 0


def _parse(argv: list[str]) -> BenchSettings:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", required=True, type=Path)
    ap.add_argument("--scen", type=Path, default=None)
    ap.add_argument("--agents", required=True, type=int)
    ap.add_argument("--method", choices=METHODS, default=None, help="default: both")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--paths-out", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--restarts", type=int, default=10)
    ap.add_argument("--instances", type=int, default=1,
                    help="run this many seeded random instances (ignores --scen) and print success rates")
    ap.add_argument("--order", choices=("shortest_first", "given", "random", "longest_first"),
                    default="shortest_first",
                    help="space-time priority order (all agents start together, so this is the tie-break)")
    a = ap.parse_args(argv)
    return BenchSettings(map_path=a.map, scen_path=a.scen, agents=a.agents,
                         methods=(a.method,) if a.method else METHODS, seed=a.seed,
                         repeat=max(1, a.repeat), restarts=a.restarts, order=a.order,
                         instances=max(1, a.instances), as_json=a.json,
                         paths_out=a.paths_out)


if __name__ == "__main__":
    sys.exit(main(_parse(sys.argv[1:])))
