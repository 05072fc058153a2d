"""The replica protocol between blackboards: who decides acknowledged writes, replication, sync.

Requires: nothing (pydantic models and pure functions; ``blackboard.server`` wires them to the bus).
Provides the messages replicas exchange on ``fab/<site>/@blackboard/replica/<id>`` (a queryable each
replica declares and only replicas may query, ``bus.authz``) and the rules they follow:

- ``primary``: of the replicas that serve (synced and answering clients), the one with the smallest id
  among those a replica knows alive (liveliness ``alive/blackboard/*``) decides acknowledged writes;
- ``Replicate``: the primary sends a committed-to-be entry (value and its stamp, or a tombstone) to
  every replica before it commits it itself and answers the client; ``refuses_replicate`` is the fence:
  a serving replica refuses a ``Replicate`` from a larger id (it is the primary itself, the sender has not
  yet seen it), so the sender does not answer its client — which retries and reaches the real primary;
- ``Sync``: a (re)starting replica pulls every entry, tombstones included, from the others before it
  serves; a replica pulls again from a peer whose token appears (a healed partition, a restarted peer).
  Entries merge newest-timestamp-wins (``Store.apply_put``), so pulls commute.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Annotated, Literal

from pydantic import Field, TypeAdapter

from bus.messages import Id, Message

SYNC_CHUNK_BYTES = 1 << 20  # a sync answer is split into replies of about this size


class ReplicaEntry(Message):
    """One stored entry: ``value`` the stored JSON text, None for a tombstone; ``ts`` its stored timestamp."""

    key: str
    value: str | None
    ts: str = Field(pattern=r"^[0-9]{1,20}/[0-9a-fA-F]{1,32}$")


class Replicate(Message):
    kind: Literal["replicate"] = "replicate"
    sender: Id
    entries: list[ReplicaEntry]


class Sync(Message):
    kind: Literal["sync"] = "sync"
    sender: Id


ReplicaRequest = Annotated[Replicate | Sync, Field(discriminator="kind")]
REQUEST_ADAPTER: TypeAdapter[Replicate | Sync] = TypeAdapter(ReplicaRequest)


class ReplicaReply(Message):
    """``applied``: the entries are committed (fsynced) on ``replica``; ``refused``: not applied (``reason``);
    ``entries``: one chunk of a sync answer. ``serving``: whether ``replica`` answers clients yet."""

    replica: Id
    outcome: Literal["applied", "refused", "entries"]
    serving: bool
    entries: list[ReplicaEntry] = Field(default_factory=list)
    reason: str = ""


def primary(self_id: str, peers: Iterable[str]) -> str:
    """The replica that decides acknowledged writes as ``self_id`` sees it: the smallest id alive."""
    return min((self_id, *peers))


def refuses_replicate(self_id: str, *, serving: bool, sender: str) -> bool:
    """True if a replica must refuse a ``Replicate`` from ``sender``: it serves and has the smaller id, so it is
    the primary and the sender only believes it is one (it has not seen this replica's token yet)."""
    return serving and sender != self_id and self_id < sender


def missing_acks(required: Iterable[str], applied: Iterable[str]) -> set[str]:
    """The replicas in ``required`` (alive, by liveliness) that have not confirmed an entry."""
    return set(required) - set(applied)


def chunks(entries: Iterable[ReplicaEntry], *, max_bytes: int = SYNC_CHUNK_BYTES) -> Iterator[list[ReplicaEntry]]:
    """``entries`` in lists of about ``max_bytes`` of keys and values each (at least one entry per list; no
    empty list, but one empty list if there are no entries, so every sync is answered)."""
    out: list[ReplicaEntry] = []
    size = 0
    for e in entries:
        n = len(e.key) + len(e.ts) + (len(e.value) if e.value is not None else 0)
        if out and size + n > max_bytes:
            yield out
            out, size = [], 0
        out.append(e)
        size += n
    yield out


__all__ = ["REQUEST_ADAPTER", "ReplicaEntry", "ReplicaReply", "Replicate", "Sync", "chunks", "missing_acks",
           "primary", "refuses_replicate"]
