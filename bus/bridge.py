"""The one bridge between zenoh's threads and asyncio: the zenoh implementation of ``MessageBus``.

Requires: an open ``zenoh.Session`` and a running event loop. Provides ``Bus`` (alias ``ZenohBus``;
it satisfies ``bus.protocol.MessageBus``):

- ``put`` / ``delete``: timestamped writes of pydantic models (JSON);
- ``subscribe(key[, Model], mode="latest"|"fifo")``: ``async for msg in sub`` — "latest" keeps
  only the newest sample *per key* (state streams), "fifo" keeps every sample (events);
  ``subscribe_raw(key)``: the same with undecoded samples (deletes included);
- ``query(selector[, Model], timeout_s=…)``: replies gathered until every queryable answered
  or the timeout passed;
- ``serve(key, handler)``: a queryable whose handler is a coroutine; the handler's
  exceptions are logged and answered with ``reply_err``; the process keeps running;
- liveliness: ``declare_token``, ``alive(selector)``, ``watch_alive(selector)``,
  ``wait_alive(keys)``.

zenoh callbacks run on zenoh's threads. A subscriber's callback copies and validates the
sample there, queues it, and its last act is to wake the loop through ``LoopWaker`` (see
``_declare_feed``); query replies are collected on zenoh's thread and handed over once, when the query is
finalised. A payload that fails validation is counted (``Bus.invalid``), logged with its key
and the reason, and dropped — the subscription keeps going. The queues, the decoding and the
handler runner are ``bus.streams``' (shared with the memory bus).

No ``zenoh.ZError`` leaves this module: a call on a closed bus raises ``BusClosed``, a malformed
key expression ``KeyExprError``, anything else zenoh refuses ``BusError`` (naming the call).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, TypeVar, overload

import zenoh
from pydantic import BaseModel

from bus.authz import RateLimitedLog
from bus.keys import Key, Keys, check_value, resolve_model
from bus.messages import decode, encode
from bus.samples import TS_ATTACHMENT_PREFIX, RawSample, Received, ts_order
from bus.session import BusSettings, open_session
from bus.streams import (
    INVALID_LOG_INTERVAL_S,
    AliveStream,
    DecodedStream,
    RawStream,
    decode_checked,
    decode_replies,
    run_handler,
    wait_alive,
)
from bus.waker import LoopWaker
from fabcore.errors import BusClosed, BusError, KeyExprError, PayloadError

if TYPE_CHECKING:
    from bus.protocol import MessageBus

log = logging.getLogger("microfab.bus")

M = TypeVar("M", bound=BaseModel)
JSON = zenoh.Encoding.APPLICATION_JSON
SESSION_CLOSE_TIMEOUT_S = 3.0

_TS_PREFIX_LEN = len(TS_ATTACHMENT_PREFIX)
_DELETE = zenoh.SampleKind.DELETE


def _bus_error(err: Exception, what: str) -> BusError:
    """The typed error for a zenoh failure of ``what`` (zenoh's message, without its source location)."""
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    text = text.split(" at /", 1)[0]
    if "session closed" in text.lower():
        return BusClosed(f"{what}: the zenoh session is closed")
    if "key expr" in text.lower() or "does not intersect" in text:
        return KeyExprError(f"{what}: {text}")
    return BusError(f"{what}: {text}")


def _undeclare(entity: Any) -> None:
    """Undeclare a zenoh subscriber, queryable or token (its stub is untyped)."""
    entity.undeclare()


def _drop(query: Any) -> None:
    """Finalise a zenoh query: the querier learns this queryable is done (its stub is untyped)."""
    query.drop()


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


def _declare_feed(
    bus: Bus, key_expr: str, stream: DecodedStream[Any] | RawStream, prepare: Callable[[zenoh.Sample, str | None], Any]
) -> zenoh.Subscriber[None]:
    """Declare the zenoh subscriber that feeds ``stream``.

    zenoh's thread prepares the item (copies, and for a decoded subscription validates, the payload),
    appends it to the stream's inbox and, unless a drain is already pending, hands a drain to the loop
    through the bus's ``LoopWaker`` (which wakes the loop with the GIL released). A burst of samples
    costs one wake-up, not one per sample.
    """
    # A subscriber on a concrete key only ever sees that key: skip converting it per sample.
    concrete_key = None if any(c in key_expr for c in "*$") else key_expr
    call_soon = bus.waker.call_soon
    inbox = stream._inbox
    drain = stream._drain

    def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread
        if stream._closed:
            return
        inbox.append(prepare(sample, concrete_key))
        if not stream._drain_pending:
            stream._drain_pending = True
            call_soon(drain)  # the last act: wakes the loop with the GIL released

    try:
        return bus.session.declare_subscriber(key_expr, zenoh.handlers.Callback(on_sample, indirect=False))
    except zenoh.ZError as err:
        raise _bus_error(err, f"subscribe {key_expr!r}") from None


class RawSubscription(RawStream):
    """``await sub.next_raw()`` / ``async for raw in sub``: samples as bytes, deletes included,
    nothing decoded (the blackboard validates by key; recorders take any payload)."""

    def __init__(self, bus: Bus, key_expr: str, *, mode: Literal["latest", "fifo"]) -> None:
        super().__init__(bus.loop, key_expr, mode=mode, call_soon=bus.waker.call_soon)
        self._sub = _declare_feed(bus, key_expr, self, _raw)

    def _release(self) -> None:
        _undeclare(self._sub)


class Subscription(DecodedStream[M]):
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
        super().__init__(bus.loop, key_expr, model, mode=mode, include_deletes=include_deletes,
                         call_soon=bus.waker.call_soon, count_invalid=bus.count_invalid)
        self._sub = _declare_feed(bus, key_expr, self, self._prepare)

    def _prepare(self, sample: zenoh.Sample, key: str | None) -> Received[M] | PayloadError:
        if key is None:
            key = str(sample.key_expr)
        ts = _stored_ts(sample)
        zenoh_ts = sample.timestamp if ts is None else None
        if sample.kind == _DELETE:
            return Received(key, None, ts, True, zenoh_ts=zenoh_ts)
        try:
            value = decode_checked(key, sample.payload.to_bytes(), self._model)
        except PayloadError as err:
            return err
        return Received(key, value, ts, False, zenoh_ts=zenoh_ts)

    def _release(self) -> None:
        _undeclare(self._sub)


@dataclass
class Request:
    """A query as seen by a ``serve`` handler (satisfies ``bus.protocol.Request``)."""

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
        check_value(key, msg)
        payload = msg if isinstance(msg, bytes) else encode(msg)
        att = TS_ATTACHMENT_PREFIX + timestamp.encode() if timestamp else None
        try:
            self._query.reply(key, payload, encoding=JSON, timestamp=zenoh_timestamp, attachment=att)
        except zenoh.ZError as err:
            raise _bus_error(err, f"reply on {key!r} to a query on {self.key_expr!r}") from None
        self.replied += 1

    def reply_delete(self, key: str) -> None:
        try:
            self._query.reply_del(key)
        except zenoh.ZError as err:
            raise _bus_error(err, f"reply_delete on {key!r} to a query on {self.key_expr!r}") from None
        self.replied += 1

    def reply_err(self, reason: str) -> None:
        try:
            self._query.reply_err(reason.encode())
        except zenoh.ZError as err:
            raise _bus_error(err, f"reply_err to a query on {self.key_expr!r}") from None
        self.replied += 1


Handler = Callable[[Request], Awaitable[None]]


class LivelinessToken:
    """A declared liveliness token; ``undeclare`` withdraws it (idempotent, never raises for a closed bus)."""

    def __init__(self, token: zenoh.LivelinessToken, key: str) -> None:
        self._token: zenoh.LivelinessToken | None = token
        self.key = key

    def undeclare(self) -> None:
        tok, self._token = self._token, None
        if tok is not None:
            with contextlib.suppress(zenoh.ZError):
                _undeclare(tok)


class Bus:
    """An open zenoh session bound to one site and one event loop. Use ``async with Bus.open(…)``."""

    def __init__(self, session: zenoh.Session, *, site: str, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.keys = Keys(site)
        self.loop = loop
        self.waker = LoopWaker(loop)
        self.invalid: collections.Counter[str] = collections.Counter()
        self._log_invalid = RateLimitedLog(log, interval_s=INVALID_LOG_INTERVAL_S)
        self._subs: list[DecodedStream[Any] | RawStream | AliveWatch] = []
        self._queryables: list[Any] = []
        self._tokens: list[LivelinessToken] = []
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

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise BusClosed(f"{what}: the bus is closed")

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
            tok.undeclare()
        try:
            async with asyncio.timeout(SESSION_CLOSE_TIMEOUT_S):
                await asyncio.to_thread(self.session.close)
        except TimeoutError:
            log.error("zenoh session did not close within %.0f s; leaving it", SESSION_CLOSE_TIMEOUT_S)
            return  # zenoh may still call back: keep the waker's fd open (the process is ending)
        except zenoh.ZError as err:
            log.warning("closing the zenoh session failed: %s", err)
        self.waker.close()

    # --- errors ---------------------------------------------------------------------
    def count_invalid(self, err: PayloadError) -> None:
        self.invalid[err.key] += 1
        self._log_invalid.log(err.key, "dropped %s", err)  # one line per key per interval, with the count

    @property
    def invalid_total(self) -> int:
        return sum(self.invalid.values())

    # --- writes ---------------------------------------------------------------------
    def new_timestamp(self) -> str:
        self._check_open("new_timestamp")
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
        sample away from this session's own subscribers. A typed key refuses another model
        (TypeError).
        """
        if self._closed:
            raise BusClosed(f"put {key!r}: the bus is closed")
        check_value(key, msg)
        payload = msg if isinstance(msg, bytes) else encode(msg)
        try:
            if stored_timestamp is not None or remote_only:
                att = TS_ATTACHMENT_PREFIX + stored_timestamp.encode() if stored_timestamp else None
                zts = None if stored_timestamp else self.session.new_timestamp()
                self.session.put(
                    key,
                    payload,
                    encoding=JSON,
                    attachment=att,
                    timestamp=zts,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    allowed_destination=zenoh.Locality.REMOTE if remote_only else None,
                )
                return stored_timestamp or str(zts)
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
        except zenoh.ZError as err:
            raise _bus_error(err, f"put {key!r}") from None
        return str(ts)

    def delete(self, key: str) -> None:
        self._check_open(f"delete {key!r}")
        try:
            self.session.delete(key, timestamp=self.session.new_timestamp())
        except zenoh.ZError as err:
            raise _bus_error(err, f"delete {key!r}") from None

    # --- reads ----------------------------------------------------------------------
    @overload
    def subscribe(
        self, key_expr: Key[M], model: None = None, *, mode: Literal["latest", "fifo"] = "latest",
        include_deletes: bool = False,
    ) -> Subscription[M]: ...
    @overload
    def subscribe(
        self, key_expr: str, model: type[M], *, mode: Literal["latest", "fifo"] = "latest",
        include_deletes: bool = False,
    ) -> Subscription[M]: ...
    def subscribe(
        self,
        key_expr: str,
        model: type[M] | None = None,
        *,
        mode: Literal["latest", "fifo"] = "latest",
        include_deletes: bool = False,
    ) -> Subscription[M]:
        """Decoded samples under ``key_expr``; the model is the typed key's unless given."""
        self._check_open(f"subscribe {key_expr!r}")
        resolved = resolve_model(key_expr, model)
        sub: Subscription[M] = Subscription(self, key_expr, resolved, mode=mode, include_deletes=include_deletes)
        self._subs.append(sub)
        return sub

    def subscribe_raw(self, key_expr: str, *, mode: Literal["latest", "fifo"] = "fifo") -> RawSubscription:
        """Samples as bytes (deletes included), for consumers that validate by key themselves."""
        self._check_open(f"subscribe_raw {key_expr!r}")
        sub = RawSubscription(self, key_expr, mode=mode)
        self._subs.append(sub)
        return sub

    async def query_raw(
        self,
        selector: str,
        *,
        payload: BaseModel | bytes | None = None,
        timeout_s: float = 1.0,
    ) -> list[RawSample | str]:
        """Replies as RawSample, or the error text for a ``reply_err``."""
        self._check_open(f"query {selector!r}")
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
        try:
            self.session.get(
                selector,
                zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                payload=body,
                timeout=timeout_s,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                congestion_control=zenoh.CongestionControl.BLOCK,  # replies inherit it: none dropped
            )
        except zenoh.ZError as err:
            raise _bus_error(err, f"query {selector!r}") from None
        try:
            async with asyncio.timeout(timeout_s + 1.0):
                await asyncio.shield(done)
        except TimeoutError:
            log.warning("query %s: zenoh did not finalise within %.1f s", selector, timeout_s + 1.0)
        return list(replies)  # a copy: a late reply after a timeout must not change what we return

    @overload
    async def query(
        self, selector: Key[M], model: None = None, *, payload: BaseModel | bytes | None = None,
        timeout_s: float = 1.0,
    ) -> list[Received[M]]: ...
    @overload
    async def query(
        self, selector: str, model: type[M], *, payload: BaseModel | bytes | None = None, timeout_s: float = 1.0
    ) -> list[Received[M]]: ...
    async def query(
        self,
        selector: str,
        model: type[M] | None = None,
        *,
        payload: BaseModel | bytes | None = None,
        timeout_s: float = 1.0,
    ) -> list[Received[M]]:
        """Decoded replies; invalid ones are counted and dropped, error replies logged."""
        resolved = resolve_model(selector, model)
        raws = await self.query_raw(selector, payload=payload, timeout_s=timeout_s)
        return decode_replies(selector, raws, resolved, self.count_invalid)

    # --- queryables -----------------------------------------------------------------
    def serve(self, key_expr: str, handler: Handler, *, complete: bool = False) -> None:
        """Answer queries on ``key_expr`` with the coroutine ``handler`` (one task per query)."""
        self._check_open(f"serve {key_expr!r}")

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

        try:
            q = self.session.declare_queryable(
                key_expr, zenoh.handlers.Callback(on_query, indirect=False), complete=complete
            )
        except zenoh.ZError as err:
            raise _bus_error(err, f"serve {key_expr!r}") from None
        self._queryables.append(q)

    def _start_handler(self, handler: Handler, req: Request) -> None:
        if self._closed:
            _drop(req._query)
            return
        task = self.loop.create_task(
            run_handler(handler, req, count_invalid=self.count_invalid, finalize=lambda: _drop(req._query))
        )
        self._handlers.add(task)
        task.add_done_callback(self._handlers.discard)

    # --- liveliness -----------------------------------------------------------------
    def declare_token(self, key: str) -> LivelinessToken:
        self._check_open(f"declare_token {key!r}")
        try:
            tok = LivelinessToken(self.session.liveliness().declare_token(key), key)
        except zenoh.ZError as err:
            raise _bus_error(err, f"declare_token {key!r}") from None
        self._tokens.append(tok)
        return tok

    async def alive(self, selector: str, *, timeout_s: float = 1.0) -> set[str]:
        """Keys of the liveliness tokens alive now under ``selector``."""
        self._check_open(f"alive {selector!r}")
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

        try:
            self.session.liveliness().get(
                selector, zenoh.handlers.Callback(on_reply, on_done, indirect=False), timeout=timeout_s
            )
        except zenoh.ZError as err:
            raise _bus_error(err, f"alive {selector!r}") from None
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s + 1.0):
                await asyncio.shield(done)
        return set(keys)

    def watch_alive(self, selector: str, *, history: bool = True) -> AliveWatch:
        self._check_open(f"watch_alive {selector!r}")
        w = AliveWatch(self, selector, history=history)
        self._subs.append(w)
        return w

    async def wait_alive(self, keys: Iterable[str], *, timeout_s: float) -> None:
        """Return once every key has a live token; BusTimeout naming the missing ones."""

        keys = list(keys)
        selector = self.keys.alive_selector_for(keys)

        async def probe() -> set[str]:
            return await self.alive(selector, timeout_s=1.0)

        await wait_alive(self.watch_alive(selector), keys, timeout_s=timeout_s, probe=probe)


class AliveWatch(AliveStream):
    """``async for key, alive in watch``: liveliness tokens appearing (True) and vanishing (False)."""

    def __init__(self, bus: Bus, selector: str, *, history: bool) -> None:
        super().__init__(selector)
        offer, call_soon = self.offer, bus.waker.call_soon

        def on_sample(sample: zenoh.Sample) -> None:
            # Queued at once, in the order zenoh delivers (pop_nowait sees it before the loop is woken).
            offer((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT), call_soon)

        try:
            self._sub = bus.session.liveliness().declare_subscriber(
                selector, zenoh.handlers.Callback(on_sample, indirect=False), history=history
            )
        except zenoh.ZError as err:
            raise _bus_error(err, f"watch_alive {selector!r}") from None

    def _release(self) -> None:
        _undeclare(self._sub)


ZenohBus = Bus

if TYPE_CHECKING:
    def _satisfies_protocol(bus: Bus) -> MessageBus:
        return bus


__all__ = [
    "TS_ATTACHMENT_PREFIX",
    "AliveWatch",
    "Bus",
    "Handler",
    "LivelinessToken",
    "RawSample",
    "RawSubscription",
    "Received",
    "Request",
    "Subscription",
    "ZenohBus",
    "ts_order",
]
