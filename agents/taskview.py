"""An agent's cache of the task records on the blackboard: the truth is there, this is a copy.

Requires: an ``AgentContext`` (bus and blackboard). Provides ``TaskView``: every task record (with its stored
version, the blackboard's timestamp) that ``keep`` accepts, newest version per task; ``on_note`` is called and
``changed`` notified on every change. ``run()`` keeps it current: a watch of ``task/*`` (current values, then
every change), and a re-read of them all every ``resync_s`` of wall time and whenever a blackboard's liveliness
token appears — so a cut that hid some updates (a paused process, a lost link, a restarted blackboard) is healed, not
waited out forever. Precedence is by stored version, never by the length of a history.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from agents.base import AgentContext
from bus.messages import TaskRecord
from bus.periodic import Changed
from bus.samples import Received, ts_order
from fabcore.errors import BlackboardUnavailable

log = logging.getLogger("microfab.tasks")

RESYNC_S = 2.0


class TaskView:
    def __init__(self, ctx: AgentContext, *, keep: Callable[[TaskRecord], bool], resync_s: float = RESYNC_S,
                 on_note: Callable[[TaskRecord], None] | None = None) -> None:
        self.ctx = ctx
        self.keep = keep
        self.on_note = on_note  # called with every record taken, before ``changed`` is notified
        self.resync_s = resync_s
        self.records: dict[str, Received[TaskRecord]] = {}
        self.changed = Changed()
        self.synced = asyncio.Event()  # set after the first complete read

    def get(self, task_id: str) -> Received[TaskRecord] | None:
        return self.records.get(task_id)

    def values(self) -> list[TaskRecord]:
        return [r.v for r in self.records.values()]

    def note(self, r: Received[TaskRecord]) -> bool:
        """Take ``r`` if it is newer than what is known of its task; True if it was."""
        t = r.v
        if not self.keep(t):
            return False
        cur = self.records.get(t.task_id)
        if cur is not None and cur.timestamp and r.timestamp and ts_order(r.timestamp) <= ts_order(cur.timestamp):
            return False
        self.records[t.task_id] = r
        if self.on_note is not None:
            self.on_note(t)
        self.changed.notify()
        return True

    async def resync(self) -> None:
        try:
            got = await self.ctx.bb.get_many(self.ctx.bus.keys.all_tasks())
        except BlackboardUnavailable:
            return
        for r in got.values():
            self.note(r)
        self.synced.set()

    async def run(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._watch())
            tg.create_task(self._resync_periodically())
            tg.create_task(self._resync_on_blackboard())

    async def _watch(self) -> None:
        async for r in self.ctx.bb.watch(self.ctx.bus.keys.all_tasks()):
            if r.value is not None:
                self.note(r)

    async def _resync_periodically(self) -> None:
        while True:
            await self.resync()
            await asyncio.sleep(self.resync_s)  # wall time: how fast a lost update is healed, not cell time

    async def _resync_on_blackboard(self) -> None:
        async for _, alive in self.ctx.bus.watch_alive(self.ctx.bus.keys.all_alive("blackboard")):
            if alive:
                await self.resync()
