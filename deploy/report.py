"""The run directory that ``microfab run`` writes, and the report made from it.

Requires: the standard library (writer), numpy and matplotlib (report), ``fabcore.scenario``
for the layout and the limits. No zenoh: a report can be rebuilt offline from a copied run
directory with ``microfab report RUN_DIR``.

Provides:

- ``RunFiles(run_dir)``: the ONE definition of the run-directory format. The recorder calls
  ``posture``/``cmd``/``nmpc``/``event`` while the cell runs (files opened once, buffered,
  headers written at open so that even a run without motion has well-formed CSVs) and
  ``write_scenario``/``write_tasks``/``write_orders``/``write_processes`` at the end, then
  ``close()``.
- ``write_report(run_dir) -> Metrics``: reads those files and writes ``gantt.png``,
  ``trajectories.png``, ``separation.png``, ``inputs.png`` and ``metrics.json`` into the same
  directory. Missing, empty or partly malformed files never raise: what can be computed is,
  and ``metrics.json`` lists what was missing under ``notes`` and ``missing``.
- ``report_main(argv)``: the ``microfab report RUN_DIR`` entry point.

Run directory (all times ``t_s`` are simulated seconds, ``wall_s`` wall-clock seconds)::

    scenario.json    Scenario.model_dump_json()
    postures.csv     t_s,robot_id,x_m,y_m,yaw_rad,v_mps,omega_radps,carrying   (carrying: 0/1)
    cmds.csv         t_s,robot_id,v_mps,omega_radps
    nmpc.csv         t_s,robot_id,solve_ms,solver_status
    tasks.json       [TaskRecord JSON, ...]  (history: [[t_s, status, assignee], ...])
    orders.json      [OrderState JSON, ...]
    events.jsonl     {"wall_s": float, "key": str, "event": {ContactEvent|RobotDropped|AgentEvent}} per line
    processes.json   {"name": exit_code | null, ...}
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import threading
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

# ---------------------------------------------------------------------------------------
# File names and columns: the format, defined here only.
# ---------------------------------------------------------------------------------------
SCENARIO_FILE = "scenario.json"
POSTURES_FILE = "postures.csv"
CMDS_FILE = "cmds.csv"
NMPC_FILE = "nmpc.csv"
TASKS_FILE = "tasks.json"
ORDERS_FILE = "orders.json"
EVENTS_FILE = "events.jsonl"
PROCESSES_FILE = "processes.json"
METRICS_FILE = "metrics.json"
GANTT_PNG = "gantt.png"
TRAJECTORIES_PNG = "trajectories.png"
SEPARATION_PNG = "separation.png"
INPUTS_PNG = "inputs.png"

POSTURE_COLUMNS: tuple[str, ...] = ("t_s", "robot_id", "x_m", "y_m", "yaw_rad", "v_mps", "omega_radps",
                                    "carrying")
CMD_COLUMNS: tuple[str, ...] = ("t_s", "robot_id", "v_mps", "omega_radps")
NMPC_COLUMNS: tuple[str, ...] = ("t_s", "robot_id", "solve_ms", "solver_status")

#: Exit codes that are not a crash: a clean exit, or SIGTERM from the launcher's stop (as in
#: ``Launcher.failed``).
CLEAN_EXIT_CODES: frozenset[int] = frozenset({0, -15})

#: NMPC solver statuses that count as a solved step (NmpcStatus values and CasADi's own).
SOLVER_OK_STATUSES: frozenset[str] = frozenset({
    "ok", "ok_slack", "ok_fallback", "success", "solver_ret_success", "solve_succeeded",
    "solved_to_acceptable_level",
})


def _num(x: float) -> str:
    """Shortest exact text for a float (``repr``); non-finite values as ``nan``/``inf``."""
    return repr(float(x))


def _jsonable(obj: Any) -> Any:
    """A pydantic model (``model_dump(mode="json")``), a JSON string, or plain data, as plain data."""
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    if isinstance(obj, str | bytes):
        return json.loads(obj)
    return obj


class RunFiles:
    """Writer of a run directory (the recorder side).

    Requires: a directory path (created if missing). Provides: append methods for the
    streamed files, ``write_*`` for the end-of-run snapshots, ``flush``/``close`` and use as a
    context manager. Thread-safe (one lock), so zenoh callback threads may call it directly.
    Streamed files are opened once at construction and written with their header row, so a
    run that stops early still leaves valid (possibly empty) CSVs.
    """

    def __init__(self, run_dir: Path | str, *, buffer_bytes: int = 1 << 16) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._closed = False
        self._fh: dict[str, IO[str]] = {}
        self._csv: dict[str, Any] = {}
        for name, cols in ((POSTURES_FILE, POSTURE_COLUMNS), (CMDS_FILE, CMD_COLUMNS),
                           (NMPC_FILE, NMPC_COLUMNS)):
            fh = (self.run_dir / name).open("w", newline="", encoding="utf-8", buffering=buffer_bytes)
            self._fh[name] = fh
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(cols)
            self._csv[name] = w
        self._fh[EVENTS_FILE] = (self.run_dir / EVENTS_FILE).open("w", encoding="utf-8",
                                                                   buffering=buffer_bytes)

    # streamed -----------------------------------------------------------------------------
    def _row(self, name: str, row: Sequence[str]) -> None:
        with self._lock:
            if self._closed:
                raise ValueError(f"RunFiles({self.run_dir}) is closed")
            self._csv[name].writerow(row)

    def posture(self, t_s: float, robot_id: str, x_m: float, y_m: float, yaw_rad: float, v_mps: float,
                omega_radps: float, carrying: bool = False) -> None:
        """One robot's measured posture at one plant tick (a ``Posture`` message's fields)."""
        self._row(POSTURES_FILE, (_num(t_s), robot_id, _num(x_m), _num(y_m), _num(yaw_rad), _num(v_mps),
                                  _num(omega_radps), "1" if carrying else "0"))

    def posture_msg(self, msg: Any) -> None:
        """Same as ``posture`` from any object with a ``Posture``'s attributes (duck-typed)."""
        self.posture(msg.t_s, msg.robot_id, msg.x_m, msg.y_m, msg.yaw_rad, msg.v_mps, msg.omega_radps,
                     bool(getattr(msg, "carrying", False)))

    def cmd(self, t_s: float, robot_id: str, v_mps: float, omega_radps: float) -> None:
        """One robot's commanded input for the tick at ``t_s`` (``RobotCmd`` has ``k``: t_s = k·period)."""
        self._row(CMDS_FILE, (_num(t_s), robot_id, _num(v_mps), _num(omega_radps)))

    def nmpc(self, t_s: float, robot_id: str, solve_ms: float, solver_status: str) -> None:
        """One NMPC step of one robot (``PredictionMsg.solve_ms``/``solver_status``)."""
        self._row(NMPC_FILE, (_num(t_s), robot_id, _num(solve_ms), str(solver_status)))

    def event(self, wall_s: float, key: str, event: Mapping[str, Any] | Any) -> None:
        """One event (ContactEvent, RobotDropped or AgentEvent; a model, a JSON string or a dict)."""
        line = json.dumps({"wall_s": float(wall_s), "key": str(key), "event": _jsonable(event)},
                          separators=(",", ":"), default=str)
        with self._lock:
            if self._closed:
                raise ValueError(f"RunFiles({self.run_dir}) is closed")
            self._fh[EVENTS_FILE].write(line + "\n")

    # snapshots ----------------------------------------------------------------------------
    def _write_json(self, name: str, data: Any) -> Path:
        path = self.run_dir / name
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(data, indent=1, default=str) + "\n", encoding="utf-8")
        tmp.replace(path)
        return path

    def write_scenario(self, scenario: Any) -> Path:
        """The Scenario (a model, its JSON text or a dict) as ``scenario.json``."""
        if hasattr(scenario, "model_dump_json"):
            path = self.run_dir / SCENARIO_FILE
            path.write_text(scenario.model_dump_json(indent=1) + "\n", encoding="utf-8")
            return path
        return self._write_json(SCENARIO_FILE, _jsonable(scenario))

    def write_tasks(self, tasks: Iterable[Any]) -> Path:
        """Final TaskRecords (models or dicts) as ``tasks.json``."""
        return self._write_json(TASKS_FILE, [_jsonable(t) for t in tasks])

    def write_orders(self, orders: Iterable[Any]) -> Path:
        """Final OrderStates (models or dicts) as ``orders.json``."""
        return self._write_json(ORDERS_FILE, [_jsonable(o) for o in orders])

    def write_processes(self, exit_codes: Mapping[str, int | None]) -> Path:
        """Exit code of every launched process (None: unknown / still running) as ``processes.json``."""
        return self._write_json(PROCESSES_FILE, {str(k): (None if v is None else int(v))
                                                 for k, v in exit_codes.items()})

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

    def __enter__(self) -> RunFiles:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------
# Report parameters and result
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Tolerance:
    """A sample violates limit L when |value| > L·(1 + rel) + abs (per quantity)."""

    rel: float = 0.10
    v_abs_mps: float = 0.02
    omega_abs_radps: float = 0.05
    a_x_abs_mps2: float = 0.05
    a_y_abs_mps2: float = 0.05
    a_x_smooth_samples: int = 3  # centred moving average of the finite-difference dv/dt

    def as_dict(self) -> dict[str, Any]:
        return {
            "rule": "|value| > limit*(1+rel) + abs",
            "rel": self.rel, "v_abs_mps": self.v_abs_mps, "omega_abs_radps": self.omega_abs_radps,
            "a_x_abs_mps2": self.a_x_abs_mps2, "a_y_abs_mps2": self.a_y_abs_mps2,
            "a_x": f"dv/dt of the measured v (finite difference), centred moving average over "
                   f"{self.a_x_smooth_samples} samples (fewer at the ends)",
            "a_y": "v*omega of the measured posture",
        }


@dataclass(frozen=True, kw_only=True)
class ReportParams:
    tolerance: Tolerance = field(default_factory=Tolerance)
    max_pairs: int = 3
    dpi: int = 110


@dataclass(frozen=True)
class Metrics:
    """What ``write_report`` computed: ``data`` is exactly what ``metrics.json`` holds."""

    data: dict[str, Any]
    path: Path

    @property
    def ok(self) -> bool:
        return bool(self.data.get("ok", False))

    @property
    def notes(self) -> list[str]:
        return list(self.data.get("notes", []))

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def summary(self) -> str:
        """A few human-readable lines (what the CLI prints)."""
        d = self.data
        lines = [f"run {d.get('run_dir')}: {'OK' if self.ok else 'NOT OK'}"]
        ms = d.get("makespan_s")
        lines.append(f"  makespan_s: {'-' if ms is None else f'{ms:.2f}'}")
        for oid, o in (d.get("budget") or {}).items():
            reason = f" ({o['reason']})" if o.get("reason") else ""
            lines.append(f"  order {oid}: {o.get('status')} {o.get('parts_done')}/{o.get('quantity')} parts, "
                         f"spent {o.get('spent')} of {o.get('budget')}{reason}")
        t = d.get("tasks") or {}
        lines.append(f"  tasks: {t.get('total', 0)} {json.dumps(t.get('by_kind', {}))}, "
                     f"awarded_once={t.get('awarded_once')}")
        sep = d.get("min_separation_m")
        sep_txt = "-" if sep is None else f"{sep:.3f}"
        lines.append(f"  min separation: {sep_txt} m (delta {d.get('delta_m')} m), "
                     f"contacts: {(d.get('contacts') or {}).get('count', 0)}")
        dist = d.get("distance_m") or {}
        if dist:
            lines.append("  distance_m: " + ", ".join(f"{k} {v:.2f}" for k, v in dist.items()))
        cv = (d.get("constraint_violations") or {}).get("total", {})
        lines.append(f"  constraint violations: {json.dumps(cv)}")
        nm = (d.get("nmpc_solve_ms") or {}).get("overall", {})
        lines.append(f"  nmpc solve ms: p50 {nm.get('p50')} p95 {nm.get('p95')} max {nm.get('max')} "
                     f"n {nm.get('n')}; solver failures: {(d.get('solver_failures') or {}).get('steps', 0)}")
        au = (d.get("auctions") or {}).get("wall_ms", {})
        lines.append(f"  auction wall ms: p50 {au.get('p50')} p95 {au.get('p95')} max {au.get('max')} "
                     f"n {au.get('n')}")
        crashed = (d.get("processes") or {}).get("crashed", {})
        if crashed:
            lines.append(f"  crashed processes: {crashed}")
        lines.append(f"  plots: {json.dumps(d.get('plots', {}))}")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Track:
    """One robot's measured postures, sorted by time (one entry per tick)."""

    robot_id: str
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    v_mps: np.ndarray
    omega_radps: np.ndarray
    carrying: np.ndarray  # bool


class _Reader:
    """Tolerant reader of a run directory: every problem becomes a note, never an exception."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.notes: list[str] = []
        self.missing: list[str] = []

    def _path(self, name: str) -> Path | None:
        p = self.run_dir / name
        if not p.is_file():
            self.missing.append(name)
            self.notes.append(f"{name} is missing")
            return None
        return p

    def json_file(self, name: str) -> Any:
        p = self._path(name)
        if p is None:
            return None
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as err:
            self.notes.append(f"{name}: cannot read ({err.strerror})")
            return None
        if not text.strip():
            self.notes.append(f"{name} is empty")
            return None
        try:
            return json.loads(text)
        except json.JSONDecodeError as err:
            self.notes.append(f"{name}: not JSON ({err.msg} at line {err.lineno})")
            return None

    def csv_rows(self, name: str, columns: Sequence[str], numeric: Sequence[str]) -> list[dict[str, Any]]:
        """Rows as dicts, the ``numeric`` columns parsed to float; bad rows are skipped and counted."""
        p = self._path(name)
        if p is None:
            return []
        rows: list[dict[str, Any]] = []
        bad = 0
        try:
            with p.open(newline="", encoding="utf-8") as fh:
                reader = csv.DictReader(fh)
                header = reader.fieldnames or []
                absent = [c for c in columns if c not in header]
                if not header:
                    self.notes.append(f"{name} is empty (no header)")
                    return []
                if absent:
                    self.notes.append(f"{name}: header lacks {absent}; file ignored")
                    return []
                for raw in reader:
                    try:
                        row: dict[str, Any] = {c: raw[c] for c in columns}
                        for c in numeric:
                            row[c] = float(row[c])
                        if not math.isfinite(row.get("t_s", 0.0)):
                            raise ValueError("t_s not finite")
                    except (TypeError, ValueError, KeyError):
                        bad += 1
                        continue
                    rows.append(row)
        except (OSError, csv.Error, UnicodeDecodeError) as err:
            self.notes.append(f"{name}: cannot read ({err})")
        if bad:
            self.notes.append(f"{name}: {bad} malformed rows skipped")
        if not rows:
            self.notes.append(f"{name} has no data rows")
        return rows

    def events(self) -> list[dict[str, Any]]:
        p = self._path(EVENTS_FILE)
        if p is None:
            return []
        out: list[dict[str, Any]] = []
        bad = 0
        try:
            with p.open(encoding="utf-8") as fh:
                for line in fh:
                    if not line.strip():
                        continue
                    try:
                        rec = json.loads(line)
                        if not isinstance(rec, dict) or not isinstance(rec.get("event"), dict):
                            raise ValueError("not an event record")
                    except ValueError:
                        bad += 1
                        continue
                    out.append(rec)
        except (OSError, UnicodeDecodeError) as err:
            self.notes.append(f"{EVENTS_FILE}: cannot read ({err})")
        if bad:
            self.notes.append(f"{EVENTS_FILE}: {bad} malformed lines skipped")
        return out

    def scenario(self) -> Any:
        """The Scenario model, or None (noted) when missing or invalid."""
        from fabcore.scenario import Scenario

        p = self._path(SCENARIO_FILE)
        if p is None:
            return None
        try:
            return Scenario.model_validate_json(p.read_bytes())
        except Exception as err:  # pydantic ValidationError, OSError: the report goes on without it
            first = str(err).splitlines()[0] if str(err) else type(err).__name__
            self.notes.append(f"{SCENARIO_FILE}: invalid scenario ({first})")
            return None


def _truthy(text: Any) -> bool:
    return str(text).strip().lower() in ("1", "1.0", "true", "yes")


def _tracks(rows: list[dict[str, Any]], tick_s: float) -> dict[str, Track]:
    """Group posture rows by robot; one sample per tick (the last row wins), sorted by time."""
    by_robot: dict[str, dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in rows:
        by_robot[r["robot_id"]][round(r["t_s"] / tick_s)] = r
    out: dict[str, Track] = {}
    for rid, by_k in by_robot.items():
        rs = [by_k[k] for k in sorted(by_k)]

        def col(c: str, rs: list[dict[str, Any]] = rs) -> np.ndarray:
            return np.array([r[c] for r in rs], dtype=float)

        out[rid] = Track(rid, col("t_s"), col("x_m"), col("y_m"), col("yaw_rad"), col("v_mps"),
                         col("omega_radps"), np.array([_truthy(r["carrying"]) for r in rs], dtype=bool))
    return out


def _pct(values: Iterable[float]) -> dict[str, float | int | None]:
    a = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"p50": None, "p95": None, "max": None, "n": 0}
    return {"p50": round(float(np.percentile(a, 50)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "max": round(float(a.max()), 3), "n": int(a.size)}


def _clean(obj: Any) -> Any:
    """JSON-safe: non-finite floats become null, numpy scalars plain numbers, tuples lists."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _pair_key(a: str, b: str) -> str:
    lo, hi = sorted((a, b))
    return f"{lo}|{hi}"


# ---------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Segment:
    """One Gantt bar: ``row`` is a robot or machine id."""

    row: str
    t0_s: float
    t1_s: float
    phase: str  # "travel", "carry", "process"
    order_id: str
    label: str
    complete: bool


def _history(task: Mapping[str, Any]) -> list[tuple[float, str, str | None]]:
    out: list[tuple[float, str, str | None]] = []
    for h in task.get("history") or []:
        try:
            t, st = float(h[0]), str(h[1])
            who = h[2] if len(h) > 2 and h[2] is not None else None
        except (TypeError, ValueError, IndexError):
            continue
        if math.isfinite(t):
            out.append((t, st, None if who is None else str(who)))
    out.sort(key=lambda e: e[0])
    return out


def _task_segments(task: Mapping[str, Any], end_s: float) -> list[_Segment]:
    """Bars of one task: robots travel (awarded→picked_up) and carry (picked_up→delivered);
    machines process (processing→done). A bar cut by a failure, re-auction or the end is incomplete."""
    segs: list[_Segment] = []
    kind = task.get("kind")
    oid = str(task.get("order_id", "?"))
    label = f"{oid}.{task.get('part', '?')}" + (f" {task['step']}" if task.get("step") else "")
    cur: tuple[str, str, float] | None = None  # (who, phase, t0)

    def close(t: float, complete: bool) -> None:
        if cur is not None and t >= cur[2]:
            segs.append(_Segment(cur[0], cur[2], t, cur[1], oid, label, complete))

    for t, st, who_raw in _history(task):
        who = who_raw or (cur[0] if cur else None) or task.get("assignee")
        if kind == "transport":
            if st == "awarded":
                close(t, False)
                cur = (str(who), "travel", t) if who else None
            elif st == "picked_up":
                close(t, cur is not None and cur[0] == who and cur[1] == "travel")
                cur = (str(who), "carry", t) if who else None
            elif st == "delivered":
                close(t, cur is not None and cur[1] == "carry")
                cur = None
            elif st in ("failed", "open"):
                close(t, False)
                cur = None
        elif st == "processing":
            close(t, False)
            cur = (str(who), "process", t) if who else None
        elif st == "done":
            close(t, cur is not None)
            cur = None
        elif st in ("failed", "open", "awarded"):
            close(t, False)
            cur = None
    if cur is not None:
        close(max(end_s, cur[2]), False)
    return segs


def _segments(tasks: list[dict[str, Any]], end_s: float) -> list[_Segment]:
    return [s for t in tasks for s in _task_segments(t, end_s)]


def _task_metrics(tasks: list[dict[str, Any]]) -> dict[str, Any]:
    by_kind: dict[str, Counter[str]] = defaultdict(Counter)
    multi: list[str] = []
    reawarded: list[str] = []
    for t in tasks:
        by_kind[str(t.get("kind", "?"))][str(t.get("status", "?"))] += 1
        hist = _history(t)
        holding = ("picked_up", "delivered", "processing", "done")
        holders = {who for _, st, who in hist if who and st in holding}
        if len(holders) > 1:
            multi.append(str(t.get("task_id")))
        if len({who for _, st, who in hist if who and st == "awarded"}) > 1:
            reawarded.append(str(t.get("task_id")))
    return {
        "total": len(tasks),
        "by_kind": {k: dict(sorted(c.items())) for k, c in sorted(by_kind.items())},
        "awarded_once": not multi,
        "awarded_once_definition": "no task has two different assignees in picked_up/delivered "
                                   "(transport) or processing/done (process) entries of its history",
        "held_by_several": multi,
        "reawarded": reawarded,
    }


def _order_metrics(orders_raw: Any, tasks: list[dict[str, Any]], notes: list[str]
                   ) -> tuple[dict[str, dict[str, Any]], float | None, bool]:
    """Per-order budget and finish time, the makespan (last done order's finish) and all-done."""
    finish_by_order: dict[str, float] = {}
    for t in tasks:
        for ts, st, _ in _history(t):
            if st in ("delivered", "done"):
                oid = str(t.get("order_id"))
                finish_by_order[oid] = max(finish_by_order.get(oid, ts), ts)
    orders: dict[str, dict[str, Any]] = {}
    if isinstance(orders_raw, list):
        for o in orders_raw:
            if not isinstance(o, dict) or "order_id" not in o:
                notes.append(f"{ORDERS_FILE}: an entry without order_id was ignored")
                continue
            oid = str(o["order_id"])
            finish = finish_by_order.get(oid)
            if finish is None and o.get("status") in ("done", "failed"):
                finish = o.get("t_s")
            orders[oid] = {k: o.get(k) for k in ("status", "parts_done", "quantity", "spent", "budget",
                                                 "reason")} | {"finish_s": finish}
    elif orders_raw is not None:
        notes.append(f"{ORDERS_FILE}: not a list")
    for oid in sorted({str(t.get("order_id")) for t in tasks} - set(orders)):
        notes.append(f"order {oid} has tasks but no final state in {ORDERS_FILE}")
        orders[oid] = {"status": "unknown", "parts_done": None, "quantity": None, "spent": None,
                       "budget": None, "reason": "no final order state recorded",
                       "finish_s": finish_by_order.get(oid)}
    done = [o["finish_s"] for o in orders.values() if o["status"] == "done" and o["finish_s"] is not None]
    makespan = max(done) if done else None
    all_done = bool(orders) and all(o["status"] == "done" for o in orders.values())
    return orders, makespan, all_done


def _separations(tracks: dict[str, Track], tick_s: float
                 ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """R_ij(t) on the ticks both robots have a posture, for every pair: key "a|b" -> (t_s, R_m)."""
    ids = sorted(tracks)
    ks = {r: np.round(tracks[r].t_s / tick_s).astype(np.int64) for r in ids}
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            _, ia, ib = np.intersect1d(ks[a], ks[b], assume_unique=True, return_indices=True)
            ta, tb = tracks[a], tracks[b]
            r = np.hypot(ta.x_m[ia] - tb.x_m[ib], ta.y_m[ia] - tb.y_m[ib])
            out[_pair_key(a, b)] = (ta.t_s[ia], r)
    return out


def _smooth(a: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average; the window shrinks at the ends (no zero padding)."""
    if window <= 1 or a.size == 0:
        return a.copy()
    half = window // 2
    c = np.concatenate([[0.0], np.cumsum(a)])
    lo = np.clip(np.arange(a.size) - half, 0, a.size)
    hi = np.clip(np.arange(a.size) + half + 1, 0, a.size)
    return (c[hi] - c[lo]) / (hi - lo)


def _accel(track: Track, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, a_x) with a_x = dv/dt (finite difference at the interval midpoints, smoothed)."""
    if track.t_s.size < 2:
        return np.zeros(0), np.zeros(0)
    dt = np.diff(track.t_s)
    good = dt > 0
    ax = np.diff(track.v_mps)[good] / dt[good]
    tm = (track.t_s[:-1] + dt / 2)[good]
    return tm, _smooth(ax, window)


def _limits_of(scenario: Any, robot_id: str) -> Any:
    from fabcore.scenario import RobotLimits

    if scenario is not None:
        for r in scenario.robots:
            if r.id == robot_id:
                return r.limits
    return RobotLimits()


def _violations(tracks: dict[str, Track], scenario: Any, tol: Tolerance) -> dict[str, Any]:
    per: dict[str, Any] = {}
    total: Counter[str] = Counter()
    for rid, tr in sorted(tracks.items()):
        lim = _limits_of(scenario, rid)
        _, ax = _accel(tr, tol.a_x_smooth_samples)
        ay = tr.v_mps * tr.omega_radps
        quantities = {
            "v": (tr.v_mps, lim.v_max_mps, tol.v_abs_mps),
            "omega": (tr.omega_radps, lim.omega_max_radps, tol.omega_abs_radps),
            "a_x": (ax, lim.a_x_max_mps2, tol.a_x_abs_mps2),
            "a_y": (ay, lim.a_y_max_mps2, tol.a_y_abs_mps2),
        }
        counts: dict[str, int] = {}
        peaks: dict[str, float | None] = {}
        limits: dict[str, float] = {}
        for q, (vals, limit, abs_tol) in quantities.items():
            finite = np.abs(vals[np.isfinite(vals)])
            counts[q] = int(np.count_nonzero(finite > limit * (1 + tol.rel) + abs_tol))
            peaks[q] = round(float(finite.max()), 4) if finite.size else None
            limits[q] = limit
            total[q] += counts[q]
        per[rid] = {"counts": counts, "peak_abs": peaks, "limits": limits, "samples": int(tr.t_s.size)}
    return {"total": {q: total[q] for q in ("v", "omega", "a_x", "a_y")}, "per_robot": per,
            "tolerance": tol.as_dict()}


def _distance(track: Track) -> float:
    d = np.hypot(np.diff(track.x_m), np.diff(track.y_m))
    return float(np.nansum(d))


# ---------------------------------------------------------------------------------------
# Plots (matplotlib's object API on the Agg canvas: no pyplot state, no display)
# ---------------------------------------------------------------------------------------
def _figure(w_in: float, h_in: float, layout: Literal["constrained"] | None = None) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path, dpi: int) -> None:
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    fig.clear()


def _colours(n: int) -> list[Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(max(n, 1))]


def _plot_gantt(path: Path, segs: list[_Segment], robot_rows: list[str], machine_rows: list[str],
                order_ids: list[str], dpi: int) -> None:
    from matplotlib.patches import Patch

    rows = robot_rows + machine_rows
    colour = dict(zip(order_ids, _colours(len(order_ids)), strict=False))
    fig = _figure(11.0, 1.2 + 0.55 * len(rows))
    ax = fig.add_subplot(1, 1, 1)
    y_of = {r: len(rows) - 1 - i for i, r in enumerate(rows)}
    t_max = max((s.t1_s for s in segs), default=1.0)
    for s in segs:
        if s.row not in y_of:
            continue
        c = colour.get(s.order_id, "grey")
        style: dict[str, Any] = {"facecolor": c, "edgecolor": "black", "linewidth": 0.6}
        if s.phase == "travel":
            style |= {"alpha": 0.45, "hatch": "//"}
        if not s.complete:
            style |= {"edgecolor": "red", "linestyle": "--", "linewidth": 1.2}
        ax.barh(y_of[s.row], s.t1_s - s.t0_s, left=s.t0_s, height=0.6, **style)
        if s.phase != "travel" and (s.t1_s - s.t0_s) > 0.06 * t_max:
            ax.text((s.t0_s + s.t1_s) / 2, y_of[s.row], s.label, ha="center", va="center", fontsize=7)
    ax.set_yticks([y_of[r] for r in rows], rows)
    if robot_rows and machine_rows:
        ax.axhline(len(machine_rows) - 0.5, color="grey", linewidth=0.8)
    ax.set_xlabel("simulated time t [s]")
    ax.set_title("task assignment (robots: travel to pickup hatched, carrying solid; machines: processing)")
    ax.set_xlim(0.0, t_max * 1.02)
    ax.grid(axis="x", alpha=0.3)
    handles = [Patch(facecolor=colour[o], edgecolor="black", label=f"order {o}") for o in order_ids]
    handles += [Patch(facecolor="white", edgecolor="black", hatch="//", label="travel to pickup"),
                Patch(facecolor="lightgrey", edgecolor="black", label="carrying / processing"),
                Patch(facecolor="white", edgecolor="red", linestyle="--", label="cut short")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    _save(fig, path, dpi)


def _plot_trajectories(path: Path, scenario: Any, tracks: dict[str, Track], dpi: int) -> None:
    from matplotlib.patches import Circle, Rectangle

    if scenario is not None:
        w_m, h_m = scenario.floor.width_m, scenario.floor.height_m
    else:
        xs = np.concatenate([t.x_m for t in tracks.values()])
        ys = np.concatenate([t.y_m for t in tracks.values()])
        w_m, h_m = float(np.nanmax(xs)) + 0.5, float(np.nanmax(ys)) + 0.5
    fig = _figure(min(14.0, 2.0 + 1.6 * w_m), min(10.0, 1.0 + 1.6 * h_m))
    ax = fig.add_subplot(1, 1, 1)
    ax.add_patch(Rectangle((0, 0), w_m, h_m, fill=False, edgecolor="black", linewidth=1.5))
    if scenario is not None:
        boxes = [(b, "dimgrey", "") for b in scenario.walls]
        boxes += [(m, "steelblue", m.id) for m in scenario.machines]
        boxes += [(s, "seagreen" if s.kind == "input" else "darkorange", s.id) for s in scenario.stations]
        for b, c, name in boxes:
            ax.add_patch(Rectangle((b.x_min_m, b.y_min_m), b.size_x_m, b.size_y_m, facecolor=c, alpha=0.35,
                                   edgecolor=c))
            if name:
                ax.text(b.x_m, b.y_m, name, ha="center", va="center", fontsize=8, weight="bold")
            dock = getattr(b, "dock", None)
            if dock is not None:
                ax.plot(dock.x_m, dock.y_m, marker="x", color=c, markersize=7)
                ax.annotate("", xy=(dock.x_m + 0.2 * math.cos(dock.yaw_rad), dock.y_m + 0.2 * math.sin(
                    dock.yaw_rad)), xytext=(dock.x_m, dock.y_m), arrowprops={"arrowstyle": "->", "color": c})
    radius_m = scenario.robot_body.chassis_radius_m if scenario is not None else 0.15
    for (rid, tr), c in zip(sorted(tracks.items()), _colours(len(tracks)), strict=False):
        ax.plot(tr.x_m, tr.y_m, color=c, linewidth=1.0, label=rid)
        carry = np.where(tr.carrying, tr.y_m, np.nan)
        ax.plot(tr.x_m, carry, color=c, linewidth=3.0, alpha=0.7)
        ax.plot(tr.x_m[0], tr.y_m[0], marker="o", color=c, markersize=7, markeredgecolor="black")
        ax.plot(tr.x_m[-1], tr.y_m[-1], marker="s", color=c, markersize=7, markeredgecolor="black")
        ax.add_patch(Circle((tr.x_m[-1], tr.y_m[-1]), radius_m, fill=False, edgecolor=c, linestyle=":"))
    ax.set_xlim(-0.1, w_m + 0.1)
    ax.set_ylim(-0.1, h_m + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("driven paths (o start, ■ end, thick: carrying); boxes: machines, stations (x: dock)")
    if tracks:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    else:
        ax.text(w_m / 2, h_m / 2, "no postures recorded", ha="center", va="center", color="red")
    _save(fig, path, dpi)


def _plot_separation(path: Path, seps: dict[str, tuple[np.ndarray, np.ndarray]], pairs: list[str],
                     delta_m: float, contact_m: float, dpi: int) -> None:
    fig = _figure(9.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for key, c in zip(pairs, _colours(len(pairs)), strict=False):
        t, r = seps[key]
        ax.plot(t, r, color=c, label=f"R_{key.replace('|', ',')}(t), min {np.nanmin(r):.3f} m")
    ax.axhline(delta_m, color="red", linestyle="--", label=f"δ = {delta_m} m")
    ax.axhline(contact_m, color="black", linestyle=":", linewidth=0.8, label=f"contact {contact_m:.2f} m")
    ax.set_xlabel("simulated time t [s]")
    ax.set_ylabel("centre distance R_ij [m]")
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"separation of the {len(pairs)} closest pair(s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path, dpi)


def _plot_inputs(path: Path, tracks: dict[str, Track], cmds: dict[str, dict[str, np.ndarray]], scenario: Any,
                 tol: Tolerance, dpi: int) -> None:
    ids = sorted(tracks)
    fig = _figure(14.0, 1.0 + 2.2 * len(ids), layout="constrained")
    axes = fig.subplots(len(ids), 4, squeeze=False, sharex=True)
    for row, rid in enumerate(ids):
        tr, lim = tracks[rid], _limits_of(scenario, rid)
        tax, axv = _accel(tr, tol.a_x_smooth_samples)
        panels = [
            ("v [m/s]", tr.t_s, tr.v_mps, lim.v_max_mps, tol.v_abs_mps, "v_mps"),
            ("ω [rad/s]", tr.t_s, tr.omega_radps, lim.omega_max_radps, tol.omega_abs_radps, "omega_radps"),
            ("a_x = dv/dt [m/s²]", tax, axv, lim.a_x_max_mps2, tol.a_x_abs_mps2, None),
            ("a_y = vω [m/s²]", tr.t_s, tr.v_mps * tr.omega_radps, lim.a_y_max_mps2, tol.a_y_abs_mps2, None),
        ]
        for col, (name, t, vals, limit, abs_tol, cmd_col) in enumerate(panels):
            ax = axes[row][col]
            ax.plot(t, vals, linewidth=1.0, label="measured")
            if cmd_col and rid in cmds:
                ax.plot(cmds[rid]["t_s"], cmds[rid][cmd_col], linewidth=0.8, linestyle="--", alpha=0.8,
                        label="commanded")
            threshold = limit * (1 + tol.rel) + abs_tol
            for sgn in (1, -1):
                ax.axhline(sgn * limit, color="red", linestyle="--", linewidth=0.8)
                ax.axhline(sgn * threshold, color="grey", linestyle=":", linewidth=0.8)
            ax.set_title(f"{rid}: {name}", fontsize=9)
            ax.grid(alpha=0.3)
            if row == len(ids) - 1:
                ax.set_xlabel("t [s]")
            if row == 0 and col < 2:
                ax.legend(fontsize=7)
    fig.suptitle("measured inputs against their limits (red dashed: ±limit, grey dotted: violation threshold)")
    _save(fig, path, dpi)


# ---------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------
def write_report(run_dir: Path | str, params: ReportParams | None = None) -> Metrics:
    """Read a run directory and write its plots and ``metrics.json``.

    Requires: a directory (the files of the module docstring; any may be missing or empty) whose
    ``RunFiles`` has been closed (or flushed): buffered rows are not on disk before that.
    Provides: gantt.png, trajectories.png, separation.png, inputs.png (each only when there is
    something to draw; ``plots`` in metrics.json says which were written or why not) and
    metrics.json; returns the same data as ``Metrics``. Never raises on bad inputs, only when
    the directory itself cannot be written.
    """
    p = params or ReportParams()
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    rd = _Reader(run)
    notes = rd.notes

    scenario = rd.scenario()
    tick_s = scenario.plant.control_period_s if scenario is not None else 0.1
    delta_m = scenario.delta_m if scenario is not None else None
    if scenario is None:
        notes.append("no scenario: limits are RobotLimits defaults, tick 0.1 s, δ unknown, no floor layout")

    postures = rd.csv_rows(POSTURES_FILE, POSTURE_COLUMNS,
                           ("t_s", "x_m", "y_m", "yaw_rad", "v_mps", "omega_radps"))
    cmd_rows = rd.csv_rows(CMDS_FILE, CMD_COLUMNS, ("t_s", "v_mps", "omega_radps"))
    nmpc_rows = rd.csv_rows(NMPC_FILE, NMPC_COLUMNS, ("t_s", "solve_ms"))
    tasks_raw = rd.json_file(TASKS_FILE)
    orders_raw = rd.json_file(ORDERS_FILE)
    procs_raw = rd.json_file(PROCESSES_FILE)
    events = rd.events()

    tasks: list[dict[str, Any]] = []
    if isinstance(tasks_raw, list):
        tasks = [t for t in tasks_raw if isinstance(t, dict)]
        if len(tasks) != len(tasks_raw):
            notes.append(f"{TASKS_FILE}: {len(tasks_raw) - len(tasks)} entries that are not objects ignored")
    elif tasks_raw is not None:
        notes.append(f"{TASKS_FILE}: not a list")

    tracks = _tracks(postures, tick_s)
    cmds: dict[str, dict[str, np.ndarray]] = {}
    for rid in sorted({r["robot_id"] for r in cmd_rows}):
        rs = sorted((r for r in cmd_rows if r["robot_id"] == rid), key=lambda r: r["t_s"])
        cmds[rid] = {c: np.array([r[c] for r in rs]) for c in ("t_s", "v_mps", "omega_radps")}

    # time span -----------------------------------------------------------------------------
    times = [float(tr.t_s[-1]) for tr in tracks.values() if tr.t_s.size]
    times += [h[0] for t in tasks for h in _history(t)]
    end_s = max(times) if times else 0.0

    orders, makespan_s, all_done = _order_metrics(orders_raw, tasks, notes)
    if not orders:
        notes.append("no orders recorded")

    # separation and contacts ---------------------------------------------------------------
    seps = _separations(tracks, tick_s)
    per_pair: dict[str, Any] = {}
    for key, (t, r) in seps.items():
        if r.size == 0:
            per_pair[key] = {"min_m": None, "t_s": None, "samples": 0}
            continue
        i = int(np.nanargmin(r))
        per_pair[key] = {"min_m": round(float(r[i]), 4), "t_s": round(float(t[i]), 3), "samples": int(r.size)}
        if delta_m is not None:
            per_pair[key]["below_delta_samples"] = int(np.count_nonzero(r < delta_m))
    mins = [v["min_m"] for v in per_pair.values() if v["min_m"] is not None]
    min_sep = min(mins) if mins else None
    if len(tracks) < 2:
        notes.append("fewer than two robots with postures: no separation")

    robot_ids_known = {r.id for r in scenario.robots} if scenario is not None else set(tracks)
    contacts_by_pair: Counter[str] = Counter()
    contacts_rr = 0
    event_kinds: Counter[str] = Counter()
    agent_what: Counter[str] = Counter()
    auction_ms: list[float] = []
    auction_bids: list[float] = []
    solver_failure_events = 0
    dropped: list[dict[str, Any]] = []
    for rec in events:
        ev = rec["event"]
        kind = str(ev.get("kind", "?"))
        event_kinds[kind] += 1
        if kind == "contact":
            a, b = str(ev.get("a")), str(ev.get("b"))
            contacts_by_pair[_pair_key(a, b)] += 1
            contacts_rr += int(a in robot_ids_known and b in robot_ids_known)
        elif kind == "robot_dropped":
            dropped.append({"robot_id": ev.get("robot_id"), "t_s": ev.get("t_s"), "reason": ev.get("reason")})
        elif kind == "agent":
            what = str(ev.get("what"))
            agent_what[what] += 1
            detail = ev.get("detail") or {}
            if what == "auction" and isinstance(detail, dict):
                try:
                    auction_ms.append(float(detail["wall_ms"]))
                except (KeyError, TypeError, ValueError):
                    pass
                if isinstance(detail.get("bids"), int | float):
                    auction_bids.append(float(detail["bids"]))
            elif what == "solver_failure":
                solver_failure_events += 1

    # NMPC -----------------------------------------------------------------------------------
    nmpc_by_robot: dict[str, list[float]] = defaultdict(list)
    status_counts: Counter[str] = Counter()
    failed_by_robot: Counter[str] = Counter()
    for row in nmpc_rows:
        nmpc_by_robot[row["robot_id"]].append(row["solve_ms"])
        st = str(row["solver_status"])
        status_counts[st] += 1
        if st.strip().lower() not in SOLVER_OK_STATUSES:
            failed_by_robot[row["robot_id"]] += 1

    # processes ------------------------------------------------------------------------------
    codes: dict[str, int | None] = {}
    if isinstance(procs_raw, dict):
        for name, code in procs_raw.items():
            codes[str(name)] = code if isinstance(code, int) else None
    elif procs_raw is not None:
        notes.append(f"{PROCESSES_FILE}: not an object")
    crashed = {n: c for n, c in codes.items() if c is None or c not in CLEAN_EXIT_CODES}
    if not codes:
        notes.append("no process exit codes recorded: cannot confirm that no process crashed")

    ok = all_done and bool(codes) and not crashed

    data: dict[str, Any] = {
        "run_dir": str(run),
        "scenario": scenario.name if scenario is not None else None,
        "ok": ok,
        "ok_definition": "every recorded order is done, process exit codes are recorded and all are in "
                         f"{sorted(CLEAN_EXIT_CODES)} (0 or SIGTERM from the launcher's stop)",
        "all_orders_done": all_done,
        "makespan_s": None if makespan_s is None else round(makespan_s, 3),
        "makespan_definition": "latest finish among done orders; an order's finish is its last "
                               "delivered/done task transition (else its final state's t_s)",
        "end_s": round(end_s, 3),
        "tasks": _task_metrics(tasks),
        "distance_m": {rid: round(_distance(tr), 4) for rid, tr in sorted(tracks.items())},
        "delta_m": delta_m,
        "min_separation_m": min_sep,
        "separation": {"per_pair": per_pair, "tick_s": tick_s},
        "contacts": {"count": sum(contacts_by_pair.values()), "robot_robot": contacts_rr,
                     "by_pair": dict(sorted(contacts_by_pair.items()))},
        "constraint_violations": _violations(tracks, scenario, p.tolerance),
        "nmpc_solve_ms": {"overall": _pct(v for vs in nmpc_by_robot.values() for v in vs),
                          "per_robot": {rid: _pct(vs) for rid, vs in sorted(nmpc_by_robot.items())}},
        "solver_failures": {"steps": sum(failed_by_robot.values()),
                            "per_robot": dict(sorted(failed_by_robot.items())),
                            "status_counts": dict(sorted(status_counts.items())),
                            "events": solver_failure_events,
                            "ok_statuses": sorted(SOLVER_OK_STATUSES)},
        "auctions": {"wall_ms": _pct(auction_ms), "bids": _pct(auction_bids)},
        "budget": orders,
        "events": {"by_kind": dict(sorted(event_kinds.items())),
                   "agent_by_what": dict(sorted(agent_what.items())), "robots_dropped": dropped},
        "processes": {"exit_codes": codes, "crashed": crashed},
        "missing": rd.missing,
        "notes": notes,
        "plots": {},
    }

    # plots ----------------------------------------------------------------------------------
    plots: dict[str, str] = data["plots"]

    def attempt(name: str, reason_if_empty: str | None, draw: Any) -> None:
        out = run / name
        if reason_if_empty is not None:
            out.unlink(missing_ok=True)
            plots[name] = f"skipped: {reason_if_empty}"
            return
        try:
            draw(out)
            plots[name] = "written"
        except Exception as err:  # a plotting failure must not cost the metrics
            out.unlink(missing_ok=True)
            plots[name] = f"failed: {type(err).__name__}: {err}"
            notes.append(f"{name} could not be drawn: {type(err).__name__}: {err}")

    segs = _segments(tasks, end_s)
    robot_rows = [r.id for r in scenario.robots] if scenario is not None else []
    machine_rows = [m.id for m in scenario.machines] if scenario is not None else []
    for s in segs:
        rows = robot_rows if s.phase in ("travel", "carry") else machine_rows
        if s.row not in robot_rows and s.row not in machine_rows:
            rows.append(s.row)
    order_ids = [o.id for o in scenario.orders] if scenario is not None else []
    order_ids += sorted({s.order_id for s in segs} - set(order_ids))
    attempt(GANTT_PNG, None if segs else "no task history with an assignee",
            lambda out: _plot_gantt(out, segs, robot_rows, machine_rows, order_ids, p.dpi))
    attempt(TRAJECTORIES_PNG, None if (tracks or scenario is not None) else "no postures and no scenario",
            lambda out: _plot_trajectories(out, scenario, tracks, p.dpi))
    closest = sorted((k for k, v in per_pair.items() if v["min_m"] is not None),
                     key=lambda k: per_pair[k]["min_m"])[: p.max_pairs]
    contact_m = 2 * (scenario.robot_body.chassis_radius_m if scenario is not None else 0.15)
    attempt(SEPARATION_PNG, None if closest else "fewer than two robots with common posture ticks",
            lambda out: _plot_separation(out, seps, closest, delta_m if delta_m is not None else 0.4,
                                         contact_m, p.dpi))
    attempt(INPUTS_PNG, None if tracks else "no postures",
            lambda out: _plot_inputs(out, tracks, cmds, scenario, p.tolerance, p.dpi))
    data["separation"]["plotted_pairs"] = closest

    data = _clean(data)
    path = run / METRICS_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(path)
    return Metrics(data, path)


def report_main(argv: list[str] | None = None) -> int:
    """``microfab report RUN_DIR``: rewrite the report of a run directory and print its summary.

    Exit codes: 0 the run is ok, 1 the report was written but the run is not ok, 2 no such directory.
    """
    ap = argparse.ArgumentParser(prog="microfab report", description="rewrite the report of a run directory")
    ap.add_argument("run_dir", type=Path, help="directory written by `microfab run --out`")
    args = ap.parse_args(argv)
    if not args.run_dir.is_dir():
        print(f"microfab report: {args.run_dir} is not a directory")
        return 2
    metrics = write_report(args.run_dir)
    print(metrics.summary())
    print(f"  metrics: {metrics.path}")
    return 0 if metrics.ok else 1


if __name__ == "__main__":
    raise SystemExit(report_main())
