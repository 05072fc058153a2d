"""The two bus implementations the contract suite runs on, behind one harness.

``impl`` is parametrised: "zenoh" — a zenoh router session in this process listening on a free loopback
TCP port, and every bus a zenoh *client* session connected to it over TCP (the cell's topology) —
and "memory" — buses on one ``MemoryNetwork``. A test opens the network inside its event loop
(``async with impl.network() as net``), then buses (``async with net.bus() as a``), and calls
``await net.settle()`` after declaring subscriptions or queryables that another bus must reach
(zenoh propagates declarations through the router; the memory bus needs no wait).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from typing import Protocol

import pytest

from bus.bridge import Bus
from bus.memory import MemoryNetwork
from bus.protocol import MessageBus
from bus.session import BusSettings
from tests.conftest import free_port

SITE = "t"
ZENOH_SETTLE_S = 0.3


class Net(Protocol):
    kind: str

    def bus(self) -> contextlib.AbstractAsyncContextManager[MessageBus]: ...

    async def settle(self) -> None: ...


class Impl(Protocol):
    kind: str

    def network(self) -> contextlib.AbstractAsyncContextManager[Net]: ...


class ZenohNet:
    kind = "zenoh"

    def __init__(self, endpoint: str, router: Bus) -> None:
        self.endpoint = endpoint
        self.router = router
        self.probe = router.keys.alive("router", "probe")

    @contextlib.asynccontextmanager
    async def bus(self) -> AsyncIterator[MessageBus]:
        async with Bus.open(BusSettings(site=SITE, mode="client", connect=(self.endpoint,))) as b:
            await b.wait_alive([self.probe], timeout_s=10)  # connected to the router
            yield b

    async def settle(self) -> None:
        await asyncio.sleep(ZENOH_SETTLE_S)


class ZenohImpl:
    kind = "zenoh"

    @contextlib.asynccontextmanager
    async def network(self) -> AsyncIterator[Net]:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        async with Bus.open(BusSettings(site=SITE, mode="router", listen=(endpoint,))) as router:
            router.declare_token(router.keys.alive("router", "probe"))
            yield ZenohNet(endpoint, router)


class MemoryNet:
    kind = "memory"

    def __init__(self) -> None:
        self.network = MemoryNetwork()

    @contextlib.asynccontextmanager
    async def bus(self) -> AsyncIterator[MessageBus]:
        async with self.network.bus(SITE) as b:
            yield b

    async def settle(self) -> None:
        await asyncio.sleep(0)


class MemoryImpl:
    kind = "memory"

    @contextlib.asynccontextmanager
    async def network(self) -> AsyncIterator[Net]:
        yield MemoryNet()


@pytest.fixture(params=["zenoh", "memory"])
def impl(request: pytest.FixtureRequest) -> Impl:
    return ZenohImpl() if request.param == "zenoh" else MemoryImpl()
