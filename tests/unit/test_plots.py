"""Pictures: the run report's four and the motion plots of a synthetic closed-loop trace."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from bus.messages import TaskRecord
from deploy import plots
from deploy.metrics import RunSeries, compute_metrics
from deploy.plots import MotionLimits, MotionTrace, PlotError, RobotMotion, write_motion_plots, write_report_pictures
from deploy.report import write_report
from deploy.rundir import RunDir
from fabcore.scenario import RobotLimits
from tests.unit.test_report import assert_not_blank, write_synthetic_run


def test_every_report_picture_is_written_and_not_empty(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path)
    rd = RunDir(tmp_path)
    contents = rd.read()
    series = RunSeries.from_contents(contents)
    outcomes = write_report_pictures(rd, contents, series, compute_metrics(contents, series), dpi=60)
    assert list(outcomes) == [p.name for p in rd.pictures]
    for path in rd.pictures:
        assert outcomes[path.name].status == "written", outcomes[path.name]
        assert path.stat().st_size > 5_000
        assert_not_blank(path)


def test_a_picture_that_fails_is_reported_and_costs_nothing_else(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    write_synthetic_run(tmp_path)
    rd = RunDir(tmp_path)
    rd.gantt_png.write_bytes(b"stale")

    def broken(*args: object, **kwargs: object) -> Path:
        raise RuntimeError("no ink")

    monkeypatch.setattr(plots, "draw_gantt", broken)
    m = write_report(tmp_path)
    assert m.plots["gantt.png"].status == "failed" and m.plots["gantt.png"].reason == "RuntimeError: no ink"
    assert not rd.gantt_png.exists()
    assert "gantt.png could not be drawn: RuntimeError: no ink" in m.notes
    assert all(m.plots[p.name].status == "written" for p in rd.pictures[1:])
    assert m.all_orders_done and m.contacts.count == 1  # the metrics are all there


LIMITS = MotionLimits.of(RobotLimits())


def crossing_trace(n_robots: int, *, n: int = 61, dtau_s: float = 0.1) -> MotionTrace:
    """Robots on straight lines through (2, 2) at 0.4 m/s, headings spread over a half turn."""
    t = np.arange(n, dtype=np.float64) * np.float64(dtau_s)
    robots = []
    for i in range(n_robots):
        yaw = np.pi * i / n_robots
        heading = np.array([np.cos(yaw), np.sin(yaw)])
        start = np.array([2.0, 2.0]) - heading * (0.4 * t[-1] / 2 + 0.1 * i)
        xy = start + np.outer(0.4 * t, heading)
        v_cmd = np.full(n - 1, 0.4)
        v_cmd[:3] = [0.05, 0.1, 0.15]  # a ramp from rest (a_x 0.5 m/s²), then a step to 0.4 m/s
        robots.append(RobotMotion(
            robot_id=f"R{i + 1}", t_s=t, xy_m=xy, yaw_rad=np.full(n, yaw), v_measured_mps=np.full(n, 0.4),
            omega_measured_radps=np.zeros(n), v_cmd_mps=v_cmd, omega_cmd_radps=0.2 * np.sin(t[1:]),
            lateral_offset_t_s=t[:-10], lateral_offset_m=0.02 * np.sin(t[:-10]),  # no solves once arrived
            path_xy_m=np.array([xy[0], xy[-1]]), limits=LIMITS))
    return MotionTrace(robots=tuple(robots), dtau_s=dtau_s, delta_m=0.4)


@pytest.mark.parametrize("n_robots", [2, 3])
def test_write_motion_plots_on_a_synthetic_trace(tmp_path: Path, n_robots: int) -> None:
    trace = crossing_trace(n_robots)
    files = write_motion_plots(trace, tmp_path / "out", prefix="demo", title="synthetic crossing")
    assert [f.name for f in files] == ["demo_trajectories.png", "demo_distance.png", "demo_inputs.png"]
    for f in files:
        assert f.stat().st_size > 10_000
        assert_not_blank(f)
    pairs = trace.distances()
    assert len(pairs) == n_robots * (n_robots - 1) // 2
    a, b, t_ab, r_ab = pairs[0]
    assert (a, b) == ("R1", "R2") and t_ab.shape == (61,) and float(r_ab.min()) < 0.15


def test_motion_accelerations_start_from_rest() -> None:
    r = crossing_trace(2).robots[0]
    a_x, a_y = r.accelerations(0.1)
    assert a_x[:4] == pytest.approx([0.5, 0.5, 0.5, 2.5])
    assert a_y == pytest.approx(r.v_cmd_mps * r.omega_cmd_radps)


def test_a_motion_trace_with_mismatched_arrays_is_refused() -> None:
    good = crossing_trace(2).robots[0]
    fields = {k: getattr(good, k) for k in good.__dataclass_fields__}
    with pytest.raises(PlotError, match=r"R1: v_cmd_mps has shape \(61,\), expected \(60,\)"):
        RobotMotion(**(fields | {"v_cmd_mps": np.zeros(61)}))
    with pytest.raises(PlotError, match=r"lateral_offset_m has shape \(51,\), expected \(50,\)"):
        RobotMotion(**(fields | {"lateral_offset_t_s": np.zeros(50)}))
    with pytest.raises(PlotError, match=r"path_xy_m"):
        RobotMotion(**(fields | {"path_xy_m": np.zeros(4)}))
    with pytest.raises(PlotError, match="at least two robots"):
        MotionTrace(robots=(good,), dtau_s=0.1, delta_m=0.4)
    with pytest.raises(PlotError, match="unique"):
        MotionTrace(robots=(good, good), dtau_s=0.1, delta_m=0.4)


# --- the Gantt's bars as drawn, planned paths and time marks ------------------------------------------------------
def _track(rid: str, t_s: list[float], v_mps: list[float]) -> plots.Track:
    n = len(t_s)
    z = np.zeros(n)
    return plots.Track(robot_id=rid, t_s=np.array(t_s), x_m=z.copy(), y_m=z.copy(), yaw_rad=z.copy(),
                       v_mps=np.array(v_mps), omega_radps=z.copy(), carrying=np.zeros(n, dtype=bool))


def _transport(task_id: str, source: str, target: str, history: list[tuple[float, str, str | None]]) -> TaskRecord:
    return TaskRecord(task_id=task_id, kind="transport", order_id="O1", part=0, status=history[-1][1],  # type: ignore[arg-type]
                      assignee="R1", source=source, target=target, history=history)


def test_robot_bars_name_the_transport_and_travel_starts_when_the_robot_leaves() -> None:
    # awarded at 2 s, the robot stands still until 5 s, picks up at 8 s, delivers at 12 s; a second task awarded
    # at 10 s (while still carrying) is driven to from 12 s on.
    t1 = _transport("T1", "IN2", "M3", [(0.0, "open", None), (2.0, "awarded", "R1"), (8.0, "picked_up", "R1"),
                                         (12.0, "delivered", "R1")])
    t2 = _transport("T2", "M3", "OUT", [(9.0, "open", None), (10.0, "awarded", "R1"), (15.0, "picked_up", "R1"),
                                         (18.0, "delivered", "R1")])
    ts = [0.1 * k for k in range(200)]
    track = _track("R1", ts, [0.0 if t < 5.0 - 1e-9 else 0.3 for t in ts])
    bars, waits = plots.report_segments([t1, t2], {"R1": track}, 20.0)
    got = sorted((s.label, s.phase, round(s.t0_s, 3), round(s.t1_s, 3)) for s in bars)
    assert got == [("IN2 → M3", "carry", 8.0, 12.0), ("IN2 → M3", "travel", 5.0, 8.0),
                   ("M3 → OUT", "carry", 15.0, 18.0), ("M3 → OUT", "travel", 12.0, 15.0)]
    assert sorted((round(w.t0_s, 3), round(w.t1_s, 3)) for w in waits) == [(2.0, 5.0), (10.0, 12.0)]
    # no bar of one robot overlaps another of the same robot
    spans = sorted((s.t0_s, s.t1_s) for s in bars)
    assert all(a[1] <= b[0] + 1e-9 for a, b in itertools.pairwise(spans))


def test_a_travel_the_robot_never_drove_is_a_wait_only() -> None:
    t1 = _transport("T1", "IN1", "M2", [(0.0, "open", None), (1.0, "awarded", "R1"), (3.0, "open", None)])
    bars, waits = plots.report_segments([t1], {"R1": _track("R1", [0.1 * k for k in range(50)], [0.0] * 50)}, 5.0)
    assert bars == [] and [(w.t0_s, w.t1_s) for w in waits] == [(1.0, 3.0)]


def test_planned_path_position_at_a_time() -> None:
    p = plots.PlannedPath(robot_id="R1", task_id=None, t0_s=10.0, dt_s=0.5,
                          xy_m=np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]]))
    assert p.at(9.9) is None and p.at(11.01) is None
    assert p.at(10.0) == (0.0, 0.0)
    assert p.at(10.25) == pytest.approx((0.5, 0.0))
    assert p.at(10.75) == pytest.approx((1.0, 1.0))
    assert p.at(11.0) == pytest.approx((1.0, 2.0))
    assert [plots.time_mark_step_s(s) for s in (5.0, 60.0, 130.0, 1000.0)] == [1.0, 10.0, 20.0, 300.0]


def test_trajectories_show_the_planned_paths_of_the_runs_recording(tmp_path: Path) -> None:
    """planned_paths reads run.mcap (deploy/record.py); the picture with plans has the plan's dashed lines."""
    import asyncio

    from bus.memory import MemoryNetwork
    from bus.messages import PathMsg, Priority
    from deploy.record import McapRecorder

    run = tmp_path / "run"
    write_synthetic_run(run)
    prio = Priority(started_s=0.0, tiebreak=0.5, robot_id="R1")

    async def record() -> None:
        net = MemoryNetwork()
        async with net.bus("demo") as pub, net.bus("demo") as rb:
            rec = McapRecorder(rb, run / plots.RECORDING_NAME)
            await rec.start()
            for t0, goal_y in ((0.0, 2.0), (1.0, 2.0), (6.0, 3.5)):  # a replan of the first leg, then a second leg
                pub.put(pub.keys.path("R1"), PathMsg(robot_id="R1", priority=prio, task_id="T1", t0_s=t0, dt_s=0.5,
                                                     resolution_m=0.1, cells=[(10, 20), (50, int(goal_y * 10))],
                                                     waypoints_m=[(1.0 + t0 * 0.4, 2.0), (5.0, goal_y)]))
            await asyncio.sleep(0)
            await rec.stop()

    asyncio.run(record())
    legs = plots.planned_paths(run / plots.RECORDING_NAME)
    assert [(p.t0_s, p.xy_m[-1].tolist()) for p in legs["R1"]] == [(1.0, [5.0, 2.0]), (6.0, [5.0, 3.5])]
    assert plots.planned_paths(tmp_path / "absent.mcap") == {}

    from matplotlib.image import imread

    write_report(run)
    with_plans = np.asarray(imread(RunDir(run).trajectories_png))
    (run / plots.RECORDING_NAME).unlink()
    write_report(run)
    without = np.asarray(imread(RunDir(run).trajectories_png))
    assert_not_blank(RunDir(run).trajectories_png)
    assert with_plans.shape != without.shape or np.abs(with_plans - without).sum() > 0
