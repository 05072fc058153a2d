"""Runs recorded in MCAP, replayed onto a bus, and reported from a recording.

Requires: the ``mcap`` package (PyPI), a ``bus.protocol.MessageBus`` (the zenoh bus or the memory bus), the
wire models (``bus.messages``: their JSON Schemas go into the file) and, for the report, ``deploy.rundir``
and ``deploy.report``. Provides:

- ``McapRecorder(bus, path)``: ``await start()`` / ``await stop(processes=...)`` — every sample under
  ``fab/<site>/**`` (puts and deletes) and every liveliness change under ``fab/<site>/alive/**``, each with
  its timestamps, written as it arrives. Usable in-process next to other work on the same loop (this is
  how ``microfab run`` writes ``run.mcap``) and by ``microfab record``.
- ``read_recording(path)``: the samples back, in log-time order, with the recording's metadata.
- ``replay(bus, path, speed=...)``: publish a recording back onto a bus, paced on the recorded times.
- ``recording_to_run_dir(path, out)``: the run directory (``deploy.rundir``) a recording stands for, so
  ``microfab report run.mcap`` is the same report as ``microfab report RUN_DIR``.
- ``render_recording(path, out)`` / ``render_main``: ``microfab render FILE.mcap --out DIR``, the recorded run
  rendered in MuJoCo (robots at their recorded postures, clock and tasks written on every frame);
- ``build_subcommands``: ``microfab record``, ``microfab replay`` and ``microfab report FILE.mcap``.

The file (``FORMAT``, version ``FORMAT_VERSION``)::

    channel topic   = the zenoh key (fab/<site>/robot/R1/posture, ...)
    channel metadata {"microfab.kind": "put" | "delete" | "liveliness"}
    message_encoding "json" (a put's payload as published; a delete: empty; liveliness: {"alive": bool})
    schema          "microfab.<Model>", encoding "jsonschema", the pydantic model's JSON Schema
                    (events: the Event union's; keys without a model: no schema)
    log_time        wall-clock ns at which the recorder received the sample (snapshot: the recorder's start)
    publish_time    the sample's zenoh timestamp (its NTP64 time, in ns); log_time when it had none
    metadata        "microfab.recording": format, format_version, site, started_ns, stopped_ns, messages
                    "microfab.processes": {process name: exit code or "null"} (when the recorder was told)

With ``snapshot`` (default) the recorder first asks the blackboard for every stored key, so a recording
started on a running cell still holds the scenario, the tasks and the current states.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import struct
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal, TypeVar

from pydantic import BaseModel, ValidationError

from bus.authz import stored_selectors
from bus.messages import (
    EVENT_ADAPTER,
    PREDICTION_STANDING_STILL,
    OrderState,
    Posture,
    PredictionMsg,
    RobotCmd,
    TaskRecord,
)
from bus.protocol import AliveWatch, MessageBus, RawSubscription
from bus.samples import RawSample
from fabcore.errors import KeyExprError, MicrofabError
from fabcore.scenario import Scenario

log = logging.getLogger("microfab.record")

FORMAT = "microfab-mcap"
FORMAT_VERSION = "1"
KIND_META = "microfab.kind"
RECORDING_META = "microfab.recording"
PROCESSES_META = "microfab.processes"
SampleKind = Literal["put", "delete", "liveliness"]
BaseModelT = TypeVar("BaseModelT", bound=BaseModel)
_NS_PER_S = 1_000_000_000
_LIVELINESS_SCHEMA: dict[str, object] = {
    "title": "Liveliness", "type": "object", "additionalProperties": False, "required": ["alive"],
    "properties": {"alive": {"type": "boolean", "description": "true: the token appeared; false: it vanished"}},
}


class RecordingError(MicrofabError):
    """A recording that cannot be written, read or replayed (not MCAP, not microfab's, unreadable)."""


def ntp64_to_ns(ts: str | None) -> int | None:
    """The time of a zenoh timestamp string ``<ntp64>/<id hex>`` in UNIX ns (None for no/malformed stamp)."""
    if not ts:
        return None
    head = ts.partition("/")[0]
    try:
        ntp = int(head)
    except ValueError:
        return None
    seconds, frac = ntp >> 32, ntp & 0xFFFF_FFFF
    return seconds * _NS_PER_S + ((frac * _NS_PER_S) >> 32)


@dataclass(frozen=True, kw_only=True)
class RecorderParams:
    """``snapshot``: start with the blackboard's stored keys (a get of ``fab/<site>/**``), waiting at most
    ``snapshot_timeout_s``; ``liveliness``: record tokens appearing and vanishing; ``chunk_size``: MCAP chunk
    bytes (compressed with zstd)."""

    snapshot: bool = True
    snapshot_timeout_s: float = 3.0
    liveliness: bool = True
    chunk_size: int = 1 << 20


@dataclass(frozen=True, kw_only=True)
class RecordingSummary:
    path: Path
    messages: int
    snapshot: int
    started_ns: int
    stopped_ns: int


class McapRecorder:
    """Every key of ``bus``'s site into an MCAP file (see the module docstring).

    Requires: an open bus; ``start`` and ``stop`` on the bus's loop. Provides: ``messages`` (written so far),
    ``start``, ``stop`` (idempotent; drains what the subscription already holds, writes the metadata and
    closes the file). The file is complete only after ``stop``."""

    def __init__(self, bus: MessageBus, path: Path | str, *, params: RecorderParams | None = None) -> None:
        self.bus = bus
        self.path = Path(path)
        self.params = params or RecorderParams()
        self.messages = 0
        self.snapshot = 0
        self._fh: IO[bytes] | None = None
        self._writer: object | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, SampleKind], int] = {}
        self._sequence: dict[int, int] = {}
        self._sub: RawSubscription | None = None
        self._watch: AliveWatch | None = None
        self._task: asyncio.Task[None] | None = None
        self._started_ns = 0
        self._stopped = False

    # --- lifecycle ------------------------------------------------------------------------------------------
    async def start(self) -> None:
        """Open the file, subscribe, take the snapshot, and record in a task until ``stop``."""
        from mcap.writer import CompressionType, Writer

        if self._writer is not None:
            raise RecordingError(f"{self.path}: the recorder is already started")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._fh = self.path.open("wb")
        except OSError as err:
            raise RecordingError(f"cannot write {self.path}: {err.strerror}") from None
        writer = Writer(self._fh, chunk_size=self.params.chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"{FORMAT}/{FORMAT_VERSION}")
        self._writer = writer
        self._started_ns = time.time_ns()
        keys = self.bus.keys
        self._sub = self.bus.subscribe_raw(keys.everything(), mode="fifo")
        if self.params.liveliness:
            self._watch = self.bus.watch_alive(keys.all_alive(), history=True)
        if self.params.snapshot:
            # One get per stored collection (not of fab/<site>/**: that would reach the bidders' queryables too,
            # and the ACL refuses it in a secure cell).
            replies = [r for sel in stored_selectors(keys)
                       for r in await self.bus.query_raw(sel, timeout_s=self.params.snapshot_timeout_s)]
            for r in replies:
                if isinstance(r, RawSample):
                    self._write(r.key, "delete" if r.deleted else "put", r.payload, self._started_ns,
                                ntp64_to_ns(r.timestamp))
                    self.snapshot += 1
        self._task = asyncio.create_task(self._run(), name=f"mcap recorder {self.path}")

    async def _run(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._samples())
            if self._watch is not None:
                tg.create_task(self._alive(self._watch))

    async def _samples(self) -> None:
        assert self._sub is not None
        async for raw in self._sub:
            self._write_sample(raw)

    async def _alive(self, watch: AliveWatch) -> None:
        async for key, alive in watch:
            now = time.time_ns()
            self._write(key, "liveliness", b'{"alive":true}' if alive else b'{"alive":false}', now, now)

    async def stop(self, *, processes: Mapping[str, int | None] | None = None) -> RecordingSummary:
        """Stop recording: what the subscription already holds is written, then the metadata (``processes``:
        the exit code of every process of the run, if known) and the file's summary."""
        stopped_ns = time.time_ns()
        if self._stopped or self._writer is None:
            return RecordingSummary(path=self.path, messages=self.messages, snapshot=self.snapshot,
                                    started_ns=self._started_ns, stopped_ns=stopped_ns)
        self._stopped = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._sub is not None:
            while (raw := self._sub.pop_raw()) is not None:
                self._write_sample(raw)
            self._sub.close()
        if self._watch is not None:
            self._watch.close()
        from mcap.writer import Writer

        writer = self._writer
        assert isinstance(writer, Writer)
        writer.add_metadata(RECORDING_META, {
            "format": FORMAT, "format_version": FORMAT_VERSION, "site": self.bus.keys.site,
            "started_ns": str(self._started_ns), "stopped_ns": str(stopped_ns), "messages": str(self.messages),
        })
        if processes is not None:
            writer.add_metadata(PROCESSES_META, {str(k): "null" if v is None else str(int(v))
                                                 for k, v in processes.items()})
        writer.finish()
        assert self._fh is not None
        self._fh.close()
        log.info("recorded %d samples (%d from the snapshot) into %s", self.messages, self.snapshot, self.path)
        return RecordingSummary(path=self.path, messages=self.messages, snapshot=self.snapshot,
                                started_ns=self._started_ns, stopped_ns=stopped_ns)

    # --- writing --------------------------------------------------------------------------------------------
    def _write_sample(self, raw: RawSample) -> None:
        now = time.time_ns()
        self._write(raw.key, "delete" if raw.deleted else "put", b"" if raw.deleted else raw.payload, now,
                    ntp64_to_ns(raw.timestamp))

    def _write(self, key: str, kind: SampleKind, payload: bytes, log_ns: int, publish_ns: int | None) -> None:
        from mcap.writer import Writer

        writer = self._writer
        assert isinstance(writer, Writer)
        channel = self._channel(writer, key, kind)
        seq = self._sequence.get(channel, 0)
        self._sequence[channel] = seq + 1
        writer.add_message(channel, log_time=log_ns, data=payload,
                           publish_time=log_ns if publish_ns is None else publish_ns, sequence=seq)
        self.messages += 1

    def _channel(self, writer: object, key: str, kind: SampleKind) -> int:
        from mcap.writer import Writer

        assert isinstance(writer, Writer)
        found = self._channels.get((key, kind))
        if found is not None:
            return found
        schema_id = 0
        if kind == "liveliness":
            schema_id = self._schema(writer, "microfab.Liveliness", _LIVELINESS_SCHEMA)
        elif kind == "put":
            named = schema_of_key(self.bus, key)
            if named is not None:
                schema_id = self._schema(writer, *named)
        channel = writer.register_channel(topic=key, message_encoding="json", schema_id=schema_id,
                                          metadata={KIND_META: kind})
        self._channels[(key, kind)] = channel
        return channel

    def _schema(self, writer: object, name: str, schema: Mapping[str, object]) -> int:
        from mcap.writer import Writer

        assert isinstance(writer, Writer)
        found = self._schemas.get(name)
        if found is None:
            found = writer.register_schema(name=name, encoding="jsonschema",
                                           data=json.dumps(schema, separators=(",", ":")).encode())
            self._schemas[name] = found
        return found


def schema_of_key(bus: MessageBus, key: str) -> tuple[str, dict[str, object]] | None:
    """The schema name and JSON Schema of what ``key`` holds (``bus.messages.KEY_SPECS``; events: the Event
    union), None for a key without one model."""
    try:
        parsed = bus.keys.parse(key)
    except KeyExprError:
        return None
    if parsed.kind == "events":
        return "microfab.Event", EVENT_ADAPTER.json_schema()
    model = bus.keys.model_for(key)
    if model is None:
        return None
    return f"microfab.{model.__name__}", model.model_json_schema()


# --- reading ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class RecordedSample:
    """One sample of a recording: ``kind`` put (``payload`` as published), delete (empty payload) or
    liveliness (``alive``)."""

    key: str
    kind: SampleKind
    payload: bytes
    log_ns: int
    publish_ns: int
    schema: str | None

    @property
    def alive(self) -> bool:
        return self.kind == "liveliness" and json.loads(self.payload).get("alive") is True


@dataclass(frozen=True, kw_only=True)
class RecordingInfo:
    """The metadata of a recording and its extent."""

    path: Path
    site: str | None
    messages: int
    start_ns: int | None
    end_ns: int | None
    topics: tuple[str, ...]
    processes: dict[str, int | None] | None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def _open_reader(fh: IO[bytes], path: Path) -> object:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        return make_reader(fh)
    except (McapError, ValueError, OSError, struct.error) as err:
        raise RecordingError(f"{path} is not an MCAP file: {err or type(err).__name__}") from None


def recording_info(path: Path | str) -> RecordingInfo:
    """The metadata and summary of a recording; ``RecordingError`` if it is not a readable MCAP file."""
    from mcap.exceptions import McapError
    from mcap.reader import McapReader

    p = Path(path)
    try:
        fh = p.open("rb")
    except OSError as err:
        raise RecordingError(f"cannot read {p}: {err.strerror}") from None
    with fh:
        reader = _open_reader(fh, p)
        assert isinstance(reader, McapReader)
        try:
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            summary = reader.get_summary()
        except (McapError, ValueError, OSError, struct.error) as err:
            raise RecordingError(f"{p}: unreadable MCAP ({err})") from None
    rec = meta.get(RECORDING_META, {})
    procs_raw = meta.get(PROCESSES_META)
    processes = None if procs_raw is None else {k: None if v == "null" else int(v) for k, v in procs_raw.items()}
    stats = summary.statistics if summary is not None else None
    topics = tuple(sorted({c.topic for c in summary.channels.values()})) if summary is not None else ()
    return RecordingInfo(path=p, site=rec.get("site"), messages=stats.message_count if stats else 0,
                         start_ns=stats.message_start_time if stats else None,
                         end_ns=stats.message_end_time if stats else None, topics=topics, processes=processes,
                         metadata=meta)


def read_recording(path: Path | str) -> Iterator[RecordedSample]:
    """The samples of a recording in log-time order (``RecordingError`` if it is not MCAP)."""
    from mcap.exceptions import McapError
    from mcap.reader import McapReader

    p = Path(path)
    try:
        fh = p.open("rb")
    except OSError as err:
        raise RecordingError(f"cannot read {p}: {err.strerror}") from None
    with fh:
        reader = _open_reader(fh, p)
        assert isinstance(reader, McapReader)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                kind = channel.metadata.get(KIND_META, "put")
                if kind not in ("put", "delete", "liveliness"):
                    continue
                yield RecordedSample(key=channel.topic, kind=kind, payload=bytes(message.data),  # type: ignore[arg-type]
                                     log_ns=message.log_time, publish_ns=message.publish_time,
                                     schema=schema.name if schema is not None else None)
        except (McapError, ValueError, OSError, struct.error) as err:
            raise RecordingError(f"{p}: unreadable MCAP ({err})") from None


# --- replay -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class ReplaySummary:
    puts: int
    deletes: int
    tokens: int
    recorded_s: float
    wall_s: float


async def replay(bus: MessageBus, path: Path | str, *, speed: float | None = 1.0, liveliness: bool = False,
                 yield_every: int = 200) -> ReplaySummary:
    """Publish the recording at ``path`` onto ``bus``: every put and delete on its recorded key (with fresh
    timestamps), paced so that recorded log times are reproduced ``speed`` times faster (None or <= 0: as fast
    as possible, yielding to the loop every ``yield_every`` samples). ``liveliness``: also declare and withdraw
    the recorded tokens (off by default: a replayed token would pose as a live agent). Puts block under
    congestion rather than drop (a replay has the time)."""
    from bus.protocol import LivelinessToken

    loop = asyncio.get_running_loop()
    pace = speed if speed is not None and speed > 0 else None
    t_wall0 = loop.time()
    first_ns: int | None = None
    last_ns = 0
    puts = deletes = tokens = 0
    held: dict[str, LivelinessToken] = {}
    try:
        for n, s in enumerate(read_recording(path)):
            if first_ns is None:
                first_ns = s.log_ns
            last_ns = s.log_ns
            if pace is not None:
                due = t_wall0 + (s.log_ns - first_ns) / _NS_PER_S / pace
                delay = due - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
            elif n % yield_every == yield_every - 1:
                await asyncio.sleep(0)
            if s.kind == "put":
                bus.put(s.key, s.payload, block=True)
                puts += 1
            elif s.kind == "delete":
                bus.delete(s.key)
                deletes += 1
            elif liveliness:
                if s.alive and s.key not in held:
                    held[s.key] = bus.declare_token(s.key)
                    tokens += 1
                elif not s.alive and s.key in held:
                    held.pop(s.key).undeclare()
    finally:
        for tok in held.values():
            tok.undeclare()
    recorded_s = 0.0 if first_ns is None else (last_ns - first_ns) / _NS_PER_S
    return ReplaySummary(puts=puts, deletes=deletes, tokens=tokens, recorded_s=recorded_s,
                         wall_s=loop.time() - t_wall0)


# --- the report of a recording ----------------------------------------------------------------------------------
def _decode(model: type[BaseModelT], s: RecordedSample, notes: list[str]) -> BaseModelT | None:
    try:
        return model.model_validate_json(s.payload)
    except ValidationError as err:
        if len(notes) < 5:
            notes.append(f"{s.key}: invalid {model.__name__} skipped ({err.errors()[0]['msg']})")
        return None


def recording_to_run_dir(path: Path | str, out: Path | str) -> Path:
    """Write the run directory (``deploy.rundir``) that the recording at ``path`` stands for into ``out``: the
    same rows ``microfab run``'s recorder writes from the same samples (postures; active commands at k·tick;
    NMPC steps that solved; events with their receive time), the last scenario, task record and order state
    of every key (a delete removes it), and the process exit codes of the metadata (if recorded); and the
    recording itself as ``out/run.mcap`` (the planned paths of trajectories.png come from it). Returns ``out``.
    ``RecordingError`` for a file that is not a recording."""
    from deploy.plots import RECORDING_NAME
    from deploy.rundir import RunDir

    samples = list(read_recording(path))
    info = recording_info(path)
    notes: list[str] = []
    scenario: Scenario | None = None
    for s in samples:
        if s.kind == "put" and s.key.endswith("/scenario"):
            scenario = _decode(Scenario, s, notes) or scenario
    tick_s = scenario.plant.control_period_s if scenario is not None else 0.1
    tasks: dict[str, TaskRecord] = {}
    orders: dict[str, OrderState] = {}
    run_dir = RunDir(Path(out))
    with run_dir.writer() as files:
        if scenario is not None:
            files.write_scenario(scenario)
        for s in samples:
            if s.kind == "liveliness":
                continue
            parts = s.key.split("/")
            if len(parts) < 3 or parts[0] != "fab":
                continue
            rel = parts[2:]
            if s.kind == "delete":
                if rel[0] == "task" and len(rel) == 2:
                    tasks.pop(rel[1], None)
                elif rel[0] == "order" and len(rel) == 3 and rel[2] == "state":
                    orders.pop(rel[1], None)
                continue
            if rel[0] == "robot" and len(rel) == 3:
                if rel[2] == "posture" and (p := _decode(Posture, s, notes)) is not None:
                    files.posture(p.t_s, p.robot_id, p.x_m, p.y_m, p.yaw_rad, p.v_mps, p.omega_radps, p.carrying)
                elif rel[2] == "cmd" and (c := _decode(RobotCmd, s, notes)) is not None and c.active:
                    files.cmd(c.k * tick_s, c.robot_id, c.v_mps, c.omega_radps)
                elif rel[2] == "prediction" and (q := _decode(PredictionMsg, s, notes)) is not None \
                        and q.solver_status != PREDICTION_STANDING_STILL:
                    files.nmpc(q.t0_s, q.robot_id, q.solve_ms, q.solver_status)
            elif rel[0] == "events" and len(rel) == 2:
                try:
                    ev = json.loads(s.payload)
                except ValueError:
                    continue
                files.event(s.log_ns / _NS_PER_S, s.key, ev)
            elif rel[0] == "task" and len(rel) == 2 and (t := _decode(TaskRecord, s, notes)) is not None:
                tasks[rel[1]] = t
            elif rel[0] == "order" and len(rel) == 3 and rel[2] == "state" \
                    and (o := _decode(OrderState, s, notes)) is not None:
                orders[rel[1]] = o
        files.write_tasks(tasks[k] for k in sorted(tasks))
        files.write_orders(orders[k] for k in sorted(orders))
        if info.processes is not None:
            files.write_processes(info.processes)
    _place(Path(path), run_dir.root / RECORDING_NAME)
    for n in notes:
        log.warning("%s", n)
    return run_dir.root


def _place(src: Path, dst: Path) -> None:
    """``src`` at ``dst`` too (a hard link where possible, else a copy); nothing if they are the same file."""
    import os
    import shutil

    if dst.exists() and os.path.samefile(src, dst):
        return
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def default_report_dir(recording: Path) -> Path:
    """Where ``microfab report FILE.mcap`` writes without ``--out``: ``<stem>-report/`` beside the file."""
    return recording.parent / f"{recording.stem}-report"


# --- renders of a recorded run ------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class RecordedRun:
    """What a render needs of a recording: the scenario, every robot's postures (time order) and the task records
    as they changed (log order)."""

    scenario: Scenario
    postures: dict[str, list[Posture]]
    tasks: list[TaskRecord]

    @property
    def span_s(self) -> tuple[float, float]:
        ts = [p.t_s for ps in self.postures.values() for p in ps]
        return (min(ts), max(ts)) if ts else (0.0, 0.0)

    def postures_at(self, t_s: float) -> dict[str, Posture]:
        """Every robot's latest posture at or before ``t_s`` (robots without one yet are left out)."""
        import bisect

        out: dict[str, Posture] = {}
        for rid, ps in self.postures.items():
            i = bisect.bisect_right([p.t_s for p in ps], t_s + 1e-9) - 1
            if i >= 0:
                out[rid] = ps[i]
        return out

    def task_lines(self, t_s: float, *, limit: int = 8) -> list[str]:
        """The tasks as they stood at ``t_s``: the latest status of each (by its history) not yet final, and
        those finished in the last 5 s; ``limit`` lines at most."""
        latest: dict[str, TaskRecord] = {}
        for t in self.tasks:
            latest[t.task_id] = t
        lines: list[tuple[float, str]] = []
        for t in latest.values():
            past = [h for h in t.history if h[0] <= t_s + 1e-9]
            if not past:
                continue
            when, status, who = past[-1]
            if status in ("delivered", "done", "failed") and t_s - when > 5.0:
                continue
            what = f"{t.source} -> {t.target}" if t.kind == "transport" else (t.step or t.kind)
            lines.append((when, f"{t.task_id}: {status} {who or ''} ({what})"))
        return [text for _, text in sorted(lines)[-limit:]]


def load_recorded_run(path: Path | str, *, scenario: Scenario | None = None) -> RecordedRun:
    """The scenario (``scenario`` or the recording's), postures and task records of a recording;
    ``RecordingError`` without a scenario or postures."""
    sc = scenario
    postures: dict[str, list[Posture]] = {}
    tasks: list[TaskRecord] = []
    notes: list[str] = []
    for s in read_recording(path):
        if s.kind != "put":
            continue
        if s.key.endswith("/posture") and (p := _decode(Posture, s, notes)) is not None:
            postures.setdefault(p.robot_id, []).append(p)
        elif "/task/" in s.key and (t := _decode(TaskRecord, s, notes)) is not None:
            tasks.append(t)
        elif sc is None and s.key.endswith("/scenario"):
            sc = _decode(Scenario, s, notes)
    if sc is None:
        raise RecordingError(f"{path} holds no scenario: give it with --scenario FILE")
    if not postures:
        raise RecordingError(f"{path} holds no robot postures: nothing to render")
    for ps in postures.values():
        ps.sort(key=lambda p: p.t_s)
    return RecordedRun(scenario=sc, postures=postures, tasks=tasks)


def _overlay(frame: Any, lines: list[str]) -> Any:
    """``lines`` written on the frame's top-left corner on a dark band (Pillow: matplotlib's dependency)."""
    import numpy as np
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.asarray(frame))
    draw = ImageDraw.Draw(img)
    line_h = 13
    width = max((int(draw.textlength(ln)) for ln in lines), default=0) + 10
    draw.rectangle((0, 0, width, 6 + line_h * len(lines)), fill=(20, 20, 24))
    for i, ln in enumerate(lines):
        draw.text((5, 3 + line_h * i), ln, fill=(255, 255, 255))
    return np.asarray(img)


@dataclass(frozen=True, kw_only=True)
class RenderRecordingParams:
    fps: float = 10.0
    view: Literal["top", "perspective"] = "top"
    width: int = 640
    height: int = 480
    video: Literal["mp4", "gif", "none"] = "mp4"
    speed: float = 1.0  # simulated seconds per video second


def render_recording(path: Path | str, out_dir: Path | str, *, params: RenderRecordingParams | None = None,
                     scenario: Scenario | None = None) -> list[Path]:
    """Render a recorded run in MuJoCo: the plant's scene with every robot placed at its recorded posture (and
    pallet), frame by frame, with the clock and the tasks written on it. Writes ``<stem>_end.png`` (the last
    frame) and, unless ``video="none"``, ``<stem>.mp4``/``.gif`` (needs the ``[video]`` extra). Requires an
    off-screen GL (``MUJOCO_GL=egl``). Returns the written files."""
    import numpy as np
    from PIL import Image

    from plant.render import Renderer
    from plant.sim import PlantSim

    prm = params or RenderRecordingParams()
    if not (prm.fps > 0 and prm.speed > 0):
        raise RecordingError(f"fps ({prm.fps}) and speed ({prm.speed}) must be positive")
    src = Path(path)
    run = load_recorded_run(src, scenario=scenario)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = PlantSim(run.scenario)
    t0, t1 = run.span_s
    n_frames = max(1, int((t1 - t0) * prm.fps / prm.speed) + 1)
    writer = None
    frames: list[Any] = []
    video = None if prm.video == "none" else out / f"{src.stem}.{prm.video}"
    if video is not None and prm.video == "mp4":
        try:
            import imageio.v2 as iio2
        except ImportError:
            raise RecordingError("a video needs imageio: pip install 'microfab[video]' (or --video none)") from None
        writer = iio2.get_writer(video, format="FFMPEG", mode="I", fps=prm.fps, codec="libx264", quality=7,
                                 macro_block_size=1, pixelformat="yuv420p", ffmpeg_log_level="error")
    last: Any = None
    try:
        with Renderer(sim, width=prm.width, height=prm.height) as r:
            for i in range(n_frames):
                t = min(t1, t0 + i * prm.speed / prm.fps)
                sim.restore(run.postures_at(t), t)
                frame = _overlay(r.render(prm.view), [f"{run.scenario.name}  t = {t:6.1f} s", *run.task_lines(t)])
                last = frame
                if writer is not None:
                    writer.append_data(frame)
                elif video is not None:
                    frames.append(frame)
    finally:
        if writer is not None:
            writer.close()
    written: list[Path] = []
    end_png = out / f"{src.stem}_end.png"
    Image.fromarray(np.asarray(last)).save(end_png)
    written.append(end_png)
    if video is not None:
        if prm.video == "gif":
            try:
                import imageio.v3 as iio
            except ImportError:
                raise RecordingError("a video needs imageio: pip install 'microfab[video]' (or --video none)") \
                    from None
            iio.imwrite(video, np.stack([np.asarray(f) for f in frames]), duration=1000.0 / prm.fps, loop=0)
        written.append(video)
    return written


def render_main(argv: list[str]) -> int:
    """``microfab render FILE.mcap --out DIR [...]``: exit 0, 2 for a bad recording or arguments, 1 when rendering
    fails."""
    from fabcore.errors import PlantError
    from fabcore.scenario import load_scenario

    ap = argparse.ArgumentParser(
        prog="microfab render", allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Render a recorded run (microfab record / microfab run's run.mcap) in MuJoCo: every robot at "
        "its recorded posture, the clock and the tasks on each frame.",
        epilog="examples:\n  microfab render out/paper/run.mcap --out out/paper/render\n"
        "  microfab render run.mcap --out render --video gif --fps 5 --speed 4 --view perspective")
    ap.add_argument("recording", type=Path, metavar="FILE.mcap")
    ap.add_argument("--out", type=Path, required=True, help="output directory (created if missing)")
    ap.add_argument("--scenario", type=Path, default=None, help="scenario TOML (default: the recording's)")
    ap.add_argument("--fps", type=float, default=10.0, help="video frames per second (default 10)")
    ap.add_argument("--speed", type=float, default=1.0, help="simulated seconds per video second (default 1)")
    ap.add_argument("--view", choices=("top", "perspective"), default="top")
    ap.add_argument("--video", choices=("mp4", "gif", "none"), default="mp4")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        scenario = None if args.scenario is None else load_scenario(args.scenario)
        params = RenderRecordingParams(fps=args.fps, speed=args.speed, view=args.view, video=args.video,
                                       width=args.width, height=args.height)
        written = render_recording(args.recording, args.out, params=params, scenario=scenario)
    except (RecordingError, MicrofabError) as err:
        import sys

        print(f"microfab render: {err}", file=sys.stderr)
        return 1 if isinstance(err, PlantError) else 2
    for p in written:
        print(p)
    return 0


# --- CLI ----------------------------------------------------------------------------------------------------------
def _record(args: argparse.Namespace) -> int:
    from bus.bridge import Bus
    from bus.runtime import run_process
    from bus.session import bus_settings_from_args

    settings = bus_settings_from_args(args)
    out: Path = args.out

    async def main() -> int:
        async with Bus.open(settings) as bus:
            rec = McapRecorder(bus, out, params=RecorderParams(snapshot=not args.no_snapshot,
                                                               liveliness=not args.no_liveliness))
            await rec.start()
            try:
                if args.duration_s is not None:
                    await asyncio.sleep(args.duration_s)
                else:
                    await asyncio.Event().wait()  # until a signal
            finally:
                summary = await asyncio.shield(rec.stop())
                print(f"wrote {summary.path}: {summary.messages} samples "
                      f"({summary.snapshot} from the blackboard's snapshot)")
        return 0

    return run_process(main, name="record")


def _replay(args: argparse.Namespace) -> int:
    from bus.bridge import Bus
    from bus.runtime import run_process
    from bus.session import bus_settings_from_args

    info = recording_info(args.recording)  # RecordingError (exit 2) before joining the bus
    settings = bus_settings_from_args(args, site=info.site)

    async def main() -> int:
        async with Bus.open(settings) as bus:
            s = await replay(bus, args.recording, speed=args.speed, liveliness=args.liveliness)
            print(f"replayed {s.puts} puts, {s.deletes} deletes, {s.tokens} tokens: {s.recorded_s:.1f} s "
                  f"recorded in {s.wall_s:.1f} s")
        return 0

    return run_process(main, name="replay")


def report_any(args: argparse.Namespace) -> int:
    """``microfab report RUN_DIR | FILE.mcap [--out DIR]``."""
    from deploy.report import report_main

    src: Path = args.run_dir
    if src.suffix == ".mcap" or src.is_file():
        out = args.out or default_report_dir(src)
        recording_to_run_dir(src, out)  # RecordingError (exit 2): not a recording
        return report_main([str(out)])
    if getattr(args, "out", None) is not None:
        raise RecordingError("--out is for a recording (FILE.mcap); a run directory's report is written into it")
    return report_main([str(src)])


def _add_bus(p: argparse.ArgumentParser) -> None:
    from bus.session import add_bus_arguments

    add_bus_arguments(p)
    p.add_argument("--log-level", default="INFO")


def build_subcommands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "record", help="record every key of a site into an MCAP file (until Ctrl-C or --duration-s)",
        description="Record every sample under fab/<site>/** (and liveliness changes) with its timestamps into "
        "MCAP, with the JSON Schemas of the wire models. Starts with the blackboard's stored keys.",
        epilog="examples:\n  microfab record --connect tcp/127.0.0.1:7447 --site demo --out run.mcap\n"
        "  microfab record --connect tcp/127.0.0.1:7447 --out run.mcap --duration-s 60",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_bus(p)
    p.add_argument("--out", type=Path, required=True, metavar="FILE.mcap", help="the recording to write")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many wall seconds")
    p.add_argument("--no-snapshot", action="store_true", help="do not start with the blackboard's stored keys")
    p.add_argument("--no-liveliness", action="store_true", help="do not record liveliness tokens")
    p.set_defaults(func=_record, proc="record")

    p = sub.add_parser(
        "replay", help="publish a recording back onto a bus (zenoh-cli, the view and the report work on it)",
        epilog="examples:\n  microfab replay run.mcap --connect tcp/127.0.0.1:7447\n"
        "  microfab replay run.mcap --connect tcp/127.0.0.1:7447 --speed 10\n"
        "  microfab replay run.mcap --connect tcp/127.0.0.1:7447 --speed 0   # as fast as possible",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", type=Path, metavar="FILE.mcap")
    _add_bus(p)
    p.add_argument("--speed", type=float, default=1.0, help="times faster than recorded (0: as fast as possible)")
    p.add_argument("--liveliness", action="store_true", help="also replay the recorded liveliness tokens")
    p.set_defaults(func=_replay, proc="replay")

    report = sub.choices.get("report")
    if report is not None:  # deploy/run.py's `microfab report RUN_DIR`: also take a recording
        report.add_argument("--out", type=Path, default=None, metavar="DIR",
                            help="for FILE.mcap: the report directory (default <stem>-report/ beside the file)")
        report.set_defaults(func=report_any)

