"""The real blackboard, in-process: for tests and fault injection without a blackboard process.

Requires: a bus (``serving_blackboard``: any ``MessageBus``, best one of its own) or a
``bus.memory.MemoryNetwork`` (``memory_blackboard``: opens the blackboard's own memory bus on it, as a
blackboard process has its own session). Provides async context managers that run the real
``BlackboardServer`` on the real ``Store`` — SQLite ``:memory:`` unless a store is given — and return
once it serves (its queryables, subscription and liveliness token declared); on exit the server is
stopped and the store closed (if it was made here)::

    net = MemoryNetwork()
    async with memory_blackboard(net, "demo"), net.bus("demo") as bus:
        bb = Blackboard(bus)
        await bb.put_acked(bus.keys.task("T1"), record)
        got = await bb.get(bus.keys.task("T1"))

The ``Blackboard`` client works against it unchanged (get, get_many, put, put_acked, delete, watch).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

from blackboard.server import BlackboardServer, BlackboardSettings
from blackboard.store import Store
from bus.memory import MemoryNetwork
from bus.protocol import MessageBus
from bus.session import BusSettings
from fabcore.errors import BlackboardError

READY_TIMEOUT_S = 5.0


@contextlib.asynccontextmanager
async def serving_blackboard(
    bus: MessageBus,
    *,
    store: Store | None = None,
    server_id: str = "bb",
    commit_interval_s: float = 0.02,
    ready_timeout_s: float = READY_TIMEOUT_S,
) -> AsyncIterator[BlackboardServer]:
    """Run a ``BlackboardServer`` on ``bus`` while the block runs; ready when it is entered.

    Its queryables stay declared on ``bus`` until the bus closes, and it does not see its own re-publishes
    (they are ``remote_only``): give it a bus no client shares. ``BlackboardError`` if it fails to start
    within ``ready_timeout_s``."""
    own_store = store is None
    st = Store(None) if store is None else store
    settings = BlackboardSettings(bus=BusSettings(site=bus.keys.site), db=st.path, server_id=server_id,
                                  commit_interval_s=commit_interval_s)
    server = BlackboardServer(bus, st, settings=settings)
    running = asyncio.create_task(server.run(), name=f"blackboard-{server_id}")
    ready = asyncio.create_task(server.wait_ready())
    try:
        done, _ = await asyncio.wait({running, ready}, timeout=ready_timeout_s,
                                     return_when=asyncio.FIRST_COMPLETED)
        if ready not in done:
            if running in done and running.exception() is not None:
                raise BlackboardError(f"blackboard {server_id} failed to start: {running.exception()}")
            raise BlackboardError(f"blackboard {server_id} not serving within {ready_timeout_s} s")
        yield server
    finally:
        ready.cancel()
        running.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await running
        if own_store:
            st.close()


@contextlib.asynccontextmanager
async def memory_blackboard(
    network: MemoryNetwork,
    site: str,
    *,
    store: Store | None = None,
    server_id: str = "bb",
    commit_interval_s: float = 0.02,
) -> AsyncIterator[BlackboardServer]:
    """A blackboard on a memory bus of its own on ``network`` (``server.bus``), serving ``site``; the bus is
    closed on exit. Clients on other buses of ``network`` see it at once (token ``alive/blackboard/<id>``)."""
    async with network.bus(site) as bus, serving_blackboard(
        bus, store=store, server_id=server_id, commit_interval_s=commit_interval_s
    ) as server:
        yield server


__all__ = ["memory_blackboard", "serving_blackboard"]
