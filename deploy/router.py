"""The router process: a zenoh session in router mode (there is no zenohd binary here).

Requires: listen endpoints (default ``tcp/127.0.0.1:7447``). Provides the bus for a cell that
spans hosts, and a liveliness token ``fab/<site>/alive/router/<id>`` that launchers wait on.
"""

from __future__ import annotations

import asyncio
import logging

from bus.bridge import Bus
from bus.session import BusSettings

log = logging.getLogger("microfab.router")


async def serve_router(settings: BusSettings, *, router_id: str = "router") -> int:
    async with Bus.open(settings) as bus:
        bus.declare_token(bus.keys.alive("router", router_id))
        log.info("router %s listening on %s", router_id, ", ".join(settings.listen))
        await asyncio.Event().wait()  # until cancelled by a signal
    return 0
