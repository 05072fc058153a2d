"""Every zenoh key microfab uses, built in one place (DESIGN.md, "Keys").

Requires: a site id. Provides: ``Keys(site)`` whose methods return validated key strings
under ``fab/<site>/``, wildcard selectors for the collections, a parser, and what every key
holds (``Keys.model_for``, ``Keys.is_stored``: both read ``bus.messages.KEY_SPECS``). Call sites
never f-string keys.

Typed keys: a key (or selector) that holds one model is a ``Key[M]`` — a ``str`` with the same
value that also carries ``.model`` — so ``bus.subscribe(keys.posture(r))``,
``bb.get(keys.task(t))`` and ``bus.query(keys.all_bids("robot"))`` take the model from the key,
and type-check as ``Received[Posture]``, ``Received[TaskRecord]``, ``Received[BidReply]``.
``resolve_model`` is the one rule every bus and the blackboard client apply: the model passed
explicitly (still accepted) must be the key's; ``check_value`` refuses a put of another model.
Keys of several models or none (``events``, ``alive``, ``everything``, the generic
``robot(id, leaf)``) stay plain ``str`` and need the model passed.

Layout::

    fab/<site>/scenario                          stored   the scenario (layout, agents)
    fab/<site>/clock                             stream   plant tick
    fab/<site>/turn                              stream   plant -> the agent whose turn it is (lock-step)
    fab/<site>/robot/<id>/posture                stored   plant -> everyone
    fab/<site>/robot/<id>/cmd                    stream   robot -> plant
    fab/<site>/robot/<id>/{path,trajectory,prediction,state}   stored
    fab/<site>/machine/<id>/state, order/<id>/state            stored
    fab/<site>/task/<id>                         stored   transport task record (acknowledged writes)
    fab/<site>/dock/<place id>                   stored   a dock's reservation (acknowledged writes)
    fab/<site>/spot/<spot id>                    stored   a parking or holding spot's reservation (same)
    fab/<site>/<kind>/<id>/{bid,award}           queryable negotiation
    fab/<site>/events/<source>                   stream   events (contacts, failures)
    fab/<site>/alive/<kind>/<id>                 liveliness token
    fab/<site>/@blackboard/put/<writer>          a principal's acknowledged puts (``blackboard_put``)
    fab/<site>/@blackboard/{put,stats}           queryable of the blackboard (``@`` chunks are
                                                 verbatim: ``fab/<site>/**`` never matches them)
    fab/<site>/@blackboard/replica/<id>          a blackboard replica's own queryable (replication, sync)
"""

from __future__ import annotations

import functools
import hashlib
import re
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar, overload

from pydantic import BaseModel

from bus.messages import (
    AwardReply,
    BidReply,
    BlackboardAck,
    BlackboardStats,
    Clock,
    DockClaim,
    KeySpec,
    MachineState,
    OrderState,
    PathMsg,
    Posture,
    PredictionMsg,
    RobotCmd,
    RobotState,
    TaskRecord,
    TrajectoryMsg,
    Turn,
    key_spec,
)
from fabcore.errors import KeyExprError
from fabcore.scenario import Scenario

ROOT = "fab"
_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")

AgentKind = Literal["robot", "machine", "order", "plant", "blackboard", "router", "launcher"]
AGENT_KINDS: tuple[str, ...] = ("robot", "machine", "order", "plant", "blackboard", "router", "launcher")
ROBOT_LEAVES = ("posture", "cmd", "path", "trajectory", "prediction", "state", "bid", "award")
STORED_ROBOT_LEAVES = frozenset(leaf for leaf in ROBOT_LEAVES if key_spec("robot", leaf).stored)
StateKind = Literal["robot", "machine", "order"]
BidderKind = Literal["robot", "machine"]

M = TypeVar("M", bound=BaseModel)
M_co = TypeVar("M_co", bound=BaseModel, covariant=True)


class Key(str, Generic[M_co]):
    """A key or selector string that knows the model of the values under it (``.model``).

    Equal to, hashed like and usable wherever the plain ``str`` of the same value is (zenoh, dicts,
    JSON); string operations return plain ``str``."""

    model: type[M_co]  # covariant: a list of keys of several models is a list of Key[BaseModel]

    def __new__(cls, value: str, model: type[M_co]) -> Key[M_co]:
        self = super().__new__(cls, value)
        self.model = model
        return self

    def __getnewargs__(self) -> tuple[str, type[M_co]]:  # type: ignore[override]  # pickling
        return (str(self), self.model)


def key_model(key: str) -> type[BaseModel] | None:
    """The model a typed key carries, None for a plain ``str``."""
    return key.model if isinstance(key, Key) else None


def resolve_model(key: str, model: type[M] | None) -> type[M]:
    """The model to decode values under ``key`` with: ``model`` if given, else the key's.

    TypeError if neither names one, or if both do and they differ (the caller's model would
    silently drop every value of the key's model as invalid)."""
    carried: type[Any] | None = key_model(key)
    if model is None:
        if carried is None:
            raise TypeError(f"{key!r} carries no model: pass the model to decode its values with")
        return carried
    if carried is not None and model is not carried:
        raise TypeError(f"{key!r} holds {carried.__name__} values, not {model.__name__}")
    return model


def check_value(key: str, msg: BaseModel | bytes) -> None:
    """TypeError if ``msg`` is a model other than the one ``key`` holds (bytes always pass: the
    receivers validate them)."""
    carried = key_model(key)
    if carried is not None and not isinstance(msg, (carried, bytes)):
        raise TypeError(f"{key!r} holds {carried.__name__} values, not {type(msg).__name__}")


def check_id(what: str, value: str) -> str:
    """Return ``value`` if it is a valid id chunk, else raise KeyExprError naming ``what``."""
    if not isinstance(value, str) or not _ID.match(value):
        raise KeyExprError(f"invalid {what} {value!r}: ids are 1-64 characters of [A-Za-z0-9_-]")
    return value


_ALARM = re.compile(r"/hold/[^/]+/[^/]+/at-([0-9]+)-[0-9]+$")
_TURN = re.compile(r"/hold/[^/]+/[^/]+/turn-[A-Za-z0-9_-]+$")
_PALLET = re.compile(r"/hold/robot/([^/]+)/(attach|detach)-[0-9]+$")
_JOIN = re.compile(r"/hold/robot/([^/]+)/join-([0-9]+)-[0-9]+$")
TURN_WHAT_MAX = 59  # the hold chunk ``turn-<what>`` is an id (64 characters at most)


def alarm_due_s(key: str) -> float | None:
    """The due time (simulated seconds) of an alarm key (``Keys.alarm``), or None for any other key. The one
    conversion both the sleeper and the plant use, so that they agree to the last bit on when it is due."""
    m = _ALARM.search(key)
    return int(m.group(1)) / 1e6 if m else None


def is_turn(key: str) -> bool:
    """True for a turn request (``Keys.turn_request``): a hold the plant grants, one at a time."""
    return _TURN.search(key) is not None


def pallet_hold(key: str) -> tuple[str, Literal["attach", "detach"]] | None:
    """``(robot id, action)`` for a pallet hold (``Keys.pallet_hold``), or None for any other key."""
    m = _PALLET.search(key)
    if m is None:
        return None
    return m.group(1), "attach" if m.group(2) == "attach" else "detach"


def joining(key: str) -> tuple[str, int] | None:
    """``(robot id, tick)`` for a join hold (``Keys.join_hold``), or None for any other key."""
    m = _JOIN.search(key)
    return (m.group(1), int(m.group(2))) if m else None


def alarm_due_us(t_s: float) -> int:
    """The microsecond a sleep until ``t_s`` is due at (the nearest: float sums such as 0.1 + 0.2 are not
    pushed to the next tick)."""
    return max(0, round(t_s * 1e6))


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A key split into its parts: ``kind`` (robot, machine, order, task, scenario, clock, turn, events,
    alive, blackboard), ``entity`` (an id or None) and ``leaf`` (posture, state, … or None)."""

    kind: str
    entity: str | None
    leaf: str | None


class Keys:
    """Key builder for one site. Every method returns a concrete key or a documented selector."""

    def __init__(self, site: str) -> None:
        self.site = check_id("site", site)
        self.prefix = f"{ROOT}/{self.site}"

    @staticmethod
    def _typed(value: str, kind: str, leaf: str | None) -> Key[Any]:
        model = key_spec(kind, leaf).model
        assert model is not None, (kind, leaf)
        return Key(value, model)

    def _robot(self, robot_id: str, leaf: str) -> str:
        if leaf not in ROBOT_LEAVES:
            raise KeyExprError(f"unknown robot key leaf {leaf!r}; expected one of {ROBOT_LEAVES}")
        return f"{self.prefix}/robot/{check_id('robot id', robot_id)}/{leaf}"

    # Concrete keys ----------------------------------------------------------------
    def scenario(self) -> Key[Scenario]:
        return Key(f"{self.prefix}/scenario", Scenario)

    def clock(self) -> Key[Clock]:
        return Key(f"{self.prefix}/clock", Clock)

    def turn(self) -> Key[Turn]:
        """The lock-step plant's grant of a turn (``turn_request``)."""
        return Key(f"{self.prefix}/turn", Turn)

    def robot(self, robot_id: str, leaf: str) -> str:
        """Any robot key by its leaf, untyped (the leaf is only known at run time); prefer
        ``posture``, ``cmd``, … which are typed."""
        return self._robot(robot_id, leaf)

    def posture(self, robot_id: str) -> Key[Posture]:
        return Key(self._robot(robot_id, "posture"), Posture)

    def cmd(self, robot_id: str) -> Key[RobotCmd]:
        return Key(self._robot(robot_id, "cmd"), RobotCmd)

    def path(self, robot_id: str) -> Key[PathMsg]:
        return Key(self._robot(robot_id, "path"), PathMsg)

    def trajectory(self, robot_id: str) -> Key[TrajectoryMsg]:
        return Key(self._robot(robot_id, "trajectory"), TrajectoryMsg)

    def prediction(self, robot_id: str) -> Key[PredictionMsg]:
        return Key(self._robot(robot_id, "prediction"), PredictionMsg)

    @overload
    def state(self, kind: Literal["robot"], entity_id: str) -> Key[RobotState]: ...
    @overload
    def state(self, kind: Literal["machine"], entity_id: str) -> Key[MachineState]: ...
    @overload
    def state(self, kind: Literal["order"], entity_id: str) -> Key[OrderState]: ...
    def state(self, kind: StateKind, entity_id: str) -> Key[Any]:
        if kind not in ("robot", "machine", "order"):
            raise KeyExprError(f"no state key for kind {kind!r}")
        return self._typed(f"{self.prefix}/{kind}/{check_id(f'{kind} id', entity_id)}/state", kind, "state")

    def bid(self, kind: BidderKind, entity_id: str) -> Key[BidReply]:
        """The queryable a bidder answers calls for bids on (replies: ``BidReply``)."""
        return Key(f"{self.prefix}/{self._bidder(kind)}/{check_id(f'{kind} id', entity_id)}/bid", BidReply)

    def award(self, kind: BidderKind, entity_id: str) -> Key[AwardReply]:
        """The queryable a bidder answers awards on (replies: ``AwardReply``)."""
        return Key(f"{self.prefix}/{self._bidder(kind)}/{check_id(f'{kind} id', entity_id)}/award", AwardReply)

    @staticmethod
    def _bidder(kind: str) -> str:
        if kind not in ("robot", "machine"):
            raise KeyExprError(f"no bid or award key for kind {kind!r}")
        return kind

    def task(self, task_id: str) -> Key[TaskRecord]:
        return Key(f"{self.prefix}/task/{check_id('task id', task_id)}", TaskRecord)

    def dock(self, place_id: str) -> Key[DockClaim]:
        """The reservation of the dock of machine or station ``place_id``."""
        return Key(f"{self.prefix}/dock/{check_id('place id', place_id)}", DockClaim)

    def spot(self, spot_id: str) -> Key[DockClaim]:
        """The reservation of the parking or holding spot ``spot_id`` (``park-<robot id>``, ``hold-<i>-<j>``)."""
        return Key(f"{self.prefix}/spot/{check_id('spot id', spot_id)}", DockClaim)

    def events(self, source: str) -> str:
        """Events of ``source`` (several models: decode with ``bus.messages.EVENT_ADAPTER``)."""
        return f"{self.prefix}/events/{check_id('event source', source)}"

    def alive(self, kind: str, entity_id: str) -> str:
        if kind not in AGENT_KINDS:
            raise KeyExprError(f"unknown agent kind {kind!r}; expected one of {AGENT_KINDS}")
        return f"{self.prefix}/alive/{kind}/{check_id(f'{kind} id', entity_id)}"

    def blackboard_put(self, writer: str | None = None) -> Key[BlackboardAck]:
        """The blackboard's acknowledged put (query payload ``BlackboardPut``, reply ``BlackboardAck``).
        ``writer``: the writing principal's username (``robot-R1``, bus/authz.py ``Principal``) —
        ``@blackboard/put/<writer>``, the one key the ACL lets that principal query, so the blackboard knows
        who writes and checks the write against the writer's rights (``may_write_acked``)."""
        tail = "" if writer is None else "/" + check_id("writer", writer)
        return Key(f"{self.prefix}/@blackboard/put{tail}", BlackboardAck)

    def all_blackboard_puts(self) -> str:
        """The blackboard's queryable of acknowledged puts: the bare key and every writer's."""
        return f"{self.prefix}/@blackboard/put/**"

    def blackboard_stats(self) -> Key[BlackboardStats]:
        return Key(f"{self.prefix}/@blackboard/stats", BlackboardStats)

    def blackboard_replica(self, server_id: str) -> str:
        """The queryable of blackboard replica ``server_id`` that only other replicas query
        (``blackboard.replica``: replication of acknowledged writes, the sync of a starting replica)."""
        return f"{self.prefix}/@blackboard/replica/{check_id('blackboard id', server_id)}"

    def all_blackboard_replicas(self) -> str:
        return f"{self.prefix}/@blackboard/replica/*"

    # Selectors --------------------------------------------------------------------
    def everything(self) -> str:
        return f"{self.prefix}/**"

    @overload
    def all_robots(self, leaf: Literal["posture"]) -> Key[Posture]: ...
    @overload
    def all_robots(self, leaf: Literal["cmd"]) -> Key[RobotCmd]: ...
    @overload
    def all_robots(self, leaf: Literal["path"]) -> Key[PathMsg]: ...
    @overload
    def all_robots(self, leaf: Literal["trajectory"]) -> Key[TrajectoryMsg]: ...
    @overload
    def all_robots(self, leaf: Literal["prediction"]) -> Key[PredictionMsg]: ...
    @overload
    def all_robots(self, leaf: Literal["state"]) -> Key[RobotState]: ...
    @overload
    def all_robots(self, leaf: Literal["bid"]) -> Key[BidReply]: ...
    @overload
    def all_robots(self, leaf: Literal["award"]) -> Key[AwardReply]: ...
    @overload
    def all_robots(self, leaf: str) -> str: ...
    def all_robots(self, leaf: str) -> str:
        """``robot/*/<leaf>``, typed by the leaf (a leaf known only at run time: a ``str`` statically,
        a ``Key`` of the leaf's model at run time)."""
        if leaf not in ROBOT_LEAVES:
            raise KeyExprError(f"unknown robot key leaf {leaf!r}")
        return self._typed(f"{self.prefix}/robot/*/{leaf}", "robot", leaf)

    def all_bids(self, kind: BidderKind) -> Key[BidReply]:
        return Key(f"{self.prefix}/{self._bidder(kind)}/*/bid", BidReply)

    @overload
    def all_states(self, kind: Literal["robot"]) -> Key[RobotState]: ...
    @overload
    def all_states(self, kind: Literal["machine"]) -> Key[MachineState]: ...
    @overload
    def all_states(self, kind: Literal["order"]) -> Key[OrderState]: ...
    def all_states(self, kind: StateKind) -> Key[Any]:
        if kind not in ("robot", "machine", "order"):
            raise KeyExprError(f"no state key for kind {kind!r}")
        return self._typed(f"{self.prefix}/{kind}/*/state", kind, "state")

    def all_tasks(self) -> Key[TaskRecord]:
        return Key(f"{self.prefix}/task/*", TaskRecord)

    def all_docks(self) -> Key[DockClaim]:
        return Key(f"{self.prefix}/dock/*", DockClaim)

    def all_spots(self) -> Key[DockClaim]:
        return Key(f"{self.prefix}/spot/*", DockClaim)

    def all_events(self) -> str:
        return f"{self.prefix}/events/*"

    def hold(self, kind: str, entity_id: str, what: str) -> str:
        """A liveliness token an agent holds while the cell waits for it (a negotiation): the lock-step plant
        does not advance simulated time while any ``hold`` token is alive (plant/node.py)."""
        if kind not in AGENT_KINDS:
            raise KeyExprError(f"unknown agent kind {kind!r}; expected one of {AGENT_KINDS}")
        return f"{self.prefix}/hold/{kind}/{check_id(f'{kind} id', entity_id)}/{check_id('hold', what)}"

    def alarm(self, kind: str, entity_id: str, due_us: int, serial: int) -> str:
        """A ``hold`` token that becomes a hold only when simulated time reaches ``due_us`` (microseconds): an
        agent sleeping on simulated time until then (``agents.base.SimClock.sleep_until``). The lock-step plant
        does not step past the due time until the sleeper woke and released it, so a sleep ends at its tick,
        whatever the machine's load (``alarm_due_s`` reads the time back)."""
        if due_us < 0 or serial < 0:
            raise KeyExprError(f"an alarm's due time and serial are >= 0, got {due_us}, {serial}")
        return self.hold(kind, entity_id, f"at-{due_us}-{serial}")

    def turn_request(self, kind: str, entity_id: str, what: str) -> str:
        """A ``hold`` that asks the lock-step plant for a turn: it holds the clock like any hold, and once every
        hold alive is a turn request, the plant grants the first of them in key order (``turn``), then the next
        once the cell is quiet again — so the negotiations of one tick run one after another in an order that
        does not depend on which agent got there first (a seeded run gives the same auctions on any machine).
        ``what`` longer than an id allows is replaced by its digest (the order stays fixed, if not readable)."""
        if len(what) > TURN_WHAT_MAX or not re.fullmatch(r"[A-Za-z0-9_-]+", what):
            what = hashlib.blake2s(what.encode(), digest_size=8).hexdigest()
        return self.hold(kind, entity_id, f"turn-{what}")

    def pallet_hold(self, robot_id: str, action: Literal["attach", "detach"], serial: int) -> str:
        """The ``hold`` a robot declares to load (``attach``) or unload (``detach``) its pallet: the lock-step plant
        does that in its next step. A hold, not only a command, because declarations reach the plant in the order
        they were made but a command can reach it after a later declaration (the alarm of the loading time, the
        release of the hold before): the plant has the action before it may step (``pallet_hold`` reads it)."""
        if action not in ("attach", "detach") or serial < 0:
            raise KeyExprError(f"a pallet hold is attach or detach with a serial >= 0, got {action!r}, {serial}")
        return self.hold("robot", robot_id, f"{action}-{serial}")

    def join_hold(self, robot_id: str, k: int, serial: int) -> str:
        """The ``hold`` a robot declares as it joins the lock-step wait at tick ``k`` (a leg begins), just before it
        lets go of the hold of its planning: the plant waits for its commands from then on. A hold as well as the
        join command because the release of the planning hold can reach the plant before that command, and a plant
        that nobody else holds would step on without the robot (``joining`` reads it)."""
        if k < 0 or serial < 0:
            raise KeyExprError(f"a join hold has a tick and a serial >= 0, got {k}, {serial}")
        return self.hold("robot", robot_id, f"join-{k}-{serial}")

    def seen(self, kind: str, entity_id: str, task_id: str, status: str) -> str:
        """The ``hold`` an agent declares the moment it sees a record it waits for reach ``status`` (the other
        end of a hand-off: the writer keeps its own hold until this one is alive, ``AgentContext.handing_off``), so
        that no tick passes between a record written and its reader taking over. The chunk is a digest (task
        ids can be long; the writer and the reader compute the same one)."""
        digest = hashlib.blake2s(f"{task_id}\0{status}".encode(), digest_size=8).hexdigest()
        return self.hold(kind, entity_id, f"seen-{digest}")

    def all_holds(self) -> str:
        return f"{self.prefix}/hold/**"

    def alive_selector_for(self, keys: list[str]) -> str:
        """A selector of liveliness tokens that covers ``keys``: the agents' (``alive/**``) if they are all
        there, else the site's (holds, seen holds)."""
        under = f"{self.prefix}/alive/"
        return self.all_alive() if all(k.startswith(under) for k in keys) else f"{self.prefix}/**"

    def all_alive(self, kind: str | None = None) -> str:
        if kind is None:
            return f"{self.prefix}/alive/**"
        if kind not in AGENT_KINDS:
            raise KeyExprError(f"unknown agent kind {kind!r}")
        return f"{self.prefix}/alive/{kind}/*"

    # Parsing ----------------------------------------------------------------------
    def parse(self, key: str) -> ParsedKey:
        """Split a concrete key of this site; raise KeyExprError for anything else. (Answers are cached: the
        same few keys are parsed for every sample.)"""
        return _parse(self.prefix, key)

    def spec(self, key: str) -> KeySpec:
        """What a concrete key of this site holds (``bus.messages.KEY_SPECS``); KeyExprError for a key
        ``parse`` refuses."""
        p = self.parse(key)
        return key_spec(p.kind, p.leaf)

    def model_for(self, key: str) -> type[BaseModel] | None:
        """The model held under a concrete key, or None for keys without one (events, alive)."""
        return self.spec(key).model

    def is_stored(self, key: str) -> bool:
        """True for the keys the blackboard keeps (DESIGN.md's 'stored' column)."""
        return self.spec(key).stored


@functools.lru_cache(maxsize=16384)
def _parse(prefix: str, key: str) -> ParsedKey:
    """``Keys(<site>).parse`` (errors are raised, not cached)."""
    if any(c in key for c in "*$?#"):
        raise KeyExprError(f"{key!r} is a wildcard expression, not a concrete key")
    if not key.startswith(prefix + "/"):
        raise KeyExprError(f"{key!r} is not under {prefix}/")
    parts = key[len(prefix) + 1 :].split("/")
    head = parts[0]
    if head in ("scenario", "clock", "turn") and len(parts) == 1:
        return ParsedKey(head, None, None)
    if head in ("robot", "machine", "order") and len(parts) == 3:
        check_id(f"{head} id", parts[1])
        allowed: tuple[str, ...] = ROBOT_LEAVES if head == "robot" else ("state", "bid", "award")
        if head == "order":
            allowed = ("state",)
        if parts[2] not in allowed:
            raise KeyExprError(f"unknown {head} key leaf {parts[2]!r} in {key!r}")
        return ParsedKey(head, parts[1], parts[2])
    if head in ("task", "events", "dock", "spot") and len(parts) == 2:
        check_id(f"{head} id", parts[1])
        return ParsedKey(head, parts[1], None)
    if head == "alive" and len(parts) == 3 and parts[1] in AGENT_KINDS:
        check_id("agent id", parts[2])
        return ParsedKey("alive", parts[2], parts[1])
    if head == "hold" and len(parts) == 4 and parts[1] in AGENT_KINDS:
        check_id("agent id", parts[2])
        check_id("hold", parts[3])
        return ParsedKey("hold", parts[2], parts[3])
    if head == "@blackboard" and len(parts) == 2 and parts[1] in ("put", "stats"):
        return ParsedKey("blackboard", None, parts[1])
    if head == "@blackboard" and len(parts) == 3 and parts[1] == "put":
        return ParsedKey("blackboard", check_id("writer", parts[2]), "put")
    raise KeyExprError(f"unknown key {key!r}")
