"""The machinery every bus shares between its transport and its asyncio consumers.

Requires: a running event loop and a ``call_soon`` that runs a callable on it (``LoopWaker.call_soon``
from zenoh's threads, ``loop.call_soon`` on the loop itself). Provides, whatever the transport:

- ``Stream``: the queue between one subscriber and its consumers — "fifo" keeps every item in order,
  "latest" keeps only the newest item *per key* (oldest key first); a burst of items costs one
  hand-over to the loop;
- ``DecodedStream`` (``async for msg in sub``: validated ``Received[M]``; invalid payloads counted on
  the bus and skipped; deletes skipped unless asked for), ``RawStream`` (bytes, deletes included) and
  ``AliveStream`` (liveliness tokens appearing and vanishing);
- ``decode_reply``, ``run_handler`` and ``wait_alive``: how a query's replies are decoded, how a
  queryable's coroutine handler is run (its exceptions become error replies) and how a bus waits for
  liveliness tokens — so that the zenoh bus and the memory bus cannot drift apart.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from typing import Any, Generic, Literal, Protocol, TypeVar

from pydantic import BaseModel

from bus.authz import payload_matches_key
from bus.messages import decode
from bus.samples import RawSample, Received
from fabcore.errors import BusClosed, BusError, BusTimeout, PayloadError

log = logging.getLogger("microfab.bus")

INVALID_LOG_INTERVAL_S = 10.0  # an invalid payload is logged once per key per interval (with the count held back)


def decode_checked(key: str, payload: bytes, model: type[M]) -> M:
    """``decode``, and refuse a payload that names another id than its key (a posture of R1 under R2's key, a
    reply signed by another bidder): PayloadError, counted and dropped like any invalid payload."""
    value = decode(key, payload, model)
    lie = payload_matches_key(key, value, strict=False)
    if lie is not None:
        raise PayloadError(key, lie)
    return value

M = TypeVar("M", bound=BaseModel)
_Item = TypeVar("_Item")
Mode = Literal["latest", "fifo"]
CallSoon = Callable[[Callable[[], None]], object]
CountInvalid = Callable[[PayloadError], None]


class Stream(Generic[_Item]):
    """The queue between one subscriber and its asyncio consumers.

    The transport prepares an item (copies, and for a decoded subscription validates, the payload) and
    hands it to ``offer`` — from any thread: it appends to the inbox and, unless a drain is already
    pending, hands one drain to the loop through ``call_soon`` (its last act). "fifo": the inbox is the
    queue itself (deque appends and pops are atomic) and the drain only wakes the consumers; "latest":
    the drain moves the inbox into a dict keyed by the item's key, so the consumer sees the newest
    value of each key, oldest key first. Items must carry ``.key``.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, key_expr: str, *, mode: Mode, call_soon: CallSoon) -> None:
        if mode not in ("latest", "fifo"):
            raise BusError(f"subscription mode must be 'latest' or 'fifo', not {mode!r}")
        self._loop = loop
        self._call_soon = call_soon
        self._latest_mode = mode == "latest"
        self._inbox: collections.deque[_Item] = collections.deque()  # appended by the transport
        self._latest: dict[str, _Item] = {}  # insertion-ordered: the oldest key first
        self._fifo = self._inbox
        self._waiters: list[asyncio.Future[None]] = []
        self._drain_pending = False
        self._closed = False
        self._moved = 0  # "latest": items moved out of the inbox
        self._popped = 0  # "fifo": items taken by consumers
        self.key_expr = key_expr
        self.superseded = 0

    def offer(self, item: _Item) -> None:
        """Queue an item (any thread); ignored once the stream is closed."""
        if self._closed:
            return
        self._inbox.append(item)
        if not self._drain_pending:
            self._drain_pending = True
            self._call_soon(self._drain)  # the last act: may wake the loop

    def _drain(self) -> None:  # the loop
        self._drain_pending = False  # first: an item appended from now on schedules a new drain
        inbox = self._inbox
        if self._closed:
            inbox.clear()
            return
        if not inbox:
            return
        if self._latest_mode:
            latest = self._latest
            while inbox:
                item = inbox.popleft()
                key = item.key  # type: ignore[attr-defined]  # every item type carries its key
                if latest.pop(key, None) is not None:
                    self.superseded += 1
                latest[key] = item
                self._moved += 1
        self._wake()

    @property
    def received(self) -> int:
        """Samples queued so far ("latest": superseded ones included)."""
        if self._latest_mode:
            return self._moved + len(self._inbox)
        return self._popped + len(self._fifo)

    @property
    def closed(self) -> bool:
        return self._closed

    def _wake(self) -> None:
        if self._waiters:
            waiters, self._waiters = self._waiters, []
            for w in waiters:
                if not w.done():
                    w.set_result(None)

    def _pop(self) -> _Item | None:
        if self._latest_mode:
            if self._latest:
                return self._latest.pop(next(iter(self._latest)))
        elif self._fifo:
            self._popped += 1
            return self._fifo.popleft()
        return None

    async def _next_item(self) -> _Item:
        while True:
            item = self._pop()
            if item is not None:
                return item
            if self._closed:
                raise StopAsyncIteration
            w: asyncio.Future[None] = self._loop.create_future()
            self._waiters.append(w)
            try:
                await w
            finally:
                if w.cancelled():  # a timeout or a cancelled consumer: forget its future
                    with contextlib.suppress(ValueError):
                        self._waiters.remove(w)

    def pending(self) -> int:
        """Items ready for the consumer."""
        return len(self._latest) if self._latest_mode else len(self._fifo)

    def close(self) -> None:
        """Stop receiving; consumers get what is queued, then StopAsyncIteration."""
        if not self._closed:
            self._closed = True
            self._wake()
            with contextlib.suppress(Exception):
                self._release()

    def _release(self) -> None:
        """Undeclare the transport's subscriber (subclasses)."""


class DecodedStream(Stream["Received[M] | PayloadError"], Generic[M]):
    """``async for msg in sub``: validated ``Received[M]`` values. A payload that fails validation is
    counted (``count_invalid``: the bus's ``invalid``), logged with its key and the reason, and skipped;
    deletes are skipped unless ``include_deletes``."""

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        key_expr: str,
        model: type[M],
        *,
        mode: Mode,
        include_deletes: bool,
        call_soon: CallSoon,
        count_invalid: CountInvalid,
    ) -> None:
        super().__init__(loop, key_expr, mode=mode, call_soon=call_soon)
        self._model = model
        self._include_deletes = include_deletes
        self._count_invalid = count_invalid

    @property
    def model(self) -> type[M]:
        return self._model

    def prepare(
        self, key: str, payload: bytes | None, timestamp: str | None, deleted: bool, native_ts: object | None = None
    ) -> Received[M] | PayloadError:
        """The queue item for one sample: decoded and validated, or the reason it is invalid."""
        if deleted:
            return Received(key, None, timestamp, True, zenoh_ts=native_ts)
        try:
            value = decode_checked(key, payload or b"", self._model)
        except PayloadError as err:
            return err
        return Received(key, value, timestamp, False, zenoh_ts=native_ts)

    def prepare_shared(self, key: str, payload: bytes | None, timestamp: str | None, deleted: bool,
                       decoded: dict[type[BaseModel], BaseModel | PayloadError]) -> Received[M] | PayloadError:
        """``prepare``, decoding the payload once per model for every stream that receives the same sample
        (``decoded``: the sample's values so far, by model; the models are frozen, so sharing one is safe)."""
        if deleted:
            return Received(key, None, timestamp, True)
        value = decoded.get(self._model)
        if value is None:
            try:
                value = decode_checked(key, payload or b"", self._model)
            except PayloadError as err:
                value = err
            decoded[self._model] = value
        if isinstance(value, PayloadError):
            return value
        return Received(key, value, timestamp, False)  # type: ignore[arg-type]

    def __aiter__(self) -> AsyncIterator[Received[M]]:
        return self

    def _accept(self, item: Received[M] | PayloadError) -> Received[M] | None:
        """The item as a consumer sees it: an invalid payload counted and skipped, a delete skipped unless asked."""
        if isinstance(item, PayloadError):
            self._count_invalid(item)
            return None
        if item.deleted and not self._include_deletes:
            return None
        return item

    async def __anext__(self) -> Received[M]:
        while True:
            if (got := self._accept(await self._next_item())) is not None:
                return got

    def pop_nowait(self) -> Received[M] | None:
        """The next value if one is already here (``fifo``: everything the transport has handed over, also what
        the loop has not been told of yet), else None — never waits."""
        while (item := self._pop()) is not None:
            if (got := self._accept(item)) is not None:
                return got
        return None

    async def next(self, timeout_s: float | None = None) -> Received[M]:
        """The next value, or BusTimeout after ``timeout_s``."""
        try:
            async with asyncio.timeout(timeout_s):  # no extra task, unlike wait_for
                return await self.__anext__()
        except TimeoutError:
            raise BusTimeout(f"no sample on {self.key_expr} within {timeout_s} s") from None


class RawStream(Stream[RawSample]):
    """``await sub.next_raw()`` / ``async for raw in sub``: samples as bytes, deletes included,
    nothing decoded (the blackboard validates by key; recorders take any payload)."""

    def pop_raw(self) -> RawSample | None:
        """Take the next sample without waiting (None when nothing is pending)."""
        return self._pop()

    async def next_raw(self) -> RawSample:
        """Wait for the next sample; StopAsyncIteration when closed."""
        return await self._next_item()

    def __aiter__(self) -> AsyncIterator[RawSample]:
        return self

    async def __anext__(self) -> RawSample:
        return await self._next_item()


class AliveStream:
    """``async for key, alive in watch``: liveliness tokens appearing (True) and vanishing (False).
    ``push`` runs on the loop."""

    def __init__(self, selector: str) -> None:
        self.selector = selector
        self._queue: collections.deque[tuple[str, bool]] = collections.deque()
        self._event = asyncio.Event()
        self._closed = False

    def push(self, item: tuple[str, bool]) -> None:
        if self._closed:
            return
        self._queue.append(item)
        self._event.set()

    def offer(self, item: tuple[str, bool], call_soon: CallSoon) -> None:
        """``push`` from any thread: queued at once (``pop_nowait`` sees it), the consumer woken through
        ``call_soon``."""
        if self._closed:
            return
        self._queue.append(item)
        call_soon(self._event.set)

    def pop_nowait(self) -> tuple[str, bool] | None:
        """The next change if one is already here (also one the loop has not been told of yet), else None."""
        return self._queue.popleft() if self._queue else None

    def __aiter__(self) -> AliveStream:
        return self

    async def __anext__(self) -> tuple[str, bool]:
        while not self._queue:
            if self._closed:
                raise StopAsyncIteration
            self._event.clear()
            await self._event.wait()
        return self._queue.popleft()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._event.set()
            with contextlib.suppress(Exception):
                self._release()

    def _release(self) -> None:
        """Undeclare the transport's liveliness subscriber (subclasses)."""


def decode_replies(
    selector: str, replies: Iterable[RawSample | str], model: type[M], count_invalid: CountInvalid
) -> list[Received[M]]:
    """A query's replies decoded: invalid ones counted and dropped, error replies logged and dropped,
    deletes dropped."""
    out: list[Received[M]] = []
    for r in replies:
        if isinstance(r, str):
            log.warning("query %s: error reply: %s", selector, r)
            continue
        if r.deleted:
            continue
        try:
            out.append(Received(r.key, decode_checked(r.key, r.payload, model), r.timestamp))
        except PayloadError as err:
            count_invalid(err)
    return out


class _Answerable(Protocol):
    key_expr: str

    def reply_err(self, reason: str) -> None: ...


_Req = TypeVar("_Req", bound=_Answerable)


async def run_handler(
    handler: Callable[[_Req], Awaitable[None]],
    req: _Req,
    *,
    count_invalid: CountInvalid,
    finalize: Callable[[], None],
) -> None:
    """Run a queryable's handler for one query. A PayloadError is counted and answered with an error
    reply naming it; any other exception is logged with its traceback and answered with an error reply
    ``<Type>: <message>``; the query is finalised on every path (the querier learns this queryable is
    done), and the queryable keeps serving."""
    try:
        await handler(req)
    except asyncio.CancelledError:
        raise
    except PayloadError as err:
        count_invalid(err)
        with contextlib.suppress(Exception):
            req.reply_err(str(err))
    except Exception as err:
        log.exception("handler for %s failed", req.key_expr)
        with contextlib.suppress(Exception):
            req.reply_err(f"{type(err).__name__}: {err}")
    finally:
        finalize()


class _Watch(Protocol):
    def __aiter__(self) -> Any: ...
    async def __anext__(self) -> tuple[str, bool]: ...
    def close(self) -> None: ...


async def wait_alive(watch: _Watch, keys: Iterable[str], *, timeout_s: float,
                     probe: Callable[[], Awaitable[set[str]]] | None = None, probe_every_s: float = 1.0) -> None:
    """Return once every key has a live token on ``watch`` (which replays the live ones first); BusTimeout
    naming the missing ones. Closes the watch. ``probe`` (the keys alive now, e.g. a liveliness query) is asked
    every ``probe_every_s`` while keys are missing: a watch can miss a token that appeared while it was being
    declared (zenoh, CI: a blackboard token one session saw and another never heard of in 10 s)."""
    wanted = set(keys)
    deadline = time.monotonic() + timeout_s
    present: set[str] = set()
    try:
        while not wanted <= present:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusTimeout(f"not alive after {timeout_s} s: {sorted(wanted - present)}")
            try:
                async with asyncio.timeout(min(left, probe_every_s) if probe is not None else left):
                    key, is_alive = await watch.__anext__()
            except TimeoutError:
                if probe is not None:
                    present |= wanted & await probe()
                continue
            except StopAsyncIteration:
                raise BusClosed(f"bus closed while waiting for {sorted(wanted - present)}") from None
            if is_alive:
                present.add(key)
            else:
                present.discard(key)
    finally:
        watch.close()
