"""Random valid floors: a scenario generator, deterministic by seed, and a TOML writer for scenarios.

Requires: the scenario models and checks (``fabcore.scenario``, ``fabcore.checks``). Provides:

- ``GenerateParams`` (robots, machines, orders, seed, optional floor size) and ``Layout`` (the spacing rules);
- ``generate_scenario(params) -> Scenario``: a floor that passes every check of ``fabcore.checks`` without a
  warning. ``ScenarioError`` if the parameters are out of range or a given floor is too small (naming the
  size needed);
- ``scenario_to_toml(scenario, header=...) -> str``: the scenario in the shape of ``scenarios/*.toml``
  (``[[machines]]``, ``[[stations]]``, ... with inline poses; fields at their default left out), which
  ``load_scenario`` reads back to an equal ``Scenario``; ``generate_toml(params)``: both, with a header
  naming the command that made the file. Same parameters → byte-identical text.

The layout (``Layout`` holds every distance; see docs/scenario.md):

- machines stand along the top and bottom edges of the floor, one per slot of at least
  ``machine_pitch_m`` (≥ 1 m free between neighbours), their docks ``dock_offset_m`` in front, facing them;
- input stations stand along one side edge (left or right, by seed), output stations along the other, docks
  facing them, at least ``station_pitch_m`` apart;
- robots start — and park when idle — on a parking block in the middle of the floor: one row (≤ 5 robots)
  or two, ``parking_pitch_m`` apart (more than the robots' dock-busy radius ``checks.DOCK_CLEAR_M``), so
  every spot lies on the block's edge and none is near a dock;
- a ring aisle of at least ``aisle_m`` (between robots standing at the docks and parked robots) and
  ``side_aisle_m`` (between the station docks and the block's ends) runs around the block;
- without a floor size, the floor is the smallest that fits; a larger floor spreads the slots.

What is random (by seed): machine and station sizes, the slots' order and jitter, which side holds the
inputs, the steps, capabilities (every step offered by one machine at least), times and prices, products and
their routings, the orders (product, quantity, stations, release), the robots' spots, headings and cost per
metre. Budgets are generous (several times the cheapest plan plus congestion) and due times lie well after
the fastest completion (plus all the cell's processing, one part after another), so neither should make an
order fail.
"""

from __future__ import annotations

import json
import math
import random
import re
from dataclasses import dataclass, field

from fabcore.checks import check_scenario, estimate_order, raise_on_errors
from fabcore.errors import ScenarioError
from fabcore.scenario import Scenario

STEPS = ("mill", "drill", "turn", "grind", "assemble", "test", "polish", "coat", "inspect", "weld", "clean", "pack")
MAX_ROBOTS = 60
MAX_MACHINES = 24
MAX_ORDERS = 100


@dataclass(frozen=True, kw_only=True)
class Layout:
    """Distances of the generated layout (metres) and the planning settings written into the file."""

    dock_offset_m: float = 0.35       # dock centre in front of its box's edge (chassis 0.15 + 0.2 clear)
    machine_pitch_m: float = 2.0      # slot width along the top/bottom edge (machines ≤ 1 m wide)
    machine_gap_m: float = 1.0        # free floor between neighbouring machines, at least
    machine_x_margin_m: float = 1.6   # first slot starts this far from the side edges (the station columns)
    machine_size_x_m: tuple[float, float] = (0.6, 1.0)
    machine_size_y_m: tuple[float, float] = (0.5, 0.8)
    station_size_x_m: float = 0.4
    station_size_y_m: tuple[float, float] = (0.6, 0.8)
    station_pitch_m: float = 1.6      # station docks at least this far apart
    station_y_margin_m: float = 1.4   # stations keep this far from the top and bottom edges
    parking_pitch_m: float = 1.1      # parking spots this far apart (> DOCK_CLEAR_M + 2 arrival tolerances)
    parking_one_row_max: int = 5      # up to this many robots park in one row, more in two
    aisle_m: float = 1.6              # between robots at the machine docks and parked robots (chassis edges)
    side_aisle_m: float = 2.0         # between robots at the station docks and the parking block's ends
    min_floor_m: tuple[float, float] = (6.0, 5.0)
    chassis_radius_m: float = 0.15    # the scenario's default robot body
    grid_resolution_m: float = 0.2
    inflation_margin_m: float = 0.1
    dt_long_s: float = 0.5
    process_time_s: tuple[float, float] = (4.0, 14.0)
    price_per_s: tuple[float, float] = (0.5, 1.5)
    cost_per_m: tuple[float, float] = (0.8, 1.2)
    max_capabilities: int = 3         # per machine (more only if needed to offer every step)
    max_routing: int = 3              # steps per product
    max_products: int = 3
    release_spread_s: float = 5.0     # order i is released in [0, i × this] (at most 30 s)


@dataclass(frozen=True, kw_only=True)
class GenerateParams:
    robots: int
    machines: int
    orders: int
    seed: int = 0
    floor_m: tuple[float, float] | None = None  # (width, height); None: the smallest that fits
    max_quantity: int = 2                       # parts per order: 1..max_quantity
    name: str | None = None                     # default gen-r<N>-m<M>-o<K>-s<S>
    site: str = "demo"                          # the README's hand-started processes use site demo
    layout: Layout = field(default_factory=Layout)

    def __post_init__(self) -> None:
        if not 1 <= self.robots <= MAX_ROBOTS:
            raise ScenarioError(f"robots must be 1..{MAX_ROBOTS}, got {self.robots}")
        if not 1 <= self.machines <= MAX_MACHINES:
            raise ScenarioError(f"machines must be 1..{MAX_MACHINES}, got {self.machines}")
        if not 0 <= self.orders <= MAX_ORDERS:
            raise ScenarioError(f"orders must be 0..{MAX_ORDERS}, got {self.orders}")
        if not 1 <= self.max_quantity <= 100:
            raise ScenarioError(f"max_quantity must be 1..100, got {self.max_quantity}")

    @property
    def scenario_name(self) -> str:
        return self.name or f"gen-r{self.robots}-m{self.machines}-o{self.orders}-s{self.seed}"


def parse_floor(text: str) -> tuple[float, float]:
    """``"12x8"`` → (12.0, 8.0) metres; ScenarioError otherwise."""
    m = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]*)?)\s*[xX×]\s*([0-9]+(?:\.[0-9]*)?)\s*", text)
    if m is None or float(m.group(1)) <= 0 or float(m.group(2)) <= 0:
        raise ScenarioError(f"floor {text!r} is not WIDTHxHEIGHT in metres, e.g. 12x8")
    return float(m.group(1)), float(m.group(2))


def _r(x: float, q: float = 0.01) -> float:
    """Round to a multiple of ``q`` (and to a short decimal repr)."""
    return round(round(x / q) * q, 4)


def _ceil(x: float, q: float = 0.1) -> float:
    return round(math.ceil(x / q - 1e-9) * q, 4)


@dataclass(frozen=True)
class _Plan:
    """The sizes that follow from the counts: parking rows and columns, machines per edge, minimum floor."""

    rows: int
    cols: int
    n_top: int
    n_bottom: int
    min_w_m: float
    min_h_m: float


def _plan(p: GenerateParams, extra_top: bool) -> _Plan:
    lay = p.layout
    rows = 1 if p.robots <= lay.parking_one_row_max else 2
    cols = math.ceil(p.robots / rows)
    n_top = (p.machines + 1) // 2 if extra_top else p.machines // 2
    n_bottom = p.machines - n_top
    block_len = (cols - 1) * lay.parking_pitch_m
    r = lay.chassis_radius_m
    station_dock_x = lay.station_size_x_m + lay.dock_offset_m
    w_machines = 2 * lay.machine_x_margin_m + max(n_top, n_bottom) * lay.machine_pitch_m
    w_parking = block_len + 2 * (station_dock_x + r + lay.side_aisle_m + r)
    dock_depth = lay.machine_size_y_m[1] + lay.dock_offset_m + r  # from the edge to a docked robot's far side
    h_parking = 2 * (dock_depth + lay.aisle_m + r) + (rows - 1) * lay.parking_pitch_m
    min_w = _ceil(max(w_machines, w_parking, lay.min_floor_m[0]))
    min_h = _ceil(max(h_parking, lay.min_floor_m[1]))
    return _Plan(rows=rows, cols=cols, n_top=n_top, n_bottom=n_bottom, min_w_m=min_w, min_h_m=min_h)


def _stations_per_side(h_m: float, lay: Layout) -> int:
    band = h_m - 2 * lay.station_y_margin_m
    return max(1, min(3, math.floor(band / lay.station_pitch_m + 1e-9)))


def generate_scenario(p: GenerateParams) -> Scenario:
    """A random valid floor (see the module docstring); the same parameters give the same scenario."""
    lay = p.layout
    rng = random.Random(p.seed)
    plan = _plan(p, extra_top=rng.random() < 0.5)
    if p.floor_m is None:
        w, h = plan.min_w_m, plan.min_h_m
    else:
        w, h = p.floor_m
        if w < plan.min_w_m - 1e-9 or h < plan.min_h_m - 1e-9:
            raise ScenarioError(
                f"floor {w:g} x {h:g} m is too small for {p.robots} robots and {p.machines} machines with "
                f"comfortable aisles: it needs at least {plan.min_w_m:g} x {plan.min_h_m:g} m")
    dx = lay.dock_offset_m

    # Machines: slots along the top and bottom edges.
    steps = list(STEPS[: min(len(STEPS), max(2, rng.randint(2, p.machines + 1)))])
    rng.shuffle(steps)
    caps: list[dict[str, float]] = [{} for _ in range(p.machines)]
    for i, step in enumerate(steps):  # every step offered by at least one machine
        caps[i % p.machines][step] = _r(rng.uniform(*lay.process_time_s), 0.5)
    for c in caps:  # every machine offers one step at least, most a few
        for _ in range(rng.randint(0 if c else 1, lay.max_capabilities - len(c))):
            c.setdefault(rng.choice(steps), _r(rng.uniform(*lay.process_time_s), 0.5))
    order_of_machines = list(range(p.machines))
    rng.shuffle(order_of_machines)
    slots: list[tuple[str, int, int]] = [("top", k, plan.n_top) for k in range(plan.n_top)]
    slots += [("bottom", k, plan.n_bottom) for k in range(plan.n_bottom)]
    machines: list[dict[str, object]] = []
    x_a, x_b = lay.machine_x_margin_m, w - lay.machine_x_margin_m
    for mi, (edge, k, n) in zip(order_of_machines, slots, strict=True):
        pitch = (x_b - x_a) / n
        sx = _r(rng.uniform(*lay.machine_size_x_m), 0.1)
        sy = _r(rng.uniform(*lay.machine_size_y_m), 0.1)
        jitter = max(0.0, (pitch - sx - lay.machine_gap_m) / 2)
        x = _r(x_a + pitch * (k + 0.5) + rng.uniform(-jitter, jitter), 0.05)
        if edge == "top":
            y, dock_y, yaw = h - sy / 2, h - sy - dx, round(math.pi / 2, 6)
        else:
            y, dock_y, yaw = sy / 2, sy + dx, round(-math.pi / 2, 6)
        machines.append({"id": f"M{mi + 1}", "x_m": _r(x), "y_m": _r(y), "size_x_m": sx, "size_y_m": sy,
                         "dock": {"x_m": _r(x), "y_m": _r(dock_y), "yaw_rad": yaw},
                         "price_per_s": _r(rng.uniform(*lay.price_per_s), 0.05), "capabilities": caps[mi]})
    machines.sort(key=lambda m: int(str(m["id"])[1:]))

    # Stations: inputs along one side edge, outputs along the other.
    per_side = _stations_per_side(h, lay)
    n_in, n_out = rng.randint(1, per_side), rng.randint(1, min(2, per_side))
    inputs_left = rng.random() < 0.5
    stations: list[dict[str, object]] = []
    for kind, n, left in (("input", n_in, inputs_left), ("output", n_out, not inputs_left)):
        y_lo, band = lay.station_y_margin_m, h - 2 * lay.station_y_margin_m
        spacing = band / n
        jitter = max(0.0, min(0.2, (spacing - lay.station_pitch_m) / 2))
        for k in range(n):
            sy = _r(rng.uniform(*lay.station_size_y_m), 0.1)
            y = _r(y_lo + spacing * (k + 0.5) + rng.uniform(-jitter, jitter), 0.05)
            sx = lay.station_size_x_m
            x, dock_x, yaw = (sx / 2, sx + dx, round(math.pi, 6)) if left else (w - sx / 2, w - sx - dx, 0.0)
            prefix = "IN" if kind == "input" else "OUT"
            stations.append({"id": f"{prefix}{k + 1}", "kind": kind, "x_m": _r(x), "y_m": y, "size_x_m": sx,
                             "size_y_m": sy, "dock": {"x_m": _r(dock_x), "y_m": y, "yaw_rad": yaw}})
    inputs = [str(s["id"]) for s in stations if s["kind"] == "input"]
    outputs = [str(s["id"]) for s in stations if s["kind"] == "output"]

    # Robots: a parking block in the middle, one spot each.
    spots = [(_r(w / 2 + (c - (plan.cols - 1) / 2) * lay.parking_pitch_m),
              _r(h / 2 + (r - (plan.rows - 1) / 2) * lay.parking_pitch_m))
             for r in range(plan.rows) for c in range(plan.cols)]
    rng.shuffle(spots)
    headings = (0.0, round(math.pi / 2, 6), round(math.pi, 6), round(-math.pi / 2, 6))
    robots = [{"id": f"R{i + 1}", "start": {"x_m": spots[i][0], "y_m": spots[i][1], "yaw_rad": rng.choice(headings)},
               "cost_per_m": _r(rng.uniform(*lay.cost_per_m), 0.05)} for i in range(p.robots)]

    # Products and orders.
    n_products = rng.randint(1, max(1, min(lay.max_products, p.orders)))
    routings: list[list[str]] = []
    for _ in range(n_products):
        for _attempt in range(10):  # distinct routings where there are enough steps
            routing = rng.sample(steps, rng.randint(1, min(lay.max_routing, len(steps))))
            if routing not in routings:
                break
        routings.append(routing)
    products = [{"id": f"P{i + 1}", "routing": r} for i, r in enumerate(routings)]
    orders: list[dict[str, object]] = []
    for i in range(p.orders):
        prod = rng.choice(products)
        q = rng.randint(1, p.max_quantity)
        release_s = _r(rng.uniform(0.0, min(30.0, lay.release_spread_s * i)), 1.0)
        o: dict[str, object] = {"id": f"O{i + 1}", "product": prod["id"], "quantity": q, "budget": 0.0,
                                "release_s": release_s, "due_s": release_s + 1.0,  # both set below
                                "input": rng.choice(inputs), "output": rng.choice(outputs)}
        if q >= 2 and len(inputs) >= 2 and rng.random() < 0.3:
            o["part_inputs"] = rng.sample(inputs, 2)
        orders.append(o)

    data: dict[str, object] = {
        "schema_version": 1, "name": p.scenario_name, "site": p.site, "delta_m": 0.4,
        "floor": {"width_m": w, "height_m": h},
        "machines": machines, "stations": stations, "robots": robots, "products": products, "orders": orders,
        "planning": {"grid_resolution_m": lay.grid_resolution_m, "dt_long_s": lay.dt_long_s,
                     "inflation_margin_m": lay.inflation_margin_m},
    }
    source = f"<generated {p.scenario_name}>"
    draft = Scenario.model_validate(data)
    # Budgets and due times from the draft's estimates: generous enough that neither fails an order.
    price_max = max(m.price_per_s for m in draft.machines)
    cost_max = max(r.cost_per_m for r in draft.robots)
    all_processing_s = sum(o.quantity * sum(max(m.capabilities.get(st, 0.0) for m in draft.machines)
                                            for st in draft.product(o.product).routing) for o in draft.orders)
    for order, od in zip(draft.orders, orders, strict=True):
        est = estimate_order(draft, order)
        assert est is not None  # every step is offered
        steps_n = len(draft.product(order.product).routing)
        legs = order.quantity * (steps_n + 1)
        congestion = order.quantity * steps_n * 0.5 * price_max * all_processing_s
        od["budget"] = float(math.ceil(3 * est.cost + legs * 2 * (w + h) * cost_max + congestion + 10 * legs))
        # Due: a few times the fastest completion plus the whole cell's processing one part after another (the
        # orders share the machines); an order still waiting for a busy machine at its due date fails.
        od["due_s"] = float(math.ceil(order.release_s + 4 * est.fastest_s + 60 * order.quantity + 120
                                      + all_processing_s))
    scenario = Scenario.model_validate(data)
    report = check_scenario(scenario)
    raise_on_errors(report, source=source)  # a generator bug, never the user's: the tests keep it clean
    if report.warnings:
        raise ScenarioError(f"generated scenario {p.scenario_name} has warnings: "
                            + "; ".join(str(f) for f in report.warnings))
    return scenario


# --- TOML ------------------------------------------------------------------------------------------------------
_BARE_KEY = re.compile(r"^[A-Za-z0-9_\-]+$")
_ALWAYS = ("schema_version", "name", "site", "delta_m")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k, ensure_ascii=False)


def _value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ScenarioError(f"cannot write the non-finite number {v} to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        if not v:
            return "{}"
        return "{ " + ", ".join(f"{_key(str(k))} = {_value(x)}" for k, x in v.items()) + " }"
    raise ScenarioError(f"cannot write {type(v).__name__} to TOML")


def _items(d: dict[str, object]) -> list[tuple[str, object]]:
    """A table's entries, ``id`` and ``kind`` first (as in the hand-written scenarios)."""
    head = [k for k in ("id", "kind") if k in d]
    return [(k, d[k]) for k in head] + [(k, v) for k, v in d.items() if k not in head]


def _is_table_list(v: object) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def scenario_to_toml(scenario: Scenario, *, header: str = "") -> str:
    """The scenario as TOML (see the module docstring); ``header`` lines become ``#`` comments on top."""
    full = scenario.model_dump(mode="json")
    data = scenario.model_dump(mode="json", exclude_defaults=True)
    for k in _ALWAYS:
        data[k] = full[k]
    order = [k for k in Scenario.model_fields if k in data]
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    for k in order:  # top-level values first: TOML puts everything after a [table] header into it
        v = data[k]
        if not isinstance(v, dict) and not _is_table_list(v):
            lines.append(f"{_key(k)} = {_value(v)}")
    for k in order:
        v = data[k]
        if isinstance(v, dict):
            lines += ["", f"[{_key(k)}]"] + [f"{_key(kk)} = {_value(vv)}" for kk, vv in _items(v)]
        elif _is_table_list(v):
            assert isinstance(v, list)
            for item in v:
                lines += ["", f"[[{_key(k)}]]"] + [f"{_key(kk)} = {_value(vv)}" for kk, vv in _items(item)]
    return "\n".join(lines) + "\n"


def generate_toml(p: GenerateParams) -> str:
    """``generate_scenario`` written by ``scenario_to_toml``, with a header naming the command."""
    s = generate_scenario(p)
    floor = "" if p.floor_m is None else f" --floor {p.floor_m[0]:g}x{p.floor_m[1]:g}"
    header = (f"Generated by: microfab scenario generate --robots {p.robots} --machines {p.machines} "
              f"--orders {p.orders} --seed {p.seed}{floor}\n"
              f"Floor {s.floor.width_m:g} x {s.floor.height_m:g} m: machines along the top and bottom edges, "
              "input and output stations\nalong the side edges, robots parked on a block in the middle "
              "(fabcore/generate.py, docs/scenario.md).")
    return scenario_to_toml(s, header=header)


__all__ = ["STEPS", "GenerateParams", "Layout", "generate_scenario", "generate_toml", "parse_floor",
           "scenario_to_toml"]
