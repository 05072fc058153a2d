"""Pictures: the run report's four and the motion plots of a synthetic closed-loop trace."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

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
