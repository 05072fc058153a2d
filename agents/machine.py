"""The machine agent: bids for process steps, queues awarded parts, processes delivered parts.

Requires: an ``AgentContext`` for a machine of the scenario. Provides on the bus:

- bids (``machine/<id>/bid``): a machine bids only for steps in its capabilities; cost =
  ``price_per_s`` × processing time; ``completion_s`` = when its queue lets it finish;
- awards (``machine/<id>/award``): accepted while the queue has room and the record the award carries is
  awarded to this machine, declined otherwise;
- processing, crash-only: its jobs are the process records awarded to it on the blackboard (``TaskView``,
  re-read after a restart or a cut; an award message is only a hint). When the transport that brings a
  job's part is ``delivered``, the part is processed in simulated time, FIFO by delivery; the record goes
  awarded → ``processing`` → ``done`` (``TaskRecord.transition``) through acknowledged compare-and-set
  puts on the version read. A machine restarted while processing resumes the job where it was;
- ``machine/<id>/state``: idle / busy / waiting_for_part / waiting_for_pickup, and the queue.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field

from agents.base import AgentContext
from agents.protocol import Bidder
from agents.taskview import TaskView
from bus.messages import Announce, AwardMsg, AwardReply, BidReply, MachineState, MachineStatus, TaskRecord
from bus.periodic import poll_until
from bus.samples import Received
from fabcore.errors import BlackboardError, BusTimeout, StaleWrite
from fabcore.scenario import Machine

log = logging.getLogger("microfab.machine")

CONGESTION_SHARE = 0.5
RECHECK_S = 1.0  # wall-clock backstop of the wait for a part; the view's changes wake it at once


@dataclass
class MachineAgent:
    """A machine tool as a reconciler: its jobs are the process records awarded to it on the blackboard."""

    ctx: AgentContext
    spec: Machine
    max_queue: int = 6
    current: str | None = None
    busy_until_s: float = 0.0
    view: TaskView = field(init=False)
    # Jobs the blackboard would not let me move on: task id -> the version refused (a newer one is looked at again).
    _refused: dict[str, str | None] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        me = self.spec.id
        self.view = TaskView(self.ctx, keep=lambda t: (t.kind == "process" and t.assignee == me)
                             or (t.kind == "transport" and t.target == me))

    @property
    def machine_id(self) -> str:
        return self.spec.id

    # --- what the blackboard says -----------------------------------------------------
    def _jobs(self) -> list[TaskRecord]:
        """My unfinished process records."""
        return [t for t in self.view.values() if t.kind == "process" and t.assignee == self.machine_id
                and t.status in ("awarded", "processing") and not self._is_refused(t.task_id)]

    def _is_refused(self, task_id: str) -> bool:
        got = self.view.get(task_id)
        return task_id in self._refused and got is not None and got.timestamp == self._refused[task_id]

    def _delivered_at(self, job: TaskRecord) -> float | None:
        """When the part of ``job`` was delivered to my dock (None: not yet)."""
        for t in self.view.values():
            if (t.kind == "transport" and t.target == self.machine_id and t.status == "delivered"
                    and t.order_id == job.order_id and t.part == job.part and t.step == job.step):
                return t.history[-1][0] if t.history else 0.0
        return None

    def _processing_s(self, job: TaskRecord) -> float:
        return self.spec.capabilities.get(job.step or "", 0.0)

    def _queue_end_s(self) -> float:
        now = self.ctx.clock.now_s
        pending = sum(self._processing_s(j) for j in self._jobs() if j.task_id != self.current)
        return max(now, self.busy_until_s) + pending

    # --- bidding --------------------------------------------------------------------
    async def on_bid(self, ann: Announce) -> BidReply:
        step = ann.task.step
        if ann.task.kind != "process" or step is None or step not in self.spec.capabilities:
            return BidReply(auction_id=ann.auction_id, bidder=self.machine_id,
                            reason=f"cannot do step {step!r}")
        if len(self._jobs()) >= self.max_queue:
            return BidReply(auction_id=ann.auction_id, bidder=self.machine_id, reason="queue full")
        t_proc = self.spec.capabilities[step]
        wait_s = max(self._queue_end_s() - self.ctx.clock.now_s, 0.0)
        # Congestion pricing: a part that has to wait in the queue pays half the rate for the wait,
        # so that a busy machine loses to an idle one that is not much more expensive.
        cost = self.spec.price_per_s * (t_proc + CONGESTION_SHARE * wait_s)
        return BidReply(auction_id=ann.auction_id, bidder=self.machine_id, cost=cost,
                        completion_s=self.ctx.clock.now_s + wait_s + t_proc,
                        detail={"processing_s": t_proc, "queue_wait_s": wait_s})

    async def on_award(self, award: AwardMsg) -> AwardReply:
        task = award.task
        if task.status != "awarded" or task.assignee != self.machine_id:
            # Processing moves on from this record (TaskRecord.transition): it must be awarded to me.
            return AwardReply(auction_id=award.auction_id, bidder=self.machine_id, accepted=False,
                              reason=f"the award's record is {task.status} for {task.assignee!r}, not awarded to me")
        if task.step not in self.spec.capabilities:
            return AwardReply(auction_id=award.auction_id, bidder=self.machine_id, accepted=False,
                              reason=f"cannot do step {task.step!r}")
        if len([j for j in self._jobs() if j.task_id != task.task_id]) >= self.max_queue:
            return AwardReply(auction_id=award.auction_id, bidder=self.machine_id, accepted=False,
                              reason="queue full")
        # The record is the truth (the order stored it before sending this); the award is a hint to look now.
        await self.view.resync()
        self.publish_state()
        log.info("%s: queued %s (%s)", self.machine_id, task.task_id, task.step)
        return AwardReply(auction_id=award.auction_id, bidder=self.machine_id, accepted=True)

    # --- parts ----------------------------------------------------------------------
    async def _next_job(self) -> Received[TaskRecord] | None:
        """A job being processed (after a restart: resume it), else the earliest-delivered waiting one."""
        jobs = self._jobs()
        for j in jobs:
            if j.status == "processing":
                return self.view.get(j.task_id)
        arrived = [(at, j.task_id) for j in jobs if (at := self._delivered_at(j)) is not None]
        return self.view.get(min(arrived)[1]) if arrived else None

    async def process(self) -> None:
        keys = self.ctx.bus.keys
        await self.ctx.clock.wait_started()  # a restarted machine stamps no transition before it sees the clock
        free_since_s = self.ctx.clock.now_s  # when the machine last became free to take a part
        while True:
            held = await poll_until(self._next_job, interval_s=RECHECK_S, timeout_s=None,
                                    what=f"a part at {self.machine_id}", wake=self.view.changed)
            rec = held.v
            try:
                if rec.status == "awarded":
                    # Processing starts when the part arrived or the machine became free, whichever is later —
                    # not when this process heard of it (a tick or two later on a loaded machine): the same
                    # schedule on an idle and on a loaded machine.
                    arrived = self._delivered_at(rec)
                    start = min(max(free_since_s if arrived is None else arrived, free_since_s),
                                self.ctx.clock.now_s)
                    nxt = rec.transition("processing", t_s=start, assignee=self.machine_id)
                    with self.ctx.hold("record"):  # the cell waits for this write: no simulated time passes
                        version = await self.ctx.bb.put_acked(keys.task(rec.task_id), nxt, expect=held.timestamp)
                    self.view.note(Received(held.key, nxt, version))
                    held, rec = Received(held.key, nxt, version), nxt
                    self.ctx.emit("process_start", task_id=rec.task_id, order_id=rec.order_id, part=rec.part,
                                  step=rec.step)
                else:  # resumed: processing started before a restart
                    start = next((t for t, st, _ in reversed(rec.history) if st == "processing"), self.ctx.clock.now_s)
                    log.info("%s: resuming %s, started at t=%.1f s", self.machine_id, rec.task_id, start)
                self.current = rec.task_id
                self.busy_until_s = start + self._processing_s(rec)
                self.publish_state()
                await self.ctx.clock.sleep_until(self.busy_until_s)  # an alarm: the clock stops there for me
                done_s = self.ctx.clock.now_s
                done = rec.transition("done", t_s=done_s, assignee=self.machine_id)
                # The order moves the part on from here: the clock stays held until it has taken over.
                with self.ctx.hold("record"):
                    async with self.ctx.handing_off(keys.seen("order", rec.order_id, rec.task_id, "done")):
                        version = await self.ctx.bb.put_acked(keys.task(rec.task_id), done, expect=held.timestamp)
                self.view.note(Received(held.key, done, version))
                free_since_s = done_s
                self.ctx.emit("process_end", task_id=rec.task_id, order_id=rec.order_id, part=rec.part,
                              step=rec.step)
            except StaleWrite as err:
                log.warning("%s: %s changed under me (%s); re-reading it", self.machine_id, rec.task_id, err)
                await self.view.resync()
            except BusTimeout as err:  # no blackboard answered (not a refusal): the job stays mine; try again
                log.warning("%s: %s: %s; trying again", self.machine_id, rec.task_id, err)
                await asyncio.sleep(RECHECK_S)  # the blackboard's absence is a wall-clock matter
                await self.view.resync()
            except BlackboardError as err:  # refused (not mine to move on): a domain failure, never a crash
                log.error("%s: the blackboard refused my record of %s (%s); I leave that job", self.machine_id,
                          rec.task_id, err)
                self._refused[rec.task_id] = held.timestamp
                await self.view.resync()
            finally:
                self.current = None
                self.publish_state()

    def publish_state(self) -> None:
        jobs = self._jobs()
        waiting = [j.task_id for j in jobs if j.task_id != self.current]
        status: MachineStatus
        if self.current is not None or any(self._delivered_at(j) is not None for j in jobs):
            status = "busy"
        elif waiting:
            status = "waiting_for_part"
        else:
            status = "idle"
        self.ctx.bb.put(self.ctx.bus.keys.state("machine", self.machine_id), MachineState(
            machine_id=self.machine_id, status=status, current=self.current, queue=waiting,
            t_s=self.ctx.clock.now_s, busy_until_s=self.busy_until_s if self.current else None))

    async def run(self) -> None:
        Bidder(self.ctx.bus, kind="machine", agent_id=self.machine_id, on_bid=self.on_bid,
               on_award=self.on_award).serve()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.view.run())
            await self.view.synced.wait()  # a restarted machine knows its jobs before it bids or works
            self.publish_state()
            tg.create_task(self.process())
