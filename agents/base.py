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

import contextlib
import itertools
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

from blackboard.client import Blackboard
from blackboard.scenario import ScenarioSource
from bus.messages import AgentEvent
from bus.periodic import Changed
from bus.protocol import LivelinessToken, MessageBus
from bus.session import BusSettings
from fabcore.scenario import Scenario

log = logging.getLogger("microfab.agent")

Kind = Literal["robot", "machine", "order"]

SCENARIO_TIMEOUT_S = 30.0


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
    """The plant's clock as seen by an agent: the newest ``Clock`` sample."""

    def __init__(self, bus: MessageBus) -> None:
        self._sub = bus.subscribe(bus.keys.clock(), mode="latest")
        self._t_s = -1.0
        self._k = -1
        self._ticked = Changed()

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
            self._t_s, self._k = r.v.t_s, r.v.k
            self._ticked.notify()

    async def wait_tick(self) -> None:
        """Until the next clock sample."""
        await self._ticked.wait()

    async def sleep_until(self, t_s: float) -> None:
        while self._t_s < t_s:
            await self.wait_tick()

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

    def __init__(self, bus: MessageBus, kind: str, agent_id: str, what: str) -> None:
        self.bus = bus
        self.kind = kind
        self.agent_id = agent_id
        self.what = what
        self._token: LivelinessToken | None = None

    @property
    def held(self) -> bool:
        return self._token is not None

    def acquire(self) -> None:
        if self._token is None:
            name = f"{self.what}-{next(Hold._serial)}"
            self._token = self.bus.declare_token(self.bus.keys.hold(self.kind, self.agent_id, name))

    def release(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None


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
        return Hold(self.bus, self.settings.kind, self.settings.agent_id, what)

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
