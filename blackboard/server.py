"""The blackboard process: a durable zenoh storage of ``fab/<site>/**``.

Requires: a bus (any ``bus.protocol.MessageBus``: the zenoh bus in its own process, or the
memory bus in-process, see ``blackboard.memory``) and a ``Store``. Provides, on the bus:

- a subscriber on ``fab/<site>/**`` that keeps the latest value of every *stored* key,
  validated against its model (both from ``Keys.spec``: one table); invalid payloads are counted by
  reason, logged with their key, and dropped; puts on wildcard keys are refused;
- a queryable on ``fab/<site>/**`` answering ``get`` on any key expression with the stored
  values (the stored timestamp rides along as a ``ts=`` attachment), so
  ``zenoh get -s 'fab/demo/**'`` lists the blackboard;
- ``fab/<site>/@blackboard/put``: acknowledged puts — the reply comes only after the
  value is committed to SQLite; the committed value is then re-published to subscribers. The
  blackboard stamps acknowledged writes itself (always newer than what it stores) and honours
  compare-and-set (``BlackboardPut.expect``: "any", "absent", or the stored version the writer
  read); a conflict is answered with the stored version. Plain puts stamped more than
  ``MAX_FUTURE_S`` ahead of its clock are refused;
- a get of one stored key that holds no value is answered with a delete ("known absent"), so
  readers can tell an absent record from an unavailable blackboard;
- ``fab/<site>/@blackboard/stats``: counters (``BlackboardStats``);
- a liveliness token ``fab/<site>/alive/blackboard/<id>``.

Non-acknowledged writes are committed in batches every ``commit_interval_s``.
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import logging
from dataclasses import dataclass
from pathlib import Path

from blackboard.store import Store
from bus.authz import RateLimitedLog, payload_matches_key
from bus.bridge import Bus
from bus.keyexpr import is_wildcard
from bus.messages import BlackboardAck, BlackboardPut, BlackboardStats, decode
from bus.protocol import LivelinessToken, MessageBus, RawSubscription, Request
from bus.samples import RawSample, ts_order
from bus.session import BusSettings
from fabcore.errors import BlackboardError, KeyExprError, PayloadError

log = logging.getLogger("microfab.blackboard")

MAX_VALUE_BYTES = 512 * 1024
MAX_FUTURE_S = 2.0  # a plain put stamped further ahead of the blackboard's clock is refused
INVALID_LOG_INTERVAL_S = 10.0  # a refused write is logged once per key per interval (with the count held back)
PUT_BATCH = 64  # plain puts applied between two turns of the event loop (queries are served in between)
MAX_BACKLOG = 20_000  # pending plain puts beyond which the backlog is coalesced (newest per key)


@dataclass(frozen=True, kw_only=True)
class BlackboardSettings:
    bus: BusSettings
    db: Path | None
    server_id: str = "bb"
    commit_interval_s: float = 0.02


class BlackboardServer:
    def __init__(self, bus: MessageBus, store: Store, *, settings: BlackboardSettings) -> None:
        self.bus = bus
        self.store = store
        self.settings = settings
        self.keys = bus.keys
        self.counts: collections.Counter[str] = collections.Counter()
        self.invalid_by_reason: collections.Counter[str] = collections.Counter()
        self._log_invalid = RateLimitedLog(log, interval_s=INVALID_LOG_INTERVAL_S)  # one line per key per interval
        self._ready = asyncio.Event()

    async def wait_ready(self) -> None:
        await self._ready.wait()

    # --- validation -----------------------------------------------------------------
    def _invalid(self, key: str, category: str, reason: str) -> None:
        self.counts["invalid"] += 1
        self.invalid_by_reason[category] += 1
        self._log_invalid.log(key, "dropped write to %r (%s): %s", key, category, reason)

    def _check(self, key: str, value: bytes) -> str | None:
        """None if ``value`` may be stored under ``key``; else the category of the refusal."""
        if any(c in key for c in "*$"):
            self.counts["refused"] += 1
            self._invalid(key, "wildcard_key", "puts on wildcard key expressions are refused")
            return "wildcard_key"
        try:
            spec = self.keys.spec(key)
        except KeyExprError as err:
            self._invalid(key, "unknown_key", str(err))
            return "unknown_key"
        if not spec.stored:
            return "not_stored"
        if len(value) > MAX_VALUE_BYTES:
            self._invalid(key, "too_large", f"{len(value)} bytes > {MAX_VALUE_BYTES}")
            return "too_large"
        model = spec.model
        if model is None:
            self._invalid(key, "unknown_key", "no model for this key")
            return "unknown_key"
        try:
            msg = decode(key, value, model)
        except PayloadError as err:
            category = "not_json" if err.reason.startswith("not JSON") else "schema"
            self._invalid(key, category, err.reason)
            return category
        lie = payload_matches_key(key, msg)
        if lie is not None:  # a payload naming another id than its key (a posture of R1 under R2's key)
            self._invalid(key, "id_mismatch", lie)
            return "id_mismatch"
        return None

    # --- the three entry points ----------------------------------------------------
    def on_sample(self, raw: RawSample) -> None:
        if raw.timestamp is None:
            self._invalid(raw.key, "no_timestamp", "sample carries no timestamp")
            return
        if raw.deleted:
            if any(c in raw.key for c in "*$"):
                self.counts["refused"] += 1
                return
            if self.store.apply_delete(raw.key, raw.timestamp) == "stored":
                self.counts["deletes"] += 1
            else:
                self.counts["stale"] += 1
            return
        refusal = self._check(raw.key, raw.payload)
        if refusal is not None:
            return
        if self._from_the_future(raw.timestamp):
            self.counts["refused"] += 1
            self._invalid(raw.key, "future_timestamp", f"timestamp {raw.timestamp} is more than "
                                                       f"{MAX_FUTURE_S} s ahead of the blackboard's clock")
            return
        if self.store.apply_put(raw.key, raw.payload, raw.timestamp) == "stored":
            self.counts["puts"] += 1
        else:
            self.counts["stale"] += 1

    async def on_get(self, req: Request) -> None:
        self.counts["gets"] += 1
        found = self.store.match(req.key_expr)
        for key, entry in found:
            assert entry.value is not None
            req.reply(key, entry.value, timestamp=entry.ts)
        if not found and not is_wildcard(req.key_expr) and self._stores(req.key_expr):
            # "Known absent": a get of one stored key that holds no value is answered with a delete, so a
            # reader can tell an absent record from a blackboard that did not answer.
            req.reply_delete(req.key_expr)

    def _stores(self, key: str) -> bool:
        try:
            return self.keys.spec(key).stored
        except KeyExprError:
            return False

    def _next_ts(self, current: str | None) -> str:
        """A fresh timestamp of this blackboard, newer than ``current`` (the stored version) in any case."""
        ts = self.bus.new_timestamp()
        if current is not None and ts_order(ts) <= ts_order(current):
            _, _, ident = ts.partition("/")
            ts = f"{ts_order(current)[0] + 1}/{ident}"
        return ts

    def _from_the_future(self, ts: str) -> bool:
        ahead = ts_order(ts)[0] - ts_order(self.bus.new_timestamp())[0]
        return ahead > MAX_FUTURE_S * 2**32

    async def on_acked_put(self, req: Request) -> None:
        """Commit, then reply, then re-publish. The blackboard stamps the value itself (newer than what it
        stores: no writer can freeze a record with a far-future timestamp) and honours compare-and-set."""
        put = req.decode(BlackboardPut)
        value = put.value.encode()
        ack_key = self.keys.blackboard_put()
        refusal = self._check(put.key, value)
        if refusal is not None:
            reason = "key is not stored by the blackboard" if refusal == "not_stored" else refusal
            req.reply(ack_key, BlackboardAck(key=put.key, timestamp=put.timestamp, committed=False,
                                             outcome="refused", reason=reason))
            return
        cur = self.store.get(put.key)
        expected = put.expect
        matches = (expected == "any" or (expected == "absent" and cur is None)
                   or (cur is not None and cur.ts == expected))
        if not matches:
            if cur is not None and cur.value == value:
                # A retry of a write that was committed (its reply was lost): the same bytes are stored.
                req.reply(ack_key, BlackboardAck(key=put.key, timestamp=cur.ts, committed=True))
                return
            self.counts["conflicts"] += 1
            req.reply(ack_key, BlackboardAck(key=put.key, timestamp=put.timestamp, committed=False,
                                             outcome="conflict", current=cur.ts if cur is not None else "",
                                             reason=f"expected {expected}"))
            return
        ts = self._next_ts(cur.ts if cur is not None else None)
        self.store.apply_put(put.key, value, ts)
        self.store.commit()
        self.counts["acked_puts"] += 1
        req.reply(ack_key, BlackboardAck(key=put.key, timestamp=ts, committed=True))
        self.bus.put(put.key, value, stored_timestamp=ts, remote_only=True)

    async def on_stats(self, req: Request) -> None:
        req.reply(self.keys.blackboard_stats(), self.stats())

    def stats(self) -> BlackboardStats:
        c = self.counts
        return BlackboardStats(
            keys=len(self.store), puts=c["puts"], acked_puts=c["acked_puts"], deletes=c["deletes"],
            invalid=c["invalid"], invalid_by_reason=dict(self.invalid_by_reason), stale=c["stale"],
            refused=c["refused"], gets=c["gets"], conflicts=c["conflicts"], coalesced=c["coalesced"],
        )

    # --- lifecycle ------------------------------------------------------------------
    async def run(self) -> None:
        """Serve until cancelled or the bus closes. Its subscription and token go when it ends; its
        queryables stay declared until the bus closes (give the blackboard a bus of its own)."""
        sub: RawSubscription = self.bus.subscribe_raw(self.keys.everything(), mode="fifo")
        token: LivelinessToken | None = None
        try:
            self.bus.serve(self.keys.everything(), self.on_get, complete=True)
            self.bus.serve(self.keys.blackboard_put(), self.on_acked_put)
            self.bus.serve(self.keys.blackboard_stats(), self.on_stats)
            token = self.bus.declare_token(self.keys.alive("blackboard", self.settings.server_id))
            log.info("blackboard %s serving %s (%d keys from %s)", self.settings.server_id,
                     self.keys.everything(), len(self.store), self.settings.db)
            self._ready.set()
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._committer())
                while True:
                    try:
                        raw = await sub.next_raw()
                    except StopAsyncIteration:
                        break
                    for sample in self._batch(sub, raw):
                        self.on_sample(sample)
                    # Fair scheduling: acknowledged puts, gets and stats (query handlers) run between batches of
                    # plain puts, so a flood of plain puts delays them by one batch at most.
                    await asyncio.sleep(0)
                raise _Stopped  # ends the committer
        except* _Stopped:
            pass
        finally:
            sub.close()
            if token is not None:
                token.undeclare()

    def _batch(self, sub: RawSubscription, first: RawSample) -> list[RawSample]:
        """``first`` and up to ``PUT_BATCH - 1`` more pending samples. A backlog beyond ``MAX_BACKLOG`` (a flood)
        is coalesced: of its samples on one key only the newest by timestamp is kept (the store keeps the newest
        anyway), so memory and work stay bounded by the number of keys."""
        batch = [first]
        while len(batch) < PUT_BATCH and (nxt := sub.pop_raw()) is not None:
            batch.append(nxt)
        if sub.pending() <= MAX_BACKLOG:
            return batch
        newest: dict[str, RawSample] = {}
        n = 0
        for r in itertools.chain(batch, iter(sub.pop_raw, None)):
            n += 1
            cur = newest.get(r.key)
            if cur is None or (r.timestamp is not None and (cur.timestamp is None or
                                                            ts_order(r.timestamp) >= ts_order(cur.timestamp))):
                newest[r.key] = r
        self.counts["coalesced"] += n - len(newest)
        log.warning("plain-put backlog of %d samples coalesced to the newest of each of %d keys", n, len(newest))
        return list(newest.values())

    async def _committer(self) -> None:
        while True:
            await asyncio.sleep(self.settings.commit_interval_s)
            try:
                self.store.commit()
            except BlackboardError:
                log.exception("batch commit failed; will retry")


class _Stopped(Exception):
    """Raised inside the task group to end the committer when the bus closed."""


async def serve_blackboard(settings: BlackboardSettings) -> int:
    store = Store(settings.db)
    try:
        async with Bus.open(settings.bus) as bus:
            await BlackboardServer(bus, store, settings=settings).run()
    finally:
        store.close()
    return 0


__all__ = ["BlackboardServer", "BlackboardSettings", "serve_blackboard"]
