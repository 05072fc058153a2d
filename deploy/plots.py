"""Every picture: the run report's (gantt, trajectories, separation, inputs) and the motion plots.

Requires: matplotlib, imported lazily inside the drawing functions (it is only needed when a
picture is drawn) and used through its object API on the Agg canvas (no pyplot state, no global
backend switch, no display); numpy; the typed run (``deploy.rundir``), its series and metrics
(``deploy.metrics``).

Provides:

- ``write_report_pictures(run_dir, contents, series, metrics, dpi=...) -> dict[str, PlotOutcome]``:
  gantt.png (one row per robot and machine, bars coloured by order; a robot's bars name the transport,
  ``IN2 → M3``, and its travel to the pickup starts when it leaves, not when it was awarded: the wait
  between is a thin line), trajectories.png (driven paths over the floor layout with time marks, and
  the planned grid paths with marks at the same times when the run's recording ``run.mcap`` is in the
  directory: Figure 5a's comparison), separation.png (R_ij(t) of the closest pairs against δ) and inputs.png
  (measured v, ω, a_x, a_y against their limits). A picture with nothing to draw is skipped (and an
  old file of that name removed); one that fails to draw is reported as failed, never raised.
- ``draw_gantt``, ``draw_trajectories``, ``draw_separation``, ``draw_inputs``: the four pictures alone;
  ``report_segments`` (the Gantt bars as drawn), ``PlannedPath`` and ``planned_paths`` (from a recording).
- ``MotionTrace`` / ``RobotMotion`` / ``MotionLimits``: a closed-loop run of a few robots (e.g. the
  paper's Figure 5), and ``write_motion_plots(trace, out_dir) -> list[Path]`` writing
  ``<prefix>_trajectories.png``, ``<prefix>_distance.png`` and ``<prefix>_inputs.png``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from itertools import combinations
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from bus.messages import PathMsg, TaskRecord
from deploy.metrics import (
    CmdTrack,
    ConstraintViolations,
    GanttSegment,
    Metrics,
    PairSeries,
    PlotOutcome,
    RunSeries,
    Track,
    acceleration_x,
    gantt_segments,
)
from deploy.rundir import RunContents, RunDir
from fabcore.errors import MicrofabError
from fabcore.scenario import Machine, Scenario, Station

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FloatArray = NDArray[np.float64]

DEFAULT_DPI = 110
#: The run's recording in a run directory (``deploy.record``; ``microfab run`` writes it): the planned paths
#: of trajectories.png come from it.
RECORDING_NAME = "run.mcap"
MOTION_PLOT_NAMES: tuple[str, ...] = ("trajectories", "distance", "inputs")


class PlotError(MicrofabError):
    """A picture's input is inconsistent (e.g. arrays of mismatched lengths)."""


# ---------------------------------------------------------------------------------------
# Shared drawing helpers
# ---------------------------------------------------------------------------------------
def _figure(w_in: float, h_in: float, layout: Literal["constrained"] | None = None) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path, dpi: int, *, tight: bool = True) -> Path:
    # A figure with a layout engine (constrained) fits its contents already; a tight bounding box would draw it
    # once more to crop it (the inputs figure: ~1 of the report's 3 s on the paper floor).
    tight = tight and fig.get_layout_engine() is None
    fig.savefig(path, dpi=dpi, bbox_inches="tight" if tight else None)
    fig.clear()
    return path


def _colours(n: int) -> list[tuple[float, float, float, float]]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(max(n, 1))]


# ---------------------------------------------------------------------------------------
# The run report's pictures
# ---------------------------------------------------------------------------------------
def draw_gantt(path: Path, segments: Sequence[GanttSegment], robot_rows: Sequence[str],
               machine_rows: Sequence[str], order_ids: Sequence[str], *, dpi: int = DEFAULT_DPI,
               waits: Sequence[GanttSegment] = ()) -> Path:
    """The task assignment diagram: robots travel to the pickup (hatched) and carry (solid, labelled with the
    transport, e.g. ``IN2 → M3``), machines process; ``waits`` (awarded, not moving yet) are thin lines, not
    bars; red dashed: cut short."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    rows = [*robot_rows, *machine_rows]
    colour = dict(zip(order_ids, _colours(len(order_ids)), strict=False))
    fig = _figure(11.0, 1.2 + 0.55 * len(rows))
    ax = fig.add_subplot(1, 1, 1)
    y_of = {r: len(rows) - 1 - i for i, r in enumerate(rows)}
    t_max = max((s.t1_s for s in [*segments, *waits]), default=1.0)
    for w in waits:
        if w.row in y_of and w.t1_s > w.t0_s:
            ax.plot([w.t0_s, w.t1_s], [y_of[w.row]] * 2, color=colour.get(w.order_id, "grey"), linewidth=1.2,
                    linestyle=":", solid_capstyle="butt")
    for s in segments:
        if s.row not in y_of:
            continue
        style: dict[str, Any] = {"facecolor": colour.get(s.order_id, "grey"), "edgecolor": "black",
                                 "linewidth": 0.6}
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
    handles: list[Any] = [Patch(facecolor=colour[o], edgecolor="black", label=f"order {o}") for o in order_ids]
    handles += [Patch(facecolor="white", edgecolor="black", hatch="//", label="travel to pickup"),
                Patch(facecolor="lightgrey", edgecolor="black", label="carrying / processing"),
                Line2D([], [], color="grey", linestyle=":", label="awarded, not moving yet"),
                Patch(facecolor="white", edgecolor="red", linestyle="--", label="cut short")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return _save(fig, path, dpi)


#: A robot counts as driving off to its pickup from the first posture at least this fast (m/s).
DEPART_V_MPS = 0.02


def _segment_label(task: TaskRecord) -> str:
    if task.kind == "transport":
        return f"{task.source or '?'} → {task.target or '?'}"
    return f"{task.order_id}.{task.part}" + (f" {task.step}" if task.step else "")


def report_segments(tasks: Iterable[TaskRecord], tracks: Mapping[str, Track], end_s: float
                    ) -> tuple[list[GanttSegment], list[GanttSegment]]:
    """The Gantt bars as drawn, and the waits: ``deploy.metrics.gantt_segments`` of every task, labelled
    with the transport (``IN2 → M3``) or the process step; a robot's travel bar starts when it leaves —
    after its previous bar ended and at its first posture at least ``DEPART_V_MPS`` fast — and the time
    from the award to then is a wait (not travel). A travel bar the robot never drove in is a wait only."""
    segs = [replace(s, label=_segment_label(t)) for t in tasks for s in gantt_segments([t], end_s)]
    by_row: dict[str, list[GanttSegment]] = {}
    for s in segs:
        by_row.setdefault(s.row, []).append(s)
    bars: list[GanttSegment] = []
    waits: list[GanttSegment] = []
    for row, row_segs in by_row.items():
        track = tracks.get(row)
        busy_until = -math.inf
        for s in sorted(row_segs, key=lambda x: (x.t0_s, x.phase != "travel")):
            if s.phase != "travel" or track is None:
                bars.append(s)
                busy_until = max(busy_until, s.t1_s)
                continue
            start = max(s.t0_s, busy_until)
            moving = np.nonzero((track.t_s >= start) & (track.t_s <= s.t1_s) & (np.abs(track.v_mps) >= DEPART_V_MPS))[0]
            depart = float(track.t_s[moving[0]]) if moving.size else s.t1_s
            if depart > s.t0_s:
                waits.append(replace(s, t1_s=depart))
            if s.t1_s > depart:
                bars.append(replace(s, t0_s=depart))
            busy_until = max(busy_until, s.t1_s)
    return bars, waits


@dataclass(frozen=True, kw_only=True)
class PlannedPath:
    """One leg's planned grid path (``PathMsg``): waypoint i is where the robot should be at t0_s + i·dt_s."""

    robot_id: str
    task_id: str | None
    t0_s: float
    dt_s: float
    xy_m: FloatArray

    def at(self, t_s: float) -> tuple[float, float] | None:
        """Where the plan puts the robot at ``t_s`` (None outside the plan's time)."""
        n = self.xy_m.shape[0]
        u = (t_s - self.t0_s) / self.dt_s
        if n == 0 or u < 0 or u > n - 1:
            return None
        i = min(int(u), n - 2) if n > 1 else 0
        f = u - i if n > 1 else 0.0
        a, b = self.xy_m[i], self.xy_m[min(i + 1, n - 1)]
        return float(a[0] + f * (b[0] - a[0])), float(a[1] + f * (b[1] - a[1]))


def planned_paths(recording: Path) -> dict[str, list[PlannedPath]]:
    """The legs planned in a recording (``deploy.record``'s MCAP): of every leg (robot, task, goal) the last plan,
    by robot, in time order. Empty if there is no such file."""
    if not recording.is_file():
        return {}
    from deploy.record import read_recording

    last: dict[tuple[str, str | None, tuple[float, float]], PlannedPath] = {}
    for sample in read_recording(recording):
        if sample.kind != "put" or not sample.key.endswith("/path"):
            continue
        try:
            m = PathMsg.model_validate_json(sample.payload)
        except ValueError:
            continue
        if not m.waypoints_m:
            continue
        goal = (round(m.waypoints_m[-1][0], 3), round(m.waypoints_m[-1][1], 3))
        last[(m.robot_id, m.task_id, goal)] = PlannedPath(robot_id=m.robot_id, task_id=m.task_id, t0_s=m.t0_s,
                                                          dt_s=m.dt_s, xy_m=np.array(m.waypoints_m, dtype=float))
    out: dict[str, list[PlannedPath]] = {}
    for p in sorted(last.values(), key=lambda p: p.t0_s):
        out.setdefault(p.robot_id, []).append(p)
    return out


def time_mark_step_s(end_s: float, marks: int = 8) -> float:
    """A round step for about ``marks`` time marks over ``end_s`` seconds."""
    for step in (1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0):
        if end_s / step <= marks:
            return step
    return 10 ** math.ceil(math.log10(max(end_s / marks, 1.0)))


def draw_trajectories(path: Path, scenario: Scenario | None, tracks: dict[str, Track], *,
                      planned: Mapping[str, Sequence[PlannedPath]] | None = None, dpi: int = DEFAULT_DPI) -> Path:
    """Driven paths (thick while carrying) over the floor, machines, stations and docks of the scenario, with
    time marks (filled, labelled in seconds); the planned grid paths (dashed) with marks at the same times
    (hollow): where a robot was against where its plan had it."""
    from matplotlib.patches import Circle, Rectangle

    plans = planned or {}
    if scenario is not None:
        w_m, h_m = scenario.floor.width_m, scenario.floor.height_m
    elif tracks:
        w_m = float(max(t.x_m.max() for t in tracks.values() if t.x_m.size)) + 0.5
        h_m = float(max(t.y_m.max() for t in tracks.values() if t.y_m.size)) + 0.5
    else:
        raise PlotError("trajectories.png needs a scenario or postures")
    fig = _figure(min(14.0, 2.0 + 1.6 * w_m), min(10.0, 1.0 + 1.6 * h_m))
    ax = fig.add_subplot(1, 1, 1)
    ax.add_patch(Rectangle((0, 0), w_m, h_m, fill=False, edgecolor="black", linewidth=1.5))
    if scenario is not None:
        for wall in scenario.walls:
            ax.add_patch(Rectangle((wall.x_min_m, wall.y_min_m), wall.size_x_m, wall.size_y_m, facecolor="dimgrey",
                                   alpha=0.35, edgecolor="dimgrey"))
        docked: list[tuple[Machine | Station, str]] = [(m, "steelblue") for m in scenario.machines]
        docked += [(s, "seagreen" if s.kind == "input" else "darkorange") for s in scenario.stations]
        for b, box_colour in docked:
            ax.add_patch(Rectangle((b.x_min_m, b.y_min_m), b.size_x_m, b.size_y_m, facecolor=box_colour,
                                   alpha=0.35, edgecolor=box_colour))
            ax.text(b.x_m, b.y_m, b.id, ha="center", va="center", fontsize=8, weight="bold")
            d = b.dock
            ax.plot(d.x_m, d.y_m, marker="x", color=box_colour, markersize=7)
            ax.annotate("", xy=(d.x_m + 0.2 * math.cos(d.yaw_rad), d.y_m + 0.2 * math.sin(d.yaw_rad)),
                        xytext=(d.x_m, d.y_m), arrowprops={"arrowstyle": "->", "color": box_colour})
    radius_m = scenario.robot_body.chassis_radius_m if scenario is not None else 0.15
    end_s = max((float(t.t_s[-1]) for t in tracks.values() if t.t_s.size), default=0.0)
    step_s = time_mark_step_s(end_s)
    for (rid, tr), c in zip(sorted(tracks.items()), _colours(len(tracks)), strict=False):
        for i, plan in enumerate(plans.get(rid, ())):
            ax.plot(plan.xy_m[:, 0], plan.xy_m[:, 1], color=c, linewidth=1.0, linestyle="--", alpha=0.6,
                    label=f"{rid} planned" if i == 0 else None)
        ax.plot(tr.x_m, tr.y_m, color=c, linewidth=1.0, label=f"{rid} driven")
        ax.plot(tr.x_m, np.where(tr.carrying, tr.y_m, np.nan), color=c, linewidth=3.0, alpha=0.7)
        ax.plot(tr.x_m[0], tr.y_m[0], marker="o", color=c, markersize=7, markeredgecolor="black")
        ax.plot(tr.x_m[-1], tr.y_m[-1], marker="s", color=c, markersize=7, markeredgecolor="black")
        ax.add_patch(Circle((tr.x_m[-1], tr.y_m[-1]), radius_m, fill=False, edgecolor=c, linestyle=":"))
        if not tr.t_s.size:
            continue
        marks = np.arange(step_s, float(tr.t_s[-1]) + 1e-9, step_s)
        idx = np.clip(np.searchsorted(tr.t_s, marks), 0, tr.t_s.size - 1)
        ax.plot(tr.x_m[idx], tr.y_m[idx], linestyle="none", marker="o", markersize=4, color=c,
                markeredgecolor="black", markeredgewidth=0.5)
        for t, k in zip(marks, idx, strict=True):
            ax.annotate(f"{t:g}", (float(tr.x_m[k]), float(tr.y_m[k])), xytext=(3, 3), textcoords="offset points",
                        fontsize=6, color=c)
            for plan in plans.get(rid, ()):
                at = plan.at(float(t))
                if at is not None:
                    ax.plot(*at, linestyle="none", marker="o", markersize=5, markerfacecolor="none",
                            markeredgecolor=c, markeredgewidth=0.9)
    ax.set_xlim(-0.1, w_m + 0.1)
    ax.set_ylim(-0.1, h_m + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    planned_note = "; dashed: planned, hollow: where the plan had it at that time" if plans else ""
    ax.set_title(f"driven paths (o start, ■ end, thick: carrying; dots every {step_s:g} s, labelled t [s]"
                 f"{planned_note})", fontsize=9)
    if tracks:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    else:
        ax.text(w_m / 2, h_m / 2, "no postures recorded", ha="center", va="center", color="red")
    return _save(fig, path, dpi)


def draw_separation(path: Path, pairs: Sequence[PairSeries], delta_m: float, contact_m: float, *,
                    dpi: int = DEFAULT_DPI) -> Path:
    """R_ij(t) of the given pairs against δ and the contact distance (two chassis radii)."""
    fig = _figure(9.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for s, c in zip(pairs, _colours(len(pairs)), strict=False):
        ax.plot(s.t_s, s.r_m, color=c, label=f"R_{s.pair.replace('|', ',')}(t), min {float(np.min(s.r_m)):.3f} m")
    ax.axhline(delta_m, color="red", linestyle="--", label=f"δ = {delta_m} m")
    ax.axhline(contact_m, color="black", linestyle=":", linewidth=0.8, label=f"contact {contact_m:.2f} m")
    ax.set_xlabel("simulated time t [s]")
    ax.set_ylabel("centre distance R_ij [m]")
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"separation of the {len(pairs)} closest pair(s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path, dpi)


def draw_inputs(path: Path, tracks: dict[str, Track], cmds: dict[str, CmdTrack], violations: ConstraintViolations,
                *, dpi: int = DEFAULT_DPI) -> Path:
    """Measured (and commanded) v, ω, a_x, a_y per robot against ±limit and the violation threshold."""
    ids = sorted(tracks)
    tol = violations.tolerance
    fig = _figure(14.0, 1.0 + 2.2 * len(ids), layout="constrained")
    axes = fig.subplots(len(ids), 4, squeeze=False, sharex=True)
    for row, rid in enumerate(ids):
        tr, lim = tracks[rid], violations.per_robot[rid].limits
        t_ax, a_x = acceleration_x(tr, tol.a_x_smooth_samples)
        cmd = cmds.get(rid)
        panels: list[tuple[str, FloatArray, FloatArray, float, float, FloatArray | None]] = [
            ("v [m/s]", tr.t_s, tr.v_mps, lim.v_max_mps, tol.v_abs_mps, None if cmd is None else cmd.v_mps),
            ("ω [rad/s]", tr.t_s, tr.omega_radps, lim.omega_max_radps, tol.omega_abs_radps,
             None if cmd is None else cmd.omega_radps),
            ("a_x = dv/dt [m/s²]", t_ax, a_x, lim.a_x_max_mps2, tol.a_x_abs_mps2, None),
            ("a_y = vω [m/s²]", tr.t_s, tr.v_mps * tr.omega_radps, lim.a_y_max_mps2, tol.a_y_abs_mps2, None),
        ]
        for col, (name, t, vals, limit, abs_tol, commanded) in enumerate(panels):
            ax = axes[row][col]
            ax.plot(t, vals, linewidth=1.0, label="measured")
            if cmd is not None and commanded is not None:
                ax.plot(cmd.t_s, commanded, linewidth=0.8, linestyle="--", alpha=0.8, label="commanded")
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
    return _save(fig, path, dpi)


def write_report_pictures(run_dir: RunDir, contents: RunContents, series: RunSeries, metrics: Metrics, *,
                          dpi: int = DEFAULT_DPI) -> dict[str, PlotOutcome]:
    """Draw the report's four pictures into the run directory; the outcome of each by file name.

    Requires: the run read back, its series and the metrics computed from them (the closest pairs,
    the limits and the tolerance come from the metrics). Provides: the PNG files; never raises for a
    picture that cannot be drawn (its outcome says why), only if the directory is unwritable.
    """
    outcomes: dict[str, PlotOutcome] = {}

    def attempt(path: Path, reason_if_empty: str | None, draw: Callable[[Path], Path]) -> None:
        if reason_if_empty is not None:
            path.unlink(missing_ok=True)
            outcomes[path.name] = PlotOutcome(status="skipped", reason=reason_if_empty)
            return
        try:
            draw(path)
            outcomes[path.name] = PlotOutcome(status="written")
        except Exception as err:  # a picture that fails must not cost the metrics or the other pictures
            path.unlink(missing_ok=True)
            outcomes[path.name] = PlotOutcome(status="failed", reason=f"{type(err).__name__}: {err}")

    scenario = contents.scenario
    segs, waits = report_segments(contents.tasks, series.tracks, series.end_s)
    robot_rows = [r.id for r in scenario.robots] if scenario is not None else []
    machine_rows = [m.id for m in scenario.machines] if scenario is not None else []
    for s in segs:
        if s.row not in robot_rows and s.row not in machine_rows:
            (robot_rows if s.phase in ("travel", "carry") else machine_rows).append(s.row)
    order_ids = [o.id for o in scenario.orders] if scenario is not None else []
    order_ids += sorted({s.order_id for s in segs} - set(order_ids))
    attempt(run_dir.gantt_png, None if (segs or waits) else "no task history with an assignee",
            lambda out: draw_gantt(out, segs, robot_rows, machine_rows, order_ids, dpi=dpi, waits=waits))
    attempt(run_dir.trajectories_png,
            None if (series.tracks or scenario is not None) else "no postures and no scenario",
            lambda out: draw_trajectories(out, scenario, series.tracks,
                                          planned=planned_paths(run_dir.root / RECORDING_NAME), dpi=dpi))
    closest = [series.separations[k] for k in metrics.separation.closest_pairs]
    contact_m = 2 * (scenario.robot_body.chassis_radius_m if scenario is not None else 0.15)
    delta_m = metrics.delta_m if metrics.delta_m is not None else 0.4
    attempt(run_dir.separation_png, None if closest else "fewer than two robots with common posture ticks",
            lambda out: draw_separation(out, closest, delta_m, contact_m, dpi=dpi))
    attempt(run_dir.inputs_png, None if series.tracks else "no postures",
            lambda out: draw_inputs(out, series.tracks, series.cmds, metrics.constraint_violations, dpi=dpi))
    return outcomes


# ---------------------------------------------------------------------------------------
# Motion plots (a closed-loop run of a few robots, e.g. the paper's Figure 5)
# ---------------------------------------------------------------------------------------
class InputLimitsLike(Protocol):
    """Anything with a robot's input limits (``fabcore.scenario.RobotLimits``, ``NmpcParams``)."""

    @property
    def v_max_mps(self) -> float: ...

    @property
    def omega_max_radps(self) -> float: ...

    @property
    def a_x_max_mps2(self) -> float: ...

    @property
    def a_y_max_mps2(self) -> float: ...


@dataclass(frozen=True, kw_only=True)
class MotionLimits:
    """The limits drawn as ±dashed lines on the inputs plot."""

    v_max_mps: float
    omega_max_radps: float
    a_x_max_mps2: float
    a_y_max_mps2: float

    @classmethod
    def of(cls, limits: InputLimitsLike) -> MotionLimits:
        return cls(v_max_mps=limits.v_max_mps, omega_max_radps=limits.omega_max_radps,
                   a_x_max_mps2=limits.a_x_max_mps2, a_y_max_mps2=limits.a_y_max_mps2)


@dataclass(frozen=True, kw_only=True)
class RobotMotion:
    """One robot of a ``MotionTrace``: n measured samples, n − 1 control steps, any number of solves.

    ``t_s[i]``, ``xy_m[i]``, ``yaw_rad[i]``, ``v_measured_mps[i]``, ``omega_measured_radps[i]``: the
    measured posture at sample i (i = 0: before the first command). ``v_cmd_mps[j]``,
    ``omega_cmd_radps[j]``: the command applied from sample j to j + 1. ``lateral_offset_m[k]``: the
    lateral offset d to the path the NMPC saw at its k-th solve, made at ``lateral_offset_t_s[k]``
    (a robot that stands still or has arrived does not solve). ``path_xy_m``: the planned path,
    (m, 2), ending at the goal.
    """

    robot_id: str
    t_s: FloatArray
    xy_m: FloatArray
    yaw_rad: FloatArray
    v_measured_mps: FloatArray
    omega_measured_radps: FloatArray
    v_cmd_mps: FloatArray
    omega_cmd_radps: FloatArray
    lateral_offset_t_s: FloatArray
    lateral_offset_m: FloatArray
    path_xy_m: FloatArray
    limits: MotionLimits

    def __post_init__(self) -> None:
        n = self.t_s.shape[0] if self.t_s.ndim == 1 else -1
        if n < 1:
            raise PlotError(f"{self.robot_id}: t_s must be a non-empty 1-d array, got shape {self.t_s.shape}")
        expected: dict[str, tuple[int, ...]] = {
            "xy_m": (n, 2), "yaw_rad": (n,), "v_measured_mps": (n,), "omega_measured_radps": (n,),
            "v_cmd_mps": (n - 1,), "omega_cmd_radps": (n - 1,),
            "lateral_offset_m": (self.lateral_offset_t_s.shape[0] if self.lateral_offset_t_s.ndim == 1 else -1,),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise PlotError(f"{self.robot_id}: {name} has shape {got}, expected {shape} (n = {n} samples)")
        if self.path_xy_m.ndim != 2 or self.path_xy_m.shape[1] != 2 or self.path_xy_m.shape[0] < 1:
            raise PlotError(f"{self.robot_id}: path_xy_m has shape {self.path_xy_m.shape}, expected (m, 2)")

    def accelerations(self, dtau_s: float) -> tuple[FloatArray, FloatArray]:
        """Commanded a_x = Δv/Δτ (from rest) and a_y = v ω per control step."""
        v = np.concatenate([[0.0], self.v_cmd_mps])
        a_x: FloatArray = np.diff(v) / dtau_s
        a_y: FloatArray = self.v_cmd_mps * self.omega_cmd_radps
        return a_x, a_y


@dataclass(frozen=True, kw_only=True)
class MotionTrace:
    """A closed-loop run of two or more robots, highest priority first, sampled every ``dtau_s``."""

    robots: tuple[RobotMotion, ...]
    dtau_s: float
    delta_m: float

    def __post_init__(self) -> None:
        if len(self.robots) < 2:
            raise PlotError(f"a motion trace needs at least two robots, got {len(self.robots)}")
        if len({r.robot_id for r in self.robots}) != len(self.robots):
            raise PlotError("robot ids of a motion trace must be unique")
        if not (self.dtau_s > 0 and self.delta_m > 0):
            raise PlotError(f"dtau_s ({self.dtau_s}) and delta_m ({self.delta_m}) must be positive")

    def distances(self) -> list[tuple[str, str, FloatArray, FloatArray]]:
        """(a, b, t_s, R_ab) for every pair, on the samples both robots have (matched by tick)."""
        out = []
        for a, b in combinations(self.robots, 2):
            ka = np.round(a.t_s / self.dtau_s).astype(np.int64)
            kb = np.round(b.t_s / self.dtau_s).astype(np.int64)
            _, ia, ib = np.intersect1d(ka, kb, return_indices=True)
            r: FloatArray = np.linalg.norm(a.xy_m[ia] - b.xy_m[ib], axis=1)
            out.append((a.robot_id, b.robot_id, a.t_s[ia], r))
        return out


def _motion_colours(n: int) -> list[Any]:
    """Red and blue for the first two robots (as in the paper's figures), the tab colours after that."""
    tab = _colours(n)
    return [("tab:red", "tab:blue")[i] if i < 2 else tab[i] for i in range(n)]


def write_motion_plots(trace: MotionTrace, out_dir: Path, *, prefix: str = "fig5", title: str = "",
                       dpi: int = DEFAULT_DPI) -> list[Path]:
    """Write ``<prefix>_trajectories.png``, ``<prefix>_distance.png`` and ``<prefix>_inputs.png``.

    Requires: a ``MotionTrace``. Provides: the three PNGs in ``out_dir`` (created if missing), their
    paths in that order: driven and planned paths with δ/2 discs at the closest approach; R_ij(t)
    against δ; commanded v, ω, a_x, a_y against ±limits (measured v dotted) and the lateral offset d.
    """
    from matplotlib.patches import Circle

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    colours = dict(zip((r.robot_id for r in trace.robots), _motion_colours(len(trace.robots)), strict=True))
    dists = trace.distances()
    written: list[Path] = []

    fig = _figure(7.5, 5.2)
    ax = fig.add_subplot()
    for r in trace.robots:
        c = colours[r.robot_id]
        ax.plot(r.path_xy_m[:, 0], r.path_xy_m[:, 1], "--", color=c, alpha=0.5, label=f"{r.robot_id} planned path")
        ax.plot(r.xy_m[:, 0], r.xy_m[:, 1], "-", color=c, label=f"{r.robot_id} driven")
        ax.plot(r.xy_m[0, 0], r.xy_m[0, 1], "o", color=c)
        ax.plot(r.path_xy_m[-1, 0], r.path_xy_m[-1, 1], "x", color=c, markersize=9)
    common = [d for d in dists if d[3].size]
    if common:
        a, b, t_ab, r_ab = min(common, key=lambda d: float(np.min(d[3])))
        t_min = float(t_ab[int(np.argmin(r_ab))])
        for r in trace.robots:
            if r.robot_id in (a, b):
                k = int(np.argmin(np.abs(r.t_s - t_min)))
                ax.add_patch(Circle((float(r.xy_m[k, 0]), float(r.xy_m[k, 1])), trace.delta_m / 2, fill=False,
                                    color=colours[r.robot_id], linewidth=1.0))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"trajectories ({trace.robots[0].robot_id} higher priority); "
                          "δ/2 discs at the closest approach")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    written.append(_save(fig, out / f"{prefix}_trajectories.png", dpi, tight=False))

    fig = _figure(7.5, 3.8)
    ax = fig.add_subplot()
    r_max, r_min = trace.delta_m, math.inf
    for a, b, t_ab, r_ab in dists:
        ax.plot(t_ab, r_ab, label=f"R(t), {a}–{b}")
        if r_ab.size:
            r_max, r_min = max(r_max, float(np.max(r_ab))), min(r_min, float(np.min(r_ab)))
    ax.axhline(trace.delta_m, color="k", linestyle="--", label=f"δ = {trace.delta_m:.2f} m")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title(f"centre distance, min {r_min:.3f} m" if math.isfinite(r_min)
                 else "centre distance (no common samples)")
    ax.set_ylim(0.0, r_max * 1.05)
    ax.legend()
    ax.grid(alpha=0.3)
    written.append(_save(fig, out / f"{prefix}_distance.png", dpi, tight=False))

    fig = _figure(9.0, 8.5)
    axes = fig.subplots(5, 1, sharex=True)
    for r in trace.robots:
        c, rid, t_cmd = colours[r.robot_id], r.robot_id, r.t_s[1:]
        a_x, a_y = r.accelerations(trace.dtau_s)
        axes[0].plot(t_cmd, r.v_cmd_mps, color=c, label=f"{rid} v")
        axes[0].plot(r.t_s, r.v_measured_mps, color=c, alpha=0.4, linestyle=":", label=f"{rid} v measured")
        axes[1].plot(t_cmd, r.omega_cmd_radps, color=c, label=f"{rid} ω")
        axes[2].plot(t_cmd, a_x, color=c, label=f"{rid} a_x")
        axes[3].plot(t_cmd, a_y, color=c, label=f"{rid} a_y")
        axes[4].plot(r.lateral_offset_t_s, r.lateral_offset_m, color=c, label=f"{rid} d")
    same_limits = len({r.limits for r in trace.robots}) == 1
    for r in trace.robots if not same_limits else trace.robots[:1]:
        lim, c = r.limits, "k" if same_limits else colours[r.robot_id]
        for ax, value in ((axes[0], lim.v_max_mps), (axes[1], lim.omega_max_radps), (axes[2], lim.a_x_max_mps2),
                          (axes[3], lim.a_y_max_mps2)):
            ax.axhline(value, color=c, linestyle="--", linewidth=0.8)
            ax.axhline(-value, color=c, linestyle="--", linewidth=0.8)
    for ax, name in zip(axes, ("v [m/s]", "ω [rad/s]", "a_x [m/s²]", "a_y [m/s²]", "d [m]"), strict=True):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("commanded inputs and accelerations against their limits (dashed); lateral offset d to the path")
    written.append(_save(fig, out / f"{prefix}_inputs.png", dpi, tight=False))
    return written
