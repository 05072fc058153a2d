"""The figures of a run: a typed ``Metrics`` model computed from a run directory read back.

Requires: numpy, pydantic, ``deploy.rundir`` (the parsed run: typed rows and the wire models of
``bus.messages``) and ``fabcore.scenario`` (limits, δ, the tick). No matplotlib.

Provides:

- ``RunSeries.from_contents(contents)``: the time series derived from a run, shared by the metrics
  and the pictures: one ``Track`` of measured postures per robot (one sample per tick), one
  ``CmdTrack`` of commands per robot, ``PairSeries`` R_ij(t) per robot pair, the Gantt bars
  (``GanttSegment``) and the run's end time.
- ``compute_metrics(contents, series, params) -> Metrics``: every figure of metrics.json.
- ``Metrics``: frozen, ``extra="forbid"``, units in field names; ``metrics.json`` is
  ``Metrics.model_dump_json(indent=2)`` and reads back with ``Metrics.model_validate_json``.
  ``summary()`` gives the console lines; ``with_pictures`` records what ``deploy.plots`` drew.
- ``acceleration_x(track, window)``: the a_x the violation counts (and inputs.png) use;
  ``gantt_segments(tasks, end_s)``: the bars of the Gantt chart.
"""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from bus.messages import AgentEvent, ContactEvent, RobotDropped, TaskRecord
from deploy.rundir import CmdRow, PostureRow, RunContents
from fabcore.scenario import RobotLimits, Scenario

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Exit codes that are not a crash: a clean exit, or SIGTERM from the launcher's stop (as in
#: ``Launcher.failed``).
CLEAN_EXIT_CODES: frozenset[int] = frozenset({0, -15})

#: NMPC solver statuses that count as a solved step (NmpcStatus values and CasADi's own).
SOLVER_OK_STATUSES: frozenset[str] = frozenset({
    "ok", "ok_slack", "ok_fallback", "success", "solver_ret_success", "solve_succeeded",
    "solved_to_acceptable_level",
})

#: The tick assumed when the scenario is missing (the scenario's default control period).
_DEFAULT_TICK_S = 0.1

OK_DEFINITION = ("every recorded order is done; process exit codes are recorded and all are in "
                 f"{sorted(CLEAN_EXIT_CODES)} (0 or SIGTERM from the launcher's stop); no contact (robot-robot or "
                 "robot-obstacle); minimum separation >= delta - tolerance.separation_abs_m; no limit violation "
                 "(constraint_violations, by the tolerance's rule); no unresolved stall. `verdict` lists each failed "
                 "condition")
# Agent events (what=...) that mean the cell stopped making progress and could not recover by itself.
STALL_EVENTS = ("stall_unresolved",)
MAKESPAN_DEFINITION = ("latest finish among done orders; an order's finish is its last delivered/done task "
                       "transition (else its final state's t_s)")
AWARDED_ONCE_DEFINITION = ("no task has two different assignees in picked_up/delivered (transport) or "
                           "processing/done (process) entries of its history")
VIOLATION_RULE = "|value| > limit*(1+rel) + abs"


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# ---------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------
class Tolerance(_Model):
    """A sample violates limit L when |value| > L·(1 + rel) + abs (per quantity)."""

    rel: float = 0.10
    v_abs_mps: float = 0.02
    omega_abs_radps: float = 0.05
    a_x_abs_mps2: float = 0.05
    a_y_abs_mps2: float = 0.05
    a_x_smooth_samples: int = 3  # centred moving average of the finite-difference dv/dt
    separation_abs_m: float = 0.005  # postures are sampled once per tick: the minimum is read to this


class DurationStats(_Model):
    """Percentiles of durations (None when there are no samples)."""

    p50_ms: float | None
    p95_ms: float | None
    max_ms: float | None
    n: int


class CountStats(_Model):
    """Percentiles of a count (None when there are no samples)."""

    p50: float | None
    p95: float | None
    max: float | None
    n: int


class TaskMetrics(_Model):
    total: int
    by_kind: dict[str, dict[str, int]]  # kind -> final status -> tasks
    awarded_once: bool
    awarded_once_definition: str = AWARDED_ONCE_DEFINITION
    held_by_several: list[str]  # task ids carried or processed by two different assignees
    reawarded: list[str]  # task ids awarded to two different assignees


class PairSeparation(_Model):
    """R_ij over the ticks both robots of a pair have a posture."""

    min_m: float | None
    min_at_t_s: float | None
    samples: int
    below_delta_samples: int | None  # None when δ is unknown (no scenario)


class SeparationMetrics(_Model):
    tick_s: float
    per_pair: dict[str, PairSeparation]  # "R1|R2"
    closest_pairs: list[str]  # the pairs separation.png draws, closest first


class ContactMetrics(_Model):
    count: int
    robot_robot: int
    by_pair: dict[str, int]  # "A|B" -> contact events


class ViolationCounts(_Model):
    """Samples over the violation threshold, per quantity."""

    v: int
    omega: int
    a_x: int
    a_y: int


class InputPeaks(_Model):
    """Largest |value| of each measured quantity (None without samples)."""

    v_mps: float | None
    omega_radps: float | None
    a_x_mps2: float | None
    a_y_mps2: float | None


class InputLimits(_Model):
    v_max_mps: float
    omega_max_radps: float
    a_x_max_mps2: float
    a_y_max_mps2: float


class RobotViolations(_Model):
    counts: ViolationCounts
    peak_abs: InputPeaks
    limits: InputLimits
    samples: int


class ConstraintViolations(_Model):
    rule: str = VIOLATION_RULE
    a_x_definition: str
    a_y_definition: str = "v*omega of the measured posture"
    tolerance: Tolerance
    total: ViolationCounts
    per_robot: dict[str, RobotViolations]


class NmpcSolveTimes(_Model):
    overall: DurationStats
    per_robot: dict[str, DurationStats]


class SolverFailures(_Model):
    steps: int  # nmpc.csv rows whose status is not in ok_statuses
    per_robot: dict[str, int]
    status_counts: dict[str, int]
    failure_events: int  # "solver_failure" agent events
    ok_statuses: list[str]


class AuctionMetrics(_Model):
    wall_time: DurationStats
    bids_per_auction: CountStats


class OrderOutcome(_Model):
    """An order's final state (``unknown``: tasks were recorded but no final state) and finish time."""

    status: Literal["waiting", "running", "done", "failed", "unknown"]
    parts_done: int | None
    quantity: int | None
    spent: float | None
    budget: float | None
    reason: str
    finish_s: float | None


class DroppedRobot(_Model):
    robot_id: str
    t_s: float
    reason: str


class EventMetrics(_Model):
    by_kind: dict[str, int]
    agent_by_what: dict[str, int]
    robots_dropped: list[DroppedRobot]
    malformed_lines: int  # events.jsonl lines skipped (the notes name them)


class ProcessMetrics(_Model):
    exit_codes: dict[str, int | None]
    crashed: dict[str, int | None]


class PlotOutcome(_Model):
    """What became of one picture."""

    status: Literal["written", "skipped", "failed"]
    reason: str = ""


class Metrics(_Model):
    """Everything metrics.json holds. Times are simulated seconds unless named ``wall``."""

    schema_version: Literal[1] = 1
    run_dir: str
    scenario_name: str | None
    ok: bool
    ok_definition: str = OK_DEFINITION
    verdict: list[str] = []  # why not ok, one line per failed condition (empty when ok)
    all_orders_done: bool
    makespan_s: float | None
    makespan_definition: str = MAKESPAN_DEFINITION
    end_s: float
    tasks: TaskMetrics
    distance_m: dict[str, float]  # per robot, driven
    delta_m: float | None
    min_separation_m: float | None
    separation: SeparationMetrics
    contacts: ContactMetrics
    constraint_violations: ConstraintViolations
    nmpc_solve_time: NmpcSolveTimes
    solver_failures: SolverFailures
    auctions: AuctionMetrics
    orders: dict[str, OrderOutcome]  # status, parts, spent against budget, finish
    events: EventMetrics
    processes: ProcessMetrics
    missing: list[str]  # recorded files that were absent
    notes: list[str]
    plots: dict[str, PlotOutcome] = {}  # picture file name -> outcome

    def with_pictures(self, plots: dict[str, PlotOutcome], notes: Sequence[str] = ()) -> Metrics:
        """A copy recording what was drawn (and notes about it)."""
        return self.model_copy(update={"plots": dict(plots), "notes": [*self.notes, *notes]})

    def summary(self) -> str:
        """A few human-readable lines (what ``microfab report`` prints)."""
        lines = [f"run {self.run_dir}: {'OK' if self.ok else 'NOT OK'}"]
        lines.extend(f"  not ok: {v}" for v in self.verdict)
        lines.append(f"  makespan_s: {'-' if self.makespan_s is None else f'{self.makespan_s:.2f}'}")
        for oid, o in self.orders.items():
            reason = f" ({o.reason})" if o.reason else ""
            lines.append(f"  order {oid}: {o.status} {o.parts_done}/{o.quantity} parts, "
                         f"spent {o.spent} of {o.budget}{reason}")
        t = self.tasks
        lines.append(f"  tasks: {t.total} {json.dumps(t.by_kind)}, awarded_once={t.awarded_once}")
        sep = "-" if self.min_separation_m is None else f"{self.min_separation_m:.3f}"
        lines.append(f"  min separation: {sep} m (delta {self.delta_m} m), contacts: {self.contacts.count}")
        if self.distance_m:
            lines.append("  distance_m: " + ", ".join(f"{k} {v:.2f}" for k, v in self.distance_m.items()))
        lines.append(f"  constraint violations: {self.constraint_violations.total.model_dump_json()}")
        nm = self.nmpc_solve_time.overall
        lines.append(f"  nmpc solve time: p50 {nm.p50_ms} ms, p95 {nm.p95_ms} ms, max {nm.max_ms} ms, n {nm.n}; "
                     f"solver failures: {self.solver_failures.steps}")
        au = self.auctions.wall_time
        lines.append(f"  auction wall time: p50 {au.p50_ms} ms, p95 {au.p95_ms} ms, max {au.max_ms} ms, n {au.n}")
        if self.processes.crashed:
            lines.append(f"  crashed processes: {self.processes.crashed}")
        pics = {name: o.status + (f": {o.reason}" if o.reason else "") for name, o in self.plots.items()}
        lines.append(f"  plots: {json.dumps(pics)}")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)


@dataclass(frozen=True, kw_only=True)
class MetricsParams:
    """How violations are counted and how many closest pairs are singled out."""

    tolerance: Tolerance = field(default_factory=Tolerance)
    closest_pairs: int = 3


# ---------------------------------------------------------------------------------------
# Derived series
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Track:
    """One robot's measured postures, sorted by time (one entry per tick)."""

    robot_id: str
    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    yaw_rad: FloatArray
    v_mps: FloatArray
    omega_radps: FloatArray
    carrying: BoolArray


@dataclass(frozen=True, kw_only=True)
class CmdTrack:
    """One robot's commanded inputs, sorted by time."""

    robot_id: str
    t_s: FloatArray
    v_mps: FloatArray
    omega_radps: FloatArray


@dataclass(frozen=True, kw_only=True)
class PairSeries:
    """R_ij(t) of one robot pair (``pair`` is "a|b", a < b) on the ticks both have a posture."""

    pair: str
    t_s: FloatArray
    r_m: FloatArray


@dataclass(frozen=True, kw_only=True)
class GanttSegment:
    """One Gantt bar: ``row`` is a robot or machine id; incomplete when cut by a failure, re-auction or the end."""

    row: str
    t0_s: float
    t1_s: float
    phase: Literal["travel", "carry", "process"]
    order_id: str
    label: str
    complete: bool


@dataclass(frozen=True, kw_only=True)
class RunSeries:
    """The time series of one run (see ``from_contents``)."""

    tick_s: float
    tracks: dict[str, Track]
    cmds: dict[str, CmdTrack]
    separations: dict[str, PairSeries]
    segments: tuple[GanttSegment, ...]
    end_s: float  # the latest posture or task transition

    @classmethod
    def from_contents(cls, contents: RunContents) -> RunSeries:
        tick_s = contents.scenario.plant.control_period_s if contents.scenario is not None else _DEFAULT_TICK_S
        tracks = _tracks(contents.postures, tick_s)
        times = [float(tr.t_s[-1]) for tr in tracks.values() if tr.t_s.size]
        times += [h[0] for t in contents.tasks for h in t.history]
        end_s = max(times) if times else 0.0
        return cls(tick_s=tick_s, tracks=tracks, cmds=_cmd_tracks(contents.cmds),
                   separations=_separations(tracks, tick_s), segments=tuple(gantt_segments(contents.tasks, end_s)),
                   end_s=end_s)


def _pair_key(a: str, b: str) -> str:
    lo, hi = sorted((a, b))
    return f"{lo}|{hi}"


def _tracks(rows: Iterable[PostureRow], tick_s: float) -> dict[str, Track]:
    """Group posture rows by robot; one sample per tick (the last row wins), sorted by time."""
    by_robot: dict[str, dict[int, PostureRow]] = defaultdict(dict)
    for r in rows:
        by_robot[r.robot_id][round(r.t_s / tick_s)] = r
    out: dict[str, Track] = {}
    for rid in sorted(by_robot):
        rs = [by_robot[rid][k] for k in sorted(by_robot[rid])]
        out[rid] = Track(
            robot_id=rid, t_s=np.array([r.t_s for r in rs]), x_m=np.array([r.x_m for r in rs]),
            y_m=np.array([r.y_m for r in rs]), yaw_rad=np.array([r.yaw_rad for r in rs]),
            v_mps=np.array([r.v_mps for r in rs]), omega_radps=np.array([r.omega_radps for r in rs]),
            carrying=np.array([r.carrying for r in rs], dtype=bool))
    return out


def _cmd_tracks(rows: Iterable[CmdRow]) -> dict[str, CmdTrack]:
    by_robot: dict[str, list[CmdRow]] = defaultdict(list)
    for r in rows:
        by_robot[r.robot_id].append(r)
    out: dict[str, CmdTrack] = {}
    for rid in sorted(by_robot):
        rs = sorted(by_robot[rid], key=lambda r: r.t_s)
        out[rid] = CmdTrack(robot_id=rid, t_s=np.array([r.t_s for r in rs]), v_mps=np.array([r.v_mps for r in rs]),
                            omega_radps=np.array([r.omega_radps for r in rs]))
    return out


def _separations(tracks: dict[str, Track], tick_s: float) -> dict[str, PairSeries]:
    """R_ij(t) on the ticks both robots have a posture, for every pair."""
    ids = sorted(tracks)
    ks = {r: np.round(tracks[r].t_s / tick_s).astype(np.int64) for r in ids}
    out: dict[str, PairSeries] = {}
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            _, ia, ib = np.intersect1d(ks[a], ks[b], assume_unique=True, return_indices=True)
            ta, tb = tracks[a], tracks[b]
            key = _pair_key(a, b)
            out[key] = PairSeries(pair=key, t_s=ta.t_s[ia],
                                  r_m=np.hypot(ta.x_m[ia] - tb.x_m[ib], ta.y_m[ia] - tb.y_m[ib]))
    return out


def _task_segments(task: TaskRecord, end_s: float) -> list[GanttSegment]:
    """Bars of one task: robots travel (awarded→picked_up) and carry (picked_up→delivered);
    machines process (processing→done). A bar cut by a failure, re-auction or the end is incomplete."""
    segs: list[GanttSegment] = []
    oid = task.order_id
    label = f"{oid}.{task.part}" + (f" {task.step}" if task.step else "")
    cur: tuple[str, Literal["travel", "carry", "process"], float] | None = None  # (who, phase, t0)

    def close(t: float, complete: bool) -> None:
        if cur is not None and t >= cur[2]:
            segs.append(GanttSegment(row=cur[0], t0_s=cur[2], t1_s=t, phase=cur[1], order_id=oid, label=label,
                                     complete=complete))

    for t, st, who_raw in sorted(task.history, key=lambda h: h[0]):
        who = who_raw or (cur[0] if cur else None) or task.assignee
        if task.kind == "transport":
            if st == "awarded":
                close(t, False)
                cur = (who, "travel", t) if who else None
            elif st == "picked_up":
                close(t, cur is not None and cur[0] == who and cur[1] == "travel")
                cur = (who, "carry", t) if who else None
            elif st == "delivered":
                close(t, cur is not None and cur[1] == "carry")
                cur = None
            elif st in ("failed", "open"):
                close(t, False)
                cur = None
        elif st == "processing":
            close(t, False)
            cur = (who, "process", t) if who else None
        elif st == "done":
            close(t, cur is not None)
            cur = None
        elif st in ("failed", "open", "awarded"):
            close(t, False)
            cur = None
    if cur is not None:
        close(max(end_s, cur[2]), False)
    return segs


def gantt_segments(tasks: Iterable[TaskRecord], end_s: float) -> list[GanttSegment]:
    """The Gantt bars of every task; bars still open at the end run to ``end_s``."""
    return [s for t in tasks for s in _task_segments(t, end_s)]


def _smooth(a: FloatArray, window: int) -> FloatArray:
    """Centred moving average; the window shrinks at the ends (no zero padding)."""
    if window <= 1 or a.size == 0:
        return a.copy()
    half = window // 2
    c = np.concatenate([[0.0], np.cumsum(a)])
    lo = np.clip(np.arange(a.size) - half, 0, a.size)
    hi = np.clip(np.arange(a.size) + half + 1, 0, a.size)
    out: FloatArray = (c[hi] - c[lo]) / (hi - lo)
    return out


def acceleration_x(track: Track, window: int) -> tuple[FloatArray, FloatArray]:
    """(t_s, a_x) with a_x = dv/dt of the measured v (finite difference at the interval midpoints,
    centred moving average over ``window`` samples)."""
    if track.t_s.size < 2:
        return np.zeros(0), np.zeros(0)
    dt = np.diff(track.t_s)
    good = dt > 0
    a_x = np.diff(track.v_mps)[good] / dt[good]
    t_mid = (track.t_s[:-1] + dt / 2)[good]
    return t_mid, _smooth(a_x, window)


# ---------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------
def _percentiles(values: Iterable[float]) -> tuple[float | None, float | None, float | None, int]:
    a = np.array([v for v in values if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return None, None, None, 0
    return (round(float(np.percentile(a, 50)), 3), round(float(np.percentile(a, 95)), 3),
            round(float(a.max()), 3), int(a.size))


def _durations(values_ms: Iterable[float]) -> DurationStats:
    p50, p95, mx, n = _percentiles(values_ms)
    return DurationStats(p50_ms=p50, p95_ms=p95, max_ms=mx, n=n)


def _counts(values: Iterable[float]) -> CountStats:
    p50, p95, mx, n = _percentiles(values)
    return CountStats(p50=p50, p95=p95, max=mx, n=n)


def _task_metrics(tasks: Sequence[TaskRecord]) -> TaskMetrics:
    by_kind: dict[str, Counter[str]] = defaultdict(Counter)
    multi: list[str] = []
    reawarded: list[str] = []
    holding = ("picked_up", "delivered", "processing", "done")
    for t in tasks:
        by_kind[t.kind][t.status] += 1
        if len({who for _, st, who in t.history if who and st in holding}) > 1:
            multi.append(t.task_id)
        if len({who for _, st, who in t.history if who and st == "awarded"}) > 1:
            reawarded.append(t.task_id)
    return TaskMetrics(total=len(tasks), by_kind={k: dict(sorted(c.items())) for k, c in sorted(by_kind.items())},
                       awarded_once=not multi, held_by_several=multi, reawarded=reawarded)


def _order_outcomes(contents: RunContents, notes: list[str]) -> dict[str, OrderOutcome]:
    """Per-order state, budget and finish time (last delivered/done transition, else the final state's t_s)."""
    finish_by_order: dict[str, float] = {}
    for t in contents.tasks:
        for ts, st, _ in t.history:
            if st in ("delivered", "done"):
                finish_by_order[t.order_id] = max(finish_by_order.get(t.order_id, ts), ts)
    orders: dict[str, OrderOutcome] = {}
    for o in contents.orders:
        finish = finish_by_order.get(o.order_id)
        if finish is None and o.status in ("done", "failed"):
            finish = o.t_s
        orders[o.order_id] = OrderOutcome(status=o.status, parts_done=o.parts_done, quantity=o.quantity,
                                          spent=o.spent, budget=o.budget, reason=o.reason, finish_s=finish)
    for oid in sorted({t.order_id for t in contents.tasks} - set(orders)):
        notes.append(f"order {oid} has tasks but no final state in {contents.run_dir.orders.name}")
        orders[oid] = OrderOutcome(status="unknown", parts_done=None, quantity=None, spent=None, budget=None,
                                   reason="no final order state recorded", finish_s=finish_by_order.get(oid))
    return orders


def limits_of(scenario: Scenario | None, robot_id: str) -> RobotLimits:
    """The robot's limits from the scenario, or ``RobotLimits()`` defaults."""
    if scenario is not None:
        for r in scenario.robots:
            if r.id == robot_id:
                return r.limits
    return RobotLimits()


def _violations(series: RunSeries, scenario: Scenario | None, tol: Tolerance) -> ConstraintViolations:
    per: dict[str, RobotViolations] = {}
    total: Counter[str] = Counter()
    for rid, tr in series.tracks.items():
        lim = limits_of(scenario, rid)
        _, a_x = acceleration_x(tr, tol.a_x_smooth_samples)
        quantities = {
            "v": (tr.v_mps, lim.v_max_mps, tol.v_abs_mps),
            "omega": (tr.omega_radps, lim.omega_max_radps, tol.omega_abs_radps),
            "a_x": (a_x, lim.a_x_max_mps2, tol.a_x_abs_mps2),
            "a_y": (tr.v_mps * tr.omega_radps, lim.a_y_max_mps2, tol.a_y_abs_mps2),
        }
        counts: dict[str, int] = {}
        peaks: dict[str, float | None] = {}
        for q, (vals, limit, abs_tol) in quantities.items():
            mag = np.abs(vals)
            counts[q] = int(np.count_nonzero(mag > limit * (1 + tol.rel) + abs_tol))
            peaks[q] = round(float(mag.max()), 4) if mag.size else None
            total[q] += counts[q]
        per[rid] = RobotViolations(
            counts=ViolationCounts(v=counts["v"], omega=counts["omega"], a_x=counts["a_x"], a_y=counts["a_y"]),
            peak_abs=InputPeaks(v_mps=peaks["v"], omega_radps=peaks["omega"], a_x_mps2=peaks["a_x"],
                                a_y_mps2=peaks["a_y"]),
            limits=InputLimits(v_max_mps=lim.v_max_mps, omega_max_radps=lim.omega_max_radps,
                               a_x_max_mps2=lim.a_x_max_mps2, a_y_max_mps2=lim.a_y_max_mps2),
            samples=int(tr.t_s.size))
    return ConstraintViolations(
        a_x_definition=f"dv/dt of the measured v (finite difference), centred moving average over "
                       f"{tol.a_x_smooth_samples} samples (fewer at the ends)",
        tolerance=tol, total=ViolationCounts(v=total["v"], omega=total["omega"], a_x=total["a_x"], a_y=total["a_y"]),
        per_robot=per)


def _separation(series: RunSeries, delta_m: float | None, closest: int) -> SeparationMetrics:
    per_pair: dict[str, PairSeparation] = {}
    for key, s in series.separations.items():
        if s.r_m.size == 0:
            per_pair[key] = PairSeparation(min_m=None, min_at_t_s=None, samples=0, below_delta_samples=None)
            continue
        i = int(np.argmin(s.r_m))
        below = None if delta_m is None else int(np.count_nonzero(s.r_m < delta_m))
        per_pair[key] = PairSeparation(min_m=round(float(s.r_m[i]), 4), min_at_t_s=round(float(s.t_s[i]), 3),
                                       samples=int(s.r_m.size), below_delta_samples=below)
    with_min = [(v.min_m, k) for k, v in per_pair.items() if v.min_m is not None]
    return SeparationMetrics(tick_s=series.tick_s, per_pair=per_pair,
                             closest_pairs=[k for _, k in sorted(with_min)[:closest]])


def _verdict(*, all_done: bool, orders: dict[str, OrderOutcome], codes: dict[str, int | None],
             crashed: dict[str, int | None], contacts: ContactMetrics, min_sep_m: float | None, delta_m: float | None,
             violations: ConstraintViolations, tol: Tolerance, stalls: int) -> list[str]:
    """Every condition of OK_DEFINITION that the run fails, in words."""
    out: list[str] = []
    if not orders:
        out.append("no orders recorded")
    elif not all_done:
        out.append("orders not done: " + ", ".join(f"{oid} {o.status}" for oid, o in orders.items()
                                                  if o.status != "done"))
    if not codes:
        out.append("no process exit codes recorded")
    if crashed:
        out.append("crashed processes: " + ", ".join(f"{n} ({c})" for n, c in sorted(crashed.items())))
    if contacts.count:
        out.append(f"{contacts.count} contacts ({contacts.robot_robot} robot-robot): "
                   + ", ".join(f"{k} x{v}" for k, v in contacts.by_pair.items()))
    if min_sep_m is not None and delta_m is not None and min_sep_m < delta_m - tol.separation_abs_m:
        out.append(f"minimum separation {min_sep_m:.4f} m < delta {delta_m} m (tolerance {tol.separation_abs_m} m)")
    bad = {q: n for q, n in violations.total.model_dump().items() if n}
    if bad:
        out.append("limit violations (samples): " + ", ".join(f"{q} {n}" for q, n in bad.items()))
    if stalls:
        out.append(f"{stalls} unresolved stalls")
    return out


def compute_metrics(contents: RunContents, series: RunSeries, params: MetricsParams | None = None) -> Metrics:
    """Every figure of a run (``plots`` empty: ``deploy.plots`` fills it via ``with_pictures``).

    Requires: the run read back and its series (``RunSeries.from_contents(contents)``). Never raises
    on incomplete runs: what cannot be computed is None/empty and ``notes`` say why.
    """
    p = params or MetricsParams()
    notes = list(contents.notes)
    scenario = contents.scenario
    delta_m = scenario.delta_m if scenario is not None else None
    if scenario is None:
        notes.append("no scenario: limits are RobotLimits defaults, tick 0.1 s, δ unknown, no floor layout")

    orders = _order_outcomes(contents, notes)
    if not orders:
        notes.append("no orders recorded")
    done = [o.finish_s for o in orders.values() if o.status == "done" and o.finish_s is not None]
    makespan_s = round(max(done), 3) if done else None
    all_done = bool(orders) and all(o.status == "done" for o in orders.values())

    separation = _separation(series, delta_m, p.closest_pairs)
    mins = [v.min_m for v in separation.per_pair.values() if v.min_m is not None]
    if len(series.tracks) < 2:
        notes.append("fewer than two robots with postures: no separation")

    robot_ids = {r.id for r in scenario.robots} if scenario is not None else set(series.tracks)
    contacts_by_pair: Counter[str] = Counter()
    contacts_rr = 0
    event_kinds: Counter[str] = Counter()
    agent_what: Counter[str] = Counter()
    auction_ms: list[float] = []
    auction_bids: list[float] = []
    failure_events = 0
    dropped: list[DroppedRobot] = []
    for rec in contents.events:
        ev = rec.event
        event_kinds[ev.kind] += 1
        if isinstance(ev, ContactEvent):
            contacts_by_pair[_pair_key(ev.a, ev.b)] += 1
            contacts_rr += int(ev.a in robot_ids and ev.b in robot_ids)
        elif isinstance(ev, RobotDropped):
            dropped.append(DroppedRobot(robot_id=ev.robot_id, t_s=ev.t_s, reason=ev.reason))
        elif isinstance(ev, AgentEvent):
            agent_what[ev.what] += 1
            if ev.what == "auction":
                wall_ms, bids = ev.detail.get("wall_ms"), ev.detail.get("bids")
                if isinstance(wall_ms, int | float) and not isinstance(wall_ms, bool):
                    auction_ms.append(float(wall_ms))
                if isinstance(bids, int | float) and not isinstance(bids, bool):
                    auction_bids.append(float(bids))
            elif ev.what == "solver_failure":
                failure_events += 1

    solve_ms: dict[str, list[float]] = defaultdict(list)
    status_counts: Counter[str] = Counter()
    failed_by_robot: Counter[str] = Counter()
    for row in contents.nmpc:
        solve_ms[row.robot_id].append(row.solve_ms)
        status_counts[row.solver_status] += 1
        if row.solver_status.strip().lower() not in SOLVER_OK_STATUSES:
            failed_by_robot[row.robot_id] += 1

    codes = contents.exit_codes
    crashed = {n: c for n, c in codes.items() if c is None or c not in CLEAN_EXIT_CODES}
    if not codes:
        notes.append("no process exit codes recorded: cannot confirm that no process crashed")

    contacts = ContactMetrics(count=sum(contacts_by_pair.values()), robot_robot=contacts_rr,
                              by_pair=dict(sorted(contacts_by_pair.items())))
    violations = _violations(series, scenario, p.tolerance)
    min_sep = min(mins) if mins else None
    verdict = _verdict(all_done=all_done, orders=orders, codes=codes, crashed=crashed, contacts=contacts,
                       min_sep_m=min_sep, delta_m=delta_m, violations=violations, tol=p.tolerance,
                       stalls=sum(agent_what[w] for w in STALL_EVENTS))
    return Metrics(
        run_dir=str(contents.run_dir.root),
        scenario_name=scenario.name if scenario is not None else None,
        ok=not verdict,
        verdict=verdict,
        all_orders_done=all_done,
        makespan_s=makespan_s,
        end_s=round(series.end_s, 3),
        tasks=_task_metrics(contents.tasks),
        distance_m={rid: round(float(np.sum(np.hypot(np.diff(tr.x_m), np.diff(tr.y_m)))), 4)
                    for rid, tr in series.tracks.items()},
        delta_m=delta_m,
        min_separation_m=min_sep,
        separation=separation,
        contacts=contacts,
        constraint_violations=violations,
        nmpc_solve_time=NmpcSolveTimes(overall=_durations(v for vs in solve_ms.values() for v in vs),
                                       per_robot={rid: _durations(vs) for rid, vs in sorted(solve_ms.items())}),
        solver_failures=SolverFailures(steps=sum(failed_by_robot.values()),
                                       per_robot=dict(sorted(failed_by_robot.items())),
                                       status_counts=dict(sorted(status_counts.items())),
                                       failure_events=failure_events, ok_statuses=sorted(SOLVER_OK_STATUSES)),
        auctions=AuctionMetrics(wall_time=_durations(auction_ms), bids_per_auction=_counts(auction_bids)),
        orders=orders,
        events=EventMetrics(by_kind=dict(sorted(event_kinds.items())), agent_by_what=dict(sorted(agent_what.items())),
                            robots_dropped=dropped, malformed_lines=contents.malformed_event_lines),
        processes=ProcessMetrics(exit_codes=dict(codes), crashed=crashed),
        missing=list(contents.missing),
        notes=notes,
    )
