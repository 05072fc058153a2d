"""A robot's reservations on the blackboard: docks and parking spots are explicit resources, one holder at a time.

Requires: the agent's ``AgentContext`` (its blackboard client, clock and events). Provides ``DockClaims`` (one per
kind of resource: ``kind="dock"`` for the docks of machines and stations, ``kind="spot"`` for the parking and
holding spots a robot waits on).

The reservation of a dock is the stored ``DockClaim`` under ``dock/<place id>`` (bus/messages.py), written
through the acknowledged put with compare-and-set, so two robots that claim the same dock at once cannot both
win. A robot claims the dock of a leg (pick-up or drop-off) before it plans the leg, and gives the claim back
when it leaves for its next leg (or gives the leg up). While another live robot holds the claim, the dock is
busy: the robot waits (``GoalBlocked`` naming the holder, which is what the wait-for graph and the stall
detector of agents/robot/stall.py see). A claim whose holder has been out of sight for ``grace_s`` of wall time
(a network matter, as the order's ``auction.robot_lost_grace_s``) is taken over (a robot killed for good; the
body check of ``World.busy_goal`` still keeps a robot off a dock a dead robot stands on). A robot restarted with
the same id adopts the claims the blackboard says it holds (crash-only: its memory is a cache) and releases them
as it leaves.

The physical checks stay: a robot standing within ``dock_clear_m`` of a dock makes it busy whoever holds the
claim, so a released claim never lets a robot drive into one that is still backing out.

Spots (``spot/<spot id>``: ``park-<robot id>``, a robot's own parking spot, and ``hold-<i>-<j>``, the holding
spots of agents/robot/stall.py) work the same way: a robot claims the spot it drives to when idle or when it
gives way, stands on it holding the claim, and gives the claim back when it leaves for its next leg; two robots
that give way at the same moment never pick the same spot. The events are ``<kind>_claimed``,
``<kind>_released`` and ``<kind>_taken_over`` (deploy/invariants.py checks one holder at a time for both).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Literal

from agents.base import AgentContext
from bus.keys import Key
from bus.messages import DockClaim
from fabcore.errors import BlackboardError, BlackboardUnavailable, BusTimeout, StaleWrite

log = logging.getLogger("microfab.robot")

#: What ``claim`` returns for "busy" when the holder is unknown (no blackboard answered).
UNKNOWN_HOLDER = ""


ClaimKind = Literal["dock", "spot"]


class DockClaims:
    """The claims of one ``kind`` robot ``rid`` holds (a cache of the blackboard's: id -> version of my claim)."""

    def __init__(self, ctx: AgentContext, rid: str, *, alive: Callable[[str], bool], grace_s: float,
                 kind: ClaimKind = "dock") -> None:
        self.ctx = ctx
        self.rid = rid
        self.alive = alive
        self.grace_s = grace_s
        self.kind: ClaimKind = kind
        keys = ctx.bus.keys
        self._key: Callable[[str], Key[DockClaim]] = keys.dock if kind == "dock" else keys.spot
        self._all: Key[DockClaim] = keys.all_docks() if kind == "dock" else keys.all_spots()
        self.held: dict[str, str] = {}
        self._gone_since: dict[str, float] = {}  # holder out of sight -> simulated time first noticed

    def what(self, place_id: str) -> str:
        """'M2's dock', 'spot park-R1': for logs and reasons."""
        return f"{place_id}'s dock" if self.kind == "dock" else f"spot {place_id}"

    async def adopt(self) -> None:
        """After a (re)start: the claims the blackboard says are mine."""
        try:
            stored = await self.ctx.bb.get_many(self._all)
        except BlackboardUnavailable:
            return
        for r in stored.values():
            if r.v.robot_id == self.rid and r.timestamp is not None:
                self.held[r.v.place_id] = r.timestamp
                log.info("%s: I hold the claim of %s (from the blackboard)", self.rid, self.what(r.v.place_id))

    async def claim(self, place_id: str, task_id: str | None) -> str | None:
        """Claim ``place_id`` (a dock's place, or a spot): None if it is mine now, else who holds it
        (``UNKNOWN_HOLDER`` when no blackboard answered)."""
        key = self._key(place_id)
        holder: str | None = UNKNOWN_HOLDER
        for _ in range(3):  # a lost compare-and-set race is read again
            try:
                got = await self.ctx.bb.get(key)
            except BlackboardUnavailable:
                return UNKNOWN_HOLDER
            holder = got.v.robot_id if got is not None else None
            if holder == self.rid and got is not None and got.timestamp is not None:
                self.held[place_id] = got.timestamp
                return None
            taking_over = holder is not None
            if holder is not None:
                if self.alive(holder):
                    self._gone_since.pop(holder, None)
                    return holder
                seen = asyncio.get_running_loop().time()  # wall time: being out of sight is a network matter
                since = self._gone_since.setdefault(holder, seen)
                if seen - since < self.grace_s:
                    return holder
            now = self.ctx.clock.now_s
            mine = DockClaim(place_id=place_id, robot_id=self.rid, task_id=task_id, t_s=now)
            try:
                version = await self.ctx.bb.put_acked(key, mine, expect=got.timestamp if got is not None else None)
            except StaleWrite:
                continue
            except (BusTimeout, BlackboardError) as err:
                log.warning("%s: claiming %s: %s", self.rid, self.what(place_id), err)
                return UNKNOWN_HOLDER
            self.held[place_id] = version
            if taking_over:
                log.warning("%s: took over the claim of %s from %s (out of sight %.1f s)", self.rid,
                            self.what(place_id), holder,
                            asyncio.get_running_loop().time() - self._gone_since.get(holder or "", 0.0))
            self.ctx.emit(f"{self.kind}_taken_over" if taking_over else f"{self.kind}_claimed", robot_id=self.rid,
                          place_id=place_id, task_id=task_id or "", was=holder, version=version)
            return None
        return holder

    async def release(self, place_id: str) -> None:
        """Give the claim of ``place_id`` back (if I hold it)."""
        version = self.held.pop(place_id, None)
        if version is None:
            return
        free = DockClaim(place_id=place_id, robot_id=None, t_s=self.ctx.clock.now_s)
        try:
            released = await self.ctx.bb.put_acked(self._key(place_id), free, expect=version)
        except StaleWrite:
            log.info("%s: the claim of %s was taken over meanwhile", self.rid, self.what(place_id))
            return
        except BusTimeout as err:  # kept: released on the next leg (or taken over if I vanish)
            log.warning("%s: releasing %s: %s; trying again later", self.rid, self.what(place_id), err)
            self.held[place_id] = version
            return
        except BlackboardError as err:
            log.error("%s: releasing %s refused: %s", self.rid, self.what(place_id), err)
            return
        self.ctx.emit(f"{self.kind}_released", robot_id=self.rid, place_id=place_id, version=released)

    async def release_all(self, keep: str | None = None) -> None:
        """Release every claim but ``keep``'s."""
        for place_id in sorted(self.held):
            if place_id != keep:
                await self.release(place_id)
