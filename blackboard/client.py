"""Typed client of the blackboard: get, put, put_acked, delete, watch.

Requires: a ``Bus`` (and, for reads and acknowledged writes, a running blackboard
process). Provides ``Blackboard``:

- ``get(key, Model)`` / ``get_many(selector, Model)``: the stored values (with their
  stored timestamps);
- ``put``: a plain timestamped put (state streams: latest value wins, may drop);
- ``put_acked``: returns only after the blackboard committed the value to disk; retries with
  the *same* timestamp until it does (idempotent), raises ``BusTimeout`` after ``deadline_s``
  and ``BlackboardError`` if the blackboard refused the value;
- ``delete``;
- ``watch(selector, Model)``: the current values, then every change, with no gap: the
  subscription is declared before the get, and anything not newer than what was already
  yielded for a key is skipped.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from typing import TypeVar

from pydantic import BaseModel

from bus.bridge import Bus, Received, ts_order
from bus.messages import BlackboardAck, BlackboardPut, encode
from fabcore.errors import BlackboardError, BusTimeout

log = logging.getLogger("microfab.blackboard.client")

M = TypeVar("M", bound=BaseModel)


class Blackboard:
    def __init__(self, bus: Bus, *, get_timeout_s: float = 2.0) -> None:
        self.bus = bus
        self.keys = bus.keys
        self.get_timeout_s = get_timeout_s

    async def get(self, key: str, model: type[M]) -> Received[M] | None:
        got = await self.get_many(key, model)
        return got.get(key)

    async def get_many(self, selector: str, model: type[M]) -> dict[str, Received[M]]:
        """Stored values under ``selector``; the newest per key if several storages answer."""
        out: dict[str, Received[M]] = {}
        for r in await self.bus.query(selector, model, timeout_s=self.get_timeout_s):
            cur = out.get(r.key)
            if cur is None or _newer(r.timestamp, cur.timestamp):
                out[r.key] = r
        return out

    def put(self, key: str, msg: BaseModel, *, block: bool = True) -> str:
        """A plain put (no acknowledgement). ``block`` (default) waits for room in zenoh's queue instead of
        dropping under congestion; pass False for state streams where only the latest value matters."""
        return self.bus.put(key, msg, block=block)

    def delete(self, key: str) -> None:
        self.bus.delete(key)

    async def put_acked(
        self, key: str, msg: BaseModel, *, attempt_timeout_s: float = 0.5, deadline_s: float = 30.0
    ) -> str:
        """Write ``msg`` and wait until it is committed; returns the stored timestamp."""
        req = BlackboardPut(key=key, value=msg.model_dump_json(), timestamp=self.bus.new_timestamp())
        body = encode(req)
        t_end = time.monotonic() + deadline_s
        attempt = 0
        while True:
            attempt += 1
            replies = await self.bus.query(self.keys.blackboard_put(), BlackboardAck, payload=body,
                                           timeout_s=attempt_timeout_s)
            for r in replies:
                ack = r.v
                if ack.key != key:
                    continue
                if not ack.committed:
                    raise BlackboardError(f"blackboard refused {key!r}: {ack.reason}")
                return ack.timestamp
            if time.monotonic() >= t_end:
                raise BusTimeout(f"acknowledged put of {key!r}: no commit after {attempt} attempts "
                                 f"in {deadline_s} s (is the blackboard running?)")
            log.debug("put_acked %s: attempt %d unanswered, retrying", key, attempt)
            await asyncio.sleep(min(0.05 * attempt, 0.5))

    async def watch(self, selector: str, model: type[M]) -> AsyncIterator[Received[M]]:
        sub = self.bus.subscribe(selector, model, mode="fifo")
        seen: dict[str, tuple[int, str]] = {}
        try:
            for key, r in sorted((await self.get_many(selector, model)).items()):
                if r.timestamp:
                    seen[key] = ts_order(r.timestamp)
                yield r
            async for r in sub:
                if r.timestamp:
                    order = ts_order(r.timestamp)
                    if key_order_le(seen.get(r.key), order):
                        continue
                    seen[r.key] = order
                yield r
        finally:
            sub.close()


def _newer(a: str | None, b: str | None) -> bool:
    return bool(a and b and ts_order(a) > ts_order(b))


def key_order_le(previous: tuple[int, str] | None, new: tuple[int, str]) -> bool:
    """True if ``new`` is not newer than ``previous`` (so it was already seen)."""
    return previous is not None and new <= previous
