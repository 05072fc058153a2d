"""The one bridge between zenoh's threads and asyncio.

Requires: an open ``zenoh.Session`` and a running event loop. Provides ``Bus``:

- ``put`` / ``delete``: timestamped writes of pydantic models (JSON);
- ``subscribe(key, Model, mode="latest"|"fifo")``: ``async for msg in sub`` — "latest" keeps
  only the newest sample *per key* (state streams), "fifo" keeps every sample (events);
  ``subscribe_raw(key)``: the same with undecoded samples (deletes included);
- ``query(selector, Model, timeout_s=…)``: replies gathered until every queryable answered
  or the timeout passed;
- ``serve(key, handler)``: a queryable whose handler is a coroutine; the handler's
  exceptions are logged and answered with ``reply_err``; the process keeps running;
- liveliness: ``declare_token``, ``alive(selector)``, ``watch_alive(selector)``,
  ``wait_alive(keys)``.

zenoh callbacks run on zenoh's threads. A subscriber's callback copies and validates the
sample there, queues it, and its last act is to wake the loop through ``LoopWaker`` (see
``_Stream``); query replies are collected on zenoh's thread and handed over once, when the query is
finalised. A payload that fails validation is counted (``Bus.invalid``), logged with its key
and the reason, and dropped — the subscription keeps going.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar

import zenoh
from pydantic import BaseModel

from bus.keys import Keys
from bus.messages import decode, encode
from bus.session import BusSettings, open_session
from bus.waker import LoopWaker
from fabcore.errors import BusError, BusTimeout, PayloadError

log = logging.getLogger("microfab.bus")

M = TypeVar("M", bound=BaseModel)
JSON = zenoh.Encoding.APPLICATION_JSON
SESSION_CLOSE_TIMEOUT_S = 3.0


class _Stamped:
    """Key, delete flag and timestamp of a sample or reply. The timestamp's string form
    (``<ntp64>/<id>``) is made on first use: most consumers never read it. A stored value's
    timestamp travels as an attachment ``ts=...`` in blackboard replies and re-publishes
    (zenoh-python cannot rebuild a Timestamp from its string losslessly); otherwise it is the
    sample's own zenoh timestamp."""

    __slots__ = ("_ts", "_zenoh_ts", "deleted", "key")

    def __init__(self, key: str, timestamp: str | None, deleted: bool, zenoh_ts: zenoh.Timestamp | None) -> None:
        self.key = key
        self.deleted = deleted
        self._ts = timestamp
        self._zenoh_ts = zenoh_ts

    @property
    def timestamp(self) -> str | None:
        if self._ts is None and self._zenoh_ts is not None:
            self._ts = str(self._zenoh_ts)
        return self._ts


class RawSample(_Stamped):
    """What a raw subscriber or a query keeps of a zenoh sample: key, payload bytes, timestamp, kind."""

    __slots__ = ("payload",)

    def __init__(
        self,
        key: str,
        payload: bytes,
        timestamp: str | None = None,
        deleted: bool = False,
        *,
        zenoh_ts: zenoh.Timestamp | None = None,
    ) -> None:
        super().__init__(key, timestamp, deleted, zenoh_ts)
        self.payload = payload

    def __repr__(self) -> str:
        return f"RawSample(key={self.key!r}, {len(self.payload)} B, ts={self.timestamp}, deleted={self.deleted})"


class Received(_Stamped, Generic[M]):
    """A decoded sample or reply. ``value`` is None for a delete."""

    __slots__ = ("value",)

    def __init__(
        self,
        key: str,
        value: M | None,
        timestamp: str | None,
        deleted: bool = False,
        *,
        zenoh_ts: zenoh.Timestamp | None = None,
    ) -> None:
        super().__init__(key, timestamp, deleted, zenoh_ts)
        self.value = value

    @property
    def v(self) -> M:
        """The value; raises for a delete (use where deletes were filtered out)."""
        if self.value is None:
            raise BusError(f"{self.key}: sample is a delete, it has no value")
        return self.value

    def __repr__(self) -> str:
        return f"Received(key={self.key!r}, value={self.value!r}, ts={self.timestamp}, deleted={self.deleted})"


TS_ATTACHMENT_PREFIX = b"ts="
_TS_PREFIX_LEN = len(TS_ATTACHMENT_PREFIX)
_DELETE = zenoh.SampleKind.DELETE


def _stored_ts(sample: zenoh.Sample) -> str | None:
    """The ``ts=`` attachment of a blackboard reply or re-publish, else None."""
    att = sample.attachment
    if att is not None:
        a = att.to_bytes()
        if a.startswith(TS_ATTACHMENT_PREFIX):
            return a[_TS_PREFIX_LEN:].decode()
    return None


def _raw(sample: zenoh.Sample, key: str | None = None) -> RawSample:
    """Copy what we need out of a zenoh sample (on zenoh's thread). ``key``: the sample's key
    when the caller already knows it (a subscriber on a concrete key)."""
    if key is None:
        key = str(sample.key_expr)
    ts = _stored_ts(sample)
    return RawSample(key, sample.payload.to_bytes(), ts, sample.kind == _DELETE,
                     zenoh_ts=sample.timestamp if ts is None else None)


def ts_order(ts: str) -> tuple[int, str]:
    """Sort key of a zenoh timestamp string ``<ntp64>/<id hex>``: time first, then the id."""
    time_part, _, id_part = ts.partition("/")
    return (int(time_part), id_part.rjust(32, "0"))


_Item = TypeVar("_Item")


class _Stream(abc.ABC, Generic[_Item]):
    """The queue between one zenoh subscriber and its asyncio consumers.

    zenoh's thread prepares the item (copies, and for a decoded subscription validates, the
    payload), appends it to the inbox and, unless a drain is already pending, hands a drain to
    the loop through the bus's ``LoopWaker`` (which wakes the loop with the GIL released). A
    burst of samples costs one wake-up, not one per sample.

    "fifo" keeps every item in order; "latest" keeps only the newest item per key (a state
    stream whose consumer is slow sees the newest value of each key, oldest key first).
    """

    def __init__(self, bus: Bus, key_expr: str, *, mode: Literal["latest", "fifo"]) -> None:
        if mode not in ("latest", "fifo"):
            raise BusError(f"subscription mode must be 'latest' or 'fifo', not {mode!r}")
        self._bus = bus
        self._latest_mode = mode == "latest"
        self._inbox: collections.deque[_Item] = collections.deque()  # appended on zenoh's thread
        self._latest: dict[str, _Item] = {}  # insertion-ordered: the oldest key first
        # "fifo": the inbox is the queue itself (deque appends and pops are atomic); the drain
        # only wakes the consumers. "latest": the drain moves the inbox into ``_latest``.
        self._fifo = self._inbox
        self._waiters: list[asyncio.Future[None]] = []
        self._drain_pending = False
        self._closed = False
        self._moved = 0  # "latest": items moved out of the inbox
        self._popped = 0  # "fifo": items taken by consumers
        self.key_expr = key_expr
        self.superseded = 0
        # A subscriber on a concrete key only ever sees that key: skip converting it per sample.
        concrete_key = None if any(c in key_expr for c in "*$") else key_expr
        call_soon = bus.waker.call_soon
        inbox = self._inbox
        drain = self._drain
        prepare = self._prepare

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread
            if self._closed:
                return
            inbox.append(prepare(sample, concrete_key))
            if not self._drain_pending:
                self._drain_pending = True
                call_soon(drain)  # the last act: wakes the loop with the GIL released

        self._sub = bus.session.declare_subscriber(
            key_expr, zenoh.handlers.Callback(on_sample, indirect=False)
        )

    @abc.abstractmethod
    def _prepare(self, sample: zenoh.Sample, key: str | None) -> _Item:
        """Turn a zenoh sample into a queue item (on zenoh's thread)."""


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
            w: asyncio.Future[None] = self._bus.loop.create_future()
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
        if not self._closed:
            self._closed = True
            self._wake()
            with contextlib.suppress(Exception):
                self._sub.undeclare()


class RawSubscription(_Stream[RawSample]):
    """``await sub.next_raw()`` / ``async for raw in sub``: samples as bytes, deletes included,
    nothing decoded (the blackboard validates by key; recorders take any payload)."""

    def _prepare(self, sample: zenoh.Sample, key: str | None) -> RawSample:
        return _raw(sample, key)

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


class Subscription(_Stream["Received[M] | PayloadError"], Generic[M]):
    """``async for msg in sub``: validated ``Received[M]`` values. A payload that fails
    validation is counted on the bus (``Bus.invalid``), logged with its key and the reason, and
    skipped; deletes are skipped unless ``include_deletes``."""

    def __init__(
        self,
        bus: Bus,
        key_expr: str,
        model: type[M],
        *,
        mode: Literal["latest", "fifo"],
        include_deletes: bool,
    ) -> None:
        self._model = model
        self._include_deletes = include_deletes
        super().__init__(bus, key_expr, mode=mode)

    def _prepare(self, sample: zenoh.Sample, key: str | None) -> Received[M] | PayloadError:
        if key is None:
            key = str(sample.key_expr)
        ts = _stored_ts(sample)
        zenoh_ts = sample.timestamp if ts is None else None
        if sample.kind == _DELETE:
            return Received(key, None, ts, True, zenoh_ts=zenoh_ts)
        try:
            value = decode(key, sample.payload.to_bytes(), self._model)
        except PayloadError as err:
            return err
        return Received(key, value, ts, False, zenoh_ts=zenoh_ts)

    def __aiter__(self) -> AsyncIterator[Received[M]]:
        return self

    async def __anext__(self) -> Received[M]:
        while True:
            item = await self._next_item()
            if isinstance(item, PayloadError):
                self._bus.count_invalid(item)
                continue
            if item.deleted and not self._include_deletes:
                continue
            return item

    async def next(self, timeout_s: float | None = None) -> Received[M]:
        """The next value, or BusTimeout after ``timeout_s``."""
        try:
            async with asyncio.timeout(timeout_s):  # no extra task, unlike wait_for
                return await self.__anext__()
        except TimeoutError:
            raise BusTimeout(f"no sample on {self.key_expr} within {timeout_s} s") from None


@dataclass
class Request:
    """A query as seen by a ``serve`` handler."""

    key_expr: str
    parameters: str
    payload: bytes | None
    _query: zenoh.Query
    _bus: Bus
    replied: int = 0

    def decode(self, model: type[M]) -> M:
        """Decode the query's payload; PayloadError (answered with reply_err) if invalid."""
        if self.payload is None:
            raise PayloadError(self.key_expr, "query carries no payload")
        return decode(self.key_expr, self.payload, model)

    def reply(
        self,
        key: str,
        msg: BaseModel | bytes,
        *,
        timestamp: str | None = None,
        zenoh_timestamp: zenoh.Timestamp | None = None,
    ) -> None:
        """Reply with a value; ``timestamp`` (a stored write's) rides along as an attachment."""
        payload = msg if isinstance(msg, bytes) else encode(msg)
        att = TS_ATTACHMENT_PREFIX + timestamp.encode() if timestamp else None
        self._query.reply(key, payload, encoding=JSON, timestamp=zenoh_timestamp, attachment=att)
        self.replied += 1

    def reply_delete(self, key: str) -> None:
        self._query.reply_del(key)
        self.replied += 1

    def reply_err(self, reason: str) -> None:
        self._query.reply_err(reason.encode())
        self.replied += 1


Handler = Callable[[Request], Awaitable[None]]


class Bus:
    """An open zenoh session bound to one site and one event loop. Use ``async with Bus.open(…)``."""

    def __init__(self, session: zenoh.Session, *, site: str, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.keys = Keys(site)
        self.loop = loop
        self.waker = LoopWaker(loop)
        self.invalid: collections.Counter[str] = collections.Counter()
        self._subs: list[_Stream[Any] | AliveWatch] = []
        self._queryables: list[Any] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handlers: set[asyncio.Task[None]] = set()
        self._closed = False

    @classmethod
    @contextlib.asynccontextmanager
    async def open(cls, settings: BusSettings) -> AsyncIterator[Bus]:
        """Open a session for ``settings`` and close it on every exit path."""
        session = await asyncio.to_thread(open_session, settings)
        bus = cls(session, site=settings.site, loop=asyncio.get_running_loop())
        try:
            yield bus
        finally:
            await bus.close()

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for sub in self._subs:
            sub.close()
        for t in list(self._handlers):
            t.cancel()
        if self._handlers:
            await asyncio.gather(*self._handlers, return_exceptions=True)
        for tok in self._tokens:
            with contextlib.suppress(Exception):
                tok.undeclare()
        try:
            async with asyncio.timeout(SESSION_CLOSE_TIMEOUT_S):
                await asyncio.to_thread(self.session.close)
        except TimeoutError:
            log.error("zenoh session did not close within %.0f s; leaving it", SESSION_CLOSE_TIMEOUT_S)
            return  # zenoh may still call back: keep the waker's fd open (the process is ending)
        self.waker.close()

    # --- errors ---------------------------------------------------------------------
    def count_invalid(self, err: PayloadError) -> None:
        self.invalid[err.key] += 1
        log.warning("dropped %s", err)

    @property
    def invalid_total(self) -> int:
        return sum(self.invalid.values())

    # --- writes ---------------------------------------------------------------------
    def new_timestamp(self) -> str:
        return str(self.session.new_timestamp())

    def put(
        self,
        key: str,
        msg: BaseModel | bytes,
        *,
        block: bool = False,
        stored_timestamp: str | None = None,
        remote_only: bool = False,
    ) -> str:
        """Publish ``msg`` on ``key`` with a fresh timestamp; returns the timestamp.

        Streams of state use the default (drop under congestion, latest value wins);
        pass ``block=True`` for records — and use the blackboard's acknowledged put for
        records that must not be lost. ``stored_timestamp`` (the blackboard re-publishing
        a committed write) travels as the ``ts=`` attachment; ``remote_only`` keeps the
        sample away from this session's own subscribers.
        """
        payload = msg if isinstance(msg, bytes) else encode(msg)
        if stored_timestamp is not None or remote_only:
            att = TS_ATTACHMENT_PREFIX + stored_timestamp.encode() if stored_timestamp else None
            self.session.put(
                key,
                payload,
                encoding=JSON,
                attachment=att,
                congestion_control=zenoh.CongestionControl.BLOCK,
                allowed_destination=zenoh.Locality.REMOTE if remote_only else None,
            )
            return stored_timestamp or ""
        ts = self.session.new_timestamp()
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                encoding=JSON,
                congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            )
            self._publishers[key] = pub
        pub.put(payload, timestamp=ts)
        return str(ts)

    def delete(self, key: str) -> None:
        self.session.delete(key, timestamp=self.session.new_timestamp())

    # --- reads ----------------------------------------------------------------------
    def subscribe(
        self,
        key_expr: str,
        model: type[M],
        *,
        mode: Literal["latest", "fifo"] = "latest",
        include_deletes: bool = False,
    ) -> Subscription[M]:
        sub: Subscription[M] = Subscription(self, key_expr, model, mode=mode, include_deletes=include_deletes)
        self._subs.append(sub)
        return sub

    def subscribe_raw(self, key_expr: str, *, mode: Literal["latest", "fifo"] = "fifo") -> RawSubscription:
        """Samples as bytes (deletes included), for consumers that validate by key themselves."""
        sub = RawSubscription(self, key_expr, mode=mode)
        self._subs.append(sub)
        return sub

    async def query_raw(
        self,
        selector: str,
        *,
        payload: BaseModel | bytes | None = None,
        timeout_s: float = 1.0,
        target: zenoh.QueryTarget = zenoh.QueryTarget.ALL,
    ) -> list[RawSample | str]:
        """Replies as RawSample, or the error text for a ``reply_err``."""
        loop = self.loop
        done: asyncio.Future[None] = loop.create_future()
        replies: list[RawSample | str] = []

        # Replies are appended on zenoh's thread (list.append is atomic) and read only after the
        # query is finalised: one wake-up of the loop per query, not one per reply (a get of
        # 1,000 keys would otherwise hand the GIL back and forth 1,000 times).
        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None:
                replies.append(_raw(ok))
            else:
                err = reply.err
                replies.append(err.payload.to_string() if err is not None else "unknown error")

        def finish() -> None:
            if not done.done():
                done.set_result(None)

        def on_done() -> None:
            self.waker.call_soon(finish)

        body = None if payload is None else (payload if isinstance(payload, bytes) else encode(payload))
        self.session.get(
            selector,
            zenoh.handlers.Callback(on_reply, on_done, indirect=False),
            payload=body,
            timeout=timeout_s,
            target=target,
            consolidation=zenoh.ConsolidationMode.NONE,
            congestion_control=zenoh.CongestionControl.BLOCK,  # replies inherit it: none dropped
        )
        try:
            async with asyncio.timeout(timeout_s + 1.0):
                await asyncio.shield(done)
        except TimeoutError:
            log.warning("query %s: zenoh did not finalise within %.1f s", selector, timeout_s + 1.0)
        return list(replies)  # a copy: a late reply after a timeout must not change what we return

    async def query(
        self,
        selector: str,
        model: type[M],
        *,
        payload: BaseModel | bytes | None = None,
        timeout_s: float = 1.0,
    ) -> list[Received[M]]:
        """Decoded replies; invalid ones are counted and dropped, error replies logged."""
        out: list[Received[M]] = []
        for r in await self.query_raw(selector, payload=payload, timeout_s=timeout_s):
            if isinstance(r, str):
                log.warning("query %s: error reply: %s", selector, r)
                continue
            if r.deleted:
                continue
            try:
                out.append(Received(r.key, decode(r.key, r.payload, model), r.timestamp))
            except PayloadError as err:
                self.count_invalid(err)
        return out

    # --- queryables -----------------------------------------------------------------
    def serve(self, key_expr: str, handler: Handler, *, complete: bool = False) -> None:
        """Answer queries on ``key_expr`` with the coroutine ``handler`` (one task per query)."""

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload
            req = Request(
                key_expr=str(query.key_expr),
                parameters=str(query.parameters),
                payload=payload.to_bytes() if payload is not None else None,
                _query=query,
                _bus=self,
            )
            self.waker.call_soon(self._start_handler, handler, req)

        q = self.session.declare_queryable(
            key_expr, zenoh.handlers.Callback(on_query, indirect=False), complete=complete
        )
        self._queryables.append(q)

    def _start_handler(self, handler: Handler, req: Request) -> None:
        if self._closed:
            req._query.drop()
            return
        task = self.loop.create_task(self._run_handler(handler, req))
        self._handlers.add(task)
        task.add_done_callback(self._handlers.discard)

    async def _run_handler(self, handler: Handler, req: Request) -> None:
        try:
            await handler(req)
        except asyncio.CancelledError:
            raise
        except PayloadError as err:
            self.count_invalid(err)
            with contextlib.suppress(Exception):
                req.reply_err(str(err))
        except Exception as err:
            log.exception("handler for %s failed", req.key_expr)
            with contextlib.suppress(Exception):
                req.reply_err(f"{type(err).__name__}: {err}")
        finally:
            req._query.drop()  # finalise: the querier learns this queryable is done

    # --- liveliness -----------------------------------------------------------------
    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        tok = self.session.liveliness().declare_token(key)
        self._tokens.append(tok)
        return tok

    async def alive(self, selector: str, *, timeout_s: float = 1.0) -> set[str]:
        """Keys of the liveliness tokens alive now under ``selector``."""
        loop = self.loop
        done: asyncio.Future[None] = loop.create_future()
        keys: set[str] = set()

        def on_reply(reply: zenoh.Reply) -> None:  # on zenoh's thread; read after on_done
            ok = reply.ok
            if ok is not None:
                keys.add(str(ok.key_expr))

        def finish() -> None:
            if not done.done():
                done.set_result(None)

        def on_done() -> None:
            self.waker.call_soon(finish)

        self.session.liveliness().get(
            selector, zenoh.handlers.Callback(on_reply, on_done, indirect=False), timeout=timeout_s
        )
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s + 1.0):
                await asyncio.shield(done)
        return set(keys)

    def watch_alive(self, selector: str, *, history: bool = True) -> AliveWatch:
        w = AliveWatch(self, selector, history=history)
        self._subs.append(w)
        return w

    async def wait_alive(self, keys: Iterable[str], *, timeout_s: float) -> None:
        """Return once every key has a live token; BusTimeout naming the missing ones."""
        wanted = set(keys)
        watch = self.watch_alive(self.keys.all_alive())
        deadline = time.monotonic() + timeout_s
        present: set[str] = set()
        try:
            while not wanted <= present:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise BusTimeout(f"not alive after {timeout_s} s: {sorted(wanted - present)}")
                try:
                    async with asyncio.timeout(left):
                        key, is_alive = await watch.__anext__()
                except TimeoutError:
                    continue
                if is_alive:
                    present.add(key)
                else:
                    present.discard(key)
        finally:
            watch.close()


class AliveWatch:
    """``async for key, alive in watch``: liveliness tokens appearing (True) and vanishing (False)."""

    def __init__(self, bus: Bus, selector: str, *, history: bool) -> None:
        self._queue: collections.deque[tuple[str, bool]] = collections.deque()
        self._event = asyncio.Event()
        self._closed = False

        def on_sample(sample: zenoh.Sample) -> None:
            item = (str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            bus.waker.call_soon(self._push, item)

        self._sub = bus.session.liveliness().declare_subscriber(
            selector, zenoh.handlers.Callback(on_sample, indirect=False), history=history
        )

    def _push(self, item: tuple[str, bool]) -> None:
        self._queue.append(item)
        self._event.set()

    def __aiter__(self) -> AliveWatch:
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
                self._sub.undeclare()
