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
from dataclasses import dataclass
from typing import Any, Literal

from blackboard.client import Blackboard
from blackboard.scenario import ScenarioSource
from bus.keys import alarm_due_us
from bus.messages import AgentEvent
from bus.periodic import Changed
from bus.protocol import LivelinessToken, MessageBus
from bus.session import BusSettings
from fabcore.scenario import Scenario

log = logging.getLogger("microfab.agent")

Kind = Literal["robot", "machine", "order"]

SCENARIO_TIMEOUT_S = 30.0
BRIDGE_MAX_S = 2.0  # wall time a bridge (SimClock.bridge) holds the clock at most
HAND_OFF_S = 2.0  # wall time a writer holds the clock at most for its reader to take over (AgentContext.handing_off)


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

    def bridge(self, *, max_wall_s: float = BRIDGE_MAX_S) -> None:
        """Hold the clock until this agent's next hold or alarm is in place (``release_bridge``), at most
        ``max_wall_s`` of wall time: for a step out of one wait into another with code between them — a robot
        leaving the lock-step at the end of a leg, to stand still for loading or to plan the next one — so that
        no tick slips between the two (how many would depend on the machine's load)."""
        if self._owner is None or self._bridge is not None:
            return
        self._bridge = self._bus.declare_token(self._bus.keys.hold(*self._owner, f"bridge-{next(SimClock._serial)}"))
        self._bridge_timer = asyncio.get_running_loop().call_later(max_wall_s, self._bridge_expired, max_wall_s)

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
        return max(self._t_s, 0.0)

    @property
    def k(self) -> int:
        return self._k

    @property
    def started(self) -> bool:
        return self._k >= 0

    async def run(self) -> None:
        async for r in self._sub:
            self._t_s, self._k, self.mode = r.v.t_s, r.v.k, r.v.mode
            self._ticked.notify()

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
                 on_acquired: Callable[[], None] | None = None) -> None:
        self.bus = bus
        self.kind = kind
        self.agent_id = agent_id
        self.what = what
        self.on_acquired = on_acquired  # called after each acquisition (the clock's bridge lets go)
        self._token: LivelinessToken | None = None

    @property
    def held(self) -> bool:
        return self._token is not None

    def acquire(self) -> None:
        if self._token is None:
            name = f"{self.what}-{next(Hold._serial)}"
            self._token = self.bus.declare_token(self.bus.keys.hold(self.kind, self.agent_id, name))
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


@dataclass
class AgentContext:
    settings: AgentSettings
    bus: MessageBus
    bb: Blackboard
    scenario: Scenario
    clock: SimClock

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
