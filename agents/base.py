"""What every agent process shares: settings, the scenario, the plant's clock, events, presence.

Requires: a bus (any ``bus.protocol.MessageBus``: zenoh's in a process, the memory bus in-process)
and (for reads of the scenario and acknowledged writes) a blackboard. Provides:

- ``AgentSettings``: one frozen settings object per process (built by agents/cli.py);
- ``AgentContext``: the bus, the blackboard client, the scenario, ``SimClock`` and ``emit``
  (an ``AgentEvent`` on ``events/<kind>-<id>``);
- ``SimClock``: the plant's simulated time (``clock`` key, latest value) with ``now_s`` and
  ``sleep_until``/``sleep`` in simulated seconds — machines process and orders wait in the
  plant's time, so a lock-step run is as fast as the computers allow.

The scenario is loaded once per process by the loader the plant shares
(``blackboard.scenario.load_scenario_for_process``, from ``AgentSettings.scenario``).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass, field
from typing import Any, Literal

from blackboard.client import Blackboard
from blackboard.scenario import ScenarioSource
from bus.keys import alarm_due_us
from bus.messages import AgentEvent, Turn
from bus.periodic import Changed
from bus.protocol import LivelinessToken, MessageBus, Subscription
from bus.session import BusSettings
from fabcore.scenario import Scenario

log = logging.getLogger("microfab.agent")

Kind = Literal["robot", "machine", "order"]

SCENARIO_TIMEOUT_S = 30.0
BRIDGE_MAX_S = 2.0  # wall time a bridge (SimClock.bridge) holds the clock at most
HAND_OFF_S = 2.0  # wall time a writer holds the clock at most for its reader to take over (AgentContext.handing_off)
TURN_WAIT_S = 30.0  # wall time a turn request waits for the plant's grant at most; then it goes on without one


@dataclass(frozen=True, kw_only=True)
class AgentSettings:
    """``scenario``: the scenario the CLI loaded (or a file, or None: the blackboard's, waited for up to
    ``scenario_timeout_s``)."""

    kind: Kind
    agent_id: str
    bus: BusSettings
    scenario: ScenarioSource = None
    scenario_timeout_s: float = SCENARIO_TIMEOUT_S
    seed: int = 0


class SimClock:
    """The plant's clock as seen by an agent: the newest ``Clock`` sample.

    With ``kind`` and ``agent_id`` every ``sleep_until`` is an alarm (``Keys.alarm``): a liveliness token that
    the lock-step plant treats as a hold from its due time on, so simulated time does not run past the end of a
    sleep before the sleeper woke. The token goes one loop pass after the wake: whatever the sleeper does next
    without awaiting (acquiring a ``Hold``, writing a record under one) is in place before the plant can step
    again — a machine's processing ends at its tick on an idle and on a loaded machine alike."""

    _serial = itertools.count()

    def __init__(self, bus: MessageBus, *, kind: str | None = None, agent_id: str | None = None) -> None:
        self._bus = bus
        self._sub = bus.subscribe(bus.keys.clock(), mode="latest")
        self._t_s = -1.0
        self._k = -1
        self._ticked = Changed()
        self._owner = (kind, agent_id) if kind is not None and agent_id is not None else None
        self.mode: str | None = None  # the plant's: lockstep or realtime (None before the first tick)
        self._bridge: LivelinessToken | None = None
        self._bridge_timer: asyncio.TimerHandle | None = None
        self._bridge_key: str | None = None

    def bridge(self, *, max_wall_s: float = BRIDGE_MAX_S) -> str | None:
        """Hold the clock until this agent's next hold or alarm is in place (``release_bridge``), at most
        ``max_wall_s`` of wall time: for a step out of one wait into another with code between them — a robot
        leaving the lock-step at the end of a leg, to stand still for loading or to plan the next one — so that
        no tick slips between the two (how many would depend on the machine's load). Returns the bridge's key (None
        without an owner), for a command that must not be stepped before the plant has seen it
        (``RobotCmd.after_hold``)."""
        if self._owner is None:
            return None
        if self._bridge is None:
            self._bridge_key = self._bus.keys.hold(*self._owner, f"bridge-{next(SimClock._serial)}")
            self._bridge = self._bus.declare_token(self._bridge_key)
            self._bridge_timer = asyncio.get_running_loop().call_later(max_wall_s, self._bridge_expired, max_wall_s)
        return self._bridge_key

    def _bridge_expired(self, max_wall_s: float) -> None:
        log.info("%s: no hold or alarm followed the bridge within %g s; letting go", self._owner, max_wall_s)
        self._bridge_timer = None
        self.release_bridge()

    def release_bridge(self) -> None:
        if self._bridge_timer is not None:
            self._bridge_timer.cancel()
            self._bridge_timer = None
        if self._bridge is not None:
            self._bridge.undeclare()
            self._bridge = None

    @property
    def now_s(self) -> float:
        self._take_arrived()
        return max(self._t_s, 0.0)

    @property
    def k(self) -> int:
        self._take_arrived()
        return self._k

    def _take_arrived(self) -> None:
        """A clock sample already in the inbox counts before the loop has run ``run`` on it: what an agent reads
        the time for (a record written in this tick, which came after this tick's clock) must see this tick."""
        while (r := self._sub.pop_nowait()) is not None:
            self._note(r.v.k, r.v.t_s, r.v.mode)

    def _note(self, k: int, t_s: float, mode: str | None) -> None:
        # Never a tick back (a robot's own posture may have moved its clock on first: ``advance``), except to a
        # plant that started over.
        if k >= self._k or k < self._k - 1:
            self._t_s, self._k, self.mode = t_s, k, mode
            self._ticked.notify()

    def advance(self, k: int, t_s: float) -> None:
        """Tick ``k`` has begun at ``t_s`` (a robot's own posture of it: the plant puts it before the clock
        sample), so that the time the robot acts at is the tick it acts in."""
        if k > self._k:
            self._note(k, t_s, self.mode)

    @property
    def started(self) -> bool:
        return self._k >= 0

    async def run(self) -> None:
        async for r in self._sub:
            self._note(r.v.k, r.v.t_s, r.v.mode)

    async def wait_tick(self) -> None:
        """Until the next clock sample."""
        await self._ticked.wait()

    async def sleep_until(self, t_s: float) -> None:
        """Until the plant's clock reaches ``t_s`` (to the microsecond: ``bus.keys.alarm_due_us``)."""
        due_us = alarm_due_us(t_s)
        due_s = due_us / 1e6
        if self._t_s >= due_s:
            return
        token = None
        if self._owner is not None:
            token = self._bus.declare_token(self._bus.keys.alarm(*self._owner, due_us, next(SimClock._serial)))
            self.release_bridge()
        woke = False
        try:
            while self._t_s < due_s:
                await self.wait_tick()
            woke = True
        finally:
            if token is not None:
                if woke:
                    asyncio.get_running_loop().call_soon(token.undeclare)
                else:
                    token.undeclare()

    async def sleep(self, duration_s: float) -> None:
        await self.sleep_until(self.now_s + duration_s)

    async def wait_started(self) -> None:
        while not self.started:
            await self.wait_tick()


class Hold:
    """A liveliness token under ``hold/``: while one is alive the lock-step plant does not advance simulated time
    (plant/node.py), so what the cell waits for — a negotiation, an acknowledged write, a robot planning its next
    leg until it has joined the lock-step — takes no simulated time, whatever the machine's load. ``acquire`` and
    ``release`` are idempotent; each acquisition is a token of its own (a unique key), and the token vanishes with
    the process, so a dead holder never freezes the clock. Never hold across a wait on simulated time."""

    _serial = itertools.count()

    def __init__(self, bus: MessageBus, kind: str, agent_id: str, what: str,
                 on_acquired: Callable[[], None] | None = None, *, key: str | None = None) -> None:
        self.bus = bus
        self.kind = kind
        self.agent_id = agent_id
        self.what = what
        self.on_acquired = on_acquired  # called after each acquisition (the clock's bridge lets go)
        self.key = key  # a fixed key (one acquisition: e.g. ``Keys.pallet_hold``); else ``what``-<serial> each time
        self._token: LivelinessToken | None = None

    @property
    def held(self) -> bool:
        return self._token is not None

    def acquire(self) -> None:
        if self._token is None:
            key = self.key or self.bus.keys.hold(self.kind, self.agent_id, f"{self.what}-{next(Hold._serial)}")
            self._token = self.bus.declare_token(key)
            if self.on_acquired is not None:
                self.on_acquired()

    def release(self) -> None:
        """Let go — one loop pass later, so that a hold the agent takes next in the same step (a write after a
        read, a leg after a record) is on the wire first and the plant never sees a gap between the two."""
        if self._token is not None:
            token, self._token = self._token, None
            try:
                asyncio.get_running_loop().call_soon(token.undeclare)
            except RuntimeError:  # no loop running (shutting down): at once
                token.undeclare()


class Turns:
    """The plant's grants (``Keys.turn``) as one subscription of the agent's, opened at the first request: a
    future per pending request, resolved by the first grant naming it at or after the tick it was made."""

    def __init__(self, bus: MessageBus) -> None:
        self.bus = bus
        self.pending: dict[str, tuple[int, asyncio.Future[None]]] = {}
        self._task: asyncio.Task[None] | None = None

    def expect(self, request: str, k: int) -> asyncio.Future[None]:
        """A future for the grant of ``request`` (made at tick ``k``); call before the request is declared."""
        if self._task is None or self._task.done():
            # Subscribed here, not in the task: a grant that answers the request at once must find it in place.
            sub = self.bus.subscribe(self.bus.keys.turn(), Turn, mode="fifo")
            self._task = asyncio.get_running_loop().create_task(self._follow(sub))
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.pending[request] = (k, fut)
        return fut

    async def _follow(self, sub: Subscription[Turn]) -> None:
        async for r in sub:
            got = self.pending.get(r.v.request)
            if got is not None and r.v.k >= got[0] and not got[1].done():
                got[1].set_result(None)


@dataclass
class AgentContext:
    settings: AgentSettings
    bus: MessageBus
    bb: Blackboard
    scenario: Scenario
    clock: SimClock
    _turns: Turns | None = field(default=None, init=False, repr=False)

    @property
    def source(self) -> str:
        return f"{self.settings.kind}-{self.settings.agent_id}"

    def holder(self, what: str) -> Hold:
        """A ``Hold`` of the lock-step clock named ``what`` (not yet acquired)."""
        return Hold(self.bus, self.settings.kind, self.settings.agent_id, what, on_acquired=self.clock.release_bridge)

    @contextlib.asynccontextmanager
    async def handing_off(self, seen_key: str, *, timeout_s: float = HAND_OFF_S) -> AsyncIterator[None]:
        """Wrap a write another agent waits for, while holding the clock: after the block, wait until that
        agent's ``seen`` hold (``Keys.seen``) has appeared, so that the clock cannot tick between this hold and
        the reader's — the write and the reaction happen at one tick however loaded the machine is. The watch
        starts before the block (the reader may take over and let go before the write's acknowledgement is
        back). Lock-step only; bounded by ``timeout_s`` of wall time (the clock is held meanwhile: a reader gone
        or not waiting costs wall time, never a tick)."""
        if self.clock.mode != "lockstep":
            yield
            return
        watch = self.bus.watch_alive(seen_key, history=True)
        try:
            yield
            try:
                async with asyncio.timeout(timeout_s):
                    async for _, alive in watch:
                        if alive:
                            break
            except TimeoutError:
                log.info("%s: no reader took %s over within %g s", self.source, seen_key, timeout_s)
        finally:
            watch.close()

    @contextlib.asynccontextmanager
    async def turn(self, what: str, *, idle: Callable[[], AbstractAsyncContextManager[None]] | None = None
                   ) -> AsyncIterator[None]:
        """Run the block as a negotiation of its own: lock-step, wait for the plant's grant of the turn request
        ``what`` (``Keys.turn_request``: the negotiations of one tick run one at a time, in key order, once the
        cell is quiet), then hold the clock while the block runs. ``idle`` lets go of what the caller holds
        while it waits (the request holds the clock meanwhile). A grant not come within ``TURN_WAIT_S`` of wall
        time (no lock-step plant: none will come) is not waited for longer: the block runs, a warning says so.
        Not lock-step: the block runs at once, holding the clock."""
        if self.clock.mode != "lockstep":
            with self.hold("negotiation"):
                yield
            return
        if self._turns is None:
            self._turns = Turns(self.bus)
        key = self.bus.keys.turn_request(self.settings.kind, self.settings.agent_id, what)
        granted = self._turns.expect(key, self.clock.k)
        request = self.bus.declare_token(key)
        try:
            async with idle() if idle is not None else contextlib.nullcontext():
                try:
                    async with asyncio.timeout(TURN_WAIT_S):
                        await granted
                except TimeoutError:
                    log.warning("%s: no grant of %s within %g s; going on without a turn", self.source, key,
                                TURN_WAIT_S)
            h = self.holder("granted")
            h.acquire()
        finally:
            self._turns.pending.pop(key, None)
            granted.cancel()
            # At once: the granted hold (declared above) is on the wire before, and a request with the same key
            # right after this one (a retry in the same tick) must not overlap it.
            request.undeclare()
        try:
            yield
        finally:
            h.release()

    @contextlib.contextmanager
    def hold(self, what: str) -> Iterator[None]:
        """While the block runs, the lock-step plant does not advance simulated time (see ``Hold``)."""
        h = self.holder(what)
        h.acquire()
        try:
            yield
        finally:
            h.release()

    def emit(self, what: str, **detail: Any) -> None:
        self.bus.put(self.bus.keys.events(self.source),
                     AgentEvent(source=self.source, t_s=self.clock.now_s, what=what, detail=detail), block=True)
