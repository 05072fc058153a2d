"""Scenario models: the factory floor, machines, stations, robots, products, orders and tuning.

Requires: a TOML file (``load_scenario``) or a dict (``Scenario.model_validate``).
Provides: frozen pydantic models shared by the plant, the agents and the launcher; the
scenario is also published on the blackboard (key ``fab/<site>/scenario``) so that a
process on another host needs only ``--connect`` and ``--id``.

Coordinates: metres, world frame with its origin at the floor's lower-left corner,
x to the right, y up, yaw counter-clockwise from +x.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Final, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fabcore.errors import ScenarioError

SCENARIO_SCHEMA_VERSION: Final = 1

Id = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]{1,64}$")]
PosFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Pose2D(_Model):
    x_m: Finite
    y_m: Finite
    yaw_rad: Finite = 0.0


class Box(_Model):
    """An axis-aligned rectangle on the floor, given by its centre and size."""

    x_m: Finite
    y_m: Finite
    size_x_m: PosFloat
    size_y_m: PosFloat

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


class Floor(_Model):
    width_m: PosFloat
    height_m: PosFloat


class Wall(Box):
    id: Id


class Machine(Box):
    """A stationary machine tool: footprint, docking pose, capabilities and price."""

    id: Id
    dock: Pose2D
    capabilities: dict[str, PosFloat] = Field(
        description="process step name -> processing time in seconds for one part"
    )
    price_per_s: NonNegFloat = 1.0


class Station(Box):
    """An input or output buffer (parts enter and leave the cell here)."""

    id: Id
    kind: Literal["input", "output"]
    dock: Pose2D


class RobotBody(_Model):
    """Geometry and dynamics of the differential-drive robot with a castor wheel."""

    chassis_radius_m: PosFloat = 0.15
    chassis_height_m: PosFloat = 0.08
    chassis_mass_kg: PosFloat = 4.0
    wheel_radius_m: PosFloat = 0.04
    wheel_width_m: PosFloat = 0.02
    track_m: PosFloat = Field(default=0.24, description="distance between the two drive wheels")
    castor_offset_m: PosFloat = Field(default=0.10, description="castor swivel axis behind the axle")
    castor_wheel_radius_m: PosFloat = 0.02
    motor_armature_kgm2: NonNegFloat = Field(default=0.002, description="reflected rotor inertia per wheel")
    motor_kv: PosFloat = Field(default=2.0, description="velocity servo gain [N m s / rad]")
    motor_torque_max_nm: PosFloat = 2.0

    @model_validator(mode="after")
    def _fits(self) -> Self:
        if self.track_m / 2 + self.wheel_width_m / 2 > self.chassis_radius_m + 1e-9:
            raise ValueError("track_m/2 + wheel_width_m/2 must not exceed chassis_radius_m")
        if self.castor_offset_m >= self.chassis_radius_m:
            raise ValueError("castor_offset_m must be smaller than chassis_radius_m")
        return self


class RobotLimits(_Model):
    v_max_mps: PosFloat = 0.5
    omega_max_radps: PosFloat = 1.5
    a_x_max_mps2: PosFloat = 0.5
    a_y_max_mps2: PosFloat = 0.5
    omega_dot_max_radps2: PosFloat = 3.0


class Robot(_Model):
    id: Id
    start: Pose2D
    limits: RobotLimits = RobotLimits()
    cost_per_m: NonNegFloat = 1.0
    rgba: tuple[float, float, float, float] | None = None


class Product(_Model):
    id: Id
    routing: list[str] = Field(min_length=1, description="ordered process steps")


class Order(_Model):
    id: Id
    product: Id
    quantity: Annotated[int, Field(ge=1, le=100)]
    budget: NonNegFloat
    release_s: NonNegFloat = 0.0
    due_s: PosFloat
    input: Id = Field(description="station id where the parts enter")
    output: Id = Field(description="station id where finished parts leave")
    part_inputs: list[Id] = Field(
        default_factory=list,
        description="input stations the parts are staged at, part i at part_inputs[i % n] (default: input)",
    )

    def input_of(self, part: int) -> str:
        return self.part_inputs[part % len(self.part_inputs)] if self.part_inputs else self.input


class PlanningParams(_Model):
    grid_resolution_m: PosFloat = 0.1
    inflation_margin_m: NonNegFloat = 0.05
    connectivity: Literal[4, 8] = 8
    dt_long_s: PosFloat = Field(default=0.5, description="long-term step ΔT")
    method: Literal["spacetime", "paper"] = "spacetime"
    horizon_steps: Annotated[int, Field(ge=10)] = 2000


class MotionParams(_Model):
    horizon_steps: Annotated[int, Field(ge=5, le=200)] = 30
    dtau_s: PosFloat = Field(default=0.1, description="NMPC step Δτ (also the control period)")
    v_desired_mps: PosFloat = 0.4
    safety_margin_m: NonNegFloat = 0.05
    neighbour_radius_m: PosFloat = 3.0
    solver: Literal["fatrop", "ipopt"] = "fatrop"


class PlantParams(_Model):
    timestep_s: PosFloat = 0.004  # 4 ms: 10 robots >= 50x real time (bench/plant.py); tracking tests pass at 2 and 4 ms
    control_period_s: PosFloat = 0.1
    lockstep_timeout_s: PosFloat = 5.0
    posture_rate_hz: PosFloat = 10.0


class AuctionParams(_Model):
    bid_deadline_s: PosFloat = 0.5
    award_timeout_s: PosFloat = 3.0
    max_rounds: Annotated[int, Field(ge=1)] = 20
    robot_lost_grace_s: NonNegFloat = 0.5


class Scenario(_Model):
    schema_version: Literal[1] = SCENARIO_SCHEMA_VERSION
    name: str
    site: Id = "demo"
    delta_m: PosFloat = Field(default=0.4, description="safe centre-to-centre distance δ between robots")
    floor: Floor
    walls: list[Wall] = []
    machines: list[Machine] = []
    stations: list[Station] = []
    robot_body: RobotBody = RobotBody()
    robots: list[Robot] = Field(min_length=1)
    products: list[Product] = []
    orders: list[Order] = []
    planning: PlanningParams = PlanningParams()
    motion: MotionParams = MotionParams()
    plant: PlantParams = PlantParams()
    auction: AuctionParams = AuctionParams()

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


def parse_scenario(data: dict[str, object], *, source: str = "<dict>") -> Scenario:
    """Validate a scenario mapping; raise ScenarioError naming the source and the bad field."""
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(_format_validation_error(source, err)) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML (or, by suffix, JSON) scenario file. Raises ScenarioError naming the file
    and the field."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ScenarioError(f"cannot read scenario {p}: {err.strerror}") from None
    if p.suffix.lower() == ".json":
        import json

        try:
            return parse_scenario(json.loads(raw), source=str(p))
        except (ValueError, UnicodeDecodeError) as err:
            raise ScenarioError(f"scenario {p} is not valid JSON: {err}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ScenarioError(f"scenario {p} is not valid TOML: {err}") from None
    return parse_scenario(data, source=str(p))


def yaw_wrap(a_rad: float) -> float:
    """Wrap an angle to (-π, π]."""
    return math.atan2(math.sin(a_rad), math.cos(a_rad))
