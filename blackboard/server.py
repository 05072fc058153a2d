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
- a liveliness token ``fab/<site>/alive/blackboard/<id>``;
- ``fab/<site>/@blackboard/replica/<id>``: the replica protocol (``blackboard.replica``).

Non-acknowledged writes are committed in batches every ``commit_interval_s``.

Replicas: any number of blackboards (each its own id and SQLite file) may serve one site. Every one stores
the plain puts it sees and answers gets (the client takes the newest answer by stored timestamp). A starting
replica first pulls every entry (tombstones included) from the replicas alive, merges them newest-wins, and
only then declares its get/put queryables and its token; it pulls again from a replica whose token appears
later (a restarted peer, a healed partition). Acknowledged puts are decided by one replica, the primary (the
smallest id alive that serves): it checks compare-and-set, stamps, sends the entry to every replica and waits
until each one it knows alive committed it (or its token vanished), then commits it itself and answers. The
others do not answer a client's acknowledged put, so the client gets one answer. A replica that serves refuses
an entry from a larger id (which has not seen it yet): the sender then answers nobody and the client's retry
reaches the primary. Guarantee: **an acknowledged put is committed (fsynced) on every replica alive — by
liveliness, as the primary saw it — when it was answered; with two replicas alive, either may be killed
(kill -9) without losing an acknowledged write.** Not guaranteed: during a partition each side's replica
decides alone (availability over consistency); once the sides see each other again, their entries merge
newest-timestamp-wins, so of two acknowledged writes of one key made on both sides the older is overwritten,
and a compare-and-set does not fence across the partition. The primary's stamps come from its clock: replicas'
clocks must agree to well within a failover's duration (liveliness loss: milliseconds on a closed connection,
zenoh's lease of 10 s on a silent host). A replica that keeps its token but stops answering (a frozen process)
holds acknowledged writes back until it answers or its lease expires.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from blackboard.replica import (
    REQUEST_ADAPTER,
    ReplicaEntry,
    ReplicaReply,
    Replicate,
    Sync,
    chunks,
    missing_acks,
    primary,
    refuses_replicate,
)
from blackboard.store import Entry, Store
from bus.authz import Principal, RateLimitedLog, may_put_acked_under, may_write_acked, payload_matches_key
from bus.bridge import Bus
from bus.keyexpr import is_wildcard
from bus.messages import BlackboardAck, BlackboardPut, BlackboardStats, decode, encode
from bus.protocol import AliveWatch, LivelinessToken, MessageBus, RawSubscription, Request
from bus.samples import RawSample, ts_order
from bus.session import BusSettings
from fabcore.errors import BlackboardError, BusError, KeyExprError, PayloadError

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
    replicate_attempt_s: float = 1.0  # one round of sending an entry to the replicas (retried while one is missing)
    sync_timeout_s: float = 5.0  # how long a starting replica waits for the others' entries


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
        self.peers: set[str] = set()  # the other replicas alive (liveliness)
        self.serving = False  # synced; answering clients' gets and acknowledged puts
        self._key_locks: collections.defaultdict[str, asyncio.Lock] = collections.defaultdict(asyncio.Lock)

    @property
    def is_primary(self) -> bool:
        """Whether this replica decides acknowledged writes now (``blackboard.replica.primary``)."""
        return self.serving and primary(self.settings.server_id, self.peers) == self.settings.server_id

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
        if not self.is_primary:
            self.counts["not_primary"] += 1  # the primary answers; a second answer could contradict it
            return
        put = req.decode(BlackboardPut)
        value = put.value.encode()
        ack_key = req.key_expr  # the writer's own key (or the bare one): replies must intersect the query
        refusal = self._check(put.key, value)
        writer: Principal | None = None
        if refusal is None:
            try:
                writer = self._writer(req.key_expr)
            except KeyExprError as err:
                refusal = str(err)
        if refusal is not None:
            reason = "key is not stored by the blackboard" if refusal == "not_stored" else refusal
            req.reply(ack_key, BlackboardAck(key=put.key, timestamp=put.timestamp, committed=False,
                                             outcome="refused", reason=reason))
            return
        async with self._key_locks[put.key]:  # compare-and-set, replication and commit of one key in turn
            await self._decide(req, put, value, writer)

    def _writer(self, query_key: str) -> Principal | None:
        """The principal an acknowledged put comes from: the last chunk of ``@blackboard/put/<writer>`` (the
        ACL lets only that principal query its key); None for the bare key (no role may query it under the
        ACL: an insecure cell)."""
        parsed = self.keys.parse(query_key)
        if parsed.kind != "blackboard" or parsed.leaf != "put":
            raise KeyExprError(f"{query_key!r} is not an acknowledged-put key")
        return None if parsed.entity is None else Principal.parse(parsed.entity)

    def _may_write(self, writer: Principal, key: str, value: bytes, cur: Entry | None) -> str | None:
        """None if ``writer``'s rights allow this write over the stored ``cur`` (bus/authz.py), else why not."""
        model = self.keys.spec(key).model
        if model is None:
            return f"no model for {key!r}"
        stored = None
        if cur is not None and cur.value is not None:
            with contextlib.suppress(PayloadError):
                stored = decode(key, cur.value, model)
        return may_write_acked(writer, self.keys, key, decode(key, value, model), stored)

    async def _decide(self, req: Request, put: BlackboardPut, value: bytes, writer: Principal | None = None) -> None:
        ack_key = req.key_expr
        cur = self.store.get(put.key)
        # Compare-and-set first: a writer whose version is stale learns that it was fenced off (a typed
        # StaleWrite it can act on), even when the record has since been awarded to someone else and the
        # authorisation below would refuse it; only a write on the current version is checked for rights.
        expected = put.expect
        matches = (expected == "any" or (expected == "absent" and cur is None)
                   or (cur is not None and cur.ts == expected))
        if not matches:
            denied = None if writer is None else may_put_acked_under(writer, self.keys, put.key)
            if denied is not None:  # no right to the key at all: refused, whatever the version
                self.counts["refused"] += 1
                req.reply(ack_key, BlackboardAck(key=put.key, timestamp=put.timestamp, committed=False,
                                                 outcome="refused", reason=denied))
                return
            if cur is not None and cur.value == value:
                # A retry of a write that was committed (its reply was lost): the same bytes are stored.
                req.reply(ack_key, BlackboardAck(key=put.key, timestamp=cur.ts, committed=True))
                return
            self.counts["conflicts"] += 1
            req.reply(ack_key, BlackboardAck(key=put.key, timestamp=put.timestamp, committed=False,
                                             outcome="conflict", current=cur.ts if cur is not None else "",
                                             reason=f"expected {expected}"))
            return
        if writer is not None:
            denied = self._may_write(writer, put.key, value, cur)
            if denied is not None:
                self.counts["refused"] += 1
                self._log_invalid.log(f"{writer.username} {put.key}", "refused %s's acknowledged put of %r: %s",
                                      writer.username, put.key, denied)
                req.reply(ack_key, BlackboardAck(key=put.key, timestamp=put.timestamp, committed=False,
                                                 outcome="refused", reason=denied))
                return
        ts = self._next_ts(cur.ts if cur is not None else None)
        if not await self._replicate([ReplicaEntry(key=put.key, value=put.value, ts=ts)]):
            return  # fenced off by a replica with a smaller id: the client's retry reaches it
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

    # --- replicas -------------------------------------------------------------------
    async def _replicate(self, entries: list[ReplicaEntry]) -> bool:
        """Send ``entries`` to every replica; True once each one alive (liveliness) confirmed their commit (one
        whose token vanishes meanwhile is no longer waited for), False if a replica with a smaller id that serves
        refused them (it is the primary)."""
        me = self.settings.server_id
        body = encode(Replicate(sender=me, entries=entries))
        applied: set[str] = set()
        attempt = 0
        while True:
            attempt += 1
            replies = await self.bus.query_raw(self.keys.all_blackboard_replicas(), payload=body,
                                               timeout_s=self.settings.replicate_attempt_s)
            for r in self._replica_replies(replies):
                if r.outcome == "refused":
                    self.counts["fenced"] += 1
                    log.info("%s is not the primary (%s refused the write: %s); leaving it to %s", me, r.replica,
                             r.reason, r.replica)
                    return False
                if r.outcome == "applied":
                    applied.add(r.replica)
            missing = missing_acks(self.peers, applied)
            if not missing:
                return True
            (log.warning if attempt % 5 == 0 else log.debug)(
                "replication of %s: no commit from %s after %d attempts; retrying while they are alive",
                entries[0].key, ", ".join(sorted(missing)), attempt)

    def _replica_replies(self, replies: Iterable[RawSample | str]) -> list[ReplicaReply]:
        out: list[ReplicaReply] = []
        for r in replies:
            if isinstance(r, str) or r.deleted:
                continue
            try:
                rep = decode(r.key, r.payload, ReplicaReply)
            except PayloadError as err:
                self.bus.count_invalid(err)
                continue
            if rep.replica != self.settings.server_id:
                out.append(rep)
        return out

    def _apply_entries(self, entries: Iterable[ReplicaEntry]) -> int:
        """Merge ``entries`` newest-wins and commit (fsynced); the number that changed the store."""
        changed = 0
        for e in entries:
            if e.value is None:
                if any(c in e.key for c in "*$"):
                    continue
                changed += self.store.apply_delete(e.key, e.ts) == "stored"
                continue
            value = e.value.encode()
            if self._check(e.key, value) is not None:
                continue
            changed += self.store.apply_put(e.key, value, e.ts) == "stored"
        self.store.commit()
        return changed

    async def _pull(self, target: str) -> int:
        """Merge the entries of the replicas under ``target`` (one replica's key, or all of them)."""
        body = encode(Sync(sender=self.settings.server_id))
        replies = await self.bus.query_raw(target, payload=body, timeout_s=self.settings.sync_timeout_s)
        got = [r for r in self._replica_replies(replies) if r.outcome == "entries"]
        changed = self._apply_entries(e for r in got for e in r.entries)
        sources = sorted({r.replica for r in got})
        self.counts["synced"] += changed
        log.info("blackboard %s synced %d entries (%d changed) from %s", self.settings.server_id,
                 sum(len(r.entries) for r in got), changed, ", ".join(sources) or "no other replica")
        return changed

    async def on_replica(self, req: Request) -> None:
        me = self.settings.server_id
        try:
            msg = REQUEST_ADAPTER.validate_json(req.payload or b"")
        except ValidationError as err:
            req.reply_err(f"not a replica request: {err.errors()[0]['msg']}")
            return
        if msg.sender == me:
            return  # our own query reaches our own queryable: no answer
        key = self.keys.blackboard_replica(me)
        if isinstance(msg, Sync):
            entries = (ReplicaEntry(key=k, value=None if e.value is None else e.value.decode(), ts=e.ts)
                       for k, e in self.store.entries())
            for chunk in chunks(entries):
                req.reply(key, ReplicaReply(replica=me, outcome="entries", serving=self.serving, entries=chunk))
            return
        if refuses_replicate(me, serving=self.serving, sender=msg.sender):
            self.counts["refused_replicas"] += 1
            req.reply(key, ReplicaReply(replica=me, outcome="refused", serving=True,
                                        reason=f"{me} serves and is the primary"))
            return
        self._apply_entries(msg.entries)
        self.counts["replicated"] += len(msg.entries)
        req.reply(key, ReplicaReply(replica=me, outcome="applied", serving=self.serving))

    async def _watch_peers(self, watch: AliveWatch, tg: asyncio.TaskGroup) -> None:
        """Keep ``peers`` from the replicas' tokens; pull from one that appears once this replica serves."""
        me = self.settings.server_id
        async for key, alive in watch:
            peer = key.rsplit("/", 1)[-1]
            if peer == me:
                continue
            if not alive:
                self.peers.discard(peer)
                log.info("blackboard %s: replica %s gone (primary now %s)", me, peer, primary(me, self.peers))
                continue
            if peer in self.peers:
                continue
            self.peers.add(peer)
            log.info("blackboard %s: replica %s alive (primary now %s)", me, peer, primary(me, self.peers))
            if self.serving:
                tg.create_task(self._pull_logged(peer))

    async def _pull_logged(self, peer: str) -> None:
        try:
            await self._pull(self.keys.blackboard_replica(peer))
        except BusError as err:
            log.warning("blackboard %s: pull from %s failed: %s", self.settings.server_id, peer, err)

    # --- lifecycle ------------------------------------------------------------------
    async def run(self) -> None:
        """Serve until cancelled or the bus closes. Its subscription and token go when it ends; its
        queryables stay declared until the bus closes (give the blackboard a bus of its own)."""
        sub: RawSubscription = self.bus.subscribe_raw(self.keys.everything(), mode="fifo")
        watch = self.bus.watch_alive(self.keys.all_alive("blackboard"), history=True)
        token: LivelinessToken | None = None
        try:
            async with asyncio.TaskGroup() as tg:
                # Align first: what the other replicas hold (plain puts meanwhile queue in ``sub``; entries an
                # acknowledged put replicates meanwhile reach the replica queryable), then serve.
                self.bus.serve(self.keys.blackboard_replica(self.settings.server_id), self.on_replica)
                tg.create_task(self._watch_peers(watch, tg))
                await self._pull(self.keys.all_blackboard_replicas())
                self.bus.serve(self.keys.everything(), self.on_get, complete=True)
                self.bus.serve(self.keys.all_blackboard_puts(), self.on_acked_put)
                self.bus.serve(self.keys.blackboard_stats(), self.on_stats)
                self.serving = True
                token = self.bus.declare_token(self.keys.alive("blackboard", self.settings.server_id))
                log.info("blackboard %s serving %s (%d keys from %s; replicas alive: %s)", self.settings.server_id,
                         self.keys.everything(), len(self.store), self.settings.db,
                         ", ".join(sorted(self.peers)) or "none")
                self._ready.set()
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
            watch.close()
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
