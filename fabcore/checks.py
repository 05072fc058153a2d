"""Scenario checks beyond field validation: can robots of this size do the work on this floor?

Requires: a ``Scenario`` that passed its models' validation (field types, unique ids, cross-references)
and numpy. Provides:

- ``check_scenario(scenario) -> CheckReport``: every ``Finding`` (error or warning), each naming its element
  by kind and id (``robot R3: start (1.10, 2.00) is inside machine M2``), never by a bare index;
- ``ScenarioCheckFailed`` (a ``ScenarioError``): raised by ``fabcore.scenario.parse_scenario`` and
  ``load_scenario`` when a report has errors, so that every process refuses a bad file at load (the CLIs
  turn ``ScenarioError`` into exit 2);
- ``estimate_order`` / ``makespan_lower_bound_s``: the cheapest plan of an order (what the budget warning
  compares against) and the fastest one (the benchmarks' lower bound on the makespan).

Errors (the scenario is refused):

- ``footprint``: a machine or station footprint reaches outside the floor or overlaps another machine,
  station or a wall (walls may overlap each other);
- ``dock_clear`` / ``start_clear``: a dock or a robot start closer than the chassis radius to a box (walls,
  machines, stations — its own included) or to the floor edge: the robot standing there would touch it;
- ``dock_spacing``: two docks closer than δ (robots at both would be closer than δ);
- ``start_spacing``: two robot starts closer than δ;
- ``parking``: a robot start (where the robot parks when idle) closer than δ to a dock;
- ``reachable``: a dock or start that a robot cannot reach from the free floor. The floor is rasterised
  as the robots' planner does (``agents/robot/navigation/grid.py``): cells of ``planning.grid_resolution_m``
  whose centre is closer than chassis radius + ``planning.inflation_margin_m`` to a box or the floor edge
  are blocked; cells closer than the chassis radius are never passable, margin-only cells may be crossed
  to join a dock to the largest free region. Flood fill (4-connected) from that region;
- ``routing``: a product's routing step that no machine offers.

Warnings (the scenario loads; ``microfab scenario check`` prints them):

- ``busy_radius``: a robot start within ``DOCK_CLEAR_M`` of a dock or of another start, or two docks within
  it: the robots count a dock (or a parking spot) as busy while any robot stands that close, so a robot
  parked there makes it busy for as long as it stays;
- ``budget``: an order's budget below its cheapest plan (processing price × time on the cheapest capable
  machine per step plus transport at the cheapest robot's cost per metre along straight lines between the
  docks; queueing and empty drives come on top, so the real cost is higher);
- ``due``: an order due before its fastest possible completion (processing plus straight-line travel at the
  fastest robot's v_max, from its release).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Final, Literal

import numpy as np
from numpy.typing import NDArray

from fabcore.errors import ScenarioError
from fabcore.scenario import Box, Machine, Order, Scenario, Station, Wall

#: A dock or parking spot counts as busy while a robot stands this close to it. Mirrors
#: ``agents.robot.params.RobotParams.dock_clear_m`` (fabcore may not import agents; a unit test keeps the two
#: equal).
DOCK_CLEAR_M: Final = 0.8

Severity = Literal["error", "warning"]
Rule = Literal["footprint", "dock_clear", "start_clear", "dock_spacing", "start_spacing", "parking", "reachable",
               "routing", "busy_radius", "budget", "due"]
XY = tuple[float, float]
BoolGrid = NDArray[np.bool_]


@dataclass(frozen=True)
class Finding:
    """One problem of a scenario: which rule, which element (``"robot R3"``) and what."""

    severity: Severity
    rule: Rule
    element: str
    message: str

    def __str__(self) -> str:
        return f"{self.element}: {self.message}"


@dataclass(frozen=True)
class CheckReport:
    findings: tuple[Finding, ...] = ()

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "warning"]

    @property
    def ok(self) -> bool:
        return not self.errors


class ScenarioCheckFailed(ScenarioError):
    """A scenario whose fields are valid but which robots cannot work on; ``findings`` lists the errors."""

    def __init__(self, source: str, findings: Sequence[Finding]) -> None:
        lines = [f"invalid scenario {source}:"] + [f"  {f}" for f in findings]
        super().__init__("\n".join(lines))
        self.source = source
        self.findings = tuple(findings)


@dataclass(frozen=True)
class OrderEstimate:
    """The cheapest and the fastest plan of one order, over all its parts (straight-line transport).

    ``cost`` = ``processing_cost`` + ``transport_cost`` (currency); ``fastest_s``: the slowest part's fastest
    route (processing plus travel at v_max), from the release."""

    order_id: str
    cost: float
    processing_cost: float
    transport_cost: float
    fastest_s: float


# --- geometry -----------------------------------------------------------------------------------------------
def _fmt(xy: XY) -> str:
    return f"({xy[0]:.2f}, {xy[1]:.2f})"


def _label(box: Box) -> str:
    if isinstance(box, Machine):
        return f"machine {box.id}"
    if isinstance(box, Station):
        return f"station {box.id}"
    if isinstance(box, Wall):
        return f"wall {box.id}"
    return "a box"


def _place_label(p: Machine | Station) -> str:
    return f"machine {p.id}" if isinstance(p, Machine) else f"station {p.id}"


def _edge_distance_m(s: Scenario, xy: XY) -> float:
    return min(xy[0], s.floor.width_m - xy[0], xy[1], s.floor.height_m - xy[1])


def _clearance_problem(s: Scenario, xy: XY) -> str | None:
    """Why a robot centred at ``xy`` would touch a box or the floor edge (None: it would not)."""
    r = s.robot_body.chassis_radius_m
    for box in s.obstacles():
        if box.contains(*xy):
            return f"is inside {_label(box)}"
    for box in s.obstacles():
        d = box.distance_m(*xy)
        if d < r - 1e-9:
            return f"is {d:.2f} m from {_label(box)}, closer than the chassis radius {r:g} m"
    e = _edge_distance_m(s, xy)
    if e < r - 1e-9:
        return f"is {e:.2f} m from the floor edge, closer than the chassis radius {r:g} m"
    return None


def _overlap(a: Box, b: Box) -> bool:
    eps = 1e-9
    return (a.x_min_m < b.x_max_m - eps and b.x_min_m < a.x_max_m - eps
            and a.y_min_m < b.y_max_m - eps and b.y_min_m < a.y_max_m - eps)


# --- the planning grid ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Grid:
    """The floor as the planner rasterises it: ``soft`` (chassis radius + margin) and ``hard`` (chassis radius)
    blocked cells, ``reach``: cells a robot can get to from the largest free region."""

    resolution_m: float
    soft: BoolGrid
    hard: BoolGrid
    reach: BoolGrid
    cx_m: NDArray[np.float64] = field(repr=False)
    cy_m: NDArray[np.float64] = field(repr=False)

    def cell(self, xy: XY) -> tuple[int, int] | None:
        ix, iy = math.floor(xy[0] / self.resolution_m), math.floor(xy[1] / self.resolution_m)
        h, w = self.soft.shape
        return (ix, iy) if 0 <= ix < w and 0 <= iy < h else None


def _flood(seed: BoolGrid, passable: BoolGrid) -> BoolGrid:
    """Cells 4-connected to ``seed`` through ``passable`` cells."""
    reach = seed & passable
    while True:
        grown = reach.copy()
        grown[1:, :] |= reach[:-1, :]
        grown[:-1, :] |= reach[1:, :]
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown &= passable
        if np.array_equal(grown, reach):
            return reach
        reach = grown


def _largest_region(free: BoolGrid) -> BoolGrid:
    left = free.copy()
    best = np.zeros_like(free)
    best_n = 0
    while left.any():
        flat = int(np.flatnonzero(left)[0])
        seed = np.zeros_like(free)
        seed.flat[flat] = True
        region = _flood(seed, free)
        n = int(region.sum())
        if n > best_n:
            best, best_n = region, n
        left &= ~region
        if best_n > int(left.sum()):
            break  # nothing left can be larger
    return best


def _rasterise(s: Scenario) -> _Grid:
    res = s.planning.grid_resolution_m
    w = max(1, math.ceil(s.floor.width_m / res - 1e-9))
    h = max(1, math.ceil(s.floor.height_m / res - 1e-9))
    cx: NDArray[np.float64] = (np.arange(w, dtype=np.float64) + 0.5) * res
    cy: NDArray[np.float64] = (np.arange(h, dtype=np.float64) + 0.5) * res
    xx, yy = np.meshgrid(cx, cy)  # shape (h, w)
    r_hard = s.robot_body.chassis_radius_m
    r_soft = r_hard + s.planning.inflation_margin_m
    soft = np.zeros((h, w), dtype=bool)
    hard = np.zeros((h, w), dtype=bool)
    for b in s.obstacles():
        dx = np.maximum(np.maximum(b.x_min_m - xx, xx - b.x_max_m), 0.0)
        dy = np.maximum(np.maximum(b.y_min_m - yy, yy - b.y_max_m), 0.0)
        d2 = dx * dx + dy * dy
        soft |= d2 < r_soft * r_soft
        hard |= d2 < r_hard * r_hard
    edge = np.minimum(np.minimum(xx, s.floor.width_m - xx), np.minimum(yy, s.floor.height_m - yy))
    soft |= edge < r_soft
    hard |= edge < r_hard
    main = _largest_region(~soft)
    reach = _flood(main, ~hard)
    return _Grid(resolution_m=res, soft=soft, hard=hard, reach=reach, cx_m=cx, cy_m=cy)


def _reach_problem(s: Scenario, grid: _Grid, xy: XY) -> str | None:
    cell = grid.cell(xy)
    r = s.robot_body.chassis_radius_m
    where = (f"for a robot of chassis radius {r:g} m (grid {grid.resolution_m:g} m, inflation margin "
             f"{s.planning.inflation_margin_m:g} m)")
    if cell is None:
        return "is outside the planning grid"
    ix, iy = cell
    if grid.hard[iy, ix]:
        centre = (float(grid.cx_m[ix]), float(grid.cy_m[iy]))
        near = min(s.obstacles(), key=lambda b: b.distance_m(*centre), default=None)
        what = "the floor edge"
        if near is not None and near.distance_m(*centre) <= _edge_distance_m(s, centre):
            what = _label(near)
        return (f"lies in grid cell {_fmt(centre)}, which is closer than the chassis radius to {what} "
                f"(grid {grid.resolution_m:g} m): the planner cannot use it")
    if not grid.reach[iy, ix]:
        return f"cannot be reached from the free floor {where}: it is walled off or the way is too narrow"
    return None


# --- the checks -----------------------------------------------------------------------------------------------
def _places(s: Scenario) -> list[Machine | Station]:
    return [*s.machines, *s.stations]


def _geometry(s: Scenario) -> Iterator[Finding]:
    delta = s.delta_m
    places = _places(s)
    flagged: set[str] = set()
    for p in places:
        el = _place_label(p)
        if (p.x_min_m < -1e-9 or p.y_min_m < -1e-9 or p.x_max_m > s.floor.width_m + 1e-9
                or p.y_max_m > s.floor.height_m + 1e-9):
            yield Finding("error", "footprint", el, "footprint reaches outside the floor")
    for a, b in itertools.combinations(places, 2):
        if _overlap(a, b):
            yield Finding("error", "footprint", _place_label(b), f"footprint overlaps {_place_label(a)}")
    for p in places:
        for wall in s.walls:
            if _overlap(wall, p):
                yield Finding("error", "footprint", _place_label(p), f"footprint overlaps wall {wall.id}")
    for p in places:
        xy = (p.dock.x_m, p.dock.y_m)
        why = _clearance_problem(s, xy)
        if why is not None:
            flagged.add(_place_label(p))
            yield Finding("error", "dock_clear", _place_label(p), f"dock {_fmt(xy)} {why}")
    for r in s.robots:
        xy = (r.start.x_m, r.start.y_m)
        why = _clearance_problem(s, xy)
        if why is not None:
            flagged.add(f"robot {r.id}")
            yield Finding("error", "start_clear", f"robot {r.id}", f"start {_fmt(xy)} {why}")
    for a, b in itertools.combinations(places, 2):
        d = math.hypot(a.dock.x_m - b.dock.x_m, a.dock.y_m - b.dock.y_m)
        if d < delta - 1e-9:
            yield Finding("error", "dock_spacing", _place_label(b),
                          f"dock {_fmt((b.dock.x_m, b.dock.y_m))} is {d:.2f} m from the dock of {_place_label(a)}, "
                          f"closer than δ = {delta:g} m")
        elif d < DOCK_CLEAR_M - 1e-9:
            yield Finding("warning", "busy_radius", _place_label(b),
                          f"dock is {d:.2f} m from the dock of {_place_label(a)}, within {DOCK_CLEAR_M:g} m: a robot "
                          "at one makes the other busy")
    for ra, rb in itertools.combinations(s.robots, 2):
        d = math.hypot(ra.start.x_m - rb.start.x_m, ra.start.y_m - rb.start.y_m)
        if d < delta - 1e-9:
            yield Finding("error", "start_spacing", f"robot {rb.id}",
                          f"start {_fmt((rb.start.x_m, rb.start.y_m))} is {d:.2f} m from robot {ra.id}'s start, "
                          f"closer than δ = {delta:g} m")
        elif d < DOCK_CLEAR_M - 1e-9:
            yield Finding("warning", "busy_radius", f"robot {rb.id}",
                          f"start is {d:.2f} m from robot {ra.id}'s start, within {DOCK_CLEAR_M:g} m: robots count "
                          "a parking spot as busy while another robot stands that close")
    for r in s.robots:
        for p in places:
            d = math.hypot(r.start.x_m - p.dock.x_m, r.start.y_m - p.dock.y_m)
            xy = (r.start.x_m, r.start.y_m)
            if d < delta - 1e-9:
                yield Finding("error", "parking", f"robot {r.id}",
                              f"start {_fmt(xy)} (its parking spot) is {d:.2f} m from the dock of {_place_label(p)}, "
                              f"closer than δ = {delta:g} m: a parked robot would block the dock")
            elif d < DOCK_CLEAR_M - 1e-9:
                yield Finding("warning", "busy_radius", f"robot {r.id}",
                              f"start {_fmt(xy)} (its parking spot) is {d:.2f} m from the dock of {_place_label(p)}, "
                              f"within {DOCK_CLEAR_M:g} m: while the robot is parked the dock counts as busy")
    grid = _rasterise(s)
    for p in places:
        el = _place_label(p)
        if el in flagged:
            continue
        why = _reach_problem(s, grid, (p.dock.x_m, p.dock.y_m))
        if why is not None:
            yield Finding("error", "reachable", el, f"dock {_fmt((p.dock.x_m, p.dock.y_m))} {why}")
    for r in s.robots:
        el = f"robot {r.id}"
        if el in flagged:
            continue
        why = _reach_problem(s, grid, (r.start.x_m, r.start.y_m))
        if why is not None:
            yield Finding("error", "reachable", el, f"start {_fmt((r.start.x_m, r.start.y_m))} {why}")


def _routings(s: Scenario) -> Iterator[Finding]:
    offered = {step for m in s.machines for step in m.capabilities}
    for p in s.products:
        for i, step in enumerate(p.routing):
            if step not in offered:
                yield Finding("error", "routing", f"product {p.id}",
                              f"routing step {i + 1} {step!r} is offered by no machine")


def _dist_m(a: Machine | Station, b: Machine | Station) -> float:
    return math.hypot(a.dock.x_m - b.dock.x_m, a.dock.y_m - b.dock.y_m)


def estimate_order(s: Scenario, o: Order) -> OrderEstimate | None:
    """The cheapest and the fastest plan of ``o`` (see ``OrderEstimate``); None if a step has no machine."""
    routing = s.product(o.product).routing
    stages: list[list[Machine]] = [[m for m in s.machines if step in m.capabilities] for step in routing]
    if any(not st for st in stages):
        return None
    cost_per_m = min(r.cost_per_m for r in s.robots)
    v_mps = max(r.limits.v_max_mps for r in s.robots)
    out = s.station(o.output)
    total_proc = total_move = 0.0
    fastest = 0.0
    for part in range(o.quantity):
        src = s.station(o.input_of(part))
        # Dynamic programme over the stages: (cost, processing part of it) and time, per machine.
        cost: dict[str, tuple[float, float]] = {src.id: (0.0, 0.0)}
        time_s: dict[str, float] = {src.id: 0.0}
        prev: list[Machine | Station] = [src]
        for step, machines in zip(routing, stages, strict=True):
            nxt_cost: dict[str, tuple[float, float]] = {}
            nxt_time: dict[str, float] = {}
            for m in machines:
                proc = m.price_per_s * m.capabilities[step]
                nxt_cost[m.id] = min((cost[a.id][0] + _dist_m(a, m) * cost_per_m + proc, cost[a.id][1] + proc)
                                     for a in prev)
                nxt_time[m.id] = min(time_s[a.id] + _dist_m(a, m) / v_mps for a in prev) + m.capabilities[step]
            cost, time_s, prev = nxt_cost, nxt_time, list(machines)
        best = min((cost[a.id][0] + _dist_m(a, out) * cost_per_m, cost[a.id][1]) for a in prev)
        total_proc += best[1]
        total_move += best[0] - best[1]
        fastest = max(fastest, min(time_s[a.id] + _dist_m(a, out) / v_mps for a in prev))
    return OrderEstimate(order_id=o.id, cost=total_proc + total_move, processing_cost=total_proc,
                         transport_cost=total_move, fastest_s=fastest)


def makespan_lower_bound_s(s: Scenario) -> float:
    """No run can finish before this: the latest over the orders' parts of release + the fastest route
    (processing plus straight-line travel at v_max; no waiting, handling or auction time)."""
    bound = 0.0
    for o in s.orders:
        est = estimate_order(s, o)
        if est is not None:
            bound = max(bound, o.release_s + est.fastest_s)
    return bound


def _orders(s: Scenario) -> Iterator[Finding]:
    for o in s.orders:
        est = estimate_order(s, o)
        if est is None:
            continue  # the routing error names the product
        if o.budget < est.cost - 1e-9:
            yield Finding("warning", "budget", f"order {o.id}",
                          f"budget {o.budget:g} is below the cheapest plan {est.cost:.2f} (processing "
                          f"{est.processing_cost:.2f} + transport at least {est.transport_cost:.2f}): it will fail")
        if o.due_s < o.release_s + est.fastest_s - 1e-9:
            yield Finding("warning", "due", f"order {o.id}",
                          f"due at {o.due_s:g} s, before its fastest possible completion at "
                          f"{o.release_s + est.fastest_s:.1f} s: it will be late")


def check_scenario(s: Scenario) -> CheckReport:
    """Every finding of the rules in the module docstring, errors first."""
    found = [*_geometry(s), *_routings(s), *_orders(s)]
    found.sort(key=lambda f: f.severity != "error")
    return CheckReport(tuple(found))


def raise_on_errors(report: CheckReport, *, source: str) -> None:
    """``ScenarioCheckFailed`` listing the report's errors, if it has any."""
    if report.errors:
        raise ScenarioCheckFailed(source, report.errors)


__all__ = ["DOCK_CLEAR_M", "CheckReport", "Finding", "OrderEstimate", "ScenarioCheckFailed", "check_scenario",
           "estimate_order", "makespan_lower_bound_s", "raise_on_errors"]
