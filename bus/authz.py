"""Who may do what on the bus, and payloads that cannot lie about whose they are.

Requires: a site's ``Keys`` (bus/keys.py) and the wire models. Provides, all pure (no session, no I/O):

- ``Principal`` (a role and an id; its zenoh ``username``) and ``Rights`` / ``rights_for``: the key
  expressions each role may put, declare queryables and liveliness tokens on, query, reply on and write
  through the blackboard's acknowledged put. It is the one table the router's ACL is generated from
  (``deploy/secure.py``) and that the blackboard checks acknowledged writes against (``may_write_acked``);
- ``payload_matches_key(key, msg)``: None if the id a payload names is the key's (a posture under
  ``robot/R2/posture`` must say ``robot_id="R2"``), else the reason — receivers and the blackboard
  refuse the sample;
- ``RateLimitedLog``: one log line per key (or any grouping) per interval, with the count of what it
  held back, so a flood of invalid samples costs one line per key per interval, not one per sample.

Rights are default deny: what a role is not given here it cannot do once the router enforces the ACL.
Every role but the router's peers reads the site (subscribe, liveliness, queries on the stored keys);
queries are granted on the stored collections only, never on ``fab/<site>/**``, because a wildcard
query would reach the bidders' ``award`` queryables (zenoh routes a query to every queryable it
intersects). Nobody deletes: no process of the cell deletes a key.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, get_args

from pydantic import BaseModel

from bus.keyexpr import includes
from bus.keys import Keys
from bus.messages import (
    AgentEvent,
    AwardReply,
    BidReply,
    ContactEvent,
    DockClaim,
    MachineState,
    OrderState,
    PathMsg,
    Posture,
    PredictionMsg,
    RobotCmd,
    RobotDropped,
    RobotState,
    TaskRecord,
    TrajectoryMsg,
)
from fabcore.errors import KeyExprError

Role = Literal["robot", "machine", "order", "plant", "blackboard", "launcher", "viewer", "router"]
ROLES: tuple[Role, ...] = get_args(Role)
# Roles with one process per site whose id is the role itself (username "plant", not "plant-plant").
SINGLETON_ROLES: frozenset[str] = frozenset({"plant", "launcher", "viewer"})
PLANT_EVENTS_SOURCE = "plant"
ROBOT_OWN_PUT_LEAVES = ("cmd", "path", "trajectory", "prediction", "state")


@dataclass(frozen=True, slots=True, order=True)
class Principal:
    """One identity on the bus: a role and its id (a robot's id in the scenario, a host's name for a
    router). ``username`` is what it authenticates as and what the ACL names."""

    role: Role
    id: str

    @property
    def username(self) -> str:
        return self.role if self.id == self.role else f"{self.role}-{self.id}"

    @classmethod
    def parse(cls, username: str) -> Principal:
        """The principal of a username (``robot-R1``, ``plant``); KeyExprError if it names no role."""
        role, sep, ident = username.partition("-")
        if role not in ROLES:
            raise KeyExprError(f"username {username!r} names no role (expected one of {ROLES})")
        if not sep:
            if role not in SINGLETON_ROLES:
                raise KeyExprError(f"username {username!r}: a {role} needs an id ({role}-<id>)")
            ident = role
        return cls(role=role, id=ident)


@dataclass(frozen=True, kw_only=True)
class Rights:
    """Absolute key expressions per kind of message a principal sends (zenoh ACL ``ingress`` on the
    router) or receives (``egress``). ``acked_put`` is enforced by the blackboard, not the router: the
    keys of an acknowledged put travel in the query's payload, which the ACL cannot see."""

    put: tuple[str, ...] = ()
    declare_queryable: tuple[str, ...] = ()
    reply: tuple[str, ...] = ()  # keys its replies may carry: those of its queryables
    serves: tuple[str, ...] = ()  # query key expressions routed to its queryables (egress queries)
    query: tuple[str, ...] = ()
    liveliness_token: tuple[str, ...] = ()
    acked_put: tuple[str, ...] = ()
    reads: bool = True  # subscribe, liveliness subscribe/query, receive puts, replies and tokens
    everything: bool = False  # a linked router: every message, both ways
    read_keys: tuple[str, ...] = field(default=())  # where reads apply (the site)
    read_queries: tuple[str, ...] = field(default=())  # the stored collections it may query


def stored_selectors(k: Keys) -> tuple[str, ...]:
    """Selectors of every stored key of a site (what the blackboard answers), one per collection."""
    robot = tuple(f"{k.prefix}/robot/*/{leaf}" for leaf in ("posture", "path", "trajectory", "prediction", "state"))
    return (str(k.scenario()), *robot, str(k.all_states("machine")), str(k.all_states("order")), str(k.all_tasks()),
            str(k.all_docks()), str(k.all_spots()))


def _holds(k: Keys, kind: str, agent_id: str) -> str:
    """The agent's own hold tokens (agents/base.py ``Hold``): ``hold/<kind>/<id>/*``."""
    return k.hold(kind, agent_id, "x").rsplit("/", 1)[0] + "/*"


def rights_for(p: Principal, k: Keys) -> Rights:
    """What ``p`` may do on site ``k`` (see the module docstring); every key expression absolute."""
    reads = (k.everything(), f"{k.prefix}/@blackboard/**")
    stored = stored_selectors(k)
    read_queries = (*stored, str(k.blackboard_stats()))
    acked = (str(k.blackboard_put(p.username)),)  # its own acknowledged-put key: the blackboard knows who writes
    if p.role == "robot":
        return Rights(
            put=(*(k.robot(p.id, leaf) for leaf in ROBOT_OWN_PUT_LEAVES), k.events(f"robot-{p.id}")),
            declare_queryable=(str(k.bid("robot", p.id)), str(k.award("robot", p.id))),
            reply=(str(k.bid("robot", p.id)), str(k.award("robot", p.id))),
            serves=(str(k.all_bids("robot")), str(k.bid("robot", p.id)), str(k.award("robot", p.id))),
            query=acked, liveliness_token=(k.alive("robot", p.id), _holds(k, "robot", p.id)),
            acked_put=(str(k.all_tasks()), str(k.all_docks()), str(k.all_spots())),
            read_keys=reads, read_queries=read_queries)
    if p.role == "machine":
        return Rights(
            put=(str(k.state("machine", p.id)), k.events(f"machine-{p.id}")),
            declare_queryable=(str(k.bid("machine", p.id)), str(k.award("machine", p.id))),
            reply=(str(k.bid("machine", p.id)), str(k.award("machine", p.id))),
            serves=(str(k.all_bids("machine")), str(k.bid("machine", p.id)), str(k.award("machine", p.id))),
            query=acked, liveliness_token=(k.alive("machine", p.id), _holds(k, "machine", p.id)),
            acked_put=(str(k.all_tasks()),),
            read_keys=reads, read_queries=read_queries)
    if p.role == "order":
        negotiation = (str(k.all_bids("robot")), str(k.all_bids("machine")),
                       f"{k.prefix}/robot/*/award", f"{k.prefix}/machine/*/award")
        return Rights(
            put=(str(k.state("order", p.id)), k.events(f"order-{p.id}")),
            query=(*acked, *negotiation), liveliness_token=(k.alive("order", p.id), _holds(k, "order", p.id)),
            acked_put=(str(k.all_tasks()), str(k.state("order", p.id))), read_keys=reads, read_queries=read_queries)
    if p.role == "plant":
        return Rights(put=(str(k.all_robots("posture")), str(k.clock()), str(k.turn()), k.events(PLANT_EVENTS_SOURCE)),
                      liveliness_token=(k.alive("plant", "plant"),), read_keys=reads, read_queries=read_queries)
    if p.role == "blackboard":
        # It re-publishes what it commits through the acknowledged put, and nothing else: the keys some role
        # may write that way (not postures: only the plant puts those).
        republished = (str(k.scenario()), str(k.all_states("order")), str(k.all_tasks()), str(k.all_docks()),
                       str(k.all_spots()))
        # Its own replica queryable, and queries of the others' (only replicas query replicas).
        served = (k.everything(), k.all_blackboard_puts(), str(k.blackboard_stats()), k.blackboard_replica(p.id))
        return Rights(put=republished, declare_queryable=served, reply=(*reads,), serves=reads,
                      query=(k.all_blackboard_replicas(),), liveliness_token=(k.alive("blackboard", p.id),),
                      read_keys=reads, read_queries=read_queries)
    if p.role == "launcher":
        return Rights(query=acked, acked_put=(str(k.scenario()),), read_keys=reads, read_queries=read_queries)
    if p.role == "viewer":
        return Rights(read_keys=reads, read_queries=read_queries)
    if p.role == "router":
        return Rights(everything=True, read_keys=reads)
    raise KeyExprError(f"no rights defined for role {p.role!r}")


def _allowed(exprs: tuple[str, ...], key: str) -> bool:
    return any(includes(e, key) for e in exprs)


def may_put_acked_under(p: Principal, k: Keys, key: str) -> str | None:
    """None if ``p``'s rights cover an acknowledged put under ``key`` at all (whatever the value); else why not."""
    if not _allowed(rights_for(p, k).acked_put, key):
        return f"{p.username} may not write {key} through the acknowledged put"
    return None


def may_write_acked(p: Principal, k: Keys, key: str, new: BaseModel, stored: BaseModel | None) -> str | None:
    """None if ``p`` may write ``new`` under ``key`` through the blackboard's acknowledged put, where
    ``stored`` is the value the blackboard holds now; else the reason. For a task record: an order writes
    only its own orders' records; a robot only transport tasks, a machine only process tasks, and only
    those the stored record has awarded to it (an order awards, a holder moves its task on). For a dock's
    claim or a spot's (robots only): a robot claims one for itself only, and releases only a claim it holds (taking
    over a vanished holder's claim is a claim for itself, on the version it read)."""
    denied = may_put_acked_under(p, k, key)
    if denied is not None:
        return denied
    mismatch = payload_matches_key(key, new)
    if mismatch is not None:
        return mismatch
    if isinstance(new, TaskRecord):
        old = stored if isinstance(stored, TaskRecord) else None
        if p.role == "order":
            if new.order_id != p.id or (old is not None and old.order_id != p.id):
                return f"{p.username} may only write task records of order {p.id}"
            return None
        if p.role in ("robot", "machine"):
            kind = "transport" if p.role == "robot" else "process"
            if new.kind != kind:
                return f"{p.username} may only write {kind} task records"
            if old is None or old.assignee != p.id or old.kind != kind:
                return f"{p.username} may only move on a task the stored record awards to it"
            if new.status == "awarded":
                return f"{p.username} may not award a task (an order awards; a holder gives one back as open)"
    if isinstance(new, DockClaim):
        held = stored.robot_id if isinstance(stored, DockClaim) else None
        if new.robot_id is not None and new.robot_id != p.id:
            return f"{p.username} may only claim a dock or a spot for itself"
        if new.robot_id is None and held != p.id:
            return f"{p.username} may only release a dock or a spot it holds"
    return None


def payload_matches_key(key: str, msg: BaseModel, *, strict: bool = True) -> str | None:
    """None if the ids ``msg`` names agree with those ``key`` names, else the reason (a receiver drops the
    sample). ``key`` is a concrete key ``fab/<site>/...``; keys without an id (scenario, clock) always match.

    robot/<id>/{posture,cmd,path,trajectory,prediction,state}: ``robot_id`` (and a path's, trajectory's or
    prediction's ``priority.robot_id``); machine/<id>/state, order/<id>/state: ``machine_id``, ``order_id``;
    <kind>/<id>/bid and award replies: ``bidder``; task/<id>: ``task_id``; events/<source>: an agent event's
    ``source``, contacts and dropped robots from the plant only.

    ``strict=False`` (receivers on the bus) objects only to an id that contradicts the key: a key it cannot
    parse, or a model the key does not carry, is not its business there (tools read keys with models of their
    choosing)."""
    parts = key.split("/")
    if len(parts) < 3:
        return f"{key!r} is not a key of a site" if strict else None
    try:
        parsed = Keys(parts[1]).parse(key)
    except KeyExprError as err:
        return str(err) if strict else None
    ident = parsed.entity

    def differs(field_name: str, value: str) -> str | None:
        return None if value == ident else f"{type(msg).__name__}.{field_name} is {value!r}, the key names {ident!r}"

    if parsed.kind == "robot":
        if isinstance(msg, (Posture, RobotCmd, RobotState)):
            return differs("robot_id", msg.robot_id)
        if isinstance(msg, (PathMsg, TrajectoryMsg, PredictionMsg)):
            return differs("robot_id", msg.robot_id) or differs("priority.robot_id", msg.priority.robot_id)
    if parsed.kind in ("robot", "machine") and isinstance(msg, (BidReply, AwardReply)):
        return differs("bidder", msg.bidder)
    if parsed.kind == "machine" and isinstance(msg, MachineState):
        return differs("machine_id", msg.machine_id)
    if parsed.kind == "order" and isinstance(msg, OrderState):
        return differs("order_id", msg.order_id)
    if parsed.kind == "task" and isinstance(msg, TaskRecord):
        return differs("task_id", msg.task_id)
    if parsed.kind in ("dock", "spot") and isinstance(msg, DockClaim):
        return differs("place_id", msg.place_id)
    if parsed.kind == "events":
        if isinstance(msg, AgentEvent):
            return differs("source", msg.source)
        if isinstance(msg, (ContactEvent, RobotDropped)):
            return None if ident == PLANT_EVENTS_SOURCE else f"{msg.kind} events come from the plant only"
    if parsed.kind in ("scenario", "clock", "turn") or not strict:
        return None
    return f"{type(msg).__name__} is not a value of {key!r}"


@dataclass
class _Bucket:
    window_start_s: float
    held: int = 0
    last_reason: str = ""


class RateLimitedLog:
    """At most one line per group (a key, usually) per ``interval_s``; lines held back are counted and
    reported with the next line of that group (``... (+N more since)``) or by ``flush``.

    ``clock`` is injectable (tests use a fake one); the default is ``time.monotonic``. Not thread-safe:
    call it from one thread (the event loop, or the one thread that reads a log stream)."""

    def __init__(self, logger: logging.Logger, *, interval_s: float = 10.0, level: int = logging.WARNING,
                 clock: Callable[[], float] = time.monotonic, max_groups: int = 4096) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self.level = level
        self.clock = clock
        self.max_groups = max_groups
        self._buckets: dict[str, _Bucket] = {}
        self.total = 0
        self.emitted = 0

    def log(self, group: str, msg: str, *args: object) -> bool:
        """Log ``msg % args`` for ``group`` unless a line of that group went out less than ``interval_s``
        ago (then count it); True if a line was written."""
        self.total += 1
        now = self.clock()
        b = self._buckets.get(group)
        if b is not None and now - b.window_start_s < self.interval_s:
            b.held += 1
            b.last_reason = msg % args if args else msg
            return False
        held = b.held if b is not None else 0
        if b is None and len(self._buckets) >= self.max_groups:
            self._evict(now)
        self._buckets[group] = _Bucket(window_start_s=now)
        suffix = f" (+{held} more since the last line of this key)" if held else ""
        self.logger.log(self.level, (msg % args if args else msg) + suffix)
        self.emitted += 1
        return True

    def flush(self) -> None:
        """One line per group with held-back lines (their count and the last of them)."""
        for group, b in self._buckets.items():
            if b.held:
                self.logger.log(self.level, "%s: %d more like this, the last: %s", group, b.held, b.last_reason)
                self.emitted += 1
                b.held = 0

    def held(self, group: str) -> int:
        b = self._buckets.get(group)
        return b.held if b is not None else 0

    def _evict(self, now: float) -> None:
        for group, b in list(self._buckets.items()):
            if now - b.window_start_s >= self.interval_s and not b.held:
                del self._buckets[group]
        while len(self._buckets) >= self.max_groups:
            self._buckets.pop(next(iter(self._buckets)))
