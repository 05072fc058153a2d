"""Typed client of the blackboard: get, put, put_acked, delete, watch.

Requires: a bus (any ``bus.protocol.MessageBus``: the zenoh bus or the memory bus) and, for
reads and acknowledged writes, a running blackboard (its own process, or ``blackboard.memory``
in-process). Provides ``Blackboard``:

- ``get(key)`` / ``get_many(selector)``: the stored values (with their stored timestamps),
  decoded with the typed key's model (or the model passed, which must be the key's); ``get`` tells
  an absent key (None) from a blackboard that did not answer (``BlackboardUnavailable``);
- ``put``: a plain timestamped put (state streams: latest value wins, may drop);
- ``put_acked``: returns only after the blackboard committed the value to disk; retries the
  same write until it does (idempotent), raises ``BusTimeout`` after ``deadline_s``,
  ``BlackboardError`` if the blackboard refused the value, ``StaleWrite`` when a compare-and-set
  (``expect=``) finds another version stored;
- ``delete``;
- ``watch(selector)``: the current values, then every change, with no gap: the
  subscription is declared before the get, and anything not newer than what was already
  yielded for a key is skipped.

A write of a model other than the typed key's is refused with TypeError before it leaves.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from typing import TypeVar, overload

from pydantic import BaseModel

from bus.keys import Key, check_value, resolve_model
from bus.messages import BlackboardAck, BlackboardPut, decode, encode
from bus.protocol import MessageBus
from bus.samples import Received, ts_order
from fabcore.errors import BlackboardError, BlackboardUnavailable, BusTimeout, PayloadError, StaleWrite

log = logging.getLogger("microfab.blackboard.client")

M = TypeVar("M", bound=BaseModel)


class Blackboard:
    def __init__(self, bus: MessageBus, *, get_timeout_s: float = 2.0, writer: str | None = None) -> None:
        """``writer``: this process's principal (its username, ``robot-R1``): acknowledged puts go to
        ``@blackboard/put/<writer>``, the key its ACL grants it, and the blackboard checks them against its
        rights (bus/authz.py); None: the bare key (insecure cells only — no role may query it under the ACL)."""
        self.bus = bus
        self.keys = bus.keys
        self.get_timeout_s = get_timeout_s
        self.writer = writer

    @overload
    async def get(self, key: Key[M], model: None = None) -> Received[M] | None: ...
    @overload
    async def get(self, key: str, model: type[M]) -> Received[M] | None: ...
    async def get(self, key: str, model: type[M] | None = None) -> Received[M] | None:
        """The stored value of ``key``, or None if the blackboard says it holds none.

        ``BlackboardUnavailable`` (a ``BusTimeout``) if no blackboard answered within ``get_timeout_s``:
        absence is never guessed from silence — retry, or treat the value as unknown."""
        resolved = resolve_model(key, model)
        best: Received[M] | None = None
        answered = False
        for r in await self.bus.query_raw(str(key), timeout_s=self.get_timeout_s):
            if isinstance(r, str):
                continue  # an error reply (e.g. zenoh's "Timeout"): no answer
            answered = True
            if r.deleted or r.key != key:
                continue
            try:
                got = Received(r.key, decode(r.key, r.payload, resolved), r.timestamp)
            except PayloadError as err:
                self.bus.count_invalid(err)
                continue
            if best is None or _newer(got.timestamp, best.timestamp):
                best = got
        if not answered:
            raise BlackboardUnavailable(f"get {key!r}: no blackboard answered within {self.get_timeout_s} s")
        return best

    @overload
    async def get_many(self, selector: Key[M], model: None = None) -> dict[str, Received[M]]: ...
    @overload
    async def get_many(self, selector: str, model: type[M]) -> dict[str, Received[M]]: ...
    async def get_many(self, selector: str, model: type[M] | None = None) -> dict[str, Received[M]]:
        """Stored values under ``selector``; the newest per key if several storages answer."""
        resolved = resolve_model(selector, model)
        out: dict[str, Received[M]] = {}
        for r in await self.bus.query(str(selector), resolved, timeout_s=self.get_timeout_s):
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
        self, key: str, msg: BaseModel, *, expect: str | None = "any", attempt_timeout_s: float = 0.5,
        deadline_s: float = 30.0,
    ) -> str:
        """Write ``msg`` and wait until it is committed; returns the stored version (its timestamp).

        ``expect`` makes it a compare-and-set: "any" (default) writes unconditionally; None writes only if
        the key holds no value (never overwrite a live record with a fresh one); a version (the
        ``Received.timestamp`` of the value read) writes only if that is still the stored one — otherwise
        ``StaleWrite`` names the stored version (fencing: someone else wrote since). Unanswered attempts are
        retried with the same write until ``deadline_s`` (a retry of a write that was committed is answered
        as committed), then ``BusTimeout``; ``BlackboardError`` if the blackboard refused the value."""
        check_value(key, msg)
        want = "absent" if expect is None else expect
        req = BlackboardPut(key=key, value=msg.model_dump_json(), timestamp=self.bus.new_timestamp(), expect=want)
        body = encode(req)
        t_end = time.monotonic() + deadline_s
        attempt = 0
        while True:
            attempt += 1
            replies = await self.bus.query(self.keys.blackboard_put(self.writer), BlackboardAck, payload=body,
                                           timeout_s=attempt_timeout_s)
            for r in replies:
                ack = r.v
                if ack.key != key:
                    continue
                if ack.outcome == "conflict":
                    raise StaleWrite(key, expect if expect not in (None, "any") else None, ack.current or None)
                if not ack.committed:
                    raise BlackboardError(f"blackboard refused {key!r}: {ack.reason}")
                return ack.timestamp
            if time.monotonic() >= t_end:
                raise BusTimeout(f"acknowledged put of {key!r}: no commit after {attempt} attempts "
                                 f"in {deadline_s} s (is the blackboard running?)")
            log.debug("put_acked %s: attempt %d unanswered, retrying", key, attempt)
            await asyncio.sleep(min(0.05 * attempt, 0.5))

    @overload
    def watch(self, selector: Key[M], model: None = None) -> AsyncIterator[Received[M]]: ...
    @overload
    def watch(self, selector: str, model: type[M]) -> AsyncIterator[Received[M]]: ...
    async def watch(self, selector: str, model: type[M] | None = None) -> AsyncIterator[Received[M]]:
        """The stored values under ``selector`` (by key), then every change, with no gap and no repeat."""
        resolved = resolve_model(selector, model)
        sub = self.bus.subscribe(str(selector), resolved, mode="fifo")
        seen: dict[str, tuple[int, str]] = {}
        try:
            for key, r in sorted((await self.get_many(str(selector), resolved)).items()):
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
