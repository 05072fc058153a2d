"""Every zenoh key microfab uses, built in one place (DESIGN.md, "Keys").

Requires: a site id. Provides: ``Keys(site)`` whose methods return validated key strings
under ``fab/<site>/``, wildcard selectors for the collections, a parser, and the set of
keys the blackboard stores. Call sites never f-string keys.

Layout::

    fab/<site>/scenario                          stored   the scenario (layout, agents)
    fab/<site>/clock                             stream   plant tick
    fab/<site>/robot/<id>/posture                stored   plant -> everyone
    fab/<site>/robot/<id>/cmd                    stream   robot -> plant
    fab/<site>/robot/<id>/{path,trajectory,prediction,state}   stored
    fab/<site>/machine/<id>/state, order/<id>/state            stored
    fab/<site>/task/<id>                         stored   transport task record (acknowledged writes)
    fab/<site>/<kind>/<id>/{bid,award}           queryable negotiation
    fab/<site>/events/<source>                   stream   events (contacts, failures)
    fab/<site>/alive/<kind>/<id>                 liveliness token
    fab/<site>/@blackboard/{put,stats}           queryable of the blackboard (``@`` chunks are
                                                 verbatim: ``fab/<site>/**`` never matches them)
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from fabcore.errors import KeyExprError

ROOT = "fab"
_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")

AgentKind = Literal["robot", "machine", "order", "plant", "blackboard", "router", "launcher"]
AGENT_KINDS: tuple[str, ...] = ("robot", "machine", "order", "plant", "blackboard", "router", "launcher")
ROBOT_LEAVES = ("posture", "cmd", "path", "trajectory", "prediction", "state", "bid", "award")
STORED_ROBOT_LEAVES = frozenset({"posture", "path", "trajectory", "prediction", "state"})


def check_id(what: str, value: str) -> str:
    """Return ``value`` if it is a valid id chunk, else raise KeyExprError naming ``what``."""
    if not isinstance(value, str) or not _ID.match(value):
        raise KeyExprError(f"invalid {what} {value!r}: ids are 1-64 characters of [A-Za-z0-9_-]")
    return value


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A key split into its parts: ``kind`` (robot, machine, order, task, scenario, clock, events,
    alive, blackboard), ``entity`` (an id or None) and ``leaf`` (posture, state, … or None)."""

    kind: str
    entity: str | None
    leaf: str | None


class Keys:
    """Key builder for one site. Every method returns a concrete key or a documented selector."""

    def __init__(self, site: str) -> None:
        self.site = check_id("site", site)
        self.prefix = f"{ROOT}/{self.site}"

    # Concrete keys ----------------------------------------------------------------
    def scenario(self) -> str:
        return f"{self.prefix}/scenario"

    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def robot(self, robot_id: str, leaf: str) -> str:
        if leaf not in ROBOT_LEAVES:
            raise KeyExprError(f"unknown robot key leaf {leaf!r}; expected one of {ROBOT_LEAVES}")
        return f"{self.prefix}/robot/{check_id('robot id', robot_id)}/{leaf}"

    def posture(self, robot_id: str) -> str:
        return self.robot(robot_id, "posture")

    def cmd(self, robot_id: str) -> str:
        return self.robot(robot_id, "cmd")

    def path(self, robot_id: str) -> str:
        return self.robot(robot_id, "path")

    def trajectory(self, robot_id: str) -> str:
        return self.robot(robot_id, "trajectory")

    def prediction(self, robot_id: str) -> str:
        return self.robot(robot_id, "prediction")

    def state(self, kind: Literal["robot", "machine", "order"], entity_id: str) -> str:
        if kind not in ("robot", "machine", "order"):
            raise KeyExprError(f"no state key for kind {kind!r}")
        return f"{self.prefix}/{kind}/{check_id(f'{kind} id', entity_id)}/state"

    def bid(self, kind: Literal["robot", "machine"], entity_id: str) -> str:
        return f"{self.prefix}/{kind}/{check_id(f'{kind} id', entity_id)}/bid"

    def award(self, kind: Literal["robot", "machine"], entity_id: str) -> str:
        return f"{self.prefix}/{kind}/{check_id(f'{kind} id', entity_id)}/award"

    def task(self, task_id: str) -> str:
        return f"{self.prefix}/task/{check_id('task id', task_id)}"

    def events(self, source: str) -> str:
        return f"{self.prefix}/events/{check_id('event source', source)}"

    def alive(self, kind: str, entity_id: str) -> str:
        if kind not in AGENT_KINDS:
            raise KeyExprError(f"unknown agent kind {kind!r}; expected one of {AGENT_KINDS}")
        return f"{self.prefix}/alive/{kind}/{check_id(f'{kind} id', entity_id)}"

    def blackboard_put(self) -> str:
        return f"{self.prefix}/@blackboard/put"

    def blackboard_stats(self) -> str:
        return f"{self.prefix}/@blackboard/stats"

    # Selectors --------------------------------------------------------------------
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def all_robots(self, leaf: str) -> str:
        if leaf not in ROBOT_LEAVES:
            raise KeyExprError(f"unknown robot key leaf {leaf!r}")
        return f"{self.prefix}/robot/*/{leaf}"

    def all_bids(self, kind: Literal["robot", "machine"]) -> str:
        return f"{self.prefix}/{kind}/*/bid"

    def all_states(self, kind: Literal["robot", "machine", "order"]) -> str:
        return f"{self.prefix}/{kind}/*/state"

    def all_tasks(self) -> str:
        return f"{self.prefix}/task/*"

    def all_events(self) -> str:
        return f"{self.prefix}/events/*"

    def all_alive(self, kind: str | None = None) -> str:
        if kind is None:
            return f"{self.prefix}/alive/**"
        if kind not in AGENT_KINDS:
            raise KeyExprError(f"unknown agent kind {kind!r}")
        return f"{self.prefix}/alive/{kind}/*"

    # Parsing ----------------------------------------------------------------------
    def parse(self, key: str) -> ParsedKey:
        """Split a concrete key of this site; raise KeyExprError for anything else."""
        if any(c in key for c in "*$?#"):
            raise KeyExprError(f"{key!r} is a wildcard expression, not a concrete key")
        if not key.startswith(self.prefix + "/"):
            raise KeyExprError(f"{key!r} is not under {self.prefix}/")
        parts = key[len(self.prefix) + 1 :].split("/")
        head = parts[0]
        if head in ("scenario", "clock") and len(parts) == 1:
            return ParsedKey(head, None, None)
        if head in ("robot", "machine", "order") and len(parts) == 3:
            check_id(f"{head} id", parts[1])
            allowed = ROBOT_LEAVES if head == "robot" else ("state", "bid", "award")
            if head == "order":
                allowed = ("state",)
            if parts[2] not in allowed:
                raise KeyExprError(f"unknown {head} key leaf {parts[2]!r} in {key!r}")
            return ParsedKey(head, parts[1], parts[2])
        if head in ("task", "events") and len(parts) == 2:
            check_id(f"{head} id", parts[1])
            return ParsedKey(head, parts[1], None)
        if head == "alive" and len(parts) == 3 and parts[1] in AGENT_KINDS:
            check_id("agent id", parts[2])
            return ParsedKey("alive", parts[2], parts[1])
        if head == "@blackboard" and len(parts) == 2 and parts[1] in ("put", "stats"):
            return ParsedKey("blackboard", None, parts[1])
        raise KeyExprError(f"unknown key {key!r}")

    def is_stored(self, key: str) -> bool:
        """True for the keys the blackboard keeps (DESIGN.md's 'stored' column)."""
        p = self.parse(key)
        if p.kind == "scenario" or p.kind == "task":
            return True
        if p.kind == "robot":
            return p.leaf in STORED_ROBOT_LEAVES
        if p.kind in ("machine", "order"):
            return p.leaf == "state"
        return False
