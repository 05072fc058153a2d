"""A robot's dock reservations on the blackboard: docks are explicit resources, one holder at a time.

Requires: the agent's ``AgentContext`` (its blackboard client, clock and events). Provides ``DockClaims``.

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
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from agents.base import AgentContext
from bus.messages import DockClaim
from fabcore.errors import BlackboardError, BlackboardUnavailable, BusTimeout, StaleWrite

log = logging.getLogger("microfab.robot")

#: What ``claim`` returns for "busy" when the holder is unknown (no blackboard answered).
UNKNOWN_HOLDER = ""


class DockClaims:
    """The claims robot ``rid`` holds (a cache of the blackboard's: place id -> version of my claim)."""

    def __init__(self, ctx: AgentContext, rid: str, *, alive: Callable[[str], bool], grace_s: float) -> None:
        self.ctx = ctx
        self.rid = rid
        self.alive = alive
        self.grace_s = grace_s
        self.held: dict[str, str] = {}
        self._gone_since: dict[str, float] = {}  # holder out of sight -> simulated time first noticed

    async def adopt(self) -> None:
        """After a (re)start: the claims the blackboard says are mine."""
        try:
            stored = await self.ctx.bb.get_many(self.ctx.bus.keys.all_docks())
        except BlackboardUnavailable:
            return
        for r in stored.values():
            if r.v.robot_id == self.rid and r.timestamp is not None:
                self.held[r.v.place_id] = r.timestamp
                log.info("%s: I hold the claim of %s's dock (from the blackboard)", self.rid, r.v.place_id)

    async def claim(self, place_id: str, task_id: str | None) -> str | None:
        """Claim ``place_id``'s dock: None if it is mine now, else who holds it (``UNKNOWN_HOLDER`` when no
        blackboard answered)."""
        key = self.ctx.bus.keys.dock(place_id)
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
                log.warning("%s: claiming %s's dock: %s", self.rid, place_id, err)
                return UNKNOWN_HOLDER
            self.held[place_id] = version
            if taking_over:
                log.warning("%s: took over the claim of %s's dock from %s (out of sight %.1f s)", self.rid,
                            place_id, holder,
                            asyncio.get_running_loop().time() - self._gone_since.get(holder or "", 0.0))
            self.ctx.emit("dock_taken_over" if taking_over else "dock_claimed", robot_id=self.rid,
                          place_id=place_id, task_id=task_id or "", was=holder, version=version)
            return None
        return holder

    async def release(self, place_id: str) -> None:
        """Give the claim of ``place_id``'s dock back (if I hold it)."""
        version = self.held.pop(place_id, None)
        if version is None:
            return
        free = DockClaim(place_id=place_id, robot_id=None, t_s=self.ctx.clock.now_s)
        try:
            released = await self.ctx.bb.put_acked(self.ctx.bus.keys.dock(place_id), free, expect=version)
        except StaleWrite:
            log.info("%s: the claim of %s's dock was taken over meanwhile", self.rid, place_id)
            return
        except BusTimeout as err:  # kept: released on the next leg (or taken over if I vanish)
            log.warning("%s: releasing %s's dock: %s; trying again later", self.rid, place_id, err)
            self.held[place_id] = version
            return
        except BlackboardError as err:
            log.error("%s: releasing %s's dock refused: %s", self.rid, place_id, err)
            return
        self.ctx.emit("dock_released", robot_id=self.rid, place_id=place_id, version=released)

    async def release_all(self, keep: str | None = None) -> None:
        """Release every claim but ``keep``'s."""
        for place_id in sorted(self.held):
            if place_id != keep:
                await self.release(place_id)
