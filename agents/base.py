"""What every agent process shares: settings, the scenario, the plant's clock, events, presence.

Requires: a ``Bus`` and (for reads of the scenario and acknowledged writes) a blackboard.
Provides:

- ``AgentSettings``: one frozen settings object per process (built by agents/cli.py);
- ``AgentContext``: the bus, the blackboard client, the scenario, ``SimClock`` and ``emit``
  (an ``AgentEvent`` on ``events/<kind>-<id>``);
- ``SimClock``: the plant's simulated time (``clock`` key, latest value) with ``now_s`` and
  ``sleep_until``/``sleep`` in simulated seconds — machines process and orders wait in the
  plant's time, so a lock-step run is as fast as the computers allow;
- ``load_agent_scenario``: from ``--scenario FILE`` or, on another host, from the blackboard.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from blackboard.client import Blackboard
from bus.bridge import Bus
from bus.messages import AgentEvent, Clock
from bus.session import BusSettings
from fabcore.errors import ScenarioError
from fabcore.scenario import Scenario, load_scenario

log = logging.getLogger("microfab.agent")

Kind = Literal["robot", "machine", "order"]


@dataclass(frozen=True, kw_only=True)
class AgentSettings:
    kind: Kind
    agent_id: str
    bus: BusSettings
    scenario_path: Path | None = None
    seed: int = 0


class SimClock:
    """The plant's clock as seen by an agent: the newest ``Clock`` sample."""

    def __init__(self, bus: Bus) -> None:
        self._sub = bus.subscribe(bus.keys.clock(), Clock, mode="latest")
        self._t_s = -1.0
        self._k = -1
        self._changed = asyncio.Event()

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
            self._changed.set()

    async def wait_tick(self) -> None:
        self._changed.clear()
        await self._changed.wait()

    async def sleep_until(self, t_s: float) -> None:
        while self._t_s < t_s:
            await self.wait_tick()

    async def sleep(self, duration_s: float) -> None:
        await self.sleep_until(self.now_s + duration_s)

    async def wait_started(self) -> None:
        while not self.started:
            await self.wait_tick()


@dataclass
class AgentContext:
    settings: AgentSettings
    bus: Bus
    bb: Blackboard
    scenario: Scenario
    clock: SimClock

    @property
    def source(self) -> str:
        return f"{self.settings.kind}-{self.settings.agent_id}"

    def emit(self, what: str, **detail: Any) -> None:
        self.bus.put(self.bus.keys.events(self.source),
                     AgentEvent(source=self.source, t_s=self.clock.now_s, what=what, detail=detail), block=True)


async def load_agent_scenario(bus: Bus, path: Path | None, *, timeout_s: float = 30.0) -> Scenario:
    """The scenario from ``path``, or from the blackboard (waiting up to ``timeout_s`` for it)."""
    if path is not None:
        return load_scenario(path)
    bb = Blackboard(bus)
    loop = asyncio.get_running_loop()
    t_end = loop.time() + timeout_s
    while True:
        got = await bb.get(bus.keys.scenario(), Scenario)
        if got is not None:
            return got.v
        if loop.time() >= t_end:
            raise ScenarioError(f"no --scenario given and none on the blackboard at {bus.keys.scenario()}")
        await asyncio.sleep(0.2)
