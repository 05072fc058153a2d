"""An in-process bus with the zenoh bus's semantics, for tests and fault injection.

Requires: a running event loop (every bus of one network on the same loop). Provides
``MemoryNetwork`` — one hub, like a zenoh router with its sessions — and ``MemoryBus``, which
satisfies ``bus.protocol.MessageBus``::

    net = MemoryNetwork()
    async with net.bus("demo") as a, net.bus("demo") as b:   # or: a = net.open("demo"); …; await a.close()
        sub = b.subscribe(b.keys.posture("R1"))
        a.put(a.keys.posture("R1"), posture)

What it keeps of zenoh (``tests/contract`` runs the same assertions on both):

- payloads are encoded to JSON bytes by the writer and decoded and validated by each subscription; an
  invalid payload is counted in the receiving bus's ``invalid``, logged and dropped;
- subscriptions are ``bus.streams``' (the zenoh bus's): "latest" keeps the newest sample per key, "fifo"
  every one in order; deletes arrive as deletes;
- key expressions match as zenoh's (``*``, ``**``, verbatim ``@`` chunks: ``bus.keyexpr``); a malformed
  one raises ``KeyExprError``;
- timestamps have zenoh's form ``<ntp64>/<id hex>`` from one hybrid clock for the network (strictly
  increasing for every bus, ordered by ``bus.samples.ts_order``); ``stored_timestamp`` travels with the
  sample and becomes its ``timestamp``; ``remote_only`` keeps a sample away from the writer's own
  subscriptions;
- a query reaches every matching queryable of every reachable bus (the querier's own included, as
  zenoh's ``QueryTarget.ALL``) and returns as soon as each finalised its reply, or at its timeout with
  what came and the error reply "Timeout" (zenoh sends one per route that timed out: one or more); with
  no matching queryable it returns at once; a reply must intersect the query's key expression; a
  handler's exception is answered as an error reply and the queryable keeps serving;
- liveliness tokens appear and vanish (``undeclare``, or their bus closing); ``watch_alive(history=True)``
  replays the live ones first; a bus sees its own tokens;
- ``close`` drops the bus's subscriptions, queryables and tokens; every later call raises ``BusClosed``.

What it adds, for fault injection: ``MemoryBus.disconnect()`` / ``reconnect()`` cut the bus off the network
and join it again. While cut off nothing passes between it and the other buses, in either direction: its
puts reach no other bus and it receives none of theirs, its tokens vanish for the others (and theirs for
it) and reappear on reconnect, its queryables are unreachable (queries in flight across the cut end for
the querier as if that queryable had finalised), and its own queries reach only its own queryables. A
bus still talks to itself, as a zenoh session cut off its router does.

What it does not model: congestion (``block`` has no effect: nothing is ever dropped), declaration
propagation delays (a subscription receives from the moment it is declared), and several tokens of the
same key on different buses (here the key is alive while any of them is).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import secrets
import time
from collections.abc import AsyncIterator, Iterable
from typing import TYPE_CHECKING, Any, Literal, TypeVar, overload

from pydantic import BaseModel

from bus.authz import RateLimitedLog
from bus.keyexpr import KeyExprCache
from bus.keys import Key, Keys, check_value, resolve_model
from bus.messages import decode, encode
from bus.samples import RawSample, Received
from bus.streams import (
    INVALID_LOG_INTERVAL_S,
    AliveStream,
    DecodedStream,
    RawStream,
    decode_replies,
    run_handler,
    wait_alive,
)
from fabcore.errors import BusClosed, BusError, KeyExprError, PayloadError

if TYPE_CHECKING:
    from bus.protocol import Handler, MessageBus

log = logging.getLogger("microfab.bus.memory")

M = TypeVar("M", bound=BaseModel)
Mode = Literal["latest", "fifo"]
_NS_PER_S = 1_000_000_000
QUERY_TIMEOUT_REPLY = "Timeout"  # zenoh's error reply for a query that timed out


def _ntp64(ns: int) -> int:
    """NTP64 of a UNIX time in nanoseconds: seconds in the high 32 bits, the fraction in the low 32."""
    seconds, rest = divmod(ns, _NS_PER_S)
    return (seconds << 32) | ((rest << 32) // _NS_PER_S)


class MemoryNetwork:
    """One in-process hub: every bus opened on it sees the others like zenoh sessions on one router.

    Requires: a running event loop (the first bus binds the network to it). Provides ``open(site)`` /
    ``async with bus(site)`` and the buses' shared clock, routing and liveliness."""

    def __init__(self) -> None:
        self._buses: list[MemoryBus] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last_ntp = 0
        self._queries: set[_PendingQuery] = set()
        self.key_exprs = KeyExprCache()
        # Who receives a sample, per (sender, key, remote_only): the same few keys are put every tick. Forgotten
        # whenever a bus, a subscription or the connectivity changes (``routes_changed``).
        self._routes: dict[tuple[int, str, bool], list[MemorySubscription[Any] | MemoryRawSubscription]] = {}

    @property
    def buses(self) -> tuple[MemoryBus, ...]:
        """The open buses."""
        return tuple(self._buses)

    def open(self, site: str) -> MemoryBus:
        """A new bus on this network for ``site``, bound to the running loop; close it with ``await bus.close()``."""
        loop = asyncio.get_running_loop()
        if self._loop is None or not self._buses:
            self._loop = loop
        elif loop is not self._loop:
            raise BusError("every bus of a MemoryNetwork must run on the same event loop")
        bus = MemoryBus(self, site=site, loop=loop)
        self._buses.append(bus)
        self.routes_changed()
        return bus

    @contextlib.asynccontextmanager
    async def bus(self, site: str) -> AsyncIterator[MemoryBus]:
        """``open(site)``, closed on every exit path."""
        b = self.open(site)
        try:
            yield b
        finally:
            await b.close()

    # --- for the buses ----------------------------------------------------------------
    def next_ntp(self) -> int:
        """The network's hybrid clock: wall time, strictly increasing across every bus."""
        ntp = max(_ntp64(time.time_ns()), self._last_ntp + 1)
        self._last_ntp = ntp
        return ntp

    @staticmethod
    def reachable(a: MemoryBus, b: MemoryBus) -> bool:
        """True if samples, queries and tokens pass between ``a`` and ``b`` (a bus always reaches itself)."""
        return a is b or (a.connected and b.connected)

    def deliver(
        self, sender: MemoryBus, key: str, payload: bytes, timestamp: str, *, deleted: bool, remote_only: bool
    ) -> None:
        """Hand a sample to every subscription it reaches (in the order of the buses, then of their streams)."""
        route_key = (id(sender), key, remote_only)
        route = self._routes.get(route_key)
        if route is None:
            intersects = self.key_exprs.intersects
            route = [sub for bus in self._buses if not (bus is sender and remote_only) and self.reachable(sender, bus)
                     for sub in bus.streams if intersects(sub.key_expr, key)]
            if len(self._routes) >= 16384:
                self._routes.clear()
            self._routes[route_key] = route
        decoded: dict[type[BaseModel], BaseModel | PayloadError] = {}  # one decode per model per sample
        for sub in route:
            sub.feed(key, payload, timestamp, deleted, decoded)

    def routes_changed(self) -> None:
        """Forget who receives what (a bus, a subscription or the connectivity changed)."""
        self._routes.clear()

    def queryables_for(self, querier: MemoryBus, key_expr: str) -> list[tuple[MemoryBus, _Queryable]]:
        intersects = self.key_exprs.intersects
        return [(bus, q) for bus in self._buses if self.reachable(querier, bus)
                for q in bus.queryables if intersects(q.key_expr, key_expr)]

    def alive_for(self, viewer: MemoryBus, selector: str) -> set[str]:
        """Keys of the tokens ``viewer`` sees under ``selector``."""
        intersects = self.key_exprs.intersects
        return {t.key for bus in self._buses if self.reachable(viewer, bus)
                for t in bus.tokens if intersects(selector, t.key)}

    def token_visible(self, viewer: MemoryBus, key: str) -> bool:
        """True if ``viewer`` sees a token of exactly ``key``."""
        return any(t.key == key for bus in self._buses if self.reachable(viewer, bus) for t in bus.tokens)

    def liveliness_changed(self, key: str | None = None) -> None:
        """Tell every watch to compare what it sees with what it saw: of the one token ``key`` (declared or
        withdrawn), or of all (``None``: who reaches whom changed). One token's change costs each watch one
        look at that key, not a scan of every token (holds come and go several times per tick)."""
        for bus in self._buses:
            for w in bus.watches:
                if key is None:
                    w.refresh()
                else:
                    w.refresh_key(key)

    def connectivity_changed(self) -> None:
        self.routes_changed()
        for q in list(self._queries):
            q.drop_unreachable()
        self.liveliness_changed()

    def bus_closed(self, bus: MemoryBus) -> None:
        with contextlib.suppress(ValueError):
            self._buses.remove(bus)
        self.routes_changed()
        for q in list(self._queries):
            q.drop_bus(bus)
        self.liveliness_changed()

    def query_started(self, q: _PendingQuery) -> None:
        self._queries.add(q)

    def query_ended(self, q: _PendingQuery) -> None:
        self._queries.discard(q)


class MemorySubscription(DecodedStream[M]):
    """``async for msg in sub``: validated ``Received[M]`` (``bus.streams.DecodedStream``) fed by the network."""

    def __init__(self, bus: MemoryBus, key_expr: str, model: type[M], *, mode: Mode, include_deletes: bool) -> None:
        super().__init__(bus.loop, key_expr, model, mode=mode, include_deletes=include_deletes,
                         call_soon=bus.loop.call_soon, count_invalid=bus.count_invalid)
        self._bus = bus

    def feed(self, key: str, payload: bytes, timestamp: str, deleted: bool,
             decoded: dict[type[BaseModel], BaseModel | PayloadError]) -> None:
        if not self._closed:
            self.offer(self.prepare_shared(key, payload, timestamp, deleted, decoded))

    def _release(self) -> None:
        self._bus.forget_stream(self)


class MemoryRawSubscription(RawStream):
    """Samples as bytes, deletes included (``bus.streams.RawStream``) fed by the network."""

    def __init__(self, bus: MemoryBus, key_expr: str, *, mode: Mode) -> None:
        super().__init__(bus.loop, key_expr, mode=mode, call_soon=bus.loop.call_soon)
        self._bus = bus

    def feed(self, key: str, payload: bytes, timestamp: str, deleted: bool,
             decoded: dict[type[BaseModel], BaseModel | PayloadError]) -> None:
        if not self._closed:
            self.offer(RawSample(key, payload, timestamp, deleted))

    def _release(self) -> None:
        self._bus.forget_stream(self)


class MemoryAliveWatch(AliveStream):
    """Tokens appearing and vanishing as this bus sees them: ``refresh`` compares with what it saw."""

    def __init__(self, bus: MemoryBus, selector: str, *, history: bool) -> None:
        super().__init__(selector)
        self._bus = bus
        self._seen = bus.network.alive_for(bus, selector)
        if history:
            for key in sorted(self._seen):
                self.push((key, True))

    def refresh(self) -> None:
        if self._closed:
            return
        now = self._bus.network.alive_for(self._bus, self.selector)
        for key in sorted(self._seen - now):
            self.push((key, False))
        for key in sorted(now - self._seen):
            self.push((key, True))
        self._seen = now

    def refresh_key(self, key: str) -> None:
        """``refresh`` for one token key (the only one that changed)."""
        if self._closed or not self._bus.network.key_exprs.intersects(self.selector, key):
            return
        now = self._bus.network.token_visible(self._bus, key)
        if now != (key in self._seen):
            self.push((key, now))
            if now:
                self._seen.add(key)
            else:
                self._seen.discard(key)

    def _release(self) -> None:
        self._bus.forget_watch(self)


class MemoryToken:
    """A liveliness token of a memory bus; ``undeclare`` withdraws it (idempotent)."""

    def __init__(self, bus: MemoryBus, key: str) -> None:
        self._bus: MemoryBus | None = bus
        self.key = key

    def undeclare(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.forget_token(self)


class _Queryable:
    def __init__(self, key_expr: str, handler: Handler, *, complete: bool) -> None:
        self.key_expr = key_expr
        self.handler = handler
        self.complete = complete


class _PendingQuery:
    """One query in flight: its replies and the requests that have not finalised yet."""

    def __init__(self, querier: MemoryBus, key_expr: str) -> None:
        self.querier = querier
        self.key_expr = key_expr
        self.replies: list[RawSample | str] = []
        self.outstanding: set[MemoryRequest] = set()
        self.done: asyncio.Future[None] = querier.loop.create_future()
        self.finished = False

    def add(self, req: MemoryRequest, item: RawSample | str) -> None:
        if not self.finished and req in self.outstanding:
            self.replies.append(item)

    def finalize(self, req: MemoryRequest) -> None:
        self.outstanding.discard(req)
        if not self.outstanding:
            self.finish()

    def finish(self) -> None:
        self.finished = True
        self.outstanding.clear()
        if not self.done.done():
            self.done.set_result(None)

    def drop_unreachable(self) -> None:
        for req in list(self.outstanding):
            if not MemoryNetwork.reachable(self.querier, req.replier):
                self.finalize(req)

    def drop_bus(self, bus: MemoryBus) -> None:
        if bus is self.querier:
            self.finish()
            return
        for req in list(self.outstanding):
            if req.replier is bus:
                self.finalize(req)


class MemoryRequest:
    """A query as a memory bus's ``serve`` handler sees it (satisfies ``bus.protocol.Request``)."""

    def __init__(
        self, query: _PendingQuery, replier: MemoryBus, *, key_expr: str, parameters: str, payload: bytes | None
    ) -> None:
        self._query = query
        self.replier = replier
        self.key_expr = key_expr
        self.parameters = parameters
        self.payload = payload
        self.replied = 0

    def decode(self, model: type[M]) -> M:
        """Decode the query's payload; PayloadError (answered with reply_err) if invalid."""
        if self.payload is None:
            raise PayloadError(self.key_expr, "query carries no payload")
        return decode(self.key_expr, self.payload, model)

    def _check_key(self, key: str, what: str) -> str:
        k = str(key)
        if not self.replier.network.key_exprs.intersects(k, self.key_expr):
            raise KeyExprError(f"{what} on {k!r} to a query on {self.key_expr!r}: the key does not intersect "
                               "the query's key expression")
        return k

    def reply(self, key: str, msg: BaseModel | bytes, *, timestamp: str | None = None) -> None:
        """Reply with a value; ``timestamp`` (a stored write's) becomes the reply's timestamp."""
        check_value(key, msg)
        k = self._check_key(key, "reply")
        payload = msg if isinstance(msg, bytes) else encode(msg)
        self._query.add(self, RawSample(k, payload, timestamp or None, False))
        self.replied += 1

    def reply_delete(self, key: str) -> None:
        k = self._check_key(key, "reply_delete")
        self._query.add(self, RawSample(k, b"", None, True))
        self.replied += 1

    def reply_err(self, reason: str) -> None:
        self._query.add(self, reason)
        self.replied += 1

    def finalize(self) -> None:
        """No more replies from this queryable (run after its handler, on every path)."""
        self._query.finalize(self)


class MemoryBus:
    """A bus on a ``MemoryNetwork`` bound to one site and one event loop (see the module docstring)."""

    def __init__(self, network: MemoryNetwork, *, site: str, loop: asyncio.AbstractEventLoop) -> None:
        self.network = network
        self.keys = Keys(site)
        self.loop = loop
        self.zid = f"{secrets.randbits(128) | (1 << 127):032x}"  # like a zenoh id: 32 hex digits
        self.invalid: collections.Counter[str] = collections.Counter()
        self._log_invalid = RateLimitedLog(log, interval_s=INVALID_LOG_INTERVAL_S)
        self.streams: list[MemorySubscription[Any] | MemoryRawSubscription] = []
        self.watches: list[MemoryAliveWatch] = []
        self.queryables: list[_Queryable] = []
        self.tokens: list[MemoryToken] = []
        self._handlers: set[asyncio.Task[None]] = set()
        self._closed = False
        self._connected = True

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("connected" if self._connected else "disconnected")
        return f"MemoryBus({self.keys.site!r}, {self.zid[:8]}…, {state})"

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def connected(self) -> bool:
        return self._connected and not self._closed

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise BusClosed(f"{what}: the bus is closed")

    def _key(self, key: str, what: str) -> str:
        self._check_open(what)
        k = str(key)
        self.network.key_exprs.get(k)  # KeyExprError if malformed
        return k

    # --- fault injection ----------------------------------------------------------------
    def disconnect(self) -> None:
        """Cut this bus off the network (see the module docstring); idempotent."""
        self._check_open("disconnect")
        if self._connected:
            self._connected = False
            log.info("%r cut off the network", self)
            self.network.connectivity_changed()

    def reconnect(self) -> None:
        """Join the network again after ``disconnect``; idempotent."""
        self._check_open("reconnect")
        if not self._connected:
            self._connected = True
            log.info("%r joined the network again", self)
            self.network.connectivity_changed()

    # --- lifecycle ----------------------------------------------------------------------
    async def close(self) -> None:
        """Drop subscriptions, watches, queryables and tokens; idempotent."""
        if self._closed:
            return
        for sub in list(self.streams):
            sub.close()
        for w in list(self.watches):
            w.close()
        self._closed = True
        for t in list(self._handlers):
            t.cancel()
        if self._handlers:
            await asyncio.gather(*self._handlers, return_exceptions=True)
        self.queryables.clear()
        self.tokens.clear()
        self.network.bus_closed(self)

    def forget_stream(self, stream: MemorySubscription[Any] | MemoryRawSubscription) -> None:
        with contextlib.suppress(ValueError):
            self.streams.remove(stream)
        self.network.routes_changed()

    def forget_watch(self, watch: MemoryAliveWatch) -> None:
        with contextlib.suppress(ValueError):
            self.watches.remove(watch)

    def forget_token(self, token: MemoryToken) -> None:
        if token in self.tokens:
            self.tokens.remove(token)
            self.network.liveliness_changed(token.key)

    # --- errors -------------------------------------------------------------------------
    def count_invalid(self, err: PayloadError) -> None:
        self.invalid[err.key] += 1
        self._log_invalid.log(err.key, "dropped %s", err)  # one line per key per interval, with the count

    @property
    def invalid_total(self) -> int:
        return sum(self.invalid.values())

    # --- writes -------------------------------------------------------------------------
    def new_timestamp(self) -> str:
        self._check_open("new_timestamp")
        return f"{self.network.next_ntp()}/{self.zid}"

    def put(
        self,
        key: str,
        msg: BaseModel | bytes,
        *,
        block: bool = False,
        stored_timestamp: str | None = None,
        remote_only: bool = False,
    ) -> str:
        """Publish ``msg`` on ``key``; returns its timestamp (``stored_timestamp`` if given). ``block`` has
        no effect (nothing is dropped here); ``remote_only`` skips this bus's own subscriptions."""
        k = self._key(key, f"put {key!r}")
        check_value(key, msg)
        payload = msg if isinstance(msg, bytes) else encode(msg)
        ts = stored_timestamp if stored_timestamp is not None else self.new_timestamp()
        self.network.deliver(self, k, payload, ts, deleted=False, remote_only=remote_only)
        return ts

    def delete(self, key: str) -> None:
        k = self._key(key, f"delete {key!r}")
        self.network.deliver(self, k, b"", self.new_timestamp(), deleted=True, remote_only=False)

    # --- reads --------------------------------------------------------------------------
    @overload
    def subscribe(
        self, key_expr: Key[M], model: None = None, *, mode: Mode = "latest", include_deletes: bool = False
    ) -> MemorySubscription[M]: ...
    @overload
    def subscribe(
        self, key_expr: str, model: type[M], *, mode: Mode = "latest", include_deletes: bool = False
    ) -> MemorySubscription[M]: ...
    def subscribe(
        self, key_expr: str, model: type[M] | None = None, *, mode: Mode = "latest", include_deletes: bool = False
    ) -> MemorySubscription[M]:
        """Decoded samples under ``key_expr``; the model is the typed key's unless given."""
        k = self._key(key_expr, f"subscribe {key_expr!r}")
        resolved = resolve_model(key_expr, model)
        sub: MemorySubscription[M] = MemorySubscription(self, k, resolved, mode=mode, include_deletes=include_deletes)
        self.streams.append(sub)
        self.network.routes_changed()
        return sub

    def subscribe_raw(self, key_expr: str, *, mode: Mode = "fifo") -> MemoryRawSubscription:
        k = self._key(key_expr, f"subscribe_raw {key_expr!r}")
        sub = MemoryRawSubscription(self, k, mode=mode)
        self.streams.append(sub)
        self.network.routes_changed()
        return sub

    async def query_raw(
        self, selector: str, *, payload: BaseModel | bytes | None = None, timeout_s: float = 1.0
    ) -> list[RawSample | str]:
        """Replies as RawSample, or the error text of a ``reply_err``."""
        key_expr, _, parameters = str(selector).partition("?")
        self._key(key_expr, f"query {selector!r}")
        body = None if payload is None else (payload if isinstance(payload, bytes) else encode(payload))
        q = _PendingQuery(self, key_expr)
        for bus, queryable in self.network.queryables_for(self, key_expr):
            req = MemoryRequest(q, bus, key_expr=key_expr, parameters=parameters, payload=body)
            q.outstanding.add(req)
            bus.loop.call_soon(bus.start_handler, queryable.handler, req)
        if not q.outstanding:
            return []
        self.network.query_started(q)
        try:
            try:
                async with asyncio.timeout(timeout_s):
                    await asyncio.shield(q.done)
            except TimeoutError:
                if q.outstanding:  # as zenoh: the queryables that did not finalise are an error reply
                    q.replies.append(QUERY_TIMEOUT_REPLY)
        finally:
            q.finish()
            self.network.query_ended(q)
        return list(q.replies)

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
        self, selector: str, model: type[M] | None = None, *, payload: BaseModel | bytes | None = None,
        timeout_s: float = 1.0,
    ) -> list[Received[M]]:
        """Decoded replies; invalid ones counted and dropped, error replies logged and dropped."""
        resolved = resolve_model(selector, model)
        raws = await self.query_raw(selector, payload=payload, timeout_s=timeout_s)
        return decode_replies(selector, raws, resolved, self.count_invalid)

    # --- queryables ---------------------------------------------------------------------
    def serve(self, key_expr: str, handler: Handler, *, complete: bool = False) -> None:
        """Answer queries on ``key_expr`` with the coroutine ``handler`` (one task per query)."""
        k = self._key(key_expr, f"serve {key_expr!r}")
        self.queryables.append(_Queryable(k, handler, complete=complete))

    def start_handler(self, handler: Handler, req: MemoryRequest) -> None:
        if self._closed or req not in req._query.outstanding:
            req.finalize()
            return
        task = self.loop.create_task(run_handler(handler, req, count_invalid=self.count_invalid,
                                                 finalize=req.finalize))
        self._handlers.add(task)
        task.add_done_callback(self._handlers.discard)

    # --- liveliness ---------------------------------------------------------------------
    def declare_token(self, key: str) -> MemoryToken:
        k = self._key(key, f"declare_token {key!r}")
        tok = MemoryToken(self, k)
        self.tokens.append(tok)
        self.network.liveliness_changed(k)
        return tok

    async def alive(self, selector: str, *, timeout_s: float = 1.0) -> set[str]:
        """Keys of the liveliness tokens alive now under ``selector`` (answered at once)."""
        k = self._key(selector, f"alive {selector!r}")
        return self.network.alive_for(self, k)

    def watch_alive(self, selector: str, *, history: bool = True) -> MemoryAliveWatch:
        k = self._key(selector, f"watch_alive {selector!r}")
        w = MemoryAliveWatch(self, k, history=history)
        self.watches.append(w)
        return w

    async def wait_alive(self, keys: Iterable[str], *, timeout_s: float) -> None:
        """Return once every key has a live token; BusTimeout naming the missing ones."""
        keys = list(keys)
        await wait_alive(self.watch_alive(self.keys.alive_selector_for(keys)), keys, timeout_s=timeout_s)


if TYPE_CHECKING:
    def _satisfies_protocol(bus: MemoryBus) -> MessageBus:
        return bus


__all__ = [
    "MemoryAliveWatch",
    "MemoryBus",
    "MemoryNetwork",
    "MemoryRawSubscription",
    "MemoryRequest",
    "MemorySubscription",
    "MemoryToken",
]
