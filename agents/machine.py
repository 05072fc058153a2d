"""The machine agent: bids for process steps, queues awarded parts, processes delivered parts.

Requires: an ``AgentContext`` for a machine of the scenario. Provides on the bus:

- bids (``machine/<id>/bid``): a machine bids only for steps in its capabilities; cost =
  ``price_per_s`` × processing time; ``completion_s`` = when its queue lets it finish;
- awards (``machine/<id>/award``): accepted while the queue has room and the record the award carries is
  awarded to this machine, declined otherwise;
- processing: when the transport task that brings a part here is ``delivered`` (watched on the
  blackboard), the part is processed in simulated time, FIFO by arrival; the process task record
  goes awarded → ``processing`` → ``done`` (``TaskRecord.transition``) through acknowledged puts;
- ``machine/<id>/state``: idle / busy / waiting_for_part / waiting_for_pickup, and the queue.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field

from agents.base import AgentContext
from agents.protocol import Bidder
from bus.messages import Announce, AwardMsg, AwardReply, BidReply, MachineState, MachineStatus, TaskRecord
from fabcore.scenario import Machine

log = logging.getLogger("microfab.machine")

CONGESTION_SHARE = 0.5


@dataclass
class Job:
    record: TaskRecord
    processing_s: float
    arrived: bool = False
    done: bool = False


@dataclass
class MachineAgent:
    ctx: AgentContext
    spec: Machine
    max_queue: int = 6
    jobs: dict[str, Job] = field(default_factory=dict)
    arrivals: asyncio.Queue[str] = field(default_factory=asyncio.Queue)
    current: str | None = None
    busy_until_s: float = 0.0

    @property
    def machine_id(self) -> str:
        return self.spec.id

    # --- bidding --------------------------------------------------------------------
    def _queue_end_s(self) -> float:
        now = self.ctx.clock.now_s
        pending = sum(j.processing_s for j in self.jobs.values() if not j.done and j.record.task_id != self.current)
        return max(now, self.busy_until_s) + pending

    async def on_bid(self, ann: Announce) -> BidReply:
        step = ann.task.step
        if ann.task.kind != "process" or step is None or step not in self.spec.capabilities:
            return BidReply(auction_id=ann.auction_id, bidder=self.machine_id,
                            reason=f"cannot do step {step!r}")
        if len([j for j in self.jobs.values() if not j.done]) >= self.max_queue:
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
        if len([j for j in self.jobs.values() if not j.done]) >= self.max_queue:
            return AwardReply(auction_id=award.auction_id, bidder=self.machine_id, accepted=False,
                              reason="queue full")
        self.jobs[task.task_id] = Job(record=task, processing_s=self.spec.capabilities[task.step or ""])
        self.publish_state()
        log.info("%s: queued %s (%s)", self.machine_id, task.task_id, task.step)
        return AwardReply(auction_id=award.auction_id, bidder=self.machine_id, accepted=True)

    # --- parts ----------------------------------------------------------------------
    def _job_for_delivery(self, transport: TaskRecord) -> Job | None:
        for j in self.jobs.values():
            r = j.record
            if (not j.arrived and r.order_id == transport.order_id and r.part == transport.part
                    and r.step == transport.step):
                return j
        return None

    async def watch_deliveries(self) -> None:
        async for rec in self.ctx.bb.watch(self.ctx.bus.keys.all_tasks()):
            t = rec.value
            if t is None or t.kind != "transport" or t.target != self.machine_id or t.status != "delivered":
                continue
            job = self._job_for_delivery(t)
            if job is None:
                continue
            job.arrived = True
            await self.arrivals.put(job.record.task_id)
            self.publish_state()

    async def process(self) -> None:
        while True:
            task_id = await self.arrivals.get()
            job = self.jobs[task_id]
            now = self.ctx.clock.now_s
            self.current = task_id
            self.busy_until_s = now + job.processing_s
            rec = job.record.transition("processing", t_s=now, assignee=self.machine_id)
            await self.ctx.bb.put_acked(self.ctx.bus.keys.task(task_id), rec)
            self.publish_state()
            self.ctx.emit("process_start", task_id=task_id, order_id=rec.order_id, part=rec.part, step=rec.step)
            await self.ctx.clock.sleep_until(self.busy_until_s)
            end = self.ctx.clock.now_s
            rec = rec.transition("done", t_s=end, assignee=self.machine_id)
            await self.ctx.bb.put_acked(self.ctx.bus.keys.task(task_id), rec)
            job.record, job.done = rec, True
            self.current = None
            self.ctx.emit("process_end", task_id=task_id, order_id=rec.order_id, part=rec.part, step=rec.step)
            self.publish_state()

    def publish_state(self) -> None:
        waiting = [j.record.task_id for j in self.jobs.values() if not j.done and j.record.task_id != self.current]
        status: MachineStatus
        if self.current is not None:
            status = "busy"
        elif any(j.arrived and not j.done for j in self.jobs.values()):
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
        self.publish_state()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.watch_deliveries())
            tg.create_task(self.process())
