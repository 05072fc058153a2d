"""Shared fixtures: free loopback ports, real router/blackboard processes, an asyncio runner."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import pytest

from bus.bridge import Bus
from bus.session import BusSettings

T = TypeVar("T")
REPO = Path(__file__).resolve().parents[1]


def run(coro: Awaitable[T], timeout_s: float = 120.0) -> T:
    """Run a coroutine to completion in a fresh loop, with an overall timeout."""

    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.asynccontextmanager
async def peer_pair() -> AsyncIterator[tuple[Bus, Bus]]:
    """Two real zenoh peer sessions over loopback TCP (no router); returns once they see each other."""
    port = free_port()
    a_set = BusSettings(site="t", mode="peer", listen=(f"tcp/127.0.0.1:{port}",))
    b_set = BusSettings(site="t", mode="peer", connect=(f"tcp/127.0.0.1:{port}",))
    async with Bus.open(a_set) as a, Bus.open(b_set) as b:
        a.declare_token(a.keys.alive("plant", "probe"))
        await b.wait_alive([b.keys.alive("plant", "probe")], timeout_s=10)
        yield a, b


def cli_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", *args]


@dataclass
class Proc:
    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen[bytes] | None = None

    def start(self) -> Proc:
        with self.log_path.open("ab") as log:
            self.popen = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                                          start_new_session=True)
        return self

    def kill9(self) -> None:
        assert self.popen is not None
        os.killpg(self.popen.pid, signal.SIGKILL)
        self.popen.wait(10)

    def stop(self) -> int | None:
        if self.popen is None:
            return None
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, signal.SIGTERM)
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(10)
        return self.popen.returncode

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


@dataclass
class Cell:
    """A router (+ optionally a blackboard) running as real processes on a free loopback port."""

    tmp: Path
    port: int
    site: str = "test"
    procs: dict[str, Proc] = field(default_factory=dict)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def settings(self) -> BusSettings:
        return BusSettings(site=self.site, mode="client", connect=(self.endpoint,))

    def spawn(self, name: str, *args: str) -> Proc:
        p = Proc(name, cli_argv(*args), self.tmp / f"{name}.log").start()
        self.procs[name] = p
        return p

    def start_router(self) -> Proc:
        return self.spawn("router", "router", "--listen", self.endpoint, "--site", self.site)

    def start_blackboard(self, db: Path | None = None) -> Proc:
        return self.spawn("blackboard", "blackboard", "--connect", self.endpoint, "--site", self.site,
                          "--db", str(db or self.tmp / "bb.sqlite3"))

    async def wait_alive(self, bus: Bus, *kinds_ids: tuple[str, str], timeout_s: float = 30.0) -> None:
        await bus.wait_alive([bus.keys.alive(k, i) for k, i in kinds_ids], timeout_s=timeout_s)

    def stop_all(self) -> dict[str, int | None]:
        return {n: p.stop() for n, p in reversed(list(self.procs.items()))}

    def logs(self) -> str:
        return "\n".join(f"--- {n} ---\n{p.log()}" for n, p in self.procs.items())


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[Cell]:
    c = Cell(tmp=tmp_path, port=free_port())
    c.start_router()
    try:
        yield c
    finally:
        c.stop_all()


@pytest.fixture
def cell_bb(cell: Cell) -> Cell:
    """A cell with a running blackboard; readiness is awaited by liveliness."""
    cell.start_blackboard()

    async def ready() -> None:
        async with Bus.open(cell.settings()) as bus:
            await cell.wait_alive(bus, ("router", "router"), ("blackboard", "bb"))

    run(ready(), 60)
    return cell


def wait_until(pred: Callable[[], Any], timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
