"""The cell as a rerun recording (``.rrd``): what the live view shows, on rerun's timeline of simulated time.

Requires: rerun-sdk (the ``[view]`` extra: ``pip install 'microfab[view]'``; imported only when a recording is
made — ``RerunMissing`` otherwise), the samples of a cell as ``deploy.view.apply_sample`` hands them out (the
live view's bus subscriptions, or a recording's: ``deploy.record.read_recording``). Provides:

- ``RerunSink(path)``: a ``deploy.view.CellSink`` writing a rerun recording into ``path``; ``close()`` flushes
  it and returns what was logged (``RrdSummary``). ``microfab view --connect … --rrd FILE`` attaches one to the
  live view (``LiveView(..., sinks=[sink])``), so the page and the recording follow the same samples.
- ``recording_to_rrd(mcap, rrd)``: the rerun recording of an MCAP recording (``microfab run``'s ``run.mcap``, or
  ``microfab record``'s): ``microfab view --recording run.mcap --rrd run.rrd``, no bus needed.

What is in it (entity paths; every time on the timeline ``TIMELINE``, in simulated seconds; open it with
``rerun FILE.rrd``, which shows the layout of ``blueprint``)::

    cell                      view coordinates: x right, y forward, z up (the floor seen from above)
    cell/floor                the floor's outline (static)
    cell/walls, cell/stations boxes, labelled (static); cell/docks: a point per dock, labelled (static)
    cell/machines/<id>        the machine's box, coloured by its state (idle, busy, ...)
    cell/robots/<id>          the robot: its position (Points3D, radius: the chassis; labelled with its status),
                              an arrow along its yaw (Arrows3D) and the δ/2 circle (LineStrips3D: two circles
                              touch at R_ij = δ)
    cell/robots/<id>/path, /trajectory, /prediction   the planned grid path, the long-term trajectory R*, the
                              NMPC prediction Q* (cleared when the robot deletes them)
    gantt/<robot or machine>  the task chart: one lane per robot and machine (StateChange: "travel IN1 → M2",
                              "carry IN1 → M2", "O1.0 mill"; a gap when idle)
    tasks/<task id>           the task's status (StateChange) and its fields (AnyValues: kind, order, assignee,
                              source, target, step)
    orders/<order id>         the order's status (StateChange) and progress (AnyValues)
    log                       every task transition and robot, machine and order status change (TextLog)
    plots/separation/min_r_ij the smallest robot-robot distance R_ij, and plots/separation/delta: δ
    plots/<q>/<robot id>      v_mps, omega_radps, a_x_mps2 (dv/dt between postures, unsmoothed), a_y_mps2 (v ω)
    plots/<q>/<robot id>/limit   ± the robot's limit of that quantity (scenario: robots[].limits), a point every
                              LIMITS_EVERY_S and at the robot's last posture
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from bus.keys import Keys
from bus.messages import (
    Clock,
    MachineState,
    OrderState,
    PathMsg,
    Posture,
    PredictionMsg,
    RobotState,
    TaskRecord,
    TrajectoryMsg,
    decode,
)
from deploy.view import SeparationTracker, apply_sample
from fabcore.errors import KeyExprError, MicrofabError, PayloadError
from fabcore.scenario import Machine, RobotLimits, Scenario, Station

if TYPE_CHECKING:
    import rerun

log = logging.getLogger("microfab.rrd")

APPLICATION_ID = "microfab"
TIMELINE = "sim_time"
INSTALL_HINT = "pip install 'microfab[view]'"
PALETTE = (0x1F77B4, 0xD62728, 0x2CA02C, 0x9467BD, 0xFF7F0E, 0x17BECF, 0xE377C2, 0x8C564B, 0xBCBD22, 0x7F7F7F)
MACHINE_RGBA = {"idle": 0x4A6FA5FF, "busy": 0x6D8FC7FF}
MACHINE_OTHER_RGBA = 0xA05050FF  # failed, down, ...
STATION_RGBA = {"input": 0x3C9D5DFF, "output": 0xC9743AFF}
WALL_RGBA = 0x555A60FF
FLOOR_RGBA = 0xC9C6B8FF
CIRCLE_SEGMENTS = 48
_UNIT_CIRCLE = [(math.cos(2 * math.pi * i / CIRCLE_SEGMENTS), math.sin(2 * math.pi * i / CIRCLE_SEGMENTS))
                for i in range(CIRCLE_SEGMENTS + 1)]
LIMITS_EVERY_S = 1.0  # simulated seconds between two points of a limit's (flat) line
# Quantities plotted per robot against their limits: (entity name, limit field of RobotLimits).
LIMITED = (("v_mps", "v_max_mps"), ("omega_radps", "omega_max_radps"), ("a_x_mps2", "a_x_max_mps2"),
           ("a_y_mps2", "a_y_max_mps2"))


class RerunMissing(MicrofabError):
    """rerun-sdk is not installed (it is the ``[view]`` extra)."""


def import_rerun() -> Any:
    """The ``rerun`` module, or ``RerunMissing`` naming the extra to install."""
    try:
        import rerun
    except ImportError as err:
        raise RerunMissing(f"a rerun recording needs rerun-sdk ({err}): {INSTALL_HINT}") from None
    return rerun


def _c(values: Sequence[int]) -> NDArray[np.uint32]:
    """Colours as rerun takes them unambiguously: 0xRRGGBBAA in a uint32 array."""
    return np.asarray(values, dtype=np.uint32)


def rgba(rgb: int, alpha: int = 0xFF) -> int:
    return (rgb << 8) | alpha


def task_label(t: TaskRecord) -> str:
    """What a task does: the transport (``IN1 → M2``) or the process step (``O1.0 mill``)."""
    if t.kind == "transport":
        return f"{t.source or '?'} → {t.target or '?'}"
    return f"{t.order_id}.{t.part}" + (f" {t.step}" if t.step else "")


@dataclass(frozen=True, kw_only=True)
class RrdSummary:
    path: Path
    logged: dict[str, int]  # samples taken, by kind (posture, task, ...)
    robots: tuple[str, ...]
    tasks: tuple[str, ...]
    end_s: float  # the latest simulated time logged


class RerunSink:
    """A ``deploy.view.CellSink`` that writes the rerun recording described in the module docstring.

    Requires: rerun-sdk. Samples before the scenario are logged without the floor and the limits (the
    scenario comes first from the bus, the blackboard or a recording's snapshot). Not thread-safe: feed it
    from one thread (the view's loop)."""

    def __init__(self, path: Path | str, *, recording_id: str | None = None) -> None:
        self._rr = import_rerun()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec: rerun.RecordingStream = self._rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self._rec.save(self.path)
        self._scenario: Scenario | None = None
        self._colour: dict[str, int] = {}
        self._now_s = 0.0
        self._separation = SeparationTracker()
        self._last_motion: dict[str, tuple[float, float]] = {}  # robot -> (t_s, v_mps) of its last posture
        self._limits_at: dict[str, float] = {}  # robot ("": δ) -> when its limit lines were last extended
        self._status: dict[str, str] = {}  # robot -> its status (the robot's label)
        self._tasks: dict[str, TaskRecord] = {}
        self._history_seen: dict[str, int] = {}
        self._lanes: dict[str, dict[str, tuple[int, float, str]]] = {}  # row -> task -> (rank, t0_s, state)
        self._lane_state: dict[str, str | None] = {}
        self._said: dict[str, str] = {}  # entity -> the last status written to the log (only changes are)
        self.logged: Counter[str] = Counter()
        self._closed = False

    # --- time --------------------------------------------------------------------------------------------------
    def _at(self, t_s: float) -> None:
        self._now_s = max(self._now_s, t_s)
        self._rec.set_time(TIMELINE, duration=t_s)

    def _log(self, entity: str, *archetypes: Any, static: bool = False) -> None:
        self._rec.log(entity, *archetypes, static=static)

    def _text(self, t_s: float, key: str, text: str, level: str = "INFO") -> None:
        if self._said.get(key) == text:
            return
        self._said[key] = text
        self._at(t_s)
        self._log("log", self._rr.TextLog(text, level=level))

    # --- the CellSink --------------------------------------------------------------------------------------------
    def set_scenario(self, sc: Scenario) -> None:
        rr = self._rr
        first = self._scenario is None
        self._scenario = sc
        self.logged["scenario"] += 1
        self._colour = {r.id: PALETTE[i % len(PALETTE)] for i, r in enumerate(sc.robots)}
        w, h = sc.floor.width_m, sc.floor.height_m
        self._log("cell", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._log("cell/floor", rr.LineStrips3D([[(0.0, 0.0, 0.0), (w, 0.0, 0.0), (w, h, 0.0), (0.0, h, 0.0),
                                                  (0.0, 0.0, 0.0)]], colors=_c([FLOOR_RGBA]), labels=[sc.name]),
                  static=True)
        if sc.walls:
            self._log("cell/walls", rr.Boxes3D(
                centers=[(b.x_m, b.y_m, 0.0) for b in sc.walls],
                half_sizes=[(b.size_x_m / 2, b.size_y_m / 2, 0.01) for b in sc.walls],
                colors=_c([WALL_RGBA] * len(sc.walls)), fill_mode="solid"), static=True)
        if sc.stations:
            self._log("cell/stations", rr.Boxes3D(
                centers=[(s.x_m, s.y_m, 0.0) for s in sc.stations],
                half_sizes=[(s.size_x_m / 2, s.size_y_m / 2, 0.01) for s in sc.stations],
                colors=_c([STATION_RGBA.get(s.kind, WALL_RGBA) for s in sc.stations]),
                labels=[s.id for s in sc.stations], fill_mode="solid"), static=True)
        places: list[Machine | Station] = [*sc.machines, *sc.stations]
        if places:
            self._log("cell/docks", rr.Points3D([(p.dock.x_m, p.dock.y_m, 0.0) for p in places],
                                                radii=[0.04], colors=_c([0x333333FF]),
                                                labels=[f"{p.id} dock" for p in places]), static=True)
        self._log("plots/separation/min_r_ij", rr.SeriesLines(names=["min R_ij"], colors=_c([0x7FC7FFFF])), static=True)
        self._log("plots/separation/delta", rr.SeriesLines(names=["δ"], colors=_c([0xE05050FF])), static=True)
        for r in sc.robots:
            col = rgba(self._colour[r.id])
            for q, _ in LIMITED:
                self._log(f"plots/{q}/{r.id}", rr.SeriesLines(names=[r.id], colors=_c([col])), static=True)
                self._log(f"plots/{q}/{r.id}/limit", rr.SeriesLines(names=[f"{r.id} +limit", f"{r.id} -limit"],
                                                                    colors=_c([0xE05050FF, 0xE05050FF])), static=True)
        if first:
            self._at(self._now_s)
            for m in sc.machines:
                self._machine_box(m.id, "idle")
            self._rec.send_blueprint(blueprint(sc))

    def set_clock(self, c: Clock) -> None:
        self.logged["clock"] += 1
        self._now_s = max(self._now_s, c.t_s)

    def set_posture(self, p: Posture) -> None:
        rr = self._rr
        self.logged["posture"] += 1
        rid = p.robot_id
        self._at(p.t_s)
        col = _c([rgba(self._colour.get(rid, PALETTE[len(self._colour) % len(PALETTE)]))])
        body_r = self._scenario.robot_body.chassis_radius_m if self._scenario is not None else 0.15
        status = self._status.get(rid)
        body = [rr.Points3D([(p.x_m, p.y_m, 0.0)], radii=[body_r], colors=col,
                            labels=[f"{rid} {status}" if status else rid]),
                rr.Arrows3D(origins=[(p.x_m, p.y_m, 0.0)], colors=_c([0x111111FF]),
                            vectors=[(1.6 * body_r * math.cos(p.yaw_rad), 1.6 * body_r * math.sin(p.yaw_rad), 0.0)])]
        if self._scenario is not None:
            r = self._scenario.delta_m / 2
            body.append(rr.LineStrips3D([[(p.x_m + r * c, p.y_m + r * s, 0.0) for c, s in _UNIT_CIRCLE]], colors=col))
        self._log(f"cell/robots/{rid}", *body)  # one call: rerun's logging costs per call, and this is per tick
        # v, ω, a_x, a_y against the limits (the limits once per LIMITS_EVERY_S and at the end: a flat line)
        prev = self._last_motion.get(rid)
        self._last_motion[rid] = (p.t_s, p.v_mps)
        values: dict[str, float] = {"v_mps": p.v_mps, "omega_radps": p.omega_radps, "a_y_mps2": p.v_mps * p.omega_radps}
        if prev is not None and p.t_s > prev[0]:
            values["a_x_mps2"] = (p.v_mps - prev[1]) / (p.t_s - prev[0])
        for q, v in values.items():
            self._log(f"plots/{q}/{rid}", rr.Scalars([v]))
        if p.t_s - self._limits_at.get(rid, -math.inf) >= LIMITS_EVERY_S:
            self._log_limits(rid, p.t_s)
        sample = self._separation.update(p)
        if sample is not None:
            self._log("plots/separation/min_r_ij", rr.Scalars([sample.r_m]))
            if self._scenario is not None and sample.t_s - self._limits_at.get("", -math.inf) >= LIMITS_EVERY_S:
                self._limits_at[""] = sample.t_s
                self._log("plots/separation/delta", rr.Scalars([self._scenario.delta_m]))

    def _log_limits(self, rid: str, t_s: float) -> None:
        limits = self._limits(rid)
        if limits is None:
            return
        self._limits_at[rid] = t_s
        for q, field in LIMITED:
            lim = float(getattr(limits, field))
            self._log(f"plots/{q}/{rid}/limit", self._rr.Scalars([lim, -lim]))

    def _limits(self, rid: str) -> RobotLimits | None:
        if self._scenario is None:
            return None
        for r in self._scenario.robots:
            if r.id == rid:
                return r.limits
        return None

    def set_path(self, m: PathMsg) -> None:
        self.logged["path"] += 1
        self._at(m.t0_s)
        self._log(f"cell/robots/{m.robot_id}/path", self._rr.LineStrips3D(
            [[(x, y, 0.01) for x, y in m.waypoints_m]], radii=[0.015],
            colors=_c([rgba(self._colour.get(m.robot_id, PALETTE[0]), 0x90)]),
            labels=[m.task_id or "park"]))

    def set_trajectory(self, m: TrajectoryMsg) -> None:
        self.logged["trajectory"] += 1
        self._at(m.t0_s)
        self._log(f"cell/robots/{m.robot_id}/trajectory", self._rr.Points3D(
            [(x, y, 0.02) for x, y in m.points_m], radii=[0.02],
            colors=_c([rgba(self._colour.get(m.robot_id, PALETTE[0]), 0xA0)])))

    def set_prediction(self, m: PredictionMsg) -> None:
        self.logged["prediction"] += 1
        self._at(m.t0_s)
        self._log(f"cell/robots/{m.robot_id}/prediction", self._rr.LineStrips3D(
            [[(x, y, 0.03) for x, y, _ in m.states]], radii=[0.025],
            colors=_c([rgba(self._colour.get(m.robot_id, PALETTE[0]))]), labels=[m.solver_status]))

    def set_robot_state(self, m: RobotState) -> None:
        self.logged["robot_state"] += 1
        self._status[m.robot_id] = m.status
        what = f" {m.task_id}" if m.task_id else ""
        self._text(m.t_s, f"robot/{m.robot_id}", f"{m.robot_id}: {m.status}{what}")

    def set_machine(self, m: MachineState) -> None:
        self.logged["machine"] += 1
        self._at(m.t_s)
        self._machine_box(m.machine_id, m.status)
        what = f" {m.current}" if m.current else ""
        self._text(m.t_s, f"machine/{m.machine_id}", f"{m.machine_id}: {m.status}{what}")

    def _machine_box(self, mid: str, status: str) -> None:
        if self._scenario is None:
            return
        for m in self._scenario.machines:
            if m.id == mid:
                self._log(f"cell/machines/{mid}", self._rr.Boxes3D(
                    centers=[(m.x_m, m.y_m, 0.0)], half_sizes=[(m.size_x_m / 2, m.size_y_m / 2, 0.02)],
                    colors=_c([MACHINE_RGBA.get(status, MACHINE_OTHER_RGBA)]), labels=[f"{mid} {status}"],
                    fill_mode="solid"))

    def set_order(self, m: OrderState) -> None:
        rr = self._rr
        self.logged["order"] += 1
        self._at(m.t_s)
        self._log(f"orders/{m.order_id}", rr.StateChange(state=m.status),
                  rr.AnyValues(parts_done=m.parts_done, quantity=m.quantity, spent=m.spent, budget=m.budget))
        why = f" ({m.reason})" if m.reason else ""
        self._text(m.t_s, f"order/{m.order_id}", f"{m.order_id}: {m.status}, {m.parts_done}/{m.quantity} parts{why}",
                   level="WARN" if m.status == "failed" else "INFO")

    def set_task(self, m: TaskRecord) -> None:
        rr = self._rr
        self.logged["task"] += 1
        self._tasks[m.task_id] = m
        label = task_label(m)
        fields = rr.AnyValues(kind=m.kind, order_id=m.order_id, part=m.part, step=m.step or "",
                              assignee=m.assignee or "", source=m.source or "", target=m.target or "", label=label)
        history = sorted(m.history, key=lambda h: h[0])
        new = history[self._history_seen.get(m.task_id, 0):]
        self._history_seen[m.task_id] = len(history)
        if not history:
            self._at(self._now_s)
            self._log(f"tasks/{m.task_id}", rr.StateChange(state=m.status), fields)
        for t_s, status, who in new:
            self._at(t_s)
            self._log(f"tasks/{m.task_id}", rr.StateChange(state=status), fields)
            by = f" by {who}" if who else ""
            self._text(t_s, f"task/{m.task_id}", f"{m.task_id}: {status}{by} ({label})",
                       level="WARN" if status == "failed" else "INFO")
            self._lane(m, t_s, status, who or m.assignee, label)

    def _lane(self, m: TaskRecord, t_s: float, status: str, who: str | None, label: str) -> None:
        """The Gantt lanes: a robot travels (awarded) then carries (picked_up) until delivered; a machine processes
        until done. A lane shows its busiest task (carrying/processing before travelling; the earlier first)."""
        for row, held in self._lanes.items():  # the task leaves whichever lane held it
            if m.task_id in held and (row != who or status in ("open", "failed", "delivered", "done")):
                del held[m.task_id]
                self._show_lane(row, t_s)
        phase = {"awarded": (0, "travel"), "picked_up": (1, "carry"), "processing": (1, "process")}.get(status)
        if who is None or phase is None or (m.kind == "process" and status != "processing"):
            return
        state = f"{phase[1]} {label}" if m.kind == "transport" else label
        self._lanes.setdefault(who, {})[m.task_id] = (phase[0], t_s, state)
        self._show_lane(who, t_s)

    def _show_lane(self, row: str, t_s: float) -> None:
        held = self._lanes.get(row, {})
        state = min(held.values(), key=lambda e: (-e[0], e[1]))[2] if held else None
        if self._lane_state.get(row, None) == state and row in self._lane_state:
            return
        self._lane_state[row] = state
        self._at(t_s)
        rr = self._rr
        self._log(f"gantt/{row}", rr.StateChange(state=state) if state is not None else rr.StateChange.cleared())

    def drop(self, what: str, entity: str, leaf: str | None = None) -> None:
        self.logged["delete"] += 1
        self._at(self._now_s)
        if what == "task":
            self._tasks.pop(entity, None)
            self._log(f"tasks/{entity}", self._rr.Clear(recursive=False))
        elif what == "robot" and leaf in ("path", "trajectory", "prediction"):
            self._log(f"cell/robots/{entity}/{leaf}", self._rr.Clear(recursive=False))

    # --- the end -------------------------------------------------------------------------------------------------
    def close(self) -> RrdSummary:
        """Flush the recording into its file (idempotent) and say what it holds."""
        if not self._closed:
            self._closed = True
            for rid, (t_s, _) in self._last_motion.items():  # the limit lines reach the last posture
                if self._limits_at.get(rid) != t_s:
                    self._at(t_s)
                    self._log_limits(rid, t_s)
            self._rec.flush()
            self._rec.disconnect()
        robots = sorted(self._last_motion) if self._scenario is None else \
            [r.id for r in self._scenario.robots]
        return RrdSummary(path=self.path, logged=dict(self.logged), robots=tuple(robots),
                          tasks=tuple(sorted(self._history_seen)), end_s=self._now_s)


def blueprint(sc: Scenario) -> Any:
    """The layout ``rerun FILE.rrd`` opens with: the floor from above and the task chart on the left; R_ij against
    δ, the inputs against their limits, the task states and the log on the right."""
    import rerun.blueprint as rrb

    w, h = sc.floor.width_m, sc.floor.height_m
    eye = rrb.EyeControls3D(position=(w / 2, h / 2 - 0.01, 1.3 * max(w, h)), look_target=(w / 2, h / 2, 0.0),
                            eye_up=(0.0, 1.0, 0.0))
    limits = rrb.Tabs(*(rrb.TimeSeriesView(origin=f"/plots/{q}", name=q) for q, _ in LIMITED), name="limits")
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(rrb.Spatial3DView(origin="/cell", name=f"floor · {sc.name}", eye_controls=eye),
                     rrb.StateTimelineView(origin="/gantt", name="tasks by robot and machine"), row_shares=[3, 2]),
        rrb.Vertical(rrb.TimeSeriesView(origin="/plots/separation", name="min R_ij against δ"), limits,
                     rrb.StateTimelineView(origin="/tasks", name="task states"),
                     rrb.TextLogView(origin="/log", name="log")),
        column_shares=[3, 2]))


def recording_to_rrd(recording: Path | str, out: Path | str, *, scenario: Scenario | None = None) -> RrdSummary:
    """The rerun recording (``out``) of an MCAP recording (``deploy.record``): every put and delete it holds,
    decoded by its key's model (``bus.messages.KEY_SPECS``) and handed to a ``RerunSink`` in log order, as the
    live view would have taken them. ``scenario``: when the recording holds none. ``RecordingError`` for a file
    that is not a microfab recording."""
    from deploy.record import RecordingError, read_recording, recording_info

    info = recording_info(recording)
    if info.site is None:
        raise RecordingError(f"{recording} is not a microfab recording (no site in its metadata)")
    keys = Keys(info.site)
    sink = RerunSink(out)
    invalid = 0
    try:
        if scenario is not None:
            sink.set_scenario(scenario)
        for s in read_recording(recording):
            if s.kind == "liveliness":
                continue
            try:
                model = keys.model_for(s.key)
            except KeyExprError:
                continue
            if model is None:
                continue
            if s.kind == "delete":
                apply_sample(sink, keys, s.key, None)
                continue
            try:
                value = decode(s.key, s.payload, model)
            except PayloadError as err:
                invalid += 1
                if invalid <= 5:
                    log.warning("skipped: %s", err)
                continue
            apply_sample(sink, keys, s.key, value)
    finally:
        summary = sink.close()
    if invalid:
        log.warning("%d invalid samples skipped", invalid)
    return summary
