"""Wire models: every payload on the bus is one of these, JSON-encoded, with a schema version.

Requires: pydantic. Provides: frozen, ``extra="forbid"`` models with units in field names,
``encode``/``decode`` helpers, the status literals (``TaskStatus``, ``RobotStatus``,
``MachineStatus``, ``OrderStatus``), ``TaskRecord.transition`` (the one legal way to move a task
to its next status) and ``KEY_SPECS``: the one table of which model every key holds and whether
the blackboard stores it (``model_for``, ``bus.keys.Keys.is_stored`` and the typed keys of
``bus.keys`` all read it). NaN and infinities are refused everywhere.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Final, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from fabcore.errors import IllegalTransition, PayloadError
from fabcore.scenario import Scenario

SCHEMA_VERSION: Literal[1] = 1

Id = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]{1,64}$")]
Cell = tuple[int, int]
XY = tuple[float, float]


class Message(BaseModel):
    """Base of every wire model."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    schema_version: Literal[1] = SCHEMA_VERSION


M = TypeVar("M", bound=BaseModel)

# --- statuses -----------------------------------------------------------------------------
TaskKind = Literal["transport", "process"]
TaskStatus = Literal["open", "awarded", "picked_up", "delivered", "processing", "done", "failed"]
RobotStatus = Literal["idle", "to_pickup", "loading", "to_dropoff", "unloading", "parking", "failed"]
MachineStatus = Literal["idle", "waiting_for_part", "busy", "waiting_for_pickup"]
OrderStatus = Literal["waiting", "running", "done", "failed"]


# --- plant ------------------------------------------------------------------------------
class Clock(Message):
    k: int = Field(ge=0, description="tick index")
    t_s: float = Field(ge=0.0)
    mode: Literal["lockstep", "realtime"]
    waiting_for: list[Id] = []


class Turn(Message):
    """The lock-step plant's grant: the turn request ``request`` (``Keys.turn_request``) may go on, at tick ``k``.
    Granted again while it stays pending (a grant is a plain sample: one lost while a session reconnects must not
    freeze the cell); the requester takes it once and ignores the repeats."""

    k: int = Field(ge=0, description="tick index")
    request: str


class Posture(Message):
    """The 'global localisation system': the plant's measurement of one robot."""

    robot_id: Id
    k: int = Field(ge=0)
    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_radps: float
    carrying: bool = False


class RobotCmd(Message):
    """A robot's command for tick ``k`` (lock-step) or for 'now' (real-time)."""

    robot_id: Id
    k: int = Field(ge=0)
    v_mps: float
    omega_radps: float
    pallet: Literal["keep", "attach", "detach"] = "keep"
    active: bool = Field(True, description="False: the robot leaves the lock-step wait set")
    after_hold: str | None = Field(None, max_length=512, description="lock-step: a hold key of this robot's, "
                                   "declared before this command (the bridge at a leg's end); the plant does not "
                                   "step this tick before it has seen that hold, which can reach it after the "
                                   "command")


class ContactEvent(Message):
    kind: Literal["contact"] = "contact"
    a: str
    b: str
    t_s: float
    x_m: float
    y_m: float


class RobotDropped(Message):
    kind: Literal["robot_dropped"] = "robot_dropped"
    robot_id: Id
    t_s: float
    reason: str


class AgentEvent(Message):
    """A free-form but typed event an agent reports (task failed, order done, solver failure)."""

    kind: Literal["agent"] = "agent"
    source: str
    t_s: float
    what: str
    detail: dict[str, Any] = {}


Event = Annotated[ContactEvent | RobotDropped | AgentEvent, Field(discriminator="kind")]
EVENT_ADAPTER: TypeAdapter[ContactEvent | RobotDropped | AgentEvent] = TypeAdapter(Event)


# --- robot motion ------------------------------------------------------------------------
class Priority(Message):
    """Who started first wins; ties are broken by a random draw made once per robot."""

    started_s: float
    tiebreak: float = Field(ge=0.0, le=1.0)
    robot_id: Id

    def key(self) -> tuple[float, float, str]:
        return (self.started_s, self.tiebreak, self.robot_id)


class PathMsg(Message):
    """A grid path with one cell per long-term step ΔT, from ``t0_s``."""

    robot_id: Id
    priority: Priority
    task_id: str | None = None
    t0_s: float
    dt_s: float = Field(gt=0.0)
    resolution_m: float = Field(gt=0.0)
    cells: list[Cell]
    waypoints_m: list[XY]


class TrajectoryMsg(Message):
    """Long-term optimal trajectory R*, V* (paper Eq. 1-4)."""

    robot_id: Id
    priority: Priority
    t0_s: float
    dt_s: float = Field(gt=0.0)
    points_m: list[XY]
    velocities_mps: list[XY]


PREDICTION_STANDING_STILL = "standing_still"


class PredictionMsg(Message):
    """NMPC predicted states Q* over the horizon (x, y, yaw) at step Δτ from ``t0_s``.
    ``solver_status`` is ``PREDICTION_STANDING_STILL`` for a tick the robot stands still without a
    solve (the first tick of a leg), so that lower-priority robots waiting for this tick's Q* get it."""

    robot_id: Id
    priority: Priority
    k: int = Field(ge=0)
    t0_s: float
    dtau_s: float = Field(gt=0.0)
    states: list[tuple[float, float, float]]
    solve_ms: float = 0.0
    solver_status: str = "ok"


class RobotState(Message):
    robot_id: Id
    status: RobotStatus
    task_id: str | None = None
    queue: list[str] = []
    t_s: float
    odometer_m: float = 0.0
    detail: str = ""
    # The wait-for graph (agents/robot/stall.py): the robot standing at my goal, what the goal is, where, and
    # since when (simulated s) I wait for it; None when I am not waiting for anyone.
    waiting_for: Id | None = None
    waiting_on: str = ""
    waiting_goal_m: tuple[float, float] | None = None
    waiting_since_s: float | None = None


class MachineState(Message):
    machine_id: Id
    status: MachineStatus
    current: str | None = None
    queue: list[str] = []
    t_s: float
    busy_until_s: float | None = None


class OrderState(Message):
    order_id: Id
    status: OrderStatus
    parts_done: int = 0
    quantity: int
    spent: float = 0.0
    budget: float
    t_s: float
    reason: str = ""


class _Keep(enum.Enum):
    """Marks an argument of ``TaskRecord.transition`` that leaves its field as it is."""

    KEEP = "keep"


KEEP: Final = _Keep.KEEP

# The lifecycle of a task: which status may follow which. "open" may follow "open" (an order re-writes
# its pre-award copy after a declined award), "awarded" and "picked_up" (a lost robot's task is re-opened) and
# "processing" (a lost machine's job is re-opened: the part goes to another machine).
TASK_TRANSITIONS: Mapping[TaskStatus, frozenset[TaskStatus]] = {
    "open": frozenset({"open", "awarded", "failed"}),
    # awarded -> awarded: a re-award to another robot before the pick-up (a swap round, agents/order.py)
    "awarded": frozenset({"open", "awarded", "picked_up", "processing", "failed"}),
    "picked_up": frozenset({"open", "delivered", "failed"}),
    "processing": frozenset({"open", "done", "failed"}),
    "delivered": frozenset(),
    "done": frozenset(),
    "failed": frozenset(),
}
_STATUSES_OF_KIND: Mapping[TaskKind, frozenset[TaskStatus]] = {
    "transport": frozenset({"open", "awarded", "picked_up", "delivered", "failed"}),
    "process": frozenset({"open", "awarded", "processing", "done", "failed"}),
}
# Statuses only the task's holder reaches: the assignee must stay the one the task was awarded to.
_HOLDER_STATUSES: frozenset[TaskStatus] = frozenset({"picked_up", "delivered", "processing", "done"})


class DockClaim(Message):
    """The reservation of a dock (``dock/<place id>``, stored): ``robot_id`` holds it (None: free) for
    ``task_id`` since simulated time ``t_s``. Robots write it through the acknowledged put with compare-and-set,
    so a dock has one holder at a time; a robot claims the dock of a leg before it plans the leg and releases it
    when it leaves for the next one (agents/robot/docks.py). The same record under ``spot/<spot id>`` reserves a
    parking or holding spot (``place_id`` is then the spot's id)."""

    place_id: Id
    robot_id: Id | None = None
    task_id: str | None = None
    t_s: float = Field(ge=0.0)


class TaskRecord(Message):
    """A transport or processing task and its lifecycle. Always written with acknowledged puts.

    Move it on with ``transition`` only (the legal steps are ``TASK_TRANSITIONS``)."""

    task_id: Id
    kind: TaskKind
    order_id: Id
    part: int = Field(ge=0)
    step: str | None = None
    status: TaskStatus
    assignee: str | None = None
    source: str | None = None
    target: str | None = None
    price: float | None = None
    round: int = 0
    history: list[tuple[float, str, str | None]] = Field(
        default_factory=list, description="(t_s, status, assignee) transitions"
    )
    reason: str = ""

    def transition(
        self,
        status: TaskStatus,
        *,
        t_s: float,
        assignee: str | None,
        price: float | _Keep | None = KEEP,
        round: int | _Keep = KEEP,
        reason: str | _Keep = KEEP,
    ) -> TaskRecord:
        """A copy moved to ``status`` at simulated time ``t_s``, held by ``assignee``, with the history
        entry ``(t_s, status, assignee)`` appended; ``price``, ``round`` and ``reason`` change only when
        given. The copy is validated like a received record.

        Refuses (``IllegalTransition``) a step ``TASK_TRANSITIONS`` does not allow, a status of the
        other kind of task (``picked_up``/``delivered`` are transport's, ``processing``/``done``
        process'), an open task with an assignee, an awarded one without, and a holder's step
        (picked up, delivered, processing, done) by anyone but the holder. Time is not checked: agents
        read the plant's clock at slightly different moments.
        """
        refuse = self._refusal(status, assignee)
        if refuse:
            raise IllegalTransition(self.task_id, self.status, status, refuse)
        data = dict(self.__dict__)
        data.update(status=status, assignee=assignee, history=[*self.history, (t_s, status, assignee)])
        if price is not KEEP:
            data["price"] = price
        if round is not KEEP:
            data["round"] = round
        if reason is not KEEP:
            data["reason"] = reason
        try:
            return TaskRecord.model_validate(data)
        except ValidationError as err:
            first = err.errors()[0]
            loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
            raise IllegalTransition(self.task_id, self.status, status, f"{loc}: {first['msg']}") from None

    def _refusal(self, status: TaskStatus, assignee: str | None) -> str:
        """Why ``status`` may not follow, or "" if it may."""
        allowed = TASK_TRANSITIONS.get(self.status, frozenset())
        if not allowed:
            return f"{self.status!r} is final"
        if status not in allowed:
            return f"{self.status!r} may be followed by {sorted(allowed)} only"
        if status not in _STATUSES_OF_KIND[self.kind]:
            return f"a {self.kind} task has no status {status!r}"
        if status == "open" and assignee is not None:
            return "an open task has no assignee"
        if status == "awarded" and assignee is None:
            return "an award names its assignee"
        if status == "awarded" and self.status == "awarded" and assignee == self.assignee:
            return f"it is awarded to {assignee!r} already"
        if status in _HOLDER_STATUSES and (assignee is None or assignee != self.assignee):
            return f"only the holder {self.assignee!r} moves it on, not {assignee!r}"
        return ""


class Improve(Message):
    """A swap round's context (``Announce.improve``): the task is awarded to ``holder``, whose route reaches its
    pick-up from (``from_x_m``, ``from_y_m``) at ``cost_per_m``, for ``price``. Bidders offer to take it over
    (``agents.allocation.swap_gain``)."""

    holder: Id
    from_x_m: float = Field(allow_inf_nan=False)
    from_y_m: float = Field(allow_inf_nan=False)
    cost_per_m: float = Field(ge=0.0, allow_inf_nan=False)
    price: float = Field(ge=0.0, allow_inf_nan=False)


class Announce(Message):
    """A call for bids, sent as the payload of a query to ``<kind>/*/bid``.

    ``deadline_s`` is the wall-clock time bidders have to answer; ``budget_left`` lets a
    bidder skip what the order cannot pay; ``t_s`` is the plant's simulated time; ``improve``: a swap
    round for a task awarded already (else a first auction).
    """

    auction_id: str
    task: TaskRecord
    deadline_s: float = Field(gt=0.0)
    budget_left: float
    t_s: float = 0.0
    improve: Improve | None = None


class BidReply(Message):
    """A bid (``cost`` set) or a refusal to bid (``cost`` None, ``reason`` says why). In a swap round also
    ``gain`` (what the cell saves) and ``release`` (a swap: the task the bidder gives back; None: a transfer)."""

    auction_id: str
    bidder: Id
    cost: float | None = Field(default=None, ge=0.0)
    completion_s: float | None = None
    reason: str = ""
    detail: dict[str, float] = {}
    gain: float | None = Field(default=None, allow_inf_nan=False)
    release: Id | None = None


class AwardMsg(Message):
    """The award of ``task`` (as stored) to the bidder; ``release``: the task it gives back for it (a swap);
    ``revoked``: sent to the former holder of a task re-awarded in a swap round — it is no longer yours."""

    auction_id: str
    task: TaskRecord
    cost: float
    release: Id | None = None
    revoked: bool = False


class AwardReply(Message):
    auction_id: str
    bidder: Id
    accepted: bool
    reason: str = ""


class BlackboardPut(Message):
    """Payload of an acknowledged put: the key, the JSON value and the writer's timestamp (its write id;
    the blackboard stamps the stored value itself). ``expect``: compare-and-set — "any" writes
    unconditionally, "absent" only if the key holds no value, anything else only if the stored
    timestamp (the version the writer read) is exactly this."""

    key: str
    value: str
    timestamp: str
    expect: str = "any"


AckOutcome = Literal["committed", "conflict", "refused"]


class BlackboardAck(Message):
    """``committed``: stored (``timestamp`` is the stored version); ``conflict``: a compare-and-set whose
    expected version is not the stored one (``current`` is the stored version, "" if absent); ``refused``:
    the value may not be stored (``reason``)."""

    key: str
    timestamp: str
    committed: bool
    outcome: AckOutcome = "committed"
    current: str = ""
    reason: str = ""


class BlackboardStats(Message):
    keys: int
    puts: int
    acked_puts: int
    deletes: int
    invalid: int
    invalid_by_reason: dict[str, int]
    stale: int
    refused: int
    gets: int
    conflicts: int = 0
    coalesced: int = 0  # plain puts dropped from a flood's backlog for a newer one on the same key


# --- encoding ----------------------------------------------------------------------------
def encode(msg: BaseModel) -> bytes:
    """JSON bytes of ``msg`` (the same bytes as ``model_dump_json``, without the str round trip)."""
    return msg.__pydantic_serializer__.to_json(msg)


def decode(key: str, payload: bytes, model: type[M]) -> M:
    """Decode and validate; raise PayloadError naming the key and the reason."""
    try:
        return model.model_validate_json(payload)
    except ValidationError as err:
        first = err.errors()[0]
        if first["type"] == "json_invalid":
            raise PayloadError(key, f"not JSON: {first['msg']}") from None
        loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
        raise PayloadError(key, f"{model.__name__}.{loc}: {first['msg']}") from None
    except (ValueError, UnicodeDecodeError) as err:
        raise PayloadError(key, f"not JSON: {err}") from None


@dataclass(frozen=True, slots=True)
class KeySpec:
    """What a key holds: its model (None: no single model, e.g. events of several kinds, liveliness
    tokens) and whether the blackboard stores it (DESIGN.md's "stored" column)."""

    model: type[BaseModel] | None
    stored: bool


NO_SPEC = KeySpec(None, False)

# The one table: (kind, leaf) of a parsed key -> what it holds. Queryable keys (bid, award, the
# blackboard's put and stats) hold the model of their replies.
KEY_SPECS: Mapping[tuple[str, str | None], KeySpec] = {
    ("scenario", None): KeySpec(Scenario, True),
    ("clock", None): KeySpec(Clock, False),
    ("turn", None): KeySpec(Turn, False),
    ("robot", "posture"): KeySpec(Posture, True),
    ("robot", "cmd"): KeySpec(RobotCmd, False),
    ("robot", "path"): KeySpec(PathMsg, True),
    ("robot", "trajectory"): KeySpec(TrajectoryMsg, True),
    ("robot", "prediction"): KeySpec(PredictionMsg, True),
    ("robot", "state"): KeySpec(RobotState, True),
    ("robot", "bid"): KeySpec(BidReply, False),
    ("robot", "award"): KeySpec(AwardReply, False),
    ("machine", "state"): KeySpec(MachineState, True),
    ("machine", "bid"): KeySpec(BidReply, False),
    ("machine", "award"): KeySpec(AwardReply, False),
    ("order", "state"): KeySpec(OrderState, True),
    ("task", None): KeySpec(TaskRecord, True),
    ("dock", None): KeySpec(DockClaim, True),
    ("spot", None): KeySpec(DockClaim, True),
    ("blackboard", "put"): KeySpec(BlackboardAck, False),
    ("blackboard", "stats"): KeySpec(BlackboardStats, False),
}


def key_spec(kind: str, leaf: str | None) -> KeySpec:
    """What a parsed key (kind, leaf) holds; ``NO_SPEC`` for keys not in the table."""
    return KEY_SPECS.get((kind, leaf), NO_SPEC)


def model_for(kind: str, leaf: str | None) -> type[BaseModel] | None:
    """The model held under a parsed key (kind, leaf), or None for keys without one."""
    return key_spec(kind, leaf).model
