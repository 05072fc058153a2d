"""Auction allocation (agents/allocation.py) against the exact optimum of the same cost model."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from agents.allocation import (
    Improvement,
    RobotSpec,
    RouteState,
    TransportTask,
    allocation_cost,
    auction_with_swaps,
    batch_auction,
    best_improvement,
    marginal_cost,
    optimal_assignment,
    route_cost,
    sequential_auction,
    swap_gain,
)
from fabcore.errors import AuctionError


def task(tid: str, px: float, py: float, dx: float, dy: float) -> TransportTask:
    return TransportTask(task_id=tid, pickup_x_m=px, pickup_y_m=py, dropoff_x_m=dx, dropoff_y_m=dy)


def batch(n_tasks: int, n_robots: int, seed: int) -> tuple[list[TransportTask], list[RobotSpec]]:
    """Seeded random pick-ups, drop-offs and robot positions on a 20 m x 20 m floor."""
    rng = np.random.default_rng(seed)
    tasks = [task(f"T{i:03d}", *map(float, row)) for i, row in enumerate(rng.uniform(0, 20, (n_tasks, 4)))]
    robots = [RobotSpec(robot_id=f"R{i:03d}", x_m=float(x), y_m=float(y))
              for i, (x, y) in enumerate(rng.uniform(0, 20, (n_robots, 2)))]
    return tasks, robots


def check_complete(routes: dict[str, tuple[TransportTask, ...]], tasks: list[TransportTask],
                   capacity: int | None) -> None:
    counts = Counter(t.task_id for ts in routes.values() for t in ts)
    assert counts == Counter(t.task_id for t in tasks), "every task assigned exactly once"
    if capacity is not None:
        assert max(len(ts) for ts in routes.values()) <= capacity


def test_marginal_cost_of_an_appended_task_on_a_hand_made_example() -> None:
    robot = RobotSpec(robot_id="R1", x_m=0.0, y_m=0.0, cost_per_m=2.0)
    first = task("A", 3.0, 4.0, 3.0, 10.0)  # 5 m to the pick-up, 6 m loaded
    empty = RouteState(robot=robot)
    assert marginal_cost(empty, first) == pytest.approx(2.0 * (5.0 + 6.0))
    held = empty.with_task(first)
    second = task("B", 6.0, 14.0, 6.0, 20.0)  # from A's drop-off (3, 10): 5 m, then 6 m
    assert marginal_cost(held, second) == pytest.approx(2.0 * (5.0 + 6.0))
    assert route_cost(held.with_task(second)) == pytest.approx(44.0)
    # Depot model: to the pick-up, the load, and back home from the drop-off (10.44 m).
    assert marginal_cost(held, second, model="depot") == pytest.approx(
        2.0 * (math.hypot(6, 14) + 6.0 + math.hypot(6, 20)))
    # A grid distance is passed in by the robot agent: Manhattan here.
    manhattan = lambda a, b: abs(a[0] - b[0]) + abs(a[1] - b[1])  # noqa: E731
    assert marginal_cost(held, second, manhattan) == pytest.approx(2.0 * (3 + 4 + 6))
    # Unreachable: an infinite bid, which the auctions treat as no bid.
    assert marginal_cost(held, second, lambda a, b: math.inf) == math.inf


def test_sequential_auction_lowest_bid_wins_ties_by_robot_id_and_full_robots_do_not_bid() -> None:
    robots = [RobotSpec(robot_id="R2", x_m=0.0, y_m=0.0), RobotSpec(robot_id="R1", x_m=0.0, y_m=0.0),
              RobotSpec(robot_id="R3", x_m=100.0, y_m=0.0)]
    tasks = [task("A", 1.0, 0.0, 2.0, 0.0), task("B", 1.0, 0.0, 2.0, 0.0), task("C", 1.0, 0.0, 2.0, 0.0)]
    alloc = sequential_auction(tasks, robots, capacity=1)
    assert alloc.assignee() == {"A": "R1", "B": "R2", "C": "R3"}  # R1 wins the tie; R3 only when alone
    unlimited = sequential_auction(tasks, robots)
    # Without capacity R1, ending at x=2 after A, bids 1 + 1 for B, the same as R2 from x=0: tie to R1.
    assert unlimited.assignee() == {"A": "R1", "B": "R1", "C": "R1"}
    with pytest.raises(AuctionError, match="exceed the capacity"):
        sequential_auction([*tasks, task("D", 0, 0, 1, 1)], robots, capacity=1)


@pytest.mark.parametrize(("n_tasks", "n_robots"), [(10, 10), (50, 50)])
def test_batch_auction_is_within_15_percent_of_the_one_task_per_robot_optimum(n_tasks: int,
                                                                               n_robots: int) -> None:
    for seed in range(3):
        tasks, robots = batch(n_tasks, n_robots, seed)
        opt = optimal_assignment(tasks, robots)
        auc = batch_auction(tasks, robots, capacity=1)
        seq = sequential_auction(tasks, robots, capacity=1)
        for alloc in (opt, auc, seq):
            check_complete(dict(alloc.routes), tasks, capacity=1)
            assert alloc.total_cost == pytest.approx(allocation_cost(alloc.routes, robots))
        ratio = auc.total_cost / opt.total_cost
        assert 1.0 - 1e-9 <= ratio <= 1.15, f"{n_tasks}x{n_robots} seed {seed}: batch/optimum {ratio:.3f}"
        seq_ratio = seq.total_cost / opt.total_cost
        assert seq_ratio >= 1.0 - 1e-9, f"sequential beat the optimum: ratio {seq_ratio:.3f}"
        assert auc.total_cost <= auc.detail["greedy_cost"] + 1e-9


def test_fifty_tasks_to_ten_robots_depot_model_against_the_replicated_slot_optimum() -> None:
    for seed in range(2):
        tasks, robots = batch(50, 10, seed)
        capacity = 5  # ceil(50 / 10)
        opt = optimal_assignment(tasks, robots, model="depot")
        auc = batch_auction(tasks, robots, capacity=capacity, model="depot")
        seq = sequential_auction(tasks, robots, capacity=capacity, model="depot")
        for alloc in (opt, auc, seq):
            check_complete(dict(alloc.routes), tasks, capacity)
            assert alloc.total_cost == pytest.approx(allocation_cost(alloc.routes, robots, model="depot"))
        ratio = auc.total_cost / opt.total_cost
        assert 1.0 - 1e-9 <= ratio <= 1.15, f"50 tasks/10 robots seed {seed}: batch/optimum {ratio:.3f}"
        assert seq.total_cost / opt.total_cost >= 1.0 - 1e-9


def test_the_hungarian_optimum_matches_brute_force_on_a_small_batch() -> None:
    import itertools

    tasks, robots = batch(5, 5, seed=7)
    opt = optimal_assignment(tasks, robots)
    best = min(
        sum(marginal_cost(RouteState(robot=r), t) for r, t in zip(perm, tasks, strict=True))
        for perm in itertools.permutations(robots)
    )
    assert opt.total_cost == pytest.approx(best)


def test_optimum_refuses_the_chained_model_with_several_tasks_per_robot() -> None:
    tasks, robots = batch(6, 3, seed=1)
    with pytest.raises(ValueError, match="one task per robot"):
        optimal_assignment(tasks, robots, capacity=2)


def test_unreachable_tasks_get_no_bid() -> None:
    robots = [RobotSpec(robot_id="R1", x_m=0.0, y_m=0.0)]
    tasks = [task("A", 1.0, 0.0, 2.0, 0.0)]
    never = lambda a, b: math.inf  # noqa: E731
    with pytest.raises(AuctionError, match="no robot bid"):
        sequential_auction(tasks, robots, distance_fn=never)
    with pytest.raises(AuctionError, match="no robot bid"):
        batch_auction(tasks, robots, distance_fn=never)


def test_swap_gain_on_a_hand_made_crossing() -> None:
    """The holder H at (0, 0) won A (pick-up 10 m east), a robot Q at (10, 0) holds B (pick-up at H's feet): each
    takes the other's, and the cell saves both approaches (10 m each, at H's 2 per metre and Q's 1)."""
    a, b = task("A", 10.0, 0.0, 10.0, 1.0), task("B", 0.0, 0.0, 0.0, 1.0)
    q = RouteState(robot=RobotSpec(robot_id="Q", x_m=10.0, y_m=0.0))
    gain = swap_gain(holder_from=(0.0, 0.0), holder_cost_per_m=2.0, task=a, mine=b, my_cost_task=marginal_cost(q, a),
                     my_cost_mine=marginal_cost(q, b))
    assert gain == pytest.approx(2.0 * (11.0 - 1.0) + (11.0 - 1.0))
    # The same exchange seen from the other side saves the same.
    h = RouteState(robot=RobotSpec(robot_id="H", x_m=0.0, y_m=0.0, cost_per_m=2.0))
    back = swap_gain(holder_from=(10.0, 0.0), holder_cost_per_m=1.0, task=b, mine=a, my_cost_task=marginal_cost(h, b),
                     my_cost_mine=marginal_cost(h, a))
    assert back == pytest.approx(gain)


def test_best_improvement_takes_the_largest_saving_above_the_threshold_ties_by_bidder() -> None:
    offers = [Improvement(bidder="R3", cost=5.0, gain=2.0, release="T8"),
              Improvement(bidder="R2", cost=6.0, gain=2.0, release="T9"),
              Improvement(bidder="R1", cost=4.0, gain=0.4, release="T7"),
              Improvement(bidder="R4", cost=math.inf, gain=9.0, release="T6")]
    best = best_improvement(offers, 0.5)
    assert best is not None and (best.bidder, best.release) == ("R2", "T9")
    assert best_improvement(offers[2:3], 0.5) is None  # saves less than the threshold
    assert best_improvement([], 0.0) is None


@pytest.mark.parametrize("capacity", [1, 2])
def test_the_cells_swap_rounds_come_within_5_percent_of_the_optimum_where_the_sequential_auction_does_not(
        capacity: int) -> None:
    """50 tasks x 50 robots, the seeds of bench/auction.py's first five: the swaps the cell runs (one round after
    each award, a given-back task auctioned again) against the Hungarian optimum (one task per robot): within 5 %
    in the median, where the sequential auction alone is ~7 % above it. With room for two tasks per robot the
    swaps start once robots are full; the result is still within 5 % of the one-task optimum."""
    swap_ratios, seq_ratios = [], []
    for seed in range(5):
        tasks, robots = batch(50, 50, seed)
        opt = optimal_assignment(tasks, robots)
        alloc = auction_with_swaps(tasks, robots, capacity=capacity, min_gain=0.5)
        check_complete(dict(alloc.routes), tasks, capacity=capacity)
        assert alloc.total_cost == pytest.approx(allocation_cost(alloc.routes, robots))
        assert alloc.contracts == alloc.detail["swaps"] > 0
        swap_ratios.append(alloc.total_cost / opt.total_cost)
        seq_ratios.append(sequential_auction(tasks, robots, capacity=1).total_cost / opt.total_cost)
    if capacity == 1:
        assert min(swap_ratios) >= 1.0 - 1e-9
    assert float(np.median(swap_ratios)) <= 1.05, swap_ratios
    assert float(np.median(seq_ratios)) > 1.05, seq_ratios  # the bar the swaps clear is a real one
