"""The one bridge between zenoh's threads and asyncio.

Requires: an open ``zenoh.Session`` and a running event loop. Provides ``Bus``:

- ``put`` / ``delete``: timestamped writes of pydantic models (JSON);
- ``subscribe(key, Model, mode="latest"|"fifo")``: ``async for msg in sub`` — "latest" keeps
  only the newest sample *per key* (state streams), "fifo" keeps every sample (events);
- ``query(selector, Model, timeout_s=…)``: replies gathered until every queryable answered
  or the timeout passed;
- ``serve(key, handler)``: a queryable whose handler is a coroutine; the handler's
  exceptions are logged and answered with ``reply_err``; the process keeps running;
- liveliness: ``declare_token``, ``alive(selector)``, ``watch_alive(selector)``,
  ``wait_alive(keys)``.

zenoh callbacks run on zenoh's threads; each one only copies the sample's bytes and hands
them to the loop with ``loop.call_soon_threadsafe``. Decoding and validation happen on the
loop. A payload that fails validation is counted (``Bus.invalid``), logged with its key and
the reason, and dropped — the subscription keeps going.
"""

from __future__ import annotations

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
from fabcore.errors import BusError, BusTimeout, PayloadError

log = logging.getLogger("microfab.bus")

M = TypeVar("M", bound=BaseModel)
JSON = zenoh.Encoding.APPLICATION_JSON
SESSION_CLOSE_TIMEOUT_S = 3.0


@dataclass(frozen=True, slots=True)
class RawSample:
    key: str
    payload: bytes
    timestamp: str | None
    deleted: bool


@dataclass(frozen=True, slots=True)
class Received(Generic[M]):
    """A decoded sample or reply. ``value`` is None for a delete."""

    key: str
    value: M | None
    timestamp: str | None
    deleted: bool = False

    @property
    def v(self) -> M:
        """The value; raises for a delete (use where deletes were filtered out)."""
        if self.value is None:
            raise BusError(f"{self.key}: sample is a delete, it has no value")
        return self.value


TS_ATTACHMENT_PREFIX = b"ts="


def _raw(sample: zenoh.Sample) -> RawSample:
    """Copy what we need out of a zenoh sample (on zenoh's thread).

    A stored value's timestamp travels as an attachment ``ts=<ntp64>/<id>`` in blackboard
    replies (zenoh-python cannot rebuild a Timestamp from its string losslessly); otherwise
    the sample's own zenoh timestamp is used.
    """
    att = sample.attachment
    ts: str | None = None
    if att is not None:
        a = att.to_bytes()
        if a.startswith(TS_ATTACHMENT_PREFIX):
            ts = a[len(TS_ATTACHMENT_PREFIX) :].decode()
    if ts is None and sample.timestamp is not None:
        ts = str(sample.timestamp)
    return RawSample(
        key=str(sample.key_expr),
        payload=sample.payload.to_bytes(),
        timestamp=ts,
        deleted=sample.kind == zenoh.SampleKind.DELETE,
    )


def ts_order(ts: str) -> tuple[int, str]:
    """Sort key of a zenoh timestamp string ``<ntp64>/<id hex>``: time first, then the id."""
    time_part, _, id_part = ts.partition("/")
    return (int(time_part), id_part.rjust(32, "0"))


class Subscription(Generic[M]):
    """An async iterator over one zenoh subscriber. Close it (or the bus) to end it."""

    def __init__(
        self,
        bus: Bus,
        key_expr: str,
        model: type[M],
        *,
        mode: Literal["latest", "fifo"],
        include_deletes: bool,
    ) -> None:
        self._bus = bus
        self._model = model
        self._mode = mode
        self._include_deletes = include_deletes
        self._latest: collections.OrderedDict[str, RawSample] = collections.OrderedDict()
        self._fifo: collections.deque[RawSample] = collections.deque()
        self._event = asyncio.Event()
        self._closed = False
        self.key_expr = key_expr
        self.received = 0
        self.superseded = 0
        loop = bus.loop

        def on_sample(sample: zenoh.Sample) -> None:
            raw = _raw(sample)
            with contextlib.suppress(RuntimeError):  # loop already closed at shutdown
                loop.call_soon_threadsafe(self._push, raw)

        self._sub = bus.session.declare_subscriber(
            key_expr, zenoh.handlers.Callback(on_sample, indirect=False)
        )

    def _push(self, raw: RawSample) -> None:
        if self._closed:
            return
        self.received += 1
        if self._mode == "latest":
            if raw.key in self._latest:
                self.superseded += 1
                del self._latest[raw.key]
            self._latest[raw.key] = raw
        else:
            self._fifo.append(raw)
        self._event.set()

    def _pop(self) -> RawSample | None:
        if self._mode == "latest":
            if self._latest:
                return self._latest.popitem(last=False)[1]
        elif self._fifo:
            return self._fifo.popleft()
        return None

    def pop_raw(self) -> RawSample | None:
        """Take the next raw sample without decoding (None when nothing is pending)."""
        return self._pop()

    async def next_raw(self) -> RawSample:
        """Wait for the next raw sample (deletes included); StopAsyncIteration when closed."""
        while True:
            raw = self._pop()
            if raw is not None:
                return raw
            if self._closed:
                raise StopAsyncIteration
            self._event.clear()
            await self._event.wait()

    def pending(self) -> int:
        return len(self._latest) if self._mode == "latest" else len(self._fifo)

    def __aiter__(self) -> AsyncIterator[Received[M]]:
        return self

    async def __anext__(self) -> Received[M]:
        while True:
            raw = self._pop()
            if raw is None:
                if self._closed:
                    raise StopAsyncIteration
                self._event.clear()
                await self._event.wait()
                continue
            if raw.deleted:
                if self._include_deletes:
                    return Received(raw.key, None, raw.timestamp, deleted=True)
                continue
            try:
                value = decode(raw.key, raw.payload, self._model)
            except PayloadError as err:
                self._bus.count_invalid(err)
                continue
            return Received(raw.key, value, raw.timestamp)

    async def next(self, timeout_s: float | None = None) -> Received[M]:
        """The next sample, or BusTimeout after ``timeout_s``."""
        try:
            async with asyncio.timeout(timeout_s):  # no extra task, unlike wait_for
                return await self.__anext__()
        except TimeoutError:
            raise BusTimeout(f"no sample on {self.key_expr} within {timeout_s} s") from None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._event.set()
            with contextlib.suppress(Exception):
                self._sub.undeclare()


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
        self.invalid: collections.Counter[str] = collections.Counter()
        self._subs: list[Subscription[Any]] = []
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
            await asyncio.wait_for(asyncio.to_thread(self.session.close), SESSION_CLOSE_TIMEOUT_S)
        except TimeoutError:
            log.error("zenoh session did not close within %.0f s; leaving it", SESSION_CLOSE_TIMEOUT_S)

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

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            item: RawSample | str
            if ok is not None:
                item = _raw(ok)
            else:
                err = reply.err
                item = err.payload.to_string() if err is not None else "unknown error"
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(replies.append, item)

        def on_done() -> None:
            def finish() -> None:
                if not done.done():
                    done.set_result(None)

            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(finish)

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
            await asyncio.wait_for(asyncio.shield(done), timeout_s + 1.0)
        except TimeoutError:
            log.warning("query %s: zenoh did not finalise within %.1f s", selector, timeout_s + 1.0)
        # Let callbacks queued before `finish` run (they were scheduled first, so they have).
        return replies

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
        loop = self.loop

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload
            req = Request(
                key_expr=str(query.key_expr),
                parameters=str(query.parameters),
                payload=payload.to_bytes() if payload is not None else None,
                _query=query,
                _bus=self,
            )
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._start_handler, handler, req)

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

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None:
                k = str(ok.key_expr)
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(keys.add, k)

        def on_done() -> None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(lambda: done.done() or done.set_result(None))

        self.session.liveliness().get(
            selector, zenoh.handlers.Callback(on_reply, on_done, indirect=False), timeout=timeout_s
        )
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.shield(done), timeout_s + 1.0)
        return keys

    def watch_alive(self, selector: str, *, history: bool = True) -> AliveWatch:
        w = AliveWatch(self, selector, history=history)
        self._subs.append(w)  # type: ignore[arg-type]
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
                    key, is_alive = await asyncio.wait_for(watch.__anext__(), left)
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
        loop = bus.loop

        def on_sample(sample: zenoh.Sample) -> None:
            item = (str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._push, item)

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
