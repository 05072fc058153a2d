"""Auction benchmark: allocation cost against the exact optimum, and one auction round over zenoh.

1. Allocation (pure, agents/allocation.py): seeded random pick-ups, drop-offs and robot positions
   on a 20 m x 20 m floor, several seeds; the sequential auction (tasks announced one at a time,
   lowest marginal-cost bid wins) and the batch auction (greedy global auction + transfer/swap
   contracts) against the optimum by ``scipy.optimize.linear_sum_assignment``, computed in the same
   run under the same cost model:

   - 10 tasks x 10 robots and 50 x 50: one task per robot, cost = position -> pick-up -> drop-off;
   - 50 tasks to 10 robots: capacity ceil(50/10) = 5 per robot, and each robot returns to its
     depot after every task (cost = depot -> pick-up -> drop-off -> depot), which makes a task's
     cost independent of the robot's other tasks, so the Hungarian method on replicated robot
     slots is the exact optimum of that model. Both auctions run under the same model.

   - the cell's allocator (``auction_with_swaps``: the sequential auction with one swap round after each
     award, what the orders and robots run over the bus, with the scenario's default ``swap_min_gain``;
     chained model only, so not on the depot case).

   Reported: median and max ratio auction / optimum of the total cost, and of the empty travel
   alone (total minus the loaded legs pick-up -> drop-off, which no allocation can change;
   cost_per_m = 1 for every robot, so cost = metres).

2. One auction round over zenoh: a router process (``python -m deploy.cli router``), 20 bidders —
   20 separate zenoh client sessions in 2 helper processes (10 sessions each), all connected
   through the router — each bidding its marginal cost (``marginal_cost`` of the announced task
   appended to its own route). The auctioneer (another client session, this process) measures
   ``Auctioneer.run`` = collect_bids (one query to ``robot/*/bid``, finished when all 20 answered)
   + the award to the lowest bidder (accept), on ``bus.runtime.run_loop``.

Targets (issue 6): batch cost <= 1.15x optimum at 50x50; one round <= 20 ms. Issue 14: the allocator the cell
uses (swaps) <= 1.05x the optimum at 50x50 and <= 1.15x on empty travel (medians); one round p50 <= 10 ms.

    python bench/auction.py [--seeds 10] [--rounds 200] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from agents.allocation import (  # noqa: E402
    Allocation,
    CostModel,
    RobotSpec,
    RouteState,
    TransportTask,
    auction_with_swaps,
    batch_auction,
    euclidean,
    marginal_cost,
    optimal_assignment,
    sequential_auction,
)
from agents.protocol import Auctioneer, AuctionParams, Bidder  # noqa: E402
from bus.bridge import Bus  # noqa: E402
from bus.messages import Announce, AwardMsg, AwardReply, BidReply, Improve, TaskRecord  # noqa: E402
from bus.runtime import run_loop, run_process  # noqa: E402
from bus.session import BusSettings  # noqa: E402
from fabcore.scenario import AuctionParams as ScenarioAuction  # noqa: E402

FLOOR_M = 20.0
SWAP_MIN_GAIN = ScenarioAuction().swap_min_gain  # what the cell's orders use (scenario default)
SITE = "bench"
N_BIDDERS = 20
WORKERS = 2
TASK_SEED = 12345


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def random_batch(n_tasks: int, n_robots: int, seed: int) -> tuple[list[TransportTask], list[RobotSpec]]:
    rng = np.random.default_rng(seed)
    tasks = [TransportTask(task_id=f"T{i:04d}", pickup_x_m=float(a), pickup_y_m=float(b), dropoff_x_m=float(c),
                           dropoff_y_m=float(d))
             for i, (a, b, c, d) in enumerate(rng.uniform(0.0, FLOOR_M, (n_tasks, 4)))]
    robots = [RobotSpec(robot_id=f"R{i:03d}", x_m=float(x), y_m=float(y))
              for i, (x, y) in enumerate(rng.uniform(0.0, FLOOR_M, (n_robots, 2)))]
    return tasks, robots


# --- 1. allocation -------------------------------------------------------------------------
CASES: tuple[tuple[str, int, int, CostModel, int], ...] = (
    ("10 tasks x 10 robots", 10, 10, "chained", 1),
    ("50 tasks x 50 robots", 50, 50, "chained", 1),
    ("50 tasks to 10 robots", 50, 10, "depot", 5),
)


def allocation_bench(seeds: int) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for name, n, m, model, cap in CASES:
        methods: dict[str, Any] = {"sequential": sequential_auction, "batch": batch_auction}
        if model == "chained":
            methods["cell (swaps)"] = auction_with_swaps
        per: dict[str, dict[str, list[float]]] = {k: {"ratio": [], "empty_ratio": [], "wall_ms": []}
                                                  for k in methods}
        opt_costs: list[float] = []
        opt_ms: list[float] = []
        for seed in range(seeds):
            tasks, robots = random_batch(n, m, seed)
            loaded = sum(euclidean(t.pickup, t.dropoff) for t in tasks)
            t0 = time.perf_counter()
            opt = optimal_assignment(tasks, robots, capacity=cap, model=model)
            opt_ms.append((time.perf_counter() - t0) * 1e3)
            opt_costs.append(opt.total_cost)
            for key, fn in methods.items():
                t0 = time.perf_counter()
                alloc: Allocation = (fn(tasks, robots, capacity=cap, min_gain=SWAP_MIN_GAIN) if key == "cell (swaps)"
                                     else fn(tasks, robots, capacity=cap, model=model))
                per[key]["wall_ms"].append((time.perf_counter() - t0) * 1e3)
                assigned = sorted(t.task_id for ts in alloc.routes.values() for t in ts)
                assert assigned == sorted(t.task_id for t in tasks), f"{key}: not every task once"
                assert max(len(ts) for ts in alloc.routes.values()) <= cap
                per[key]["ratio"].append(alloc.total_cost / opt.total_cost)
                per[key]["empty_ratio"].append((alloc.total_cost - loaded) / (opt.total_cost - loaded))
        row: dict[str, Any] = {"case": name, "tasks": n, "robots": m, "model": model, "capacity": cap,
                               "seeds": seeds, "optimum_cost_median": float(np.median(opt_costs)),
                               "optimum_wall_ms_median": float(np.median(opt_ms))}
        for key, d in per.items():
            row[key] = {"ratio_median": float(np.median(d["ratio"])), "ratio_max": float(np.max(d["ratio"])),
                        "empty_ratio_median": float(np.median(d["empty_ratio"])),
                        "empty_ratio_max": float(np.max(d["empty_ratio"])),
                        "wall_ms_median": float(np.median(d["wall_ms"]))}
        out.append(row)
    return out


# --- 2. one round over zenoh -------------------------------------------------------------
def bench_tasks(n: int) -> list[TransportTask]:
    tasks, _ = random_batch(n, 0, TASK_SEED)
    return tasks


def worker_main(endpoint: str, first: int, count: int, n_tasks: int) -> int:
    """``count`` bidder sessions (ids B<first>..), each with its own route; runs until SIGTERM."""
    task_list = bench_tasks(n_tasks)
    tasks = {t.task_id: t for t in task_list}
    rng = np.random.default_rng(first)

    def serve(bus: Bus, idx: int) -> None:
        agent_id = f"B{idx:02d}"
        x, y = rng.uniform(0.0, FLOOR_M, 2)
        held = tuple(task_list[int(k)] for k in rng.integers(0, n_tasks, int(rng.integers(0, 3))))
        route = RouteState(robot=RobotSpec(robot_id=agent_id, x_m=float(x), y_m=float(y),
                                           cost_per_m=float(rng.uniform(0.8, 1.2))), tasks=held)

        async def on_bid(ann: Announce) -> BidReply:
            cost = marginal_cost(route, tasks[ann.task.task_id])
            return BidReply(auction_id=ann.auction_id, bidder=agent_id, cost=cost)

        async def on_award(award: AwardMsg) -> AwardReply:
            return AwardReply(auction_id=award.auction_id, bidder=agent_id, accepted=True)

        Bidder(bus, kind="robot", agent_id=agent_id, on_bid=on_bid, on_award=on_award).serve()
        bus.declare_token(bus.keys.alive("robot", agent_id))

    async def main() -> None:
        settings = BusSettings(site=SITE, mode="client", connect=(endpoint,))
        async with contextlib.AsyncExitStack() as stack:
            for i in range(count):
                serve(await stack.enter_async_context(Bus.open(settings)), first + i)
            await asyncio.Event().wait()

    return run_process(main, name=f"bench bidders {first}..{first + count - 1}")


async def round_bench(endpoint: str, rounds: int, n_tasks: int, warmup: int = 20) -> dict[str, Any]:
    settings = BusSettings(site=SITE, mode="client", connect=(endpoint,))
    tasks = bench_tasks(n_tasks)
    async with Bus.open(settings) as bus:
        ids = [f"B{i:02d}" for i in range(N_BIDDERS)]
        await bus.wait_alive([bus.keys.alive("robot", i) for i in ids], timeout_s=60)
        auc = Auctioneer(bus, kind="robot", params=AuctionParams(award_timeout_s=1.0, max_rounds=1))
        collect_ms: list[float] = []
        offer_ms: list[float] = []
        collect, offer = auc.collect_bids, auc.offer

        async def timed_collect(ann: Announce) -> list[BidReply]:
            t0 = time.perf_counter()
            try:
                return await collect(ann)
            finally:
                collect_ms.append((time.perf_counter() - t0) * 1e3)

        async def timed_offer(bidder: str, award: AwardMsg) -> AwardReply | None:
            t0 = time.perf_counter()
            try:
                return await offer(bidder, award)
            finally:
                offer_ms.append((time.perf_counter() - t0) * 1e3)

        def announce(k: int) -> Announce:
            t = tasks[k % n_tasks]
            rec = TaskRecord(task_id=t.task_id, kind="transport", order_id="O1", part=0, status="open")
            return Announce(auction_id=f"bench-{k}", task=rec, deadline_s=1.0, budget_left=1e9)

        for _ in range(200):  # queryables propagate after the tokens: wait for all 20 bids
            if len(await auc.collect_bids(announce(0))) == N_BIDDERS:
                break
            await asyncio.sleep(0.05)
        auc.collect_bids = timed_collect  # type: ignore[method-assign,assignment]
        auc.offer = timed_offer  # type: ignore[method-assign]
        round_ms: list[float] = []
        swap_ms: list[float] = []
        bids_seen: list[int] = []
        for k in range(warmup + rounds):
            t0 = time.perf_counter()
            ann = announce(k)
            out = await auc.run(ann, max_cost=math.inf)
            dt = (time.perf_counter() - t0) * 1e3
            # A swap round after the award (agents/order.py) asking all 20 — the worst case: the cell asks only the
            # robots that answered "queue full" and hold a task they could give back, and holds none without them.
            t1 = time.perf_counter()
            awarded = ann.task.transition("awarded", t_s=0.0, assignee=out.winner, price=out.cost)
            swap = Announce(auction_id=f"{ann.auction_id}-swap", task=awarded, deadline_s=1.0, budget_left=1e9,
                            improve=Improve(holder=out.winner, from_x_m=0.0, from_y_m=0.0, cost_per_m=1.0,
                                            price=out.cost))
            offers = await collect(swap)
            dt_swap = (time.perf_counter() - t1) * 1e3
            if k >= warmup:
                round_ms.append(dt)
                swap_ms.append(dt + dt_swap)
                bids_seen.append(min(len(out.bids), len(offers)))
                costs = [b.cost for b in out.bids if b.cost is not None]
                assert out.cost == min(costs), "the lowest bid did not win"
        collect_ms, offer_ms = collect_ms[-rounds:], offer_ms[-rounds:]

    def pct(xs: list[float]) -> dict[str, float]:
        a = np.asarray(xs)
        return {"p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)),
                "max_ms": float(a.max()), "n": len(xs)}

    return {"bidders": N_BIDDERS, "sessions": "20 zenoh client sessions in 2 processes, through a router",
            "round": pct(round_ms), "collect_bids": pct(collect_ms), "award": pct(offer_ms),
            "round_and_swap_round": pct(swap_ms),
            "bids_per_round_min": min(bids_seen)}


def zenoh_bench(rounds: int) -> dict[str, Any]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cli = [sys.executable, "-m", "deploy.cli"]
    n_tasks = 100
    procs = [subprocess.Popen([*cli, "router", "--listen", endpoint, "--site", SITE], cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)]
    try:
        per = N_BIDDERS // WORKERS
        for w in range(WORKERS):
            procs.append(subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "--worker", endpoint, str(w * per), str(per),
                 str(n_tasks)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True))
        return run_loop(round_bench(endpoint, rounds, n_tasks))
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)


# --- report --------------------------------------------------------------------------------
def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        endpoint, first, count, n_tasks = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
        return worker_main(endpoint, first, count, n_tasks)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-zenoh", action="store_true", help="allocation only")
    args = ap.parse_args()
    alloc = allocation_bench(args.seeds)
    rnd = None if args.no_zenoh else zenoh_bench(args.rounds)
    fifty = next(r for r in alloc if r["tasks"] == 50 and r["robots"] == 50)
    cell = fifty["cell (swaps)"]
    targets = {"batch_50x50_ratio_max<=1.15": fifty["batch"]["ratio_max"] <= 1.15,
               "cell_50x50_ratio_p50<=1.05": cell["ratio_median"] <= 1.05,
               "cell_50x50_empty_p50<=1.15": cell["empty_ratio_median"] <= 1.15}
    if rnd is not None:
        targets["round_p50<=20ms"] = rnd["round"]["p50_ms"] <= 20.0
        targets["round_p50<=10ms"] = rnd["round"]["p50_ms"] <= 10.0
    result = {"allocation": alloc, "zenoh_round": rnd, "targets": targets}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"allocation cost / optimum (linear_sum_assignment, same run, same cost model), {args.seeds} seeds, "
          f"{FLOOR_M:.0f} m x {FLOOR_M:.0f} m floor")
    print("  one task per robot: cost = position -> pick-up -> drop-off;")
    print("  50 to 10: capacity 5, robots return to their depot after each task (exact optimum of that model);")
    print("  'empty' = the ratio of the empty travel alone (total minus the loaded legs no allocation changes)")
    hdr = (f"{'case':<24}{'method':<14}{'ratio p50':>10}{'ratio max':>10}{'empty p50':>10}{'empty max':>10}"
           f"{'wall ms':>9}")
    print(hdr)
    for r in alloc:
        for key in ("sequential", "batch", "cell (swaps)"):
            if key not in r:
                continue
            d = r[key]
            print(f"{r['case']:<24}{key:<14}{d['ratio_median']:>9.3f}x{d['ratio_max']:>9.3f}x"
                  f"{d['empty_ratio_median']:>9.3f}x{d['empty_ratio_max']:>9.3f}x{d['wall_ms_median']:>9.1f}")
        print(f"{'':<24}{'optimum':<14}{'1.000x':>10}{'':>30}{r['optimum_wall_ms_median']:>9.1f}"
              f"   (median cost {r['optimum_cost_median']:.1f})")
    if rnd is not None:
        print(f"\none auction round over zenoh: {rnd['sessions']}, {rnd['round']['n']} rounds "
              f"(every round got {rnd['bids_per_round_min']}+ bids)")
        print(f"{'measure':<28}{'p50 ms':>9}{'p95 ms':>9}{'max ms':>9}")
        for name, key in (("round (collect + award)", "round"), ("  collect_bids", "collect_bids"),
                          ("  award (accept)", "award"), ("round + a swap round of all 20", "round_and_swap_round")):
            d = rnd[key]
            print(f"{name:<28}{d['p50_ms']:>9.2f}{d['p95_ms']:>9.2f}{d['max_ms']:>9.2f}")
    for t, ok in targets.items():
        print(f"target {t}: {'met' if ok else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
