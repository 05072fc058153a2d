"""What a subscription, a query or a queryable hands to its consumer, whatever the bus.

Requires: nothing but pydantic (no zenoh: the memory bus uses these too). Provides ``RawSample``
(key, payload bytes, timestamp, delete flag), ``Received[M]`` (the same, decoded), ``ts_order`` (the
sort key of a timestamp string) and the ``ts=`` attachment prefix a stored write's timestamp rides in.

Timestamps are zenoh's string form ``<ntp64>/<id hex>``: the NTP64 time (seconds since the UNIX epoch
in the high 32 bits, the fraction in the low 32) of the writer's hybrid logical clock, then the id of
the session that made it. ``ts_order`` orders them by time, then by id (zero-padded to 32 digits).
"""

from __future__ import annotations

from typing import Generic, TypeVar

from pydantic import BaseModel

from fabcore.errors import BusError

M = TypeVar("M", bound=BaseModel)

TS_ATTACHMENT_PREFIX = b"ts="


def ts_order(ts: str) -> tuple[int, str]:
    """Sort key of a zenoh timestamp string ``<ntp64>/<id hex>``: time first, then the id."""
    time_part, _, id_part = ts.partition("/")
    return (int(time_part), id_part.rjust(32, "0"))


class _Stamped:
    """Key, delete flag and timestamp of a sample or reply. A zenoh bus may hand over its native
    timestamp object (``native_ts``); its string form (``<ntp64>/<id>``) is made on first use, since
    most consumers never read it. A stored value's timestamp (``timestamp``) wins over the native one."""

    __slots__ = ("_native_ts", "_ts", "deleted", "key")

    def __init__(self, key: str, timestamp: str | None, deleted: bool, native_ts: object | None) -> None:
        self.key = key
        self.deleted = deleted
        self._ts = timestamp
        self._native_ts = native_ts

    @property
    def timestamp(self) -> str | None:
        if self._ts is None and self._native_ts is not None:
            self._ts = str(self._native_ts)
        return self._ts


class RawSample(_Stamped):
    """What a raw subscriber or a query keeps of a sample: key, payload bytes, timestamp, kind."""

    __slots__ = ("payload",)

    def __init__(
        self,
        key: str,
        payload: bytes,
        timestamp: str | None = None,
        deleted: bool = False,
        *,
        zenoh_ts: object | None = None,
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
        zenoh_ts: object | None = None,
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


__all__ = ["TS_ATTACHMENT_PREFIX", "RawSample", "Received", "ts_order"]
