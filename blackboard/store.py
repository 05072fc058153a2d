"""The blackboard's storage: latest value per key, ordered by zenoh timestamps, in SQLite (WAL).

Requires: a database path (or ``None``: SQLite's ``:memory:``, nothing survives the process — what
the in-process blackboard of ``blackboard.memory`` uses). Provides ``Store``:
``apply_put`` / ``apply_delete`` (last writer wins by timestamp, never an older value over a
newer one; deletes leave a tombstone so a late older put cannot resurrect the key),
``entries`` (all of them, tombstones included: a replica's sync), ``commit`` (one transaction for everything
applied since the last commit, fsynced: ``synchronous=FULL``), and ``match`` (the live entries under a key
expression).

Everything is kept in memory too, so gets never touch the disk; SQLite is the durable log.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from bus.keyexpr import is_wildcard
from bus.keyexpr import key_expr as key_expr_of
from bus.samples import ts_order
from fabcore.errors import BlackboardError

Outcome = Literal["stored", "stale"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS kv (
    key TEXT PRIMARY KEY,
    value BLOB,            -- NULL: deleted (tombstone)
    ts TEXT NOT NULL       -- zenoh timestamp '<ntp64>/<id hex>' of the winning write
)
"""


@dataclass(frozen=True, slots=True)
class Entry:
    value: bytes | None
    ts: str
    order: tuple[int, str]


class Store:
    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._mem: dict[str, Entry] = {}
        self._dirty: set[str] = set()
        try:
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(path) if path else ":memory:", isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute(_SCHEMA)
            for key, value, ts in self._db.execute("SELECT key, value, ts FROM kv"):
                self._mem[key] = Entry(value, ts, ts_order(ts))
        except sqlite3.Error as err:
            raise BlackboardError(f"cannot open blackboard database {path}: {err}") from None

    def __len__(self) -> int:
        return sum(1 for e in self._mem.values() if e.value is not None)

    @property
    def dirty(self) -> bool:
        return bool(self._dirty)

    def _newer(self, key: str, order: tuple[int, str]) -> bool:
        cur = self._mem.get(key)
        return cur is None or order > cur.order

    def apply_put(self, key: str, value: bytes, ts: str) -> Outcome:
        order = ts_order(ts)
        if not self._newer(key, order):
            return "stale"
        self._mem[key] = Entry(value, ts, order)
        self._dirty.add(key)
        return "stored"

    def apply_delete(self, key: str, ts: str) -> Outcome:
        order = ts_order(ts)
        if not self._newer(key, order):
            return "stale"
        self._mem[key] = Entry(None, ts, order)
        self._dirty.add(key)
        return "stored"

    def commit(self) -> None:
        """Write every entry changed since the last commit in one fsynced transaction."""
        if not self._dirty:
            return
        rows = [(k, self._mem[k].value, self._mem[k].ts) for k in self._dirty]
        try:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.executemany("INSERT OR REPLACE INTO kv (key, value, ts) VALUES (?, ?, ?)", rows)
            self._db.execute("COMMIT")
        except sqlite3.Error as err:
            self._db.execute("ROLLBACK")
            raise BlackboardError(f"commit to {self.path} failed: {err}") from None
        self._dirty.clear()

    def entries(self) -> list[tuple[str, Entry]]:
        """Every entry, tombstones included (what a replica hands a starting one)."""
        return list(self._mem.items())

    def get(self, key: str) -> Entry | None:
        e = self._mem.get(key)
        return e if e is not None and e.value is not None else None

    def match(self, key_expr: str) -> list[tuple[str, Entry]]:
        """Live entries whose key intersects ``key_expr`` (a concrete key or a wildcard); KeyExprError
        for a malformed expression."""
        if not is_wildcard(key_expr):
            e = self.get(key_expr)
            return [(key_expr, e)] if e is not None else []
        ke = key_expr_of(key_expr)
        return [(k, e) for k, e in self._mem.items() if e.value is not None and ke.intersects(k)]

    def close(self) -> None:
        try:
            self.commit()
        finally:
            self._db.close()
