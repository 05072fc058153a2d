"""A process that joins the bus, declares a liveliness token, then raises an uncaught exception.

Used by the lifecycle test: it must exit within 2 s with code 1 and its token must vanish.
"""

from __future__ import annotations

import asyncio
import sys

from bus.bridge import Bus
from bus.runtime import run_process, setup_logging
from bus.session import BusSettings


async def main(endpoint: str, site: str) -> int:
    async with Bus.open(BusSettings(site=site, mode="client", connect=(endpoint,))) as bus:
        bus.declare_token(bus.keys.alive("robot", "crasher"))
        await asyncio.sleep(float(sys.argv[3]))
        raise RuntimeError("deliberate crash")


if __name__ == "__main__":
    setup_logging("crasher")
    sys.exit(run_process(lambda: main(sys.argv[1], sys.argv[2]), name="crasher"))
