"""Test tiers side by side: the same scenario on the in-process tier and as real processes (``microfab run``).

Requires: the installed project. Provides a table: per tier, the wall time of each run, its median, the
simulated makespan, whether every order was done, and the ratio multiprocess / in-process of the medians,
measured in the same run on the same machine. The in-process tier is ``deploy.inprocess.run_in_process``
(memory bus, kinematic plant, every agent in one loop); the multiprocess tier is ``microfab run`` (zenoh router,
blackboard, MuJoCo plant, one process per agent).

Run: ``python bench/tiers.py [--scenario scenarios/paper.toml] [--inprocess-runs 3] [--multiprocess-runs 1]``
"""

from __future__ import annotations

import sys
from pathlib import Path

# NOTE: `python bench/tiers.py` puts bench/ first on sys.path; drop it so project packages resolve normally.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import asyncio  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402

from deploy.inprocess import InProcessSettings, run_in_process  # noqa: E402
from fabcore.scenario import load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True, kw_only=True)
class Run:
    wall_s: float
    makespan_s: float
    ok: bool


def inprocess(scenario_path: Path) -> Run:
    scen = load_scenario(scenario_path)
    res = asyncio.run(run_in_process(scen, settings=InProcessSettings()))
    done = [o.t_s for o in res.orders.values() if o.status == "done"]
    return Run(wall_s=res.wall_s, makespan_s=max(done) if done else float("nan"),
               ok=res.all_orders_done and not res.timed_out)


def multiprocess(scenario_path: Path) -> Run:
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "deploy.cli", "run", str(scenario_path), "--out", out],
                              cwd=ROOT, capture_output=True, text=True, timeout=3600)
        wall = time.perf_counter() - t0
        m = json.loads((Path(out) / "metrics.json").read_text()) if (Path(out) / "metrics.json").exists() else {}
    return Run(wall_s=wall, makespan_s=float(m.get("makespan_s") or float("nan")),
               ok=proc.returncode == 0 and bool(m.get("ok")))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--inprocess-runs", type=int, default=3)
    ap.add_argument("--multiprocess-runs", type=int, default=1)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    rows: dict[str, list[Run]] = {"in-process": [], "multiprocess": []}
    for _ in range(args.inprocess_runs):
        rows["in-process"].append(inprocess(args.scenario))
    for _ in range(args.multiprocess_runs):
        rows["multiprocess"].append(multiprocess(args.scenario))
    print(f"scenario {args.scenario.name}")
    print(f"{'tier':14s} {'wall s (each)':32s} {'median':>8s} {'makespan s':>12s} ok")
    med = {}
    for tier, runs in rows.items():
        if not runs:
            continue
        med[tier] = statistics.median(r.wall_s for r in runs)
        each = " ".join(f"{r.wall_s:.1f}" for r in runs)
        spans = " ".join(f"{r.makespan_s:.0f}" for r in runs)
        print(f"{tier:14s} {each:32s} {med[tier]:8.1f} {spans:>12s} {all(r.ok for r in runs)}")
    if len(med) == 2:
        print(f"ratio multiprocess / in-process (median wall): {med['multiprocess'] / med['in-process']:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
