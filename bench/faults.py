"""Faults and recovery, one row per fault, against the fault-free run measured in the same invocation.

Requires: the installed project. Runs ``scenarios/paper.toml`` (or ``--scenario``) on the in-process tier
(deploy/inprocess.py: every agent in one loop on the memory bus, the kinematic plant, the real blackboard store)
once without faults, then once per fault of the matrix: a robot, a machine, the order and the blackboard each
killed and restarted after 3 s (wall), each cut off the network for 3 s (a paused process or a lost link), and a
robot killed for good. The faults strike at ``--at-sim-s`` (default 20 s: the robots carry the first parts).

Per fault it prints: when it was applied (simulated s); ``detected`` — simulated seconds until an agent reported
it (the order re-auctioning the victim's task: ``task_reauctioned``; "-" when nobody had to: the victim came back
within its grace and resumed); ``progress`` — simulated seconds from the fault to the next task transition on the
blackboard (the cell moving again); orders done; ``dup`` — tasks carried or processed by two agents (exactly-once
broken); ``inv`` — the run's invariant violations (deploy/invariants.py: lost or phantom work, one holder per
award, chained transports); the makespan and its ratio to the fault-free makespan. The last line gives the median
ratio. Figures are simulated time: they do not depend on the machine's load (wall-time bounds aside).

Run: ``python bench/faults.py [--scenario scenarios/paper.toml] [--at-sim-s 20] [--seed 0]``
"""

from __future__ import annotations

import sys
from pathlib import Path

# NOTE: `python bench/faults.py` puts bench/ first on sys.path; drop it so project packages resolve normally.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import asyncio  # noqa: E402
import logging  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
from dataclasses import dataclass  # noqa: E402

from deploy.inprocess import Fault, InProcessResult, InProcessSettings, run_in_process  # noqa: E402
from deploy.invariants import check_run  # noqa: E402
from fabcore.scenario import Scenario, load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True, kw_only=True)
class Row:
    name: str
    applied_s: float | None
    detected_s: float | None
    progress_s: float | None
    orders_done: int
    orders: int
    duplicates: int
    invariant_violations: int
    makespan_s: float | None


def makespan(res: InProcessResult) -> float | None:
    done = [o.t_s for o in res.orders.values() if o.status == "done"]
    return max(done) if len(done) == len(res.scenario.orders) else None


def duplicates(res: InProcessResult) -> int:
    """Tasks whose history names two agents in its carrying/processing entries."""
    n = 0
    for t in res.tasks.values():
        doing = {"picked_up", "delivered"} if t.kind == "transport" else {"processing", "done"}
        n += len({a for _, s, a in t.history if s in doing and a}) > 1
    return n


def row(name: str, res: InProcessResult) -> Row:
    applied = res.faults[0].applied_sim_s if res.faults else None
    target = res.faults[0].fault.target.split("-", 1)[-1] if res.faults else ""
    detected = None
    progress = None
    if applied is not None:
        hits = [e.t_s for e in res.agent_events("task_reauctioned")
                if e.t_s >= applied and target in str(e.detail.get("lost", ""))]
        detected = round(min(hits) - applied, 1) if hits else None
        later = [t for rec in res.tasks.values() for t, _, _ in rec.history if t > applied]
        progress = round(min(later) - applied, 1) if later else None
    ms = makespan(res)
    return Row(name=name, applied_s=applied, detected_s=detected, progress_s=progress,
               orders_done=sum(o.status == "done" for o in res.orders.values()), orders=len(res.scenario.orders),
               duplicates=duplicates(res), invariant_violations=len(check_run(res.scenario, res.tasks, res.orders)),
               makespan_s=round(ms, 1) if ms is not None else None)


def matrix(scenario: Scenario, at_s: float) -> list[tuple[str, Fault]]:
    robot, machine, order = scenario.robots[0].id, scenario.machines[1 % len(scenario.machines)].id, \
        scenario.orders[0].id
    out: list[tuple[str, Fault]] = []
    for target in (f"robot-{robot}", f"machine-{machine}", f"order-{order}", "blackboard"):
        out.append((f"{target} killed, back after 3 s", Fault(at_sim_s=at_s, target=target, action="restart",
                                                               duration_s=3.0)))
        out.append((f"{target} cut off 3 s", Fault(at_sim_s=at_s, target=target, action="cut", duration_s=3.0)))
    out.append((f"robot-{robot} killed for good", Fault(at_sim_s=at_s, target=f"robot-{robot}", action="kill")))
    return out


def one(scenario: Scenario, fault: Fault | None, seed: int) -> InProcessResult:
    with tempfile.TemporaryDirectory() as tmp:
        return asyncio.run(run_in_process(scenario, settings=InProcessSettings(seed=seed),
                                          faults=[fault] if fault else [], db_path=Path(tmp) / "bb.sqlite3"))


def fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--at-sim-s", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    scenario = load_scenario(args.scenario)
    base = row("no fault", one(scenario, None, args.seed))
    rows = [base] + [row(name, one(scenario, f, args.seed)) for name, f in matrix(scenario, args.at_sim_s)]
    head = (f"{'fault':36} {'at_s':>6} {'detected_s':>10} {'progress_s':>10} {'orders':>7} {'dup':>4} {'inv':>4} "
            f"{'makespan_s':>10} {'ratio':>6}")
    print(f"bench/faults.py: {args.scenario.name}, in-process tier, faults at t = {args.at_sim_s} s (simulated)")
    print(head)
    ratios = []
    for r in rows:
        ratio = (r.makespan_s / base.makespan_s) if r.makespan_s and base.makespan_s else None
        if ratio is not None and r is not base:
            ratios.append(ratio)
        print(f"{r.name:36} {fmt(r.applied_s):>6} {fmt(r.detected_s):>10} {fmt(r.progress_s):>10} "
              f"{r.orders_done:>3}/{r.orders:<3} {r.duplicates:>4} {r.invariant_violations:>4} "
              f"{fmt(r.makespan_s):>10} {('-' if ratio is None else f'{ratio:.2f}'):>6}")
    complete = sum(r.orders_done == r.orders and r.invariant_violations == 0 and r.duplicates == 0 for r in rows[1:])
    med = statistics.median(ratios) if ratios else float("nan")
    print(f"faulted runs complete and clean: {complete}/{len(rows) - 1}; median makespan ratio vs no fault: {med:.2f}")
    return 0 if complete == len(rows) - 1 else 1


if __name__ == "__main__":
    sys.exit(main())
