"""What a microfab component may use of a bus: ``MessageBus`` and the objects it hands out.

Requires: nothing (typing only). Provides the ``typing.Protocol`` classes that the blackboard (client
and server), the plant node and the agents are typed against, so that they run unchanged on the
zenoh bus (``bus.bridge.Bus``, alias ``ZenohBus``) and on the in-process memory bus
(``bus.memory.MemoryBus``); ``tests/contract`` runs the same assertions on both:

- ``MessageBus``: ``keys``; timestamped ``put`` / ``delete``; ``subscribe`` (decoded, "latest" per key
  or "fifo"), ``subscribe_raw``; ``query`` / ``query_raw`` (every matching queryable, returns when all
  finalised their reply or at the timeout); ``serve`` (a coroutine handler per query; its exceptions
  become error replies); liveliness (``declare_token``, ``alive``, ``watch_alive``, ``wait_alive``);
  ``new_timestamp``; invalid-payload accounting (``invalid``, ``count_invalid``, ``invalid_total``);
  ``close``. Every failure is a ``fabcore.errors.BusError`` (``BusClosed`` after ``close``,
  ``KeyExprError`` for a malformed key expression), never a transport's own exception;
- ``Subscription[M]``, ``RawSubscription``, ``AliveWatch``: async iterators over samples and
  liveliness changes;
- ``Request``: a query as a ``serve`` handler sees it; ``Handler``; ``LivelinessToken``.

A typed key (``bus.keys.Key[M]``) gives ``subscribe`` and ``query`` their model; a model passed as well
must be the key's (TypeError otherwise), and ``put`` refuses a model other than the key's.
"""

from __future__ import annotations

import collections
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from typing import Literal, Protocol, TypeVar, overload

from pydantic import BaseModel

from bus.keys import Key, Keys
from bus.samples import RawSample, Received
from fabcore.errors import PayloadError

M = TypeVar("M", bound=BaseModel)
Mode = Literal["latest", "fifo"]


class Subscription(Protocol[M]):
    """``async for msg in sub`` / ``await sub.next(timeout_s)``: validated ``Received[M]``; ends
    (StopAsyncIteration) once closed, by ``close`` or by its bus closing."""

    key_expr: str
    superseded: int  # "latest": samples replaced by a newer one of the same key before being read

    @property
    def received(self) -> int:
        """Samples queued so far ("latest": superseded ones included)."""
        ...

    def pending(self) -> int:
        """Samples ready for the consumer."""
        ...

    def pop_nowait(self) -> Received[M] | None:
        """The next value if one is already here, else None (never waits)."""
        ...

    def close(self) -> None: ...

    def __aiter__(self) -> AsyncIterator[Received[M]]: ...

    async def __anext__(self) -> Received[M]: ...

    async def next(self, timeout_s: float | None = None) -> Received[M]:
        """The next value; ``fabcore.errors.BusTimeout`` after ``timeout_s``."""
        ...


class RawSubscription(Protocol):
    """Samples as bytes, deletes included, nothing decoded."""

    key_expr: str

    @property
    def received(self) -> int: ...

    def pending(self) -> int: ...

    def close(self) -> None: ...

    def pop_raw(self) -> RawSample | None:
        """The next sample without waiting (None when nothing is pending)."""
        ...

    async def next_raw(self) -> RawSample:
        """Wait for the next sample; StopAsyncIteration when closed."""
        ...

    def __aiter__(self) -> AsyncIterator[RawSample]: ...

    async def __anext__(self) -> RawSample: ...


class AliveWatch(Protocol):
    """``async for key, alive in watch``: liveliness tokens appearing (True) and vanishing (False)."""

    def __aiter__(self) -> AsyncIterator[tuple[str, bool]]: ...

    async def __anext__(self) -> tuple[str, bool]: ...

    def pop_nowait(self) -> tuple[str, bool] | None:
        """The next change if one is already here, else None (never waits)."""
        ...

    def close(self) -> None: ...


class LivelinessToken(Protocol):
    def undeclare(self) -> None:
        """Withdraw the token (idempotent): watchers see it vanish."""
        ...


class Request(Protocol):
    """A query as a ``serve`` handler sees it: the query's key expression (not the queryable's), its
    selector parameters (the text after ``?``) and payload; answered with any number of ``reply`` /
    ``reply_delete`` / ``reply_err``. The reply's key must intersect the query's key expression."""

    @property
    def key_expr(self) -> str: ...

    @property
    def parameters(self) -> str: ...

    @property
    def payload(self) -> bytes | None: ...

    def decode(self, model: type[M]) -> M:
        """The query's payload validated; PayloadError (answered with an error reply) if invalid."""
        ...

    def reply(self, key: str, msg: BaseModel | bytes, *, timestamp: str | None = None) -> None:
        """Reply with a value; ``timestamp`` (a stored write's) travels with it and becomes the
        reply's ``timestamp`` at the querier."""
        ...

    def reply_delete(self, key: str) -> None: ...

    def reply_err(self, reason: str) -> None: ...


Handler = Callable[[Request], Awaitable[None]]


class MessageBus(Protocol):
    """A bus bound to one site and one event loop (see the module docstring)."""

    @property
    def keys(self) -> Keys: ...

    @property
    def invalid(self) -> collections.Counter[str]:
        """Invalid payloads dropped, by key."""
        ...

    @property
    def invalid_total(self) -> int: ...

    def count_invalid(self, err: PayloadError) -> None:
        """Count and log a payload that failed validation."""
        ...

    def new_timestamp(self) -> str:
        """A fresh timestamp ``<ntp64>/<id hex>``, greater than every one this bus made before."""
        ...

    # --- writes ---------------------------------------------------------------------
    def put(
        self,
        key: str,
        msg: BaseModel | bytes,
        *,
        block: bool = False,
        stored_timestamp: str | None = None,
        remote_only: bool = False,
    ) -> str:
        """Publish ``msg`` (JSON) on ``key`` with a fresh timestamp, or with ``stored_timestamp`` (a
        committed write re-published: subscribers see it as the sample's timestamp); returns the
        timestamp. ``block``: wait for room under congestion instead of dropping (state streams drop);
        ``remote_only``: not delivered to this bus's own subscriptions."""
        ...

    def delete(self, key: str) -> None:
        """A timestamped delete of ``key``."""
        ...

    # --- reads ----------------------------------------------------------------------
    @overload
    def subscribe(
        self, key_expr: Key[M], model: None = None, *, mode: Mode = "latest", include_deletes: bool = False
    ) -> Subscription[M]: ...
    @overload
    def subscribe(
        self, key_expr: str, model: type[M], *, mode: Mode = "latest", include_deletes: bool = False
    ) -> Subscription[M]: ...
    def subscribe(
        self, key_expr: str, model: type[M] | None = None, *, mode: Mode = "latest", include_deletes: bool = False
    ) -> Subscription[M]:
        """Decoded samples under ``key_expr``: "latest" keeps the newest per key, "fifo" every one."""
        ...

    def subscribe_raw(self, key_expr: str, *, mode: Mode = "fifo") -> RawSubscription: ...

    async def query_raw(
        self, selector: str, *, payload: BaseModel | bytes | None = None, timeout_s: float = 1.0
    ) -> list[RawSample | str]:
        """Replies of every queryable matching ``selector`` (``key_expr[?parameters]``), as RawSample, or
        the error text of a ``reply_err``; returns when every queryable finalised its reply, or at
        ``timeout_s`` with what came and one or more error replies "Timeout"."""
        ...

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
        ...

    # --- queryables -----------------------------------------------------------------
    def serve(self, key_expr: str, handler: Handler, *, complete: bool = False) -> None:
        """Answer queries on ``key_expr`` with the coroutine ``handler`` (one task per query)."""
        ...

    # --- liveliness -----------------------------------------------------------------
    def declare_token(self, key: str) -> LivelinessToken: ...

    async def alive(self, selector: str, *, timeout_s: float = 1.0) -> set[str]:
        """Keys of the liveliness tokens alive now under ``selector``. zenoh (1.10, through a router) may
        miss a token that appeared a few milliseconds ago: ``watch_alive`` / ``wait_alive`` are the
        reliable way to wait for one."""
        ...

    def watch_alive(self, selector: str, *, history: bool = True) -> AliveWatch:
        """Tokens appearing and vanishing under ``selector``; ``history`` replays the live ones first."""
        ...

    async def wait_alive(self, keys: Iterable[str], *, timeout_s: float) -> None:
        """Return once every key has a live token; ``BusTimeout`` naming the missing ones."""
        ...

    async def close(self) -> None:
        """Close subscriptions, queryables and tokens (idempotent); every later call raises BusClosed."""
        ...


__all__ = [
    "AliveWatch",
    "Handler",
    "LivelinessToken",
    "MessageBus",
    "Mode",
    "RawSubscription",
    "Request",
    "Subscription",
]
