"""The order agent: drives each part of an order through its routing within the budget.

Requires: an ``AgentContext`` for an order of the scenario, live machine and robot agents.
Provides: for every part (concurrently, a small batch) and every process step: a contract net
among the machines (lowest cost wins), then a transport task from where the part is to the
winner's dock auctioned to the robots; at the end a transport to the output station. Every task
record and its lifecycle goes through the blackboard's acknowledged put. A bid above the budget
left is refused; an order that cannot be served says why (``order/<id>/state`` and the log)
instead of waiting forever. When the robot holding an unfinished transport task disappears
(liveliness), the task is re-auctioned.

After each award of a transport task, a swap round (``scenario.auction.swap_rounds``; the algorithm and what it
achieves: ``agents.allocation``, "The cell's mode"): the robots that could not bid because their queue is full,
and that hold a task they could give back, offer to take the task in exchange for the last task they hold and
have not picked up. The best offer saving more than ``swap_min_gain`` is made: the record is re-awarded
(compare-and-set, as any award), the taker accepts (giving its task back as open, for that task's order to auction
again — which holds its own swap round), and the former holder is told. A declined or unanswered swap award goes
back to the former holder.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

from agents.allocation import Improvement, best_improvement
from agents.base import AgentContext, Hold
from agents.protocol import Auctioneer, AuctionOutcome, AuctionParams, Kind, over_budget
from agents.taskview import TaskView
from bus.messages import (
    Announce,
    AwardMsg,
    BidReply,
    Improve,
    OrderState,
    OrderStatus,
    TaskRecord,
    TaskStatus,
)
from bus.periodic import Changed, poll_until
from bus.protocol import LivelinessToken
from bus.samples import Received
from fabcore.errors import AuctionBusy, AuctionError, MicrofabError, StaleWrite
from fabcore.scenario import Order

log = logging.getLogger("microfab.order")

RECHECK_S = 0.5  # a task wait looks again this often even without a change (wall time)
BUSY_RETRY_S = 5.0  # simulated seconds between auctions of a task every able bidder was too busy for
# A machine holding one of my parts that has been out of sight (no liveliness) this long, in simulated seconds, is
# given up: its job is re-opened and the part carried from its dock to another capable machine. Long enough for a
# restarted machine process to come back (it resumes its jobs from the blackboard) and for a short link loss.
MACHINE_LOST_GRACE_S = 30.0


# The hold of the lock-step clock of the part being worked on (each part runs in a task of its own): held while the
# order computes and negotiates, released while it waits on simulated time or on others (``_waiting``), so what
# the order does between two waits takes no simulated time.
_part_hold: contextvars.ContextVar[Hold | None] = contextvars.ContextVar("part_hold", default=None)


@contextlib.asynccontextmanager
async def _waiting() -> AsyncIterator[None]:
    """Release the part's hold while the block waits; take it again after."""
    h = _part_hold.get()
    if h is not None:
        h.release()
    try:
        yield
    finally:
        if h is not None:
            h.acquire()


class OrderFailed(MicrofabError):
    """The order cannot be completed; the message says why."""


@dataclass
class OrderAgent:
    ctx: AgentContext
    spec: Order
    spent: float = 0.0
    parts_done: int = 0
    status: OrderStatus = "waiting"
    reason: str = ""
    _changed: Changed = field(default_factory=Changed)
    _alive_robots: set[str] = field(default_factory=set)
    _alive_machines: set[str] = field(default_factory=set)
    _auction_lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    view: TaskView = field(init=False)

    def __post_init__(self) -> None:
        oid = self.spec.id
        self.view = TaskView(self.ctx, keep=lambda t: t.order_id == oid, on_note=self._on_record)
        self._changed = self.view.changed  # one wake-up for record and liveliness changes
        # Held from before this order's liveliness token (the plant starts the clock on it) until its parts
        # hold the clock themselves: no tick passes while a (re)started order catches up with the blackboard.
        self._start_hold = self.ctx.holder("start")
        self._start_hold.acquire()
        self._awaiting: dict[str, set[TaskStatus]] = {}  # task -> the statuses a part waits for (wait_record)
        self._seen: dict[str, LivelinessToken] = {}  # task -> the seen hold taken when it reached one of them

    def _on_record(self, rec: TaskRecord) -> None:
        """A record a part waits for reached what it waits for: take the ``seen`` hold at once (in the bus's
        callback, before any tick can pass) — its writer waits for it before letting go of the clock
        (``AgentContext.handing_off``); ``wait_record`` lets it go once the part holds the clock again."""
        want = self._awaiting.get(rec.task_id)
        if want is None or rec.task_id in self._seen or (rec.status not in want and rec.status != "failed"):
            return
        self._seen[rec.task_id] = self.ctx.bus.declare_token(
            self.ctx.bus.keys.seen("order", self.order_id, rec.task_id, rec.status))

    @property
    def records(self) -> dict[str, TaskRecord]:
        return {k: r.v for k, r in self.view.records.items()}

    @property
    def order_id(self) -> str:
        return self.spec.id

    def params(self) -> AuctionParams:
        a = self.ctx.scenario.auction
        return AuctionParams(bid_deadline_s=a.bid_deadline_s, award_timeout_s=a.award_timeout_s,
                             max_rounds=a.max_rounds)

    # --- records --------------------------------------------------------------------
    async def write(self, rec: TaskRecord, *, create: bool = False) -> TaskRecord:
        """Store ``rec``: created only if absent (``create``; a restarted order never overwrites a live
        record — it adopts it), else only on the version this order last saw (compare-and-set): a
        ``StaleWrite`` means its holder moved it on meanwhile; the record is re-read and returned as stored."""
        key = self.ctx.bus.keys.task(rec.task_id)
        held = self.view.get(rec.task_id)
        expect = None if create or held is None else (held.timestamp or "any")
        try:
            version = await self.ctx.bb.put_acked(key, rec, expect=expect)
        except StaleWrite as err:
            log.info("%s: %s was moved on meanwhile (%s); adopting the stored record", self.order_id, rec.task_id,
                     err)
            await self.view.resync()
            stored = self.view.get(rec.task_id)
            if stored is None:
                raise
            return stored.v
        self.view.note(Received(key, rec, version))
        return rec

    def newest(self, task_id: str) -> TaskRecord:
        """The newest record of the task known here: the one to move on (``TaskRecord.transition``), so
        that its history keeps every step (every award and decline)."""
        got = self.view.get(task_id)
        assert got is not None, task_id
        return got.v

    def state(self) -> OrderState:
        return OrderState(order_id=self.order_id, status=self.status, parts_done=self.parts_done,
                          quantity=self.spec.quantity, spent=round(self.spent, 6), budget=self.spec.budget,
                          t_s=self.ctx.clock.now_s, reason=self.reason)

    def publish_state(self) -> None:
        self.ctx.bb.put(self.ctx.bus.keys.state("order", self.order_id), self.state())

    async def watch_robots(self) -> None:
        async for key, alive in self.ctx.bus.watch_alive(self.ctx.bus.keys.all_alive("robot")):
            rid = key.rsplit("/", 1)[-1]
            if alive:
                self._alive_robots.add(rid)
            else:
                self._alive_robots.discard(rid)
            self._changed.notify()

    async def watch_machines(self) -> None:
        async for key, alive in self.ctx.bus.watch_alive(self.ctx.bus.keys.all_alive("machine")):
            mid = key.rsplit("/", 1)[-1]
            if alive:
                self._alive_machines.add(mid)
            else:
                self._alive_machines.discard(mid)
            self._changed.notify()

    async def wait_record(self, task_id: str, statuses: set[TaskStatus], *,
                          lost_robot_check: bool = False, lost_machine_check: bool = False) -> TaskRecord:
        """Until the task reaches one of ``statuses``; OrderFailed if it failed, _RobotLost if its robot stayed
        out of sight ``auction.robot_lost_grace_s`` (wall time), _MachineLost if its machine stayed out of sight
        ``MACHINE_LOST_GRACE_S`` (simulated). Woken by every task record and liveliness change, and every
        ``RECHECK_S``."""
        machine_gone_since: list[float | None] = [None]

        def machine_gone(rec: TaskRecord) -> bool:
            if not lost_machine_check or rec.assignee is None or rec.assignee in self._alive_machines:
                machine_gone_since[0] = None
                return False
            now = self.ctx.clock.now_s
            since = machine_gone_since[0]
            if since is None:
                machine_gone_since[0] = since = now
                log.warning("%s: machine %s holding %s is out of sight; giving it %g s", self.order_id,
                            rec.assignee, task_id, MACHINE_LOST_GRACE_S)
            return now - since >= MACHINE_LOST_GRACE_S

        def settled(rec: TaskRecord) -> TaskRecord | None:
            if rec.status in statuses:
                return rec
            if rec.status == "failed":
                raise OrderFailed(f"task {task_id} failed: {rec.reason}")
            return None

        robot_gone_since: list[float | None] = [None]

        def robot_gone(rec: TaskRecord) -> bool:
            # Suspicion before death: a robot out of sight is taken over only after the grace — wall time, a
            # network matter: at the lock-step's up-to-20x pace a 3-s link cut is a minute of simulated time, and
            # a simulated grace took over robots that were merely cut off (CI: secure cell across namespaces).
            # Fencing makes a late return harmless either way.
            if not lost_robot_check or rec.assignee is None or rec.assignee in self._alive_robots:
                robot_gone_since[0] = None
                return False
            grace_s = self.ctx.scenario.auction.robot_lost_grace_s
            now = asyncio.get_running_loop().time()
            since = robot_gone_since[0]
            if since is None:
                robot_gone_since[0] = since = now
                log.warning("%s: robot %s carrying out %s is out of sight; giving it %g s", self.order_id,
                            rec.assignee, task_id, grace_s)
            return now - since >= grace_s

        async def reached() -> TaskRecord | None:
            rec = self.newest(task_id)
            if settled(rec) is None and robot_gone(rec):
                raise _RobotLost(rec)
            if settled(rec) is None and machine_gone(rec):
                raise _MachineLost(rec)
            return settled(rec)

        self._awaiting[task_id] = statuses
        try:
            async with _waiting():
                return await poll_until(reached, interval_s=RECHECK_S, timeout_s=None, what=f"task {task_id}",
                                        wake=self._changed)
        finally:  # the part holds the clock again (``_waiting``): the seen hold has done its job
            self._awaiting.pop(task_id, None)
            seen = self._seen.pop(task_id, None)
            if seen is not None:
                seen.undeclare()

    # --- auctions -------------------------------------------------------------------
    async def auction(self, rec: TaskRecord, kind: Kind) -> TaskRecord:
        """Auction the open task ``rec`` among the ``kind`` agents; the record as awarded (or as its holder
        moved it on since)."""
        left = self.spec.budget - self.spent
        auctioneer = Auctioneer(self.ctx.bus, kind=kind, params=self.params())
        rnd = rec.round + 1
        ann = Announce(auction_id=f"{rec.task_id}-r{rnd}", task=rec, deadline_s=self.params().bid_deadline_s,
                       budget_left=left, t_s=self.ctx.clock.now_s)

        async def before_award(bidder: str, bid: BidReply) -> TaskRecord:
            return await self.write(self.newest(rec.task_id).transition(
                "awarded", t_s=self.ctx.clock.now_s, assignee=bidder, price=bid.cost, round=rnd))

        async def after_decline(bidder: str, reason: str) -> None:
            await self.write(self.newest(rec.task_id).transition(
                "open", t_s=self.ctx.clock.now_s, assignee=None, price=None, round=rnd, reason=f"{bidder} {reason}"))

        outcome = await auctioneer.run(ann, max_cost=left, before_award=before_award, after_decline=after_decline)
        self.spent += outcome.cost
        self.ctx.emit("auction", task_id=rec.task_id, kind=kind, winner=outcome.winner, cost=outcome.cost,
                      bids=len(outcome.bids), rounds=outcome.rounds, wall_ms=outcome.wall_s * 1e3)
        if kind == "robot" and self.ctx.scenario.auction.swap_rounds:
            await self.swap_round(self.newest(rec.task_id), outcome, auctioneer)
        self.publish_state()
        return self.newest(rec.task_id)

    async def swap_round(self, rec: TaskRecord, outcome: AuctionOutcome, auctioneer: Auctioneer) -> None:
        """One swap round for the transport task ``rec``, just awarded in ``outcome`` (module docstring)."""
        # Only the robots whose queue was full and who hold a task they could give back can save anything (the
        # others bid, and the holder's bid was the lowest): no such robot, no round.
        asked = sorted(b.bidder for b in outcome.bids if b.cost is None and b.detail.get("releasable"))
        holder, price = rec.assignee, rec.price
        won = next((b for b in outcome.bids if b.bidder == holder), None)
        spec = next((r for r in self.ctx.scenario.robots if r.id == holder), None)
        if (not asked or rec.status != "awarded" or holder is None or price is None or won is None or spec is None
                or "from_x_m" not in won.detail or "from_y_m" not in won.detail):
            return
        left = self.spec.budget - self.spent
        ann = Announce(auction_id=f"{rec.task_id}-r{rec.round}-swap", task=rec,
                       deadline_s=self.params().bid_deadline_s, budget_left=left + price, t_s=self.ctx.clock.now_s,
                       improve=Improve(holder=holder, from_x_m=won.detail["from_x_m"],
                                       from_y_m=won.detail["from_y_m"], cost_per_m=spec.cost_per_m, price=price))
        bids = await auctioneer.collect_bids_from(ann, asked)
        offers = [Improvement(bidder=b.bidder, cost=b.cost, gain=b.gain, release=b.release) for b in bids
                  if b.cost is not None and b.gain is not None and b.release is not None and b.bidder != holder
                  and not over_budget(b.cost - price, left)]
        best = best_improvement(offers, self.ctx.scenario.auction.swap_min_gain)
        if best is None:
            return
        moved = await self.write(self.newest(rec.task_id).transition(
            "awarded", t_s=self.ctx.clock.now_s, assignee=best.bidder, price=best.cost, round=rec.round + 1,
            reason=f"swap from {holder} for {best.release}, saves {best.gain:.2f}"))
        if moved.status != "awarded" or moved.assignee != best.bidder:
            return  # moved on meanwhile: the stored record stands
        reply = await auctioneer.offer(best.bidder, AwardMsg(auction_id=ann.auction_id, task=moved, cost=best.cost,
                                                             release=best.release))
        if reply is not None and reply.accepted:
            self.spent += best.cost - price
            # The former holder hears it before the clock goes on (the record says so too, whenever it arrives).
            await auctioneer.offer(holder, AwardMsg(auction_id=ann.auction_id, task=moved, cost=0.0, revoked=True))
            log.info("%s: %s: swap from %s to %s (for %s) saves %.2f", self.order_id, rec.task_id, holder,
                     best.bidder, best.release, best.gain)
            self.ctx.emit("task_swapped", task_id=rec.task_id, order_id=self.order_id, holder=holder,
                          taker=best.bidder, release=best.release, gain=best.gain)
            return
        why = "no answer" if reply is None else reply.reason
        log.info("%s: %s: swap to %s not taken (%s); back to %s", self.order_id, rec.task_id, best.bidder, why, holder)
        back = await self.write(self.newest(rec.task_id).transition(
            "awarded", t_s=self.ctx.clock.now_s, assignee=holder, price=price, round=rec.round + 2,
            reason=f"{best.bidder} did not take it ({why})"))
        if back.status == "awarded" and back.assignee == holder:
            await auctioneer.offer(holder, AwardMsg(auction_id=ann.auction_id, task=back, cost=price))

    async def auction_patiently(self, rec: TaskRecord, kind: Kind) -> TaskRecord:
        """``auction``, again and again while every able bidder is busy (``AuctionBusy``: busy is not unable),
        pausing ``BUSY_RETRY_S`` of simulated time between tries, until the order's due date; then it fails
        with the bidders' reasons."""
        while True:
            try:
                # A negotiation takes no simulated time, and those of one tick run one at a time in a fixed order
                # (the plant's turns): a bidder prices each on what the ones before it awarded, on any machine.
                async with self.ctx.turn(rec.task_id, idle=_waiting), self._auction_lock:
                    return await self.auction(self.newest(rec.task_id), kind)
            except AuctionBusy as err:
                if self.ctx.clock.now_s >= self.spec.due_s:
                    raise AuctionError(f"{err} — still busy at the due date {self.spec.due_s:g} s") from None
                log.info("%s: every %s is busy for %s; trying again in %g s", self.order_id, kind, rec.task_id,
                         BUSY_RETRY_S)
                async with _waiting():
                    await self.ctx.clock.sleep(BUSY_RETRY_S)

    async def transport(self, task_id: str, part: int, step: str | None, source: str, target: str) -> None:
        """Carry the part from ``source`` to ``target``: adopt the stored record if there is one (a restarted
        order), else create it; auction it while open; wait until delivered (re-auctioning a lost robot's)."""
        held = self.view.get(task_id)
        now = self.ctx.clock.now_s
        if held is not None:
            rec = held.v
        elif source == target:
            # The part is at that dock already (two steps in a row on one machine): no robot fetches it and puts
            # it back — the record says it is delivered, for the machine to take it from there.
            rec = await self.write(TaskRecord(
                task_id=task_id, kind="transport", order_id=self.order_id, part=part, step=step, status="delivered",
                source=source, target=target, history=[(now, "open", None), (now, "delivered", None)],
                reason=f"the part is at {target}'s dock already"), create=True)
            self.ctx.emit("transport_not_needed", task_id=task_id, order_id=self.order_id, part=part, at=target)
        else:
            rec = await self.write(TaskRecord(
                task_id=task_id, kind="transport", order_id=self.order_id, part=part, step=step, status="open",
                source=source, target=target, history=[(now, "open", None)]), create=True)
        while True:
            if rec.status == "delivered":
                return
            if rec.status == "open":
                rec = await self.auction_patiently(rec, "robot")
            try:
                got = await self.wait_record(task_id, {"delivered", "open"}, lost_robot_check=True)
                if got.status == "delivered":
                    return
                # Given back by its robot (a swap round: it took another task instead): auction it again.
                gave = next((who for _, st, who in reversed(got.history[:-1]) if st == "awarded"), None)
                log.info("%s: %s was given back (%s); auctioning it again", self.order_id, task_id, got.reason)
                self.ctx.emit("task_given_back", task_id=task_id, order_id=self.order_id, robot_id=gave or "")
                self.spent = self._spent_so_far()  # the robot that gave it back is not paid
                rec = got
            except _RobotLost as lost:
                log.warning("%s: robot %s lost holding %s; re-auctioning", self.order_id, lost.rec.assignee,
                            task_id)
                self.ctx.emit("task_reauctioned", task_id=task_id, lost=lost.rec.assignee or "")
                self.spent -= lost.rec.price or 0.0  # the lost robot is not paid
                rec = await self.write(self.newest(task_id).transition(
                    "open", t_s=self.ctx.clock.now_s, assignee=None, price=None,
                    reason=f"robot {lost.rec.assignee} lost"))

    async def process_step(self, pid: str, part: int, step: str) -> TaskRecord:
        """The process record of a step, adopted or created, auctioned while open."""
        held = self.view.get(pid)
        proc = held.v if held is not None else await self.write(TaskRecord(
            task_id=pid, kind="process", order_id=self.order_id, part=part, step=step, status="open",
            target=None, history=[(self.ctx.clock.now_s, "open", None)]), create=True)
        if proc.status == "open":
            proc = await self.auction_patiently(proc, "machine")
        if proc.status == "failed":
            raise OrderFailed(f"task {pid} failed: {proc.reason}")
        return proc

    def _moves_of_step(self, part: int, i: int) -> list[TaskRecord]:
        """The transports of step ``i`` of ``part`` (the first one, then re-routes), oldest first."""
        base = f"{self.order_id}-p{part}-s{i}-move"
        found = [r for tid, r in self.records.items() if tid == base or tid.startswith(base + "-")]
        return sorted(found, key=lambda r: r.history[0][0] if r.history else 0.0)

    async def deliver_step(self, part: int, i: int, step: str, location: str, machine: str) -> None:
        """Get the part of step ``i`` to ``machine``'s dock: the step's first transport from ``location``, or —
        the part already went to another machine of this step (re-routed) — one from where it was delivered."""
        moves = self._moves_of_step(part, i)
        if any(m.target == machine and m.status == "delivered" for m in moves):
            return
        base = f"{self.order_id}-p{part}-s{i}-move"
        first = self.records.get(base)
        tid = base if first is None or first.target == machine else f"{base}-{machine}"
        there = [m for m in moves if m.status == "delivered"]
        source = (there[-1].target or location) if there else location
        await self.transport(tid, part, step, source, machine)

    async def run_part(self, part: int, hold: Hold) -> None:
        """Part ``part`` through its routing, holding the clock with ``hold`` (acquired) except while it waits."""
        _part_hold.set(hold)
        try:
            await self._run_part(part)
        finally:
            hold.release()

    async def _run_part(self, part: int) -> None:
        routing = self.ctx.scenario.product(self.spec.product).routing
        location = self.spec.input_of(part)
        out_id = f"{self.order_id}-p{part}-out"
        out = self.view.get(out_id)
        if out is None or out.v.status != "delivered":
            for i, step in enumerate(routing):
                pid = f"{self.order_id}-p{part}-s{i}-{step}"
                while True:
                    proc = await self.process_step(pid, part, step)
                    machine = proc.assignee
                    assert machine is not None
                    if proc.status == "done":
                        break
                    await self.deliver_step(part, i, step, location, machine)
                    try:
                        await self.wait_record(pid, {"done"}, lost_machine_check=True)
                        break
                    except _MachineLost as lost:
                        # The part stays at the dead machine's dock: the step is auctioned again, and the part
                        # carried from there to the new winner (deliver_step). A machine that comes back finds
                        # the job no longer its own (fencing).
                        log.warning("%s: machine %s lost holding %s; re-routing part %d", self.order_id,
                                    lost.rec.assignee, pid, part)
                        self.ctx.emit("process_rerouted", task_id=pid, lost=lost.rec.assignee or "", part=part)
                        self.spent -= lost.rec.price or 0.0  # the lost machine is not paid
                        await self.write(self.newest(pid).transition(
                            "open", t_s=self.ctx.clock.now_s, assignee=None, price=None,
                            reason=f"machine {lost.rec.assignee} lost"))
                location = machine
            await self.transport(out_id, part, None, location, self.spec.output)
        self.parts_done += 1
        self.publish_state()
        self.ctx.emit("part_done", order_id=self.order_id, part=part)

    def _spent_so_far(self) -> float:
        """What the stored records say this order pays (a restarted order's budget)."""
        return sum(t.price or 0.0 for t in self.view.values() if t.status != "open" and t.price is not None)

    async def run(self) -> int:
        async with asyncio.TaskGroup() as tg:
            watchers = [tg.create_task(self.view.run()), tg.create_task(self.watch_robots()),
                        tg.create_task(self.watch_machines())]
            await self.view.synced.wait()  # a restarted order resumes from what is stored
            self.spent = self._spent_so_far()
            await self.ctx.clock.wait_started()
            if self.ctx.clock.now_s < self.spec.release_s:
                self._start_hold.release()  # the release is an alarm: the clock stops there for this order
                await self.ctx.clock.sleep_until(self.spec.release_s)
                self._start_hold.acquire()
            self.status = "running"
            self.publish_state()
            try:
                async with asyncio.TaskGroup() as parts:
                    for p in range(self.spec.quantity):
                        hold = self.ctx.holder(f"part{p}")
                        hold.acquire()  # before the start hold goes: the clock is never free of this order
                        parts.create_task(self.run_part(p, hold))
                    self._start_hold.release()
            except* (AuctionError, OrderFailed) as eg:
                self.status = "failed"
                self.reason = "; ".join(str(e) for e in eg.exceptions)
                log.error("order %s failed: %s", self.order_id, self.reason)
                self.ctx.emit("order_failed", order_id=self.order_id, reason=self.reason, spent=self.spent)
            else:
                self.status = "done"
                late = self.ctx.clock.now_s > self.spec.due_s
                self.reason = f"late by {self.ctx.clock.now_s - self.spec.due_s:.1f} s" if late else ""
                log.info("order %s done at t=%.1f s, spent %.2f of %.2f", self.order_id, self.ctx.clock.now_s,
                         self.spent, self.spec.budget)
                self.ctx.emit("order_done", order_id=self.order_id, spent=self.spent, budget=self.spec.budget,
                              t_s=self.ctx.clock.now_s)
            # The final state is a record that matters: acknowledged.
            await self.ctx.bb.put_acked(self.ctx.bus.keys.state("order", self.order_id), self.state())
            for w in watchers:
                w.cancel()
        return 0 if self.status == "done" else 1


class _MachineLost(Exception):
    def __init__(self, rec: TaskRecord) -> None:
        super().__init__(rec.task_id)
        self.rec = rec


class _RobotLost(Exception):
    def __init__(self, rec: TaskRecord) -> None:
        super().__init__(rec.task_id)
        self.rec = rec
