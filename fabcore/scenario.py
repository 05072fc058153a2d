"""Scenario models: the factory floor, machines, stations, robots, products, orders and tuning.

Requires: a TOML file (``load_scenario``) or a dict (``parse_scenario``; ``Scenario.model_validate`` checks the
fields only, not the floor).
Provides: frozen pydantic models shared by the plant, the agents and the launcher; the
scenario is also published on the blackboard (key ``fab/<site>/scenario``) so that a
process on another host needs only ``--connect`` and ``--id``.

Coordinates: metres, world frame with its origin at the floor's lower-left corner,
x to the right, y up, yaw counter-clockwise from +x.
"""

from __future__ import annotations

import json
import logging
import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Final, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fabcore.errors import ScenarioError

SCENARIO_SCHEMA_VERSION: Final = 1

log = logging.getLogger("microfab.scenario")

Id = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]{1,64}$")]
PosFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Pose2D(_Model):
    """A position and heading on the floor."""

    x_m: Finite = Field(description="x, world frame (origin at the floor's lower-left corner)")
    y_m: Finite = Field(description="y, world frame")
    yaw_rad: Finite = Field(default=0.0, description="heading, counter-clockwise from +x")


class Box(_Model):
    """An axis-aligned rectangle on the floor, given by its centre and size."""

    x_m: Finite = Field(description="centre x")
    y_m: Finite = Field(description="centre y")
    size_x_m: PosFloat = Field(description="extent along x")
    size_y_m: PosFloat = Field(description="extent along y")

    @property
    def x_min_m(self) -> float:
        return self.x_m - self.size_x_m / 2

    @property
    def x_max_m(self) -> float:
        return self.x_m + self.size_x_m / 2

    @property
    def y_min_m(self) -> float:
        return self.y_m - self.size_y_m / 2

    @property
    def y_max_m(self) -> float:
        return self.y_m + self.size_y_m / 2

    def contains(self, x_m: float, y_m: float, margin_m: float = 0.0) -> bool:
        return (
            self.x_min_m - margin_m <= x_m <= self.x_max_m + margin_m
            and self.y_min_m - margin_m <= y_m <= self.y_max_m + margin_m
        )

    def distance_m(self, x_m: float, y_m: float) -> float:
        """Euclidean distance from a point to the rectangle (0 inside it)."""
        dx = max(self.x_min_m - x_m, 0.0, x_m - self.x_max_m)
        dy = max(self.y_min_m - y_m, 0.0, y_m - self.y_max_m)
        return math.hypot(dx, dy)


class Floor(_Model):
    """The floor: a rectangle from (0, 0) to (width_m, height_m); its edges are walls for the robots."""

    width_m: PosFloat = Field(description="extent along x")
    height_m: PosFloat = Field(description="extent along y")


class Wall(Box):
    """A static obstacle (a wall segment, a pillar) as a box."""

    id: Id = Field(description="unique among walls, machines and stations")


class Machine(Box):
    """A stationary machine tool: footprint, docking pose, capabilities and price."""

    id: Id = Field(description="unique among walls, machines and stations")
    dock: Pose2D = Field(description="where a robot stands to load and unload (outside the footprint)")
    capabilities: dict[str, PosFloat] = Field(
        description="process step name -> processing time in seconds for one part"
    )
    price_per_s: NonNegFloat = Field(default=1.0, description="price of one second of processing (currency/s)")


class Station(Box):
    """An input or output buffer (parts enter and leave the cell here)."""

    id: Id = Field(description="unique among walls, machines and stations")
    kind: Literal["input", "output"] = Field(description="input: parts are staged here; output: they leave here")
    dock: Pose2D = Field(description="where a robot stands to pick up or drop off (outside the footprint)")


class RobotBody(_Model):
    """Geometry and dynamics of the differential-drive robot with a castor wheel."""

    chassis_radius_m: PosFloat = Field(default=0.15, description="radius of the round chassis (the robot's size "
                                       "for planning and for the scenario checks)")
    chassis_height_m: PosFloat = Field(default=0.08, description="height of the chassis body")
    chassis_mass_kg: PosFloat = Field(default=4.0, description="mass of the chassis")
    wheel_radius_m: PosFloat = Field(default=0.04, description="drive wheel radius")
    wheel_width_m: PosFloat = Field(default=0.02, description="drive wheel width")
    track_m: PosFloat = Field(default=0.24, description="distance between the two drive wheels")
    castor_offset_m: PosFloat = Field(default=0.10, description="castor swivel axis behind the axle")
    castor_wheel_radius_m: PosFloat = Field(default=0.02, description="castor wheel radius")
    motor_armature_kgm2: NonNegFloat = Field(default=0.002, description="reflected rotor inertia per wheel")
    motor_kv: PosFloat = Field(default=2.0, description="velocity servo gain [N m s / rad]")
    motor_torque_max_nm: PosFloat = Field(default=2.0, description="wheel motor torque limit")

    @model_validator(mode="after")
    def _fits(self) -> Self:
        if self.track_m / 2 + self.wheel_width_m / 2 > self.chassis_radius_m + 1e-9:
            raise ValueError("track_m/2 + wheel_width_m/2 must not exceed chassis_radius_m")
        if self.castor_offset_m >= self.chassis_radius_m:
            raise ValueError("castor_offset_m must be smaller than chassis_radius_m")
        return self


class RobotLimits(_Model):
    """The robot's motion limits (the NMPC's constraints, and what the report counts violations against)."""

    v_max_mps: PosFloat = Field(default=0.5, description="forward speed limit")
    omega_max_radps: PosFloat = Field(default=1.5, description="turn rate limit")
    a_x_max_mps2: PosFloat = Field(default=0.5, description="longitudinal acceleration limit")
    a_y_max_mps2: PosFloat = Field(default=0.5, description="lateral acceleration limit")
    omega_dot_max_radps2: PosFloat = Field(default=3.0, description="turn acceleration limit")


class Robot(_Model):
    """A transport robot: where it starts (and parks when idle), its limits and its price."""

    id: Id = Field(description="unique among robots")
    start: Pose2D = Field(description="start pose; also the robot's parking spot when it is idle")
    limits: RobotLimits = Field(default=RobotLimits(), description="motion limits")
    cost_per_m: NonNegFloat = Field(default=1.0, description="price of one metre of driving (currency/m), "
                                    "what the robot bids per metre of a transport")
    rgba: tuple[float, float, float, float] | None = Field(
        default=None, description="colour in renders, red/green/blue/alpha in 0..1 (default: one per robot)")


class Product(_Model):
    """A product type: the process steps each of its parts goes through, in order."""

    id: Id = Field(description="unique among products")
    routing: list[str] = Field(min_length=1, description="ordered process steps")


class Order(_Model):
    """An order: ``quantity`` parts of a product, from an input station to an output station."""

    id: Id = Field(description="unique among orders")
    product: Id = Field(description="product id")
    quantity: Annotated[int, Field(ge=1, le=100)] = Field(description="number of parts")
    budget: NonNegFloat = Field(description="what the order may spend on all its machine and transport tasks "
                                "together (currency); a bid above the budget left is refused")
    release_s: NonNegFloat = Field(default=0.0, description="simulated time the order starts")
    due_s: PosFloat = Field(description="simulated time the order is due (later: done, but reported late)")
    input: Id = Field(description="station id where the parts enter")
    output: Id = Field(description="station id where finished parts leave")
    part_inputs: list[Id] = Field(
        default=[],
        description="input stations the parts are staged at, part i at part_inputs[i % n] (default: input)",
    )

    def input_of(self, part: int) -> str:
        return self.part_inputs[part % len(self.part_inputs)] if self.part_inputs else self.input


class PlanningParams(_Model):
    """Grid planning of a robot's legs (level 1) and the long-term trajectory (level 2)."""

    grid_resolution_m: PosFloat = Field(default=0.1, description="cell size of the planning grid")
    inflation_margin_m: NonNegFloat = Field(
        default=0.05, description="boxes and floor edges are inflated by the chassis radius plus this margin "
        "on the grid (margin-only cells may be cleared to connect a dock)")
    connectivity: Literal[4, 8] = Field(default=8, description="grid neighbourhood (reserved: today space-time "
                                        "planning is 4-connected and bid distances 8-connected)")
    dt_long_s: PosFloat = Field(default=0.5, description="long-term step ΔT")
    method: Literal["spacetime", "paper"] = Field(
        default="spacetime", description="multi-robot planning method (reserved: the cell uses space-time "
        "prioritized planning; bench/mapf.py compares the paper's)")
    horizon_steps: Annotated[int, Field(ge=10)] = Field(default=2000, description="space-time search horizon, "
                                                        "in long-term steps ΔT")


class MotionParams(_Model):
    """The real-time NMPC (level 3)."""

    horizon_steps: Annotated[int, Field(ge=5, le=200)] = Field(default=30, description="NMPC horizon K, in steps Δτ")
    dtau_s: PosFloat = Field(default=0.1, description="NMPC step Δτ (also the control period)")
    v_desired_mps: PosFloat = Field(default=0.4, description="cruise speed (also the speed bids assume)")
    safety_margin_m: NonNegFloat = Field(default=0.05, description="the NMPC keeps δ plus this from other robots")
    neighbour_radius_m: PosFloat = Field(default=3.0, description="robots within this radius are NMPC neighbours")
    solver: Literal["fatrop", "ipopt"] = Field(default="fatrop", description="NLP solver (ipopt is the fallback)")
    predictions: Literal["same_tick", "previous_tick"] = Field(
        default="previous_tick", description="which prediction of a higher-priority robot the NMPC avoids: the "
        "previous tick's, shifted one step (every robot solves at once; its next position differs from the one "
        "avoided by at most 2·a_x·Δτ² plus tracking error, inside safety_margin_m) or this tick's (the paper's "
        "sequence: each tick's solves chain along the priorities)")
    nmpc_mode: Literal["full", "rti"] = Field(
        default="rti", description="full: the NMPC's NLP solved to convergence every tick; rti: one real-time "
        "iteration (one QP, warm-started) per tick, solved in full where that QP fails or its result breaks a "
        "limit or δ (agents/robot/navigation/nmpc.py)")


class PlantParams(_Model):
    """The simulated plant and its clock."""

    # 4 ms: 10 robots >= 50x real time (bench/plant.py); tracking tests pass at 2 and 4 ms
    timestep_s: PosFloat = Field(default=0.004, description="physics timestep")
    control_period_s: PosFloat = Field(default=0.1, description="one lock-step tick: commands and postures")
    lockstep_timeout_s: PosFloat = Field(default=5.0, description="lock-step: a driving robot silent this long "
                                         "(wall time) no longer holds the clock")
    posture_rate_hz: PosFloat = Field(default=10.0, description="posture publication rate in real-time mode")


class AuctionParams(_Model):
    """The contract net of the orders with the machines and the robots."""

    bid_deadline_s: PosFloat = Field(default=0.5, description="wall time bidders have to answer an announcement")
    award_timeout_s: PosFloat = Field(default=3.0, description="wall time the winner has to accept an award")
    max_rounds: Annotated[int, Field(ge=1)] = Field(default=20, description="auction rounds before the order "
                                                    "gives the task up (fails)")
    robot_lost_grace_s: NonNegFloat = Field(default=8.0, description="wall time a robot may be out of sight "
                                            "(liveliness lost: a pause, a router restart, a link cut) before "
                                            "its transport is re-auctioned (a network matter: at the lock-step's "
                                            "pace a short cut is a long simulated outage); fencing makes a late "
                                            "return "
                                            "harmless, so this only trades recovery time against needless "
                                            "write-offs")
    swap_rounds: bool = Field(default=True, description="after each award of a transport task, a swap round: a "
                              "robot whose queue is full may take the task in exchange for the last task it holds "
                              "and has not picked up (which its order auctions again), where that saves more than "
                              "swap_min_gain (agents/allocation.py)")
    swap_min_gain: NonNegFloat = Field(default=0.5, description="the least a swap must save, in cost "
                                       "units (metres x cost_per_m): smaller savings are not worth a re-award")


class Scenario(_Model):
    """A whole cell: floor, machines, stations, robots, products, orders and tuning (every length in metres,
    every time in seconds of simulated time unless stated)."""

    schema_version: Literal[1] = Field(default=SCENARIO_SCHEMA_VERSION, description="format version")
    name: str = Field(description="scenario name (reports go to out/<name> by default)")
    site: Id = Field(default="demo", description="site id: every key lives under fab/<site>/")
    delta_m: PosFloat = Field(default=0.4, description="safe centre-to-centre distance δ between robots")
    floor: Floor = Field(description="the floor's size")
    walls: list[Wall] = Field(default=[], description="static obstacles")
    machines: list[Machine] = Field(default=[], description="machine tools")
    stations: list[Station] = Field(default=[], description="input and output stations")
    robot_body: RobotBody = Field(default=RobotBody(), description="every robot's body")
    robots: list[Robot] = Field(min_length=1, description="transport robots")
    products: list[Product] = Field(default=[], description="product types and their routings")
    orders: list[Order] = Field(default=[], description="the orders to produce")
    planning: PlanningParams = Field(default=PlanningParams(), description="grid and long-term planning")
    motion: MotionParams = Field(default=MotionParams(), description="the NMPC")
    plant: PlantParams = Field(default=PlantParams(), description="the plant and its clock")
    auction: AuctionParams = Field(default=AuctionParams(), description="the contract net")

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        def unique(kind: str, ids: list[str]) -> None:
            seen: set[str] = set()
            for i in ids:
                if i in seen:
                    raise ValueError(f"duplicate {kind} id {i!r}")
                seen.add(i)

        unique("machine/station/wall", [m.id for m in self.machines] + [s.id for s in self.stations]
               + [w.id for w in self.walls])
        unique("robot", [r.id for r in self.robots])
        unique("product", [p.id for p in self.products])
        unique("order", [o.id for o in self.orders])
        if 2 * self.robot_body.chassis_radius_m >= self.delta_m:
            raise ValueError(
                f"delta_m={self.delta_m} must exceed the chassis diameter "
                f"{2 * self.robot_body.chassis_radius_m} so that δ keeps two chassis apart"
            )
        for r in self.robots:
            self._check_on_floor(f"robots[{r.id}].start", r.start.x_m, r.start.y_m)
        places: list[Machine | Station] = [*self.machines, *self.stations]
        for m in places:
            self._check_on_floor(f"{m.id}.dock", m.dock.x_m, m.dock.y_m)
            if m.contains(m.dock.x_m, m.dock.y_m):
                raise ValueError(f"{m.id}.dock lies inside its own footprint")
        products = {p.id: p for p in self.products}
        stations = {s.id: s for s in self.stations}
        for o in self.orders:
            if o.product not in products:
                raise ValueError(f"orders[{o.id}].product {o.product!r} is not a known product")
            for field, sid, kind in [("input", o.input, "input"), ("output", o.output, "output"),
                                     *[("part_inputs", s, "input") for s in o.part_inputs]]:
                if sid not in stations or stations[sid].kind != kind:
                    raise ValueError(f"orders[{o.id}].{field} {sid!r} is not an {kind} station")
            if o.due_s <= o.release_s:
                raise ValueError(f"orders[{o.id}]: due_s must be after release_s")
        return self

    def _check_on_floor(self, what: str, x_m: float, y_m: float) -> None:
        if not (0.0 <= x_m <= self.floor.width_m and 0.0 <= y_m <= self.floor.height_m):
            raise ValueError(f"{what} ({x_m}, {y_m}) is outside the floor")

    # Lookups -------------------------------------------------------------------------
    def robot(self, robot_id: str) -> Robot:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise ScenarioError(f"scenario {self.name!r} has no robot {robot_id!r}")

    def machine(self, machine_id: str) -> Machine:
        for m in self.machines:
            if m.id == machine_id:
                return m
        raise ScenarioError(f"scenario {self.name!r} has no machine {machine_id!r}")

    def station(self, station_id: str) -> Station:
        for s in self.stations:
            if s.id == station_id:
                return s
        raise ScenarioError(f"scenario {self.name!r} has no station {station_id!r}")

    def order(self, order_id: str) -> Order:
        for o in self.orders:
            if o.id == order_id:
                return o
        raise ScenarioError(f"scenario {self.name!r} has no order {order_id!r}")

    def product(self, product_id: str) -> Product:
        for p in self.products:
            if p.id == product_id:
                return p
        raise ScenarioError(f"scenario {self.name!r} has no product {product_id!r}")

    def obstacles(self) -> list[Box]:
        """Every static footprint on the floor: walls, machines and stations."""
        return [*self.walls, *self.machines, *self.stations]

    def dock(self, place_id: str) -> Pose2D:
        places: list[Machine | Station] = [*self.machines, *self.stations]
        for m in places:
            if m.id == place_id:
                return m.dock
        raise ScenarioError(f"scenario {self.name!r} has no machine or station {place_id!r}")


def _format_validation_error(path: Path | str, err: ValidationError) -> str:
    lines = [f"invalid scenario {path}:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        lines.append(f"  {loc}: {e['msg']}")
    return "\n".join(lines)


def parse_scenario(data: dict[str, object], *, source: str = "<dict>", checks: bool = True) -> Scenario:
    """Validate a scenario mapping, then (``checks``) run the floor checks (``fabcore.checks``: docks
    reachable, starts clear and apart, routings offered, ...). Raises ScenarioError naming the source and the
    bad field or element; logs the checks' warnings (budgets below the cheapest plan, ...)."""
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(_format_validation_error(source, err)) from None
    if checks:
        from fabcore.checks import check_scenario, raise_on_errors  # checks import the models

        report = check_scenario(scenario)
        raise_on_errors(report, source=source)
        for w in report.warnings:
            log.warning("scenario %s: %s", source, w)
    return scenario


def load_scenario(path: str | Path, *, checks: bool = True) -> Scenario:
    """Read and validate a TOML (or, by suffix, JSON) scenario file, and (``checks``) run the floor checks.
    Raises ScenarioError naming the file and the field or element."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ScenarioError(f"cannot read scenario {p}: {err.strerror}") from None
    if p.suffix.lower() == ".json":
        import json

        try:
            data = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as err:
            raise ScenarioError(f"scenario {p} is not valid JSON: {err}") from None
        if not isinstance(data, dict):
            raise ScenarioError(f"scenario {p} is not a JSON object")
        return parse_scenario(data, source=str(p), checks=checks)
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ScenarioError(f"scenario {p} is not valid TOML: {err}") from None
    return parse_scenario(data, source=str(p), checks=checks)


# --- the reference (docs/scenario.md) -----------------------------------------------------------------------
_UNITS: tuple[tuple[str, str], ...] = (
    ("price_per_s", "currency/s"), ("cost_per_m", "currency/m"), ("budget", "currency"), ("motor_kv", "N m s/rad"),
    ("_mps2", "m/s²"), ("_radps2", "rad/s²"), ("_mps", "m/s"), ("_radps", "rad/s"), ("_rad", "rad"),
    ("_kgm2", "kg m²"), ("_kg", "kg"), ("_nm", "N m"), ("_hz", "Hz"), ("_m", "m"), ("_s", "s"),
    ("horizon_steps", "steps"), ("quantity", "parts"), ("capabilities", "s (per step)"),
)


def field_unit(name: str) -> str:
    """The unit a field's name states (``_m`` metres, ``_s`` seconds, ...); "" for none."""
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def _schema_type(prop: dict[str, object]) -> str:
    if "$ref" in prop:
        name = str(prop["$ref"]).rsplit("/", 1)[-1]
        return f"[{name}](#{name.lower()})"
    if "allOf" in prop:
        return " and ".join(_schema_type(p) for p in prop["allOf"])  # type: ignore[attr-defined]
    if "anyOf" in prop:
        return " or ".join(_schema_type(p) for p in prop["anyOf"])  # type: ignore[attr-defined]
    if "const" in prop:
        return f"`{json.dumps(prop['const'])}`"
    if "enum" in prop:
        return " or ".join(f"`{json.dumps(v)}`" for v in prop["enum"])  # type: ignore[attr-defined]
    t = prop.get("type")
    bounds = []
    for key, sym in (("exclusiveMinimum", ">"), ("minimum", "≥"), ("exclusiveMaximum", "<"), ("maximum", "≤")):
        if key in prop:
            bounds.append(f"{sym} {prop[key]}")
    if "pattern" in prop:
        bounds.append(f"`{prop['pattern']}`")
    if t == "array":
        if "prefixItems" in prop:
            inner = ", ".join(_schema_type(p) for p in prop["prefixItems"])  # type: ignore[attr-defined]
            return f"[{inner}]"
        items = prop.get("items")
        n = f", ≥ {prop['minItems']} items" if "minItems" in prop else ""
        return f"list of {_schema_type(items) if isinstance(items, dict) else 'values'}{n}"
    if t == "object":
        extra = prop.get("additionalProperties")
        inner = _schema_type(extra) if isinstance(extra, dict) else "value"
        return f"table of name → {inner}"
    base = {"number": "number", "integer": "integer", "string": "string", "boolean": "boolean",
            "null": "none"}.get(str(t), str(t))
    return f"{base} {', '.join(bounds)}".strip()


def _schema_default(prop: dict[str, object], required: bool) -> str:
    if required:
        return "required"
    if "default" not in prop:
        return ""
    d = prop["default"]
    if isinstance(d, dict):
        return "its defaults" if d else "{}"
    return f"`{json.dumps(d, ensure_ascii=False)}`"


def scenario_reference_markdown() -> str:
    """Every model and field of a scenario as Markdown tables (type, unit, default, description), from the
    models' JSON schema: the reference section of docs/scenario.md (``microfab scenario schema --markdown``)."""
    schema = Scenario.model_json_schema()
    defs: dict[str, dict[str, object]] = schema.get("$defs", {})
    models: dict[str, dict[str, object]] = {"Scenario": schema, **defs}
    order = ["Scenario"]
    for name in order:  # breadth first, in the order the fields refer to the models
        for ref in re.findall(r'"\$ref": "#/\$defs/([A-Za-z0-9_]+)"', json.dumps(models[name].get("properties", {}))):
            if ref not in order:
                order.append(ref)
    out: list[str] = []
    for name in order:
        m = models[name]
        required = set(m.get("required", []))  # type: ignore[call-overload]
        out += [f"### {name}", "", str(m.get("description", "")).strip().replace("\n", " "), "",
                "| field | type | unit | default | description |", "|---|---|---|---|---|"]
        props: dict[str, dict[str, object]] = m.get("properties", {})  # type: ignore[assignment]
        for field, prop in props.items():
            desc = str(prop.get("description", "")).replace("|", "\\|").replace("\n", " ")
            typ = _schema_type(prop).replace("|", "\\|")
            out.append(f"| `{field}` | {typ} | {field_unit(field)} | {_schema_default(prop, field in required)} "
                       f"| {desc} |")
        out.append("")
    return "\n".join(out)


def yaw_wrap(a_rad: float) -> float:
    """Wrap an angle to (-π, π]."""
    return math.atan2(math.sin(a_rad), math.cos(a_rad))
