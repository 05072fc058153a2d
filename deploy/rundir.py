"""The run directory that ``microfab run`` writes: which files, how they are named, written and read back.

Requires: the standard library, pydantic, ``bus.messages`` (event, task and order models) and
``fabcore.scenario``. No zenoh, no numpy, no matplotlib: a run directory can be copied and read
anywhere.

Provides:

- ``RunDir(root)``: the ONE definition of the format: a path property for every file, ``writer()``
  for the recorder side and ``read()`` for the report side.
- ``RunWriter``: append methods for the streamed files (``posture``/``cmd``/``nmpc``/``event``,
  thread-safe, buffered, CSV headers written at open so that even a run without motion leaves
  well-formed files) and ``write_scenario``/``write_tasks``/``write_orders``/``write_processes``
  for the end-of-run snapshots (atomic: a temporary file renamed into place).
- ``RunContents``: what ``RunDir.read()`` returns: every file parsed into typed rows and the wire
  models of ``bus.messages`` (``EventRecord`` wraps ``ContactEvent | RobotDropped | AgentEvent``,
  ``TaskRecord``, ``OrderState``, ``Scenario``). Reading never raises on a missing, empty or partly
  malformed file: a bad row, line or entry is skipped and counted, and ``notes`` say what and where
  (the line number for events.jsonl); ``missing`` lists the absent files.
- ``parse_event_line``: the strict parser of one events.jsonl line, raising ``RunDirError`` naming
  the file, the line number and the reason (the tolerant reader counts and skips those lines).
- ``write_text_atomic``: the atomic write every snapshot (and metrics.json) uses.

Run directory (all times ``t_s`` are simulated seconds, ``wall_s`` wall-clock seconds)::

    scenario.json        Scenario.model_dump_json()
    postures.csv         t_s,robot_id,x_m,y_m,yaw_rad,v_mps,omega_radps,carrying   (Posture; carrying 0/1)
    cmds.csv             t_s,robot_id,v_mps,omega_radps                              (active RobotCmd, t_s = k·tick)
    nmpc.csv             t_s,robot_id,solve_ms,solver_status                         (PredictionMsg, t_s = t0_s)
    tasks.json           [TaskRecord JSON, ...]  (history: [[t_s, status, assignee], ...])
    orders.json          [OrderState JSON, ...]
    events.jsonl         EventRecord per line: {"wall_s": float, "key": str,
                                                "event": ContactEvent | RobotDropped | AgentEvent}
    processes.json       {"name": exit_code | null, ...}
    clock.json           {"first_t_s", "first_wall_s", "last_t_s", "last_wall_s"}: the first and last clock tick
                         the launcher saw (epoch wall seconds): the pace of the clock, without start-up or report
    blackboard.sqlite3   the blackboard's database (with its -wal/-shm files while it runs)
    metrics.json         deploy.metrics.Metrics.model_dump_json(indent=2)
    gantt.png, trajectories.png, separation.png, inputs.png   (deploy.plots)
"""

from __future__ import annotations

import csv
import json
import math
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from bus.messages import Event, OrderState, TaskRecord
from fabcore.errors import MicrofabError
from fabcore.scenario import Scenario

#: Column order of the CSV files (the header row of each).
POSTURE_COLUMNS: tuple[str, ...] = ("t_s", "robot_id", "x_m", "y_m", "yaw_rad", "v_mps", "omega_radps",
                                    "carrying")
CMD_COLUMNS: tuple[str, ...] = ("t_s", "robot_id", "v_mps", "omega_radps")
NMPC_COLUMNS: tuple[str, ...] = ("t_s", "robot_id", "solve_ms", "solver_status")

#: How many malformed lines/rows/entries a note names one by one (the rest are only counted).
_NAMED_PROBLEMS = 5


class RunDirError(MicrofabError):
    """A run-directory file (or one line of it) that cannot be read or parsed."""

    def __init__(self, path: Path, reason: str, *, line: int | None = None) -> None:
        where = f"{path.name} line {line}" if line is not None else path.name
        super().__init__(f"{where}: {reason}")
        self.path = path
        self.line = line
        self.reason = reason


class EventRecord(BaseModel):
    """One line of events.jsonl: an event as received from ``fab/<site>/events/<source>``."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    wall_s: float
    key: str
    event: Event


@dataclass(frozen=True, slots=True, kw_only=True)
class PostureRow:
    """One row of postures.csv (a ``Posture`` message without its tick index)."""

    t_s: float
    robot_id: str
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_radps: float
    carrying: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class CmdRow:
    """One row of cmds.csv (an active ``RobotCmd``, at the simulated time of its tick)."""

    t_s: float
    robot_id: str
    v_mps: float
    omega_radps: float


@dataclass(frozen=True, slots=True, kw_only=True)
class NmpcRow:
    """One row of nmpc.csv (a solved ``PredictionMsg``: its t0_s, solve time and solver status)."""

    t_s: float
    robot_id: str
    solve_ms: float
    solver_status: str


@dataclass(frozen=True, kw_only=True)
class RunContents:
    """A run directory read back. Every sequence is in file order; nothing is deduplicated here.

    ``exit_codes`` is empty when processes.json is missing or unusable (a note says which).
    """

    run_dir: RunDir
    scenario: Scenario | None
    postures: tuple[PostureRow, ...]
    cmds: tuple[CmdRow, ...]
    nmpc: tuple[NmpcRow, ...]
    tasks: tuple[TaskRecord, ...]
    orders: tuple[OrderState, ...]
    events: tuple[EventRecord, ...]
    exit_codes: dict[str, int | None]
    malformed_event_lines: int
    missing: tuple[str, ...]
    notes: tuple[str, ...]


@dataclass(frozen=True)
class RunDir:
    """The paths of one run directory (nothing is created or read by constructing it)."""

    root: Path

    @property
    def scenario(self) -> Path:
        return self.root / "scenario.json"

    @property
    def postures(self) -> Path:
        return self.root / "postures.csv"

    @property
    def cmds(self) -> Path:
        return self.root / "cmds.csv"

    @property
    def nmpc(self) -> Path:
        return self.root / "nmpc.csv"

    @property
    def tasks(self) -> Path:
        return self.root / "tasks.json"

    @property
    def orders(self) -> Path:
        return self.root / "orders.json"

    @property
    def events(self) -> Path:
        return self.root / "events.jsonl"

    @property
    def processes(self) -> Path:
        return self.root / "processes.json"

    @property
    def clock(self) -> Path:
        return self.root / "clock.json"

    @property
    def blackboard_db(self) -> Path:
        return self.root / "blackboard.sqlite3"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.json"

    @property
    def gantt_png(self) -> Path:
        return self.root / "gantt.png"

    @property
    def trajectories_png(self) -> Path:
        return self.root / "trajectories.png"

    @property
    def separation_png(self) -> Path:
        return self.root / "separation.png"

    @property
    def inputs_png(self) -> Path:
        return self.root / "inputs.png"

    @property
    def recorded(self) -> tuple[Path, ...]:
        """The files the recorder writes (the report's inputs)."""
        return (self.scenario, self.postures, self.cmds, self.nmpc, self.tasks, self.orders, self.events,
                self.processes)

    @property
    def pictures(self) -> tuple[Path, ...]:
        """The report's pictures, in the order they are drawn."""
        return (self.gantt_png, self.trajectories_png, self.separation_png, self.inputs_png)

    def writer(self, *, buffer_bytes: int = 1 << 16) -> RunWriter:
        """Create the directory and open its streamed files (truncating them) for the recorder."""
        return RunWriter(self, buffer_bytes=buffer_bytes)

    def read(self) -> RunContents:
        """Parse every recorded file (see the module docstring: never raises on bad contents)."""
        return _Reader(self).read()


def write_text_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to a temporary sibling and rename it over ``path`` (readers never see half a file)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path


def _num(x: float) -> str:
    """Shortest exact text for a float (``repr``); non-finite values as ``nan``/``inf``."""
    return repr(float(x))


class RunWriter:
    """Writer of a run directory (the recorder side).

    Requires: a ``RunDir`` (its directory is created if missing). Provides: append methods for the
    streamed files, ``write_*`` for the end-of-run snapshots, ``flush``/``close`` and use as a context
    manager. Thread-safe (one lock), so zenoh callback threads may call it directly. Events are stored
    as received (validated when read back), so that recording never loses a line.
    """

    def __init__(self, run_dir: RunDir, *, buffer_bytes: int = 1 << 16) -> None:
        self.run_dir = run_dir
        run_dir.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._closed = False
        self._fh: dict[Path, IO[str]] = {}
        self._writerow: dict[Path, Callable[[Iterable[str]], object]] = {}
        for path, cols in ((run_dir.postures, POSTURE_COLUMNS), (run_dir.cmds, CMD_COLUMNS),
                           (run_dir.nmpc, NMPC_COLUMNS)):
            fh = path.open("w", newline="", encoding="utf-8", buffering=buffer_bytes)
            self._fh[path] = fh
            self._writerow[path] = csv.writer(fh, lineterminator="\n").writerow
            self._writerow[path](cols)
        self._fh[run_dir.events] = run_dir.events.open("w", encoding="utf-8", buffering=buffer_bytes)

    # streamed -----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RunDirError(self.run_dir.root, "the run directory's writer is closed")

    def _row(self, path: Path, row: Sequence[str]) -> None:
        with self._lock:
            self._check_open()
            self._writerow[path](row)

    def posture(self, t_s: float, robot_id: str, x_m: float, y_m: float, yaw_rad: float, v_mps: float,
                omega_radps: float, carrying: bool = False) -> None:
        """One robot's measured posture at one plant tick (a ``Posture`` message's fields)."""
        self._row(self.run_dir.postures, (_num(t_s), robot_id, _num(x_m), _num(y_m), _num(yaw_rad), _num(v_mps),
                                          _num(omega_radps), "1" if carrying else "0"))

    def cmd(self, t_s: float, robot_id: str, v_mps: float, omega_radps: float) -> None:
        """One robot's commanded input for the tick at ``t_s`` (``RobotCmd`` has ``k``: t_s = k·period)."""
        self._row(self.run_dir.cmds, (_num(t_s), robot_id, _num(v_mps), _num(omega_radps)))

    def nmpc(self, t_s: float, robot_id: str, solve_ms: float, solver_status: str) -> None:
        """One NMPC step of one robot (``PredictionMsg.t0_s``/``solve_ms``/``solver_status``)."""
        self._row(self.run_dir.nmpc, (_num(t_s), robot_id, _num(solve_ms), str(solver_status)))

    def event(self, wall_s: float, key: str, event: BaseModel | Mapping[str, Any]) -> None:
        """One event as received (a ``ContactEvent``/``RobotDropped``/``AgentEvent`` model or its JSON dict)."""
        body = event.model_dump(mode="json") if isinstance(event, BaseModel) else dict(event)
        line = json.dumps({"wall_s": float(wall_s), "key": str(key), "event": body},
                          separators=(",", ":"), default=str)
        with self._lock:
            self._check_open()
            self._fh[self.run_dir.events].write(line + "\n")

    # snapshots ----------------------------------------------------------------------------
    def write_scenario(self, scenario: Scenario) -> Path:
        """The scenario as ``scenario.json``."""
        return write_text_atomic(self.run_dir.scenario, scenario.model_dump_json(indent=1) + "\n")

    def write_tasks(self, tasks: Iterable[TaskRecord]) -> Path:
        """Final task records as ``tasks.json``."""
        return self._write_json(self.run_dir.tasks, [t.model_dump(mode="json") for t in tasks])

    def write_orders(self, orders: Iterable[OrderState]) -> Path:
        """Final order states as ``orders.json``."""
        return self._write_json(self.run_dir.orders, [o.model_dump(mode="json") for o in orders])

    def write_processes(self, exit_codes: Mapping[str, int | None]) -> Path:
        """Exit code of every launched process (None: unknown / still running) as ``processes.json``."""
        return self._write_json(self.run_dir.processes,
                                {str(k): (None if v is None else int(v)) for k, v in exit_codes.items()})

    def write_clock(self, *, first_t_s: float, first_wall_s: float, last_t_s: float, last_wall_s: float) -> Path:
        """The first and last clock tick the launcher saw, with their epoch wall times, as ``clock.json``."""
        return self._write_json(self.run_dir.clock, {"first_t_s": first_t_s, "first_wall_s": first_wall_s,
                                                     "last_t_s": last_t_s, "last_wall_s": last_wall_s})

    @staticmethod
    def _write_json(path: Path, data: object) -> Path:
        return write_text_atomic(path, json.dumps(data, indent=1) + "\n")

    # lifecycle ----------------------------------------------------------------------------
    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                for fh in self._fh.values():
                    fh.flush()

    def close(self) -> None:
        """Flush and close the streamed files (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for fh in self._fh.values():
                fh.close()

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------
def _first_error(err: ValidationError, model: str) -> str:
    """The first problem of a validation error in one line (like ``bus.messages.decode``)."""
    first = err.errors()[0]
    if first["type"] == "json_invalid":
        return f"not JSON: {first['msg']}"
    loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
    return f"{model}.{loc}: {first['msg']}"


def parse_event_line(line: str, *, line_no: int, path: Path) -> EventRecord:
    """One events.jsonl line as an ``EventRecord``; ``RunDirError`` names the file, the line and why not."""
    try:
        return EventRecord.model_validate_json(line)
    except ValidationError as err:
        raise RunDirError(path, _first_error(err, "EventRecord"), line=line_no) from None


def _truthy(text: str) -> bool:
    return text.strip().lower() in ("1", "1.0", "true", "yes")


def _finite(text: str | None) -> float:
    if text is None:
        raise ValueError("a field is missing")
    x = float(text)
    if not math.isfinite(x):
        raise ValueError(f"{text} is not finite")
    return x


def _posture_row(r: Mapping[str, str | None]) -> PostureRow:
    return PostureRow(t_s=_finite(r["t_s"]), robot_id=str(r["robot_id"]), x_m=_finite(r["x_m"]),
                      y_m=_finite(r["y_m"]), yaw_rad=_finite(r["yaw_rad"]), v_mps=_finite(r["v_mps"]),
                      omega_radps=_finite(r["omega_radps"]), carrying=_truthy(str(r["carrying"])))


def _cmd_row(r: Mapping[str, str | None]) -> CmdRow:
    return CmdRow(t_s=_finite(r["t_s"]), robot_id=str(r["robot_id"]), v_mps=_finite(r["v_mps"]),
                  omega_radps=_finite(r["omega_radps"]))


def _nmpc_row(r: Mapping[str, str | None]) -> NmpcRow:
    return NmpcRow(t_s=_finite(r["t_s"]), robot_id=str(r["robot_id"]), solve_ms=_finite(r["solve_ms"]),
                   solver_status=str(r["solver_status"]))


R = TypeVar("R")
M = TypeVar("M", bound=BaseModel)


def _problems(name: str, what: str, problems: list[str]) -> str:
    shown = "; ".join(problems[:_NAMED_PROBLEMS])
    more = f"; and {len(problems) - _NAMED_PROBLEMS} more" if len(problems) > _NAMED_PROBLEMS else ""
    return f"{name}: {len(problems)} malformed {what} skipped ({shown}{more})"


class _Reader:
    """Tolerant reader of a run directory: every problem becomes a note, never an exception."""

    def __init__(self, run_dir: RunDir) -> None:
        self.run_dir = run_dir
        self.notes: list[str] = []
        self.missing: list[str] = []

    def read(self) -> RunContents:
        rd = self.run_dir
        scenario = self._scenario()
        postures = self._csv(rd.postures, POSTURE_COLUMNS, _posture_row)
        cmds = self._csv(rd.cmds, CMD_COLUMNS, _cmd_row)
        nmpc = self._csv(rd.nmpc, NMPC_COLUMNS, _nmpc_row)
        tasks = self._model_list(rd.tasks, TaskRecord)
        orders = self._model_list(rd.orders, OrderState)
        exit_codes = self._exit_codes()
        events, bad_lines = self._events()
        return RunContents(run_dir=rd, scenario=scenario, postures=tuple(postures), cmds=tuple(cmds),
                           nmpc=tuple(nmpc), tasks=tuple(tasks), orders=tuple(orders), events=tuple(events),
                           exit_codes=exit_codes, malformed_event_lines=bad_lines, missing=tuple(self.missing),
                           notes=tuple(self.notes))

    def _present(self, path: Path) -> bool:
        if path.is_file():
            return True
        self.missing.append(path.name)
        self.notes.append(f"{path.name} is missing")
        return False

    def _text(self, path: Path) -> str | None:
        if not self._present(path):
            return None
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            self.notes.append(f"{path.name}: cannot read ({err})")
            return None
        if not text.strip():
            self.notes.append(f"{path.name} is empty")
            return None
        return text

    def _json(self, path: Path) -> object:
        text = self._text(path)
        if text is None:
            return None
        try:
            data: object = json.loads(text)
        except json.JSONDecodeError as err:
            self.notes.append(f"{path.name}: not JSON ({err.msg} at line {err.lineno})")
            return None
        return data

    def _scenario(self) -> Scenario | None:
        text = self._text(self.run_dir.scenario)
        if text is None:
            return None
        try:
            return Scenario.model_validate_json(text)
        except ValidationError as err:
            self.notes.append(f"{self.run_dir.scenario.name}: invalid scenario ({_first_error(err, 'Scenario')})")
            return None

    def _model_list(self, path: Path, model: type[M]) -> list[M]:
        data = self._json(path)
        if data is None:
            return []
        if not isinstance(data, list):
            self.notes.append(f"{path.name}: not a list")
            return []
        out: list[M] = []
        problems: list[str] = []
        for i, entry in enumerate(data):
            try:
                out.append(model.model_validate(entry))
            except ValidationError as err:
                problems.append(f"entry {i}: {_first_error(err, model.__name__)}")
        if problems:
            self.notes.append(_problems(path.name, "entries", problems))
        return out

    def _exit_codes(self) -> dict[str, int | None]:
        data = self._json(self.run_dir.processes)
        if data is None:
            return {}
        if not isinstance(data, dict):
            self.notes.append(f"{self.run_dir.processes.name}: not an object")
            return {}
        return {str(k): v if isinstance(v, int) and not isinstance(v, bool) else None for k, v in data.items()}

    def _csv(self, path: Path, columns: Sequence[str], parse: Callable[[Mapping[str, str | None]], R]) -> list[R]:
        """Rows parsed by ``parse``; a row that fails (missing field, not a finite number) is skipped and counted."""
        if not self._present(path):
            return []
        rows: list[R] = []
        problems: list[str] = []
        try:
            with path.open(newline="", encoding="utf-8") as fh:
                reader = csv.DictReader(fh)
                header = reader.fieldnames or []
                if not header:
                    self.notes.append(f"{path.name} is empty (no header)")
                    return []
                absent = [c for c in columns if c not in header]
                if absent:
                    self.notes.append(f"{path.name}: header lacks {absent}; file ignored")
                    return []
                for raw in reader:
                    try:
                        rows.append(parse(raw))
                    except (TypeError, ValueError, KeyError) as err:
                        problems.append(f"line {reader.line_num}: {err}")
        except (OSError, csv.Error, UnicodeDecodeError) as err:
            self.notes.append(f"{path.name}: cannot read ({err})")
        if problems:
            self.notes.append(_problems(path.name, "rows", problems))
        if not rows:
            self.notes.append(f"{path.name} has no data rows")
        return rows

    def _events(self) -> tuple[list[EventRecord], int]:
        path = self.run_dir.events
        if not self._present(path):
            return [], 0
        out: list[EventRecord] = []
        problems: list[str] = []
        try:
            with path.open(encoding="utf-8") as fh:
                for line_no, line in enumerate(fh, start=1):
                    if not line.strip():
                        continue
                    try:
                        out.append(parse_event_line(line, line_no=line_no, path=path))
                    except RunDirError as err:
                        problems.append(f"line {line_no}: {err.reason}")
        except (OSError, UnicodeDecodeError) as err:
            self.notes.append(f"{path.name}: cannot read ({err})")
        if problems:
            self.notes.append(_problems(path.name, "lines", problems))
        return out, len(problems)
