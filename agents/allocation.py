"""Task allocation by auction: the robots' bids (marginal costs) and the batch allocators.

Pure (numpy and scipy only, no zenoh): the robot agent prices its bids with ``marginal_cost``;
``bench/auction.py`` and the unit tests compare the auctions with the exact optimum.

Requires: transport tasks (pick-up and drop-off points in metres), robots (position, speed,
cost rate) and a distance function ``distance_fn(a_xy, b_xy) -> metres`` — Euclidean by
default; the robot agent passes a grid shortest-path distance (``math.inf`` where unreachable:
such a bid is not made).

Provides:

- ``marginal_cost(route, task, distance_fn, model=)``: what appending ``task`` to the robot's
  route costs — the paper's "bids = robot costs";
- ``sequential_auction``: the contract net as the agents run it — tasks announced one at a
  time in order, each robot with room bids its marginal cost, the lowest bid wins (ties by
  robot id);
- ``auction_with_swaps``: what the cell runs — the sequential auction, each award followed by one *swap
  round* (``swap_gain``, ``best_improvement``; below);
- ``batch_auction``: the batch mode (greedy global auction + swap/transfer contracts, below);
- ``optimal_assignment``: the exact optimum (``scipy.optimize.linear_sum_assignment``) for the
  cost models in which one exists;
- ``route_cost`` / ``allocation_cost``: the one cost function every allocator is scored by.

Cost models (``CostModel``), the same for the auctions and the optimum they are compared with:

- ``"chained"`` — a robot serves its tasks in order: from its position (or its last drop-off)
  to the pick-up, then to the drop-off. Cost = metres × ``cost_per_m``. With one task per robot
  (``capacity=1``) a task's cost is position → pick-up → drop-off and the Hungarian method on
  that N×M matrix is the exact optimum. With several tasks per robot the exact optimum is a
  vehicle-routing problem (NP-hard): no exact baseline is claimed for it.
- ``"depot"`` — a robot returns to its depot (its start position) after every task: a task's
  cost is depot → pick-up → drop-off → depot, independent of the robot's other tasks. With a
  capacity of ``c`` tasks per robot, the Hungarian method on the N × (M·c) matrix of replicated
  robot slots is the exact optimum of this model — the honest baseline for N tasks > M robots.

Batch mode (``batch_auction``), a combinatorial contract net in two phases:

1. greedy global auction: each round every robot with room bids its marginal cost on every
   open task, the globally lowest bid wins (ties by robot id, then task order); only the
   winner's bids change for the next round;
2. improvement contracts until none gains (Sandholm's O- and S-contracts): a *transfer* moves
   one task to another robot with room (appended to its route), a *swap* exchanges one task of
   robot A with one task of robot B in place; the best improving contract is made each step.
   Each accepted contract lowers the total cost strictly, so the loop ends.

The cell's mode (``auction_with_swaps``; the orders and robots run it over the bus, ``agents/order.py``): an order
auctions a task as it becomes ready (the lowest marginal-cost bid wins), then runs one swap round for it among the
robots that could not bid because their queue is full: each offers to take the new task in place of the last task
it holds and has not picked up, and to give that one back (the cell saves ``swap_gain``). The largest saving above
``min_gain`` is made; the task given back is auctioned again by its order, and its own swap round follows — a chain
of exchanges that ends because each lowers the total cost by more than ``min_gain``. (A robot with room bid in the
auction, and the winner's bid was the lowest: taking the task over could not save anything, so it is not asked.)
Every step is an award of one order's task by that order (no agent writes another's records), so it works across
processes with the same fencing as any re-award. On the 50×50 case it is within a few per cent of the optimum
where the sequential auction alone is 7 % above (``python bench/auction.py``).

Measured against the optimum (``python bench/auction.py``): ≤ 1.15× at 50×50 is the target.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from fabcore.errors import AuctionError

XY = tuple[float, float]
DistanceFn = Callable[[XY, XY], float]
CostModel = Literal["chained", "depot"]

_EPS = 1e-9


def euclidean(a: XY, b: XY) -> float:
    """Straight-line distance in metres."""
    return math.hypot(b[0] - a[0], b[1] - a[1])


@dataclass(frozen=True, kw_only=True)
class TransportTask:
    """Carry a part from the pick-up point to the drop-off point (floor coordinates, metres)."""

    task_id: str
    pickup_x_m: float
    pickup_y_m: float
    dropoff_x_m: float
    dropoff_y_m: float

    @property
    def pickup(self) -> XY:
        return (self.pickup_x_m, self.pickup_y_m)

    @property
    def dropoff(self) -> XY:
        return (self.dropoff_x_m, self.dropoff_y_m)


@dataclass(frozen=True, kw_only=True)
class RobotSpec:
    """A transport robot: where it is (its depot in the ``depot`` model), how fast, what a metre costs."""

    robot_id: str
    x_m: float
    y_m: float
    speed_mps: float = 0.5
    cost_per_m: float = 1.0

    def __post_init__(self) -> None:
        if not self.speed_mps > 0.0:
            raise ValueError(f"robot {self.robot_id}: speed_mps must be > 0, got {self.speed_mps}")
        if not self.cost_per_m >= 0.0:
            raise ValueError(f"robot {self.robot_id}: cost_per_m must be >= 0, got {self.cost_per_m}")

    @property
    def position(self) -> XY:
        return (self.x_m, self.y_m)


@dataclass(frozen=True, kw_only=True)
class RouteState:
    """A robot and the tasks it already holds, in the order it will serve them."""

    robot: RobotSpec
    tasks: tuple[TransportTask, ...] = ()

    @property
    def end(self) -> XY:
        """Where the robot will be when its route is done (chained model): the last drop-off."""
        return self.tasks[-1].dropoff if self.tasks else self.robot.position

    def with_task(self, task: TransportTask) -> RouteState:
        return RouteState(robot=self.robot, tasks=(*self.tasks, task))


def marginal_distance_m(route: RouteState, task: TransportTask, distance_fn: DistanceFn = euclidean, *,
                        model: CostModel = "chained") -> float:
    """Metres the robot drives more when ``task`` is appended to its route."""
    if model == "chained":
        return distance_fn(route.end, task.pickup) + distance_fn(task.pickup, task.dropoff)
    depot = route.robot.position
    return (distance_fn(depot, task.pickup) + distance_fn(task.pickup, task.dropoff)
            + distance_fn(task.dropoff, depot))


def marginal_cost(route: RouteState, task: TransportTask, distance_fn: DistanceFn = euclidean, *,
                  model: CostModel = "chained", queue_price_per_s: float = 0.0, handling_s: float = 0.0) -> float:
    """The robot's bid: cost of appending ``task`` to its route (``math.inf``: cannot reach it).

    chained: (travel from the last drop-off, or the robot's position, to the pick-up, plus
    pick-up to drop-off) × ``cost_per_m``; depot: depot → pick-up → drop-off → depot × ``cost_per_m``.
    With ``queue_price_per_s`` > 0 (what the cell's robots bid) the time the task waits behind the route
    already held — its driving time plus ``handling_s`` per pick-up and per drop-off — is priced too, so that
    work spreads over idle robots. This is the one pricing function: the robot agent bids with it and the
    auction benchmark measures it.
    """
    cost = marginal_distance_m(route, task, distance_fn, model=model) * route.robot.cost_per_m
    if queue_price_per_s > 0.0 and route.tasks:
        cost += queue_price_per_s * queue_time_s(route, distance_fn, model=model, handling_s=handling_s)
    return cost


def queue_time_s(route: RouteState, distance_fn: DistanceFn = euclidean, *, model: CostModel = "chained",
                 handling_s: float = 0.0) -> float:
    """Time until the route held is done: its driving time plus ``handling_s`` per pick-up and drop-off."""
    return route_duration_s(route, distance_fn, model=model) + 2.0 * handling_s * len(route.tasks)


def route_distance_m(route: RouteState, distance_fn: DistanceFn = euclidean, *,
                     model: CostModel = "chained") -> float:
    """Metres driven to serve the whole route (the sum of the appended marginal distances)."""
    total = 0.0
    state = RouteState(robot=route.robot)
    for t in route.tasks:
        total += marginal_distance_m(state, t, distance_fn, model=model)
        state = state.with_task(t)
    return total


def route_cost(route: RouteState, distance_fn: DistanceFn = euclidean, *,
               model: CostModel = "chained") -> float:
    """Cost of the whole route: its metres × the robot's ``cost_per_m``."""
    return route_distance_m(route, distance_fn, model=model) * route.robot.cost_per_m


def route_duration_s(route: RouteState, distance_fn: DistanceFn = euclidean, *,
                     model: CostModel = "chained") -> float:
    """Driving time of the route at the robot's speed (no loading time)."""
    return route_distance_m(route, distance_fn, model=model) / route.robot.speed_mps


@dataclass(frozen=True, kw_only=True)
class Allocation:
    """Which robot serves which tasks, in which order, and what it costs (under ``model``)."""

    method: str
    model: CostModel
    routes: Mapping[str, tuple[TransportTask, ...]]
    total_cost: float
    rounds: int = 0
    contracts: int = 0
    detail: Mapping[str, float] = field(default_factory=dict)

    def assignee(self) -> dict[str, str]:
        """task id -> robot id."""
        return {t.task_id: rid for rid, ts in self.routes.items() for t in ts}


def allocation_cost(routes: Mapping[str, Sequence[TransportTask]], robots: Sequence[RobotSpec],
                    distance_fn: DistanceFn = euclidean, *, model: CostModel = "chained") -> float:
    """Total cost of ``routes`` (robot id -> tasks in order): the score of every allocator."""
    by_id = {r.robot_id: r for r in robots}
    return sum(route_cost(RouteState(robot=by_id[rid], tasks=tuple(ts)), distance_fn, model=model)
               for rid, ts in routes.items())


def _cached(distance_fn: DistanceFn) -> DistanceFn:
    memo: dict[tuple[XY, XY], float] = {}

    def d(a: XY, b: XY) -> float:
        key = (a, b)
        v = memo.get(key)
        if v is None:
            v = memo[key] = distance_fn(a, b)
        return v

    return d


def _check(tasks: Sequence[TransportTask], robots: Sequence[RobotSpec], capacity: int | None) -> None:
    if not robots:
        raise AuctionError(f"{len(tasks)} tasks but no robot to bid")
    ids = [r.robot_id for r in robots]
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate robot ids: {sorted(ids)}")
    tids = [t.task_id for t in tasks]
    if len(set(tids)) != len(tids):
        raise ValueError("duplicate task ids")
    if capacity is not None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if len(tasks) > capacity * len(robots):
            raise AuctionError(f"{len(tasks)} tasks exceed the capacity of {len(robots)} robots x {capacity}")


def _finish(method: str, model: CostModel, robots: Sequence[RobotSpec],
            routes: dict[str, list[TransportTask]], distance_fn: DistanceFn, *, rounds: int,
            contracts: int = 0, detail: Mapping[str, float] | None = None) -> Allocation:
    frozen = {r.robot_id: tuple(routes[r.robot_id]) for r in robots}
    return Allocation(method=method, model=model, routes=frozen,
                      total_cost=allocation_cost(frozen, robots, distance_fn, model=model),
                      rounds=rounds, contracts=contracts, detail=dict(detail or {}))


def sequential_auction(tasks: Sequence[TransportTask], robots: Sequence[RobotSpec], *,
                       capacity: int | None = None, distance_fn: DistanceFn = euclidean,
                       model: CostModel = "chained", queue_price_per_s: float = 0.0,
                       handling_s: float = 0.0) -> Allocation:
    """Announce the tasks one at a time, in order; the lowest marginal-cost bid wins each.

    Ties go to the lowest robot id; a robot holding ``capacity`` tasks does not bid; an
    infinite bid (unreachable) is no bid. ``AuctionError`` if a task gets no bid. The bids are
    ``marginal_cost`` with ``queue_price_per_s`` and ``handling_s``, as the cell's robots bid.
    """
    _check(tasks, robots, capacity)
    d = _cached(distance_fn)
    states = {r.robot_id: RouteState(robot=r) for r in robots}
    order = sorted(states)
    for task in tasks:
        best: tuple[float, str] | None = None
        for rid in order:
            st = states[rid]
            if capacity is not None and len(st.tasks) >= capacity:
                continue
            bid = marginal_cost(st, task, d, model=model, queue_price_per_s=queue_price_per_s,
                                handling_s=handling_s)
            if math.isfinite(bid) and (best is None or bid < best[0] - _EPS):
                best = (bid, rid)
        if best is None:
            raise AuctionError(f"{task.task_id}: no robot bid (all at capacity or none can reach it)")
        states[best[1]] = states[best[1]].with_task(task)
    routes = {rid: list(st.tasks) for rid, st in states.items()}
    return _finish("sequential", model, robots, routes, d, rounds=len(tasks))


def batch_auction(tasks: Sequence[TransportTask], robots: Sequence[RobotSpec], *,
                  capacity: int | None = None, distance_fn: DistanceFn = euclidean,
                  model: CostModel = "chained", improve: bool = True,
                  max_contracts: int = 100_000) -> Allocation:
    """Greedy global auction, then transfer and swap contracts until none gains (module docstring).

    Provides an ``Allocation`` with ``rounds`` = greedy rounds, ``contracts`` = improving
    contracts made and ``detail["greedy_cost"]`` = the cost before the contracts.
    """
    _check(tasks, robots, capacity)
    d = _cached(distance_fn)
    rids = sorted(r.robot_id for r in robots)
    robot_of = {r.robot_id: r for r in robots}
    n, m = len(tasks), len(rids)
    routes: dict[str, list[TransportTask]] = {rid: [] for rid in rids}

    def bids_of(i: int) -> np.ndarray:
        st = RouteState(robot=robot_of[rids[i]], tasks=tuple(routes[rids[i]]))
        return np.array([marginal_cost(st, t, d, model=model) for t in tasks], dtype=float)

    bids = np.vstack([bids_of(i) for i in range(m)]) if n else np.zeros((m, 0))
    bids[~np.isfinite(bids)] = np.inf
    open_ = np.ones(n, dtype=bool)
    rounds = 0
    while open_.any():
        masked = np.where(open_[None, :], bids, np.inf)
        if capacity is not None:
            full = np.array([len(routes[rid]) >= capacity for rid in rids])
            masked[full, :] = np.inf
        flat = int(np.argmin(masked))  # row-major: ties -> lowest robot id, then first task
        i, j = divmod(flat, n)
        if not math.isfinite(masked[i, j]):
            left = [tasks[int(k)].task_id for k in np.flatnonzero(open_)]
            raise AuctionError(f"no robot bid on {left} (all at capacity or none can reach them)")
        routes[rids[i]].append(tasks[j])
        open_[j] = False
        rounds += 1
        bids[i] = bids_of(i)
        bids[i, ~np.isfinite(bids[i])] = np.inf
    greedy_cost = allocation_cost(routes, robots, d, model=model)
    contracts = _improve(routes, robot_of, d, model=model, capacity=capacity,
                         max_contracts=max_contracts) if improve else 0
    return _finish("batch" if improve else "greedy", model, robots, routes, d, rounds=rounds,
                   contracts=contracts, detail={"greedy_cost": greedy_cost})


def _improve(routes: dict[str, list[TransportTask]], robot_of: Mapping[str, RobotSpec], d: DistanceFn, *,
             model: CostModel, capacity: int | None, max_contracts: int) -> int:
    """Best-improvement transfer/swap contracts between pairs of robots; returns how many were made."""
    rids = sorted(routes)

    def cost(rid: str, ts: Sequence[TransportTask]) -> float:
        return route_cost(RouteState(robot=robot_of[rid], tasks=tuple(ts)), d, model=model)

    current = {rid: cost(rid, routes[rid]) for rid in rids}
    made = 0
    while made < max_contracts:
        best_gain = _EPS * max(1.0, sum(current.values()))
        best: tuple[str, str, list[TransportTask], list[TransportTask]] | None = None
        for a in rids:
            ra = routes[a]
            for b in rids:
                if b == a:
                    continue
                rb = routes[b]
                base = current[a] + current[b]
                room_b = capacity is None or len(rb) < capacity
                for i in range(len(ra)):
                    without = ra[:i] + ra[i + 1:]
                    if room_b:  # transfer: a's task i goes to the end of b's route
                        new_a, new_b = without, [*rb, ra[i]]
                        gain = base - cost(a, new_a) - cost(b, new_b)
                        if gain > best_gain:
                            best_gain, best = gain, (a, b, new_a, new_b)
                    if b < a:
                        continue  # each unordered pair once for swaps
                    for j in range(len(rb)):  # swap: a's task i <-> b's task j, in place
                        new_a = [*ra[:i], rb[j], *ra[i + 1:]]
                        new_b = [*rb[:j], ra[i], *rb[j + 1:]]
                        gain = base - cost(a, new_a) - cost(b, new_b)
                        if gain > best_gain:
                            best_gain, best = gain, (a, b, new_a, new_b)
        if best is None:
            break
        a, b, new_a, new_b = best
        routes[a], routes[b] = new_a, new_b
        current[a], current[b] = cost(a, new_a), cost(b, new_b)
        made += 1
    return made


def in_place_distance_m(from_xy: XY, task: TransportTask, distance_fn: DistanceFn = euclidean) -> float:
    """Metres a robot at ``from_xy`` (where its route reaches the task) drives for it: to the pick-up, then to
    the drop-off (chained model; the task is the last of its route)."""
    return distance_fn(from_xy, task.pickup) + distance_fn(task.pickup, task.dropoff)


def swap_gain(*, holder_from: XY, holder_cost_per_m: float, task: TransportTask, mine: TransportTask,
              my_cost_task: float, my_cost_mine: float, distance_fn: DistanceFn = euclidean) -> float:
    """What the cell saves when a robot takes ``task`` (awarded to the holder, the last of its route, reached
    from ``holder_from``) in place of ``mine`` (the last of its own route), and the holder takes ``mine`` in
    place of ``task``. ``my_cost_task`` / ``my_cost_mine``: the bidder's marginal costs of either task in that
    place (``marginal_cost`` on its route without ``mine``); the time priced for waiting behind a queue is the
    same for either task in one place, so on the holder's side only the metres differ."""
    holder_delta = holder_cost_per_m * (in_place_distance_m(holder_from, task, distance_fn)
                                        - in_place_distance_m(holder_from, mine, distance_fn))
    return holder_delta + my_cost_mine - my_cost_task


@dataclass(frozen=True, kw_only=True)
class Improvement:
    """An offer in a swap round: ``bidder`` takes the task at ``cost``, giving ``release`` back; ``gain``: what the
    cell saves."""

    bidder: str
    cost: float
    gain: float
    release: str


def best_improvement(offers: Sequence[Improvement], min_gain: float) -> Improvement | None:
    """The offer that saves most, if it saves more than ``min_gain`` (ties: the lowest bidder id)."""
    best: Improvement | None = None
    for o in sorted(offers, key=lambda o: o.bidder):
        if math.isfinite(o.gain) and math.isfinite(o.cost) and o.gain > min_gain + _EPS and (
                best is None or o.gain > best.gain + _EPS):
            best = o
    return best


def auction_with_swaps(tasks: Sequence[TransportTask], robots: Sequence[RobotSpec], *,
                       capacity: int | None = None, distance_fn: DistanceFn = euclidean,
                       queue_price_per_s: float = 0.0, handling_s: float = 0.0, min_gain: float = 0.0,
                       max_chain: int = 1000) -> Allocation:
    """The cell's allocation (module docstring, "The cell's mode"), chained model: each task is auctioned as in
    ``sequential_auction``, then one swap round is held for it among the full robots; a task given back is
    auctioned again (with its own swap round) before the next task. ``contracts`` = swaps made. Without a
    ``capacity`` no robot is ever full: the same as ``sequential_auction``."""
    _check(tasks, robots, capacity)
    d = _cached(distance_fn)
    states = {r.robot_id: RouteState(robot=r) for r in robots}
    order = sorted(states)
    swaps = rounds = 0

    def bid_of(st: RouteState, task: TransportTask) -> float:
        return marginal_cost(st, task, d, queue_price_per_s=queue_price_per_s, handling_s=handling_s)

    def award(task: TransportTask) -> str:
        best: tuple[float, str] | None = None
        for rid in order:
            st = states[rid]
            if capacity is not None and len(st.tasks) >= capacity:
                continue
            bid = bid_of(st, task)
            if math.isfinite(bid) and (best is None or bid < best[0] - _EPS):
                best = (bid, rid)
        if best is None:
            raise AuctionError(f"{task.task_id}: no robot bid (all at capacity or none can reach it)")
        states[best[1]] = states[best[1]].with_task(task)
        return best[1]

    def swap_round(task: TransportTask, holder: str) -> TransportTask | None:
        nonlocal swaps
        h = states[holder]
        holder_from = RouteState(robot=h.robot, tasks=h.tasks[:-1]).end
        offers: list[Improvement] = []
        for rid in order:
            st = states[rid]
            if rid == holder or capacity is None or len(st.tasks) < capacity or not st.tasks:
                continue
            mine, base = st.tasks[-1], RouteState(robot=st.robot, tasks=st.tasks[:-1])
            cost = bid_of(base, task)
            gain = swap_gain(holder_from=holder_from, holder_cost_per_m=h.robot.cost_per_m, task=task, mine=mine,
                             my_cost_task=cost, my_cost_mine=bid_of(base, mine), distance_fn=d)
            offers.append(Improvement(bidder=rid, cost=cost, gain=gain, release=mine.task_id))
        best = best_improvement(offers, min_gain)
        if best is None:
            return None
        swaps += 1
        states[holder] = RouteState(robot=h.robot, tasks=h.tasks[:-1])
        taker = states[best.bidder]
        states[best.bidder] = RouteState(robot=taker.robot, tasks=(*taker.tasks[:-1], task))
        return taker.tasks[-1]

    for task in tasks:
        pending: TransportTask | None = task
        for _ in range(max_chain):
            if pending is None:
                break
            rounds += 1
            pending = swap_round(pending, award(pending))
        if pending is not None:
            award(pending)
    routes = {rid: list(st.tasks) for rid, st in states.items()}
    return _finish("swaps", "chained", robots, routes, d, rounds=rounds, contracts=swaps,
                   detail={"swaps": float(swaps)})


def optimal_assignment(tasks: Sequence[TransportTask], robots: Sequence[RobotSpec], *,
                       capacity: int | None = None, distance_fn: DistanceFn = euclidean,
                       model: CostModel = "chained") -> Allocation:
    """The exact optimum by ``scipy.optimize.linear_sum_assignment``, where one exists.

    - ``model="chained"``: one task per robot (``capacity`` None or 1, N tasks <= M robots);
      cost of task j for robot i = (position → pick-up → drop-off) × cost_per_m.
    - ``model="depot"``: every robot may take ``capacity`` tasks (default ceil(N/M)); cost of
      task j for robot i = (depot → pick-up → drop-off → depot) × cost_per_m, independent of
      the robot's other tasks, so the Hungarian method on the N × (M·capacity) matrix of
      replicated robot slots is exact.

    ``ValueError`` for the chained model with more than one task per robot (a routing problem
    with no exact baseline here); ``AuctionError`` if some task cannot be served at all.
    """
    n, m = len(tasks), len(robots)
    if model == "chained":
        if capacity not in (None, 1) or n > m:
            raise ValueError("chained model: the exact optimum is computed for one task per robot only "
                             f"(got {n} tasks, {m} robots, capacity {capacity}); use model='depot'")
        cap = 1
    else:
        cap = capacity if capacity is not None else max(1, math.ceil(n / max(m, 1)))
    _check(tasks, robots, cap)
    d = _cached(distance_fn)
    order = sorted(robots, key=lambda r: r.robot_id)
    per_robot = np.array([[marginal_cost(RouteState(robot=r), t, d, model=model) for t in tasks]
                          for r in order], dtype=float).reshape(m, n)
    cost = np.repeat(per_robot, cap, axis=0).T  # N tasks x (M * cap) slots, slot s -> robot s // cap
    finite = np.isfinite(cost)
    big = (float(cost[finite].max()) + 1.0) * (n + 1) if finite.any() else 1.0
    # NOTE: imported here: scipy.optimize costs ~0.5 s and ~40 MB at import, and only the benchmark's optimum
    # needs it (robots and orders price and allocate without it).
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(np.where(finite, cost, big))
    if n and not finite[rows, cols].all():
        bad = [tasks[r].task_id for r, c in zip(rows, cols, strict=True) if not finite[r, c]]
        raise AuctionError(f"no robot can serve {bad}")
    routes: dict[str, list[TransportTask]] = {r.robot_id: [] for r in order}
    for r, c in sorted(zip(rows.tolist(), cols.tolist(), strict=True)):
        routes[order[c // cap].robot_id].append(tasks[r])
    return _finish("optimal", model, robots, routes, d, rounds=0)
