"""The scenario of a process, loaded once: the one loader the agents and the plant share.

Requires: a bus (any ``bus.protocol.MessageBus``) and, when no scenario is given, a blackboard holding
one under ``fab/<site>/scenario``. Provides:

- ``ScenarioSource``: what a process's settings carry — the ``Scenario`` its command line already
  loaded and validated (the usual case: the CLI exits 2 naming the field before joining the bus), a
  file to load, or None: read it from the blackboard (a process on another host needs only
  ``--connect`` and ``--id``);
- ``load_scenario_for_process(bus, source, *, timeout_s)``: the ``Scenario``. From the blackboard it
  waits up to ``timeout_s`` for the blackboard to answer and hold one (either may come a moment after
  the process started), asking every ``interval_s``, and raises ``ScenarioError`` naming the key — and
  whether the blackboard answered at all — if none came.
"""

from __future__ import annotations

import logging
from pathlib import Path

from blackboard.client import Blackboard
from bus.periodic import poll_until
from bus.protocol import MessageBus
from fabcore.errors import BlackboardUnavailable, BusTimeout, ScenarioError
from fabcore.scenario import Scenario, load_scenario

log = logging.getLogger("microfab.scenario")

ScenarioSource = Scenario | Path | None

POLL_INTERVAL_S = 0.2


async def load_scenario_for_process(
    bus: MessageBus, source: ScenarioSource, *, timeout_s: float, interval_s: float = POLL_INTERVAL_S
) -> Scenario:
    """The scenario from ``source`` (see the module docstring)."""
    if isinstance(source, Scenario):
        return source
    if source is not None:
        return load_scenario(source)  # ScenarioError names the file and the field
    key = bus.keys.scenario()
    bb = Blackboard(bus)  # a read in flight at the deadline is cut off by the poll
    answered = False

    async def stored() -> Scenario | None:
        nonlocal answered
        try:
            got = await bb.get(key)
        except BlackboardUnavailable:
            return None  # not up yet: ask again
        answered = True
        return None if got is None else got.v

    try:
        scenario = await poll_until(stored, interval_s=interval_s, timeout_s=timeout_s,
                                    what=f"a scenario on the blackboard at {key}")
    except BusTimeout:
        why = "the blackboard holds none" if answered else "no blackboard answered (is it running?)"
        raise ScenarioError(f"no scenario given and none on the blackboard at {key} within {timeout_s:g} s: "
                            f"{why}") from None
    log.info("scenario %r read from the blackboard at %s", scenario.name, key)
    return scenario


__all__ = ["ScenarioSource", "load_scenario_for_process"]
