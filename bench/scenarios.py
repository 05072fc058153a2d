"""Generated-scenario benchmark: success rate, makespan and makespan over a lower bound, per fleet size.

Requires: the installed project. For each size (robots: 2, 4, 8, 12 by default) it generates ``--per-size``
scenarios with ``fabcore.generate`` (machines, orders and seed drawn from ``--seed``, see ``cases``) and runs
each on the in-process tier (``deploy.inprocess.run_in_process``: memory bus, kinematic plant, every agent in
one loop). Provides a table per size:

- success rate: every order done, the run's invariants hold (``deploy.invariants.check_run``), no
  robot-robot contact, minimum separation ≥ δ, no agent died, not timed out (the cell tier's verdict);
- makespan: simulated seconds until the last order was done (successful runs);
- makespan / lower bound: the lower bound is ``fabcore.checks.makespan_lower_bound_s`` — the latest, over
  the orders' parts, of release + the fastest route (processing on the fastest machines plus straight-line
  travel between the docks at v_max; no handling, waiting or auction time);
- wall time per run, and the failures by kind (timed out, order failed, invariant, contact, separation,
  agent died).

``--jobs N`` runs N cases at once (one process each; the in-process tier uses one core). ``--results FILE``
appends each outcome as a JSON line (with the git commit it ran on) and, on a rerun, takes the outcomes of
cases that FILE already holds for the same commit instead of running them again: a long sweep can be stopped
and resumed.

``--no-swaps`` turns the orders' swap rounds off (``auction.swap_rounds``), to compare the allocation's effect
on the makespan; ``--nmpc full`` solves every robot's NMPC in full every tick instead of the default real-time iteration
(``motion.nmpc_mode``).

Run: ``python bench/scenarios.py [--per-size 50] [--sizes 2,4,8,12] [--seed 0] [--jobs 2] [--results FILE]
[--no-swaps] [--nmpc full] [--json]``.
"""

from __future__ import annotations

import sys
from pathlib import Path

# NOTE: `python bench/scenarios.py` puts bench/ first on sys.path; drop it so project packages resolve normally.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse  # noqa: E402
import asyncio  # noqa: E402
import concurrent.futures  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import random  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402

from deploy.inprocess import InProcessResult, InProcessSettings, run_in_process  # noqa: E402
from deploy.invariants import check_run  # noqa: E402
from fabcore.checks import makespan_lower_bound_s  # noqa: E402
from fabcore.generate import GenerateParams, generate_scenario  # noqa: E402


@dataclass(frozen=True, kw_only=True)
class BenchSettings:
    sizes: tuple[int, ...] = (2, 4, 8, 12)
    per_size: int = 50
    seed: int = 0
    max_wall_s: float = 1800.0  # per run (wall); a run past it counts as timed out
    max_sim_s: float = 1800.0
    as_json: bool = False
    jobs: int = 1
    results: Path | None = None
    swap_rounds: bool = True  # the orders' swap rounds after each transport award (``--no-swaps``: off)
    nmpc_mode: str = "rti"  # motion.nmpc_mode (``--nmpc full``: solved in full every tick)


@dataclass(frozen=True, kw_only=True)
class Case:
    robots: int
    machines: int
    orders: int
    seed: int
    swap_rounds: bool = True
    nmpc_mode: str = "rti"

    @property
    def name(self) -> str:
        return (f"r{self.robots}-m{self.machines}-o{self.orders}-s{self.seed}" + ("" if self.swap_rounds else "-noswap")
                + ("" if self.nmpc_mode == "rti" else f"-{self.nmpc_mode}"))


@dataclass(frozen=True, kw_only=True)
class Outcome:
    case: str
    ok: bool
    failure: str  # "" if ok, else the first failed criterion and its detail
    makespan_s: float | None
    lower_bound_s: float
    sim_s: float
    wall_s: float


def cases(size: int, settings: BenchSettings) -> list[Case]:
    """``per_size`` cases of ``size`` robots: machines in [max(3, size/2), min(12, size + 2)], orders in
    [1, max(2, size/2 + 1)], generator seeds drawn from ``settings.seed`` (the same list every run)."""
    rng = random.Random(f"{settings.seed}:{size}")
    out = []
    for _ in range(settings.per_size):
        machines = rng.randint(max(3, size // 2), min(12, size + 2))
        orders = rng.randint(1, max(2, size // 2 + 1))
        out.append(Case(robots=size, machines=machines, orders=orders, seed=rng.randrange(1_000_000),
                        swap_rounds=settings.swap_rounds, nmpc_mode=settings.nmpc_mode))
    return out


def verdict(res: InProcessResult) -> str:
    """"" if the run is ok by the cell tier's criteria (tests/cell/conftest.py), else why not."""
    if res.timed_out:
        return f"timed out at sim {res.sim_s:.0f} s"
    if res.failed_agents:
        return "agent died: " + "; ".join(f"{k}: {v}" for k, v in sorted(res.failed_agents.items()))
    failed = {k: v.reason for k, v in res.orders.items() if v.status == "failed"}
    if failed:
        return "order failed: " + "; ".join(f"{k}: {v}" for k, v in sorted(failed.items()))
    broken = check_run(res.scenario, res.tasks, res.orders)
    if broken:
        return "invariant: " + "; ".join(broken[:3])
    if res.robot_contacts:
        return f"contact: {len(res.robot_contacts)} robot-robot contacts, first {res.robot_contacts[0]}"
    if res.min_separation_m < res.scenario.delta_m:
        return f"separation: {res.min_separation_m:.3f} m < δ between {res.min_separation_pair}"
    return ""


def run_case(case: Case, settings: BenchSettings) -> Outcome:
    scenario = generate_scenario(GenerateParams(robots=case.robots, machines=case.machines, orders=case.orders,
                                                seed=case.seed))
    scenario = scenario.model_copy(update={
        "auction": scenario.auction.model_copy(update={"swap_rounds": case.swap_rounds}),
        "motion": scenario.motion.model_copy(update={"nmpc_mode": case.nmpc_mode})})
    bound = makespan_lower_bound_s(scenario)

    async def bounded() -> InProcessResult:
        async with asyncio.timeout(settings.max_wall_s):
            return await run_in_process(scenario, settings=InProcessSettings(max_sim_s=settings.max_sim_s))

    t0 = time.perf_counter()
    try:
        res = asyncio.run(bounded())
    except TimeoutError:
        return Outcome(case=case.name, ok=False, failure=f"timed out: {settings.max_wall_s:g} s of wall time",
                       makespan_s=None, lower_bound_s=bound, sim_s=float("nan"), wall_s=time.perf_counter() - t0)
    why = verdict(res)
    done = [o.t_s for o in res.orders.values() if o.status == "done"]
    makespan = max(done) if done and not why else None
    return Outcome(case=case.name, ok=not why, failure=why, makespan_s=makespan, lower_bound_s=bound,
                   sim_s=res.sim_s, wall_s=res.wall_s)


def summarise(size: int, outcomes: list[Outcome]) -> dict[str, object]:
    ok = [o for o in outcomes if o.ok and o.makespan_s is not None]
    ratios = [o.makespan_s / o.lower_bound_s for o in ok if o.makespan_s is not None and o.lower_bound_s > 0]
    spans = [o.makespan_s for o in ok if o.makespan_s is not None]
    kinds: dict[str, int] = {}
    for o in outcomes:
        if not o.ok:
            kind = o.failure.split(":", 1)[0]
            kinds[kind] = kinds.get(kind, 0) + 1

    def med(xs: list[float]) -> float | None:
        return statistics.median(xs) if xs else None

    return {"robots": size, "runs": len(outcomes), "success_rate": len(ok) / len(outcomes) if outcomes else 0.0,
            "makespan_s_median": med(spans), "makespan_s_max": max(spans) if spans else None,
            "ratio_median": med(ratios), "ratio_max": max(ratios) if ratios else None,
            "wall_s_median": med([o.wall_s for o in outcomes]), "failures": kinds}


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parents[1],
                             capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out


def _known(results: Path | None, commit: str) -> dict[str, Outcome]:
    """The outcomes ``results`` holds for ``commit`` (a line that does not parse is named and skipped)."""
    if results is None or not results.exists():
        return {}
    known: dict[str, Outcome] = {}
    for n, line in enumerate(results.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if row.get("commit") == commit:
                known[row["case"]] = Outcome(**{k: row[k] for k in Outcome.__dataclass_fields__})
        except (ValueError, KeyError, TypeError) as err:
            print(f"{results}:{n}: skipped, not an outcome ({err})", file=sys.stderr)
    return known


def _run_case_quietly(case: Case, settings: BenchSettings) -> Outcome:
    logging.basicConfig(level=logging.ERROR, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return run_case(case, settings)


def main(settings: BenchSettings) -> int:
    logging.basicConfig(level=logging.ERROR, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    commit = _commit()
    known = _known(settings.results, commit)
    summaries = []
    runs: list[Outcome] = []

    def report(o: Outcome, *, cached: bool) -> None:
        if not cached and settings.results is not None:
            with settings.results.open("a") as f:
                f.write(json.dumps({"commit": commit, **asdict(o)}) + "\n")
        if not settings.as_json:
            span = "-" if o.makespan_s is None else f"{o.makespan_s:.1f} s"
            tag = "  (from --results)" if cached else ""
            print(f"  {o.case:24s} {'ok' if o.ok else 'FAIL':4s} makespan {span:>9s}  bound "
                  f"{o.lower_bound_s:6.1f} s  wall {o.wall_s:6.1f} s  {o.failure}{tag}", flush=True)

    with concurrent.futures.ProcessPoolExecutor(max_workers=max(1, settings.jobs)) as pool:
        for size in settings.sizes:
            todo = cases(size, settings)
            outcomes: dict[str, Outcome] = {}
            for case in todo:
                if case.name in known:
                    outcomes[case.name] = known[case.name]
                    report(known[case.name], cached=True)
            futures = {pool.submit(_run_case_quietly, c, settings): c for c in todo if c.name not in outcomes}
            for fut in concurrent.futures.as_completed(futures):
                o = fut.result()
                outcomes[o.case] = o
                report(o, cached=False)
            ordered = [outcomes[c.name] for c in todo]
            runs += ordered
            summaries.append(summarise(size, ordered))
    if settings.as_json:
        print(json.dumps({"settings": asdict(settings), "summary": summaries, "runs": [asdict(r) for r in runs]},
                         indent=2))
        return 0

    def f(v: object, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    print(f"\n{'robots':>6s} {'runs':>5s} {'success':>8s} {'makespan med':>13s} {'max':>8s} {'/bound med':>11s} "
          f"{'max':>6s} {'wall med':>9s}  failures")
    for s in summaries:
        print(f"{s['robots']:>6} {s['runs']:>5} {f(s['success_rate'], '.0%'):>8s} "
              f"{f(s['makespan_s_median'], '.1f'):>11s} s {f(s['makespan_s_max'], '.1f'):>6s} s "
              f"{f(s['ratio_median'], '.2f'):>10s}x {f(s['ratio_max'], '.2f'):>5s}x "
              f"{f(s['wall_s_median'], '.0f'):>7s} s  {s['failures'] or ''}")
    return 0


def _parse(argv: list[str]) -> BenchSettings:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--per-size", type=int, default=50, help="scenarios per fleet size")
    ap.add_argument("--sizes", default="2,4,8,12", help="fleet sizes (robots), comma-separated")
    ap.add_argument("--seed", type=int, default=0, help="seed of the case list")
    ap.add_argument("--max-wall-s", type=float, default=1800.0, help="wall-time bound of one run")
    ap.add_argument("--max-sim-s", type=float, default=1800.0, help="simulated-time bound of one run")
    ap.add_argument("--jobs", type=int, default=1, help="cases run at once (one process each)")
    ap.add_argument("--results", type=Path, default=None,
                    help="JSON-lines file: append each outcome; reuse those of the same commit on a rerun")
    ap.add_argument("--no-swaps", action="store_true", help="without the orders' swap rounds (to compare)")
    ap.add_argument("--nmpc", choices=("full", "rti"), default="rti", help="motion.nmpc_mode of every case")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    return BenchSettings(sizes=tuple(int(x) for x in a.sizes.split(",") if x.strip()), per_size=max(1, a.per_size),
                         seed=a.seed, max_wall_s=a.max_wall_s, max_sim_s=a.max_sim_s, as_json=a.json,
                         jobs=max(1, a.jobs), results=a.results, swap_rounds=not a.no_swaps,
                         nmpc_mode=a.nmpc)


if __name__ == "__main__":
    sys.exit(main(_parse(sys.argv[1:])))
