"""The run report: a synthetic run directory written with RunDir.writer(), read back by write_report.

Two robots cross (R1 along y = 2 to +x, R2 along x = 3 to +y, R2 dropped at t = 8 s), two machines,
one order with two parts, one contact, a few NMPC rows and auctions. Limits are exceeded on purpose
(a v spike on R1, an ω spike on R2) so that the violation counts can be computed by hand.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from bus.messages import AgentEvent, ContactEvent, OrderState, RobotDropped, TaskRecord
from deploy.metrics import Metrics, gantt_segments
from deploy.report import report_main, write_report
from deploy.rundir import RunDir
from fabcore.scenario import Scenario, parse_scenario

PNGS = ("gantt.png", "trajectories.png", "separation.png", "inputs.png")
TICK_S = 0.1
SPEED_MPS = 0.4


def scenario() -> Scenario:
    dock = {"yaw_rad": 0.0}
    return parse_scenario({
        "name": "synthetic", "floor": {"width_m": 6.0, "height_m": 5.0},
        "machines": [
            {"id": "M1", "x_m": 5.6, "y_m": 4.0, "size_x_m": 0.6, "size_y_m": 0.8,
             "dock": {"x_m": 5.0, "y_m": 4.0, **dock}, "capabilities": {"mill": 3.0}},
            {"id": "M2", "x_m": 5.6, "y_m": 1.0, "size_x_m": 0.6, "size_y_m": 0.8,
             "dock": {"x_m": 5.0, "y_m": 1.0, **dock}, "capabilities": {"mill": 3.0}},
        ],
        "stations": [
            {"id": "IN", "kind": "input", "x_m": 0.3, "y_m": 2.5, "size_x_m": 0.4, "size_y_m": 0.6,
             "dock": {"x_m": 0.85, "y_m": 2.5, **dock}},
            {"id": "OUT", "kind": "output", "x_m": 3.0, "y_m": 4.7, "size_x_m": 0.8, "size_y_m": 0.4,
             "dock": {"x_m": 3.0, "y_m": 4.1, **dock}},
        ],
        "robots": [{"id": "R1", "start": {"x_m": 1.0, "y_m": 2.0}},
                   {"id": "R2", "start": {"x_m": 3.0, "y_m": 0.2, "yaw_rad": math.pi / 2}}],
        "products": [{"id": "P", "routing": ["mill"]}],
        "orders": [{"id": "O1", "product": "P", "quantity": 2, "budget": 200.0, "due_s": 100.0,
                    "input": "IN", "output": "OUT"}],
    })


def transport(tid: str, part: int, src: str, dst: str, who: str, t_award: float, t_pick: float,
              t_drop: float) -> TaskRecord:
    return TaskRecord(task_id=tid, kind="transport", order_id="O1", part=part, status="delivered", assignee=who,
                      source=src, target=dst, price=4.0,
                      history=[(t_award - 0.1, "open", None), (t_award, "awarded", who),
                               (t_pick, "picked_up", who), (t_drop, "delivered", who)])


def process(tid: str, part: int, machine: str, t_award: float, t_start: float, t_end: float) -> TaskRecord:
    return TaskRecord(task_id=tid, kind="process", order_id="O1", part=part, step="mill", status="done",
                      assignee=machine, price=3.0,
                      history=[(t_award - 0.1, "open", None), (t_award, "awarded", machine),
                               (t_start, "processing", machine), (t_end, "done", machine)])


TASKS = [
    transport("T0", 0, "IN", "M1", "R1", 0.1, 1.0, 3.0),
    process("P0", 0, "M1", 0.5, 3.0, 6.0),
    transport("T1", 0, "M1", "OUT", "R2", 5.0, 6.5, 8.0),
    transport("T2", 1, "IN", "M2", "R2", 0.2, 1.5, 4.0),
    process("P1", 1, "M2", 0.6, 4.0, 7.0),
    transport("T3", 1, "M2", "OUT", "R1", 7.0, 7.5, 9.5),  # the last delivery: makespan 9.5 s
]


def write_synthetic_run(run: Path, *, exit_codes: dict[str, int | None] | None = None, clean: bool = False) -> None:
    """A two-robot run with one contact, a pass closer than δ and four kinds of limit violation — or, ``clean``,
    the same run without any of them (no spikes, R2 standing far away, no contact event)."""
    with RunDir(run).writer() as rf:
        rf.write_scenario(scenario())
        for k in range(101):
            t = round(k * TICK_S, 10)
            # R1: x = 1 + 0.4 t on y = 2; a v spike to 0.8 m/s at ticks 50 and 51 (limit 0.5).
            v1 = 0.8 if k in (50, 51) and not clean else SPEED_MPS
            rf.posture(t, "R1", 1.0 + SPEED_MPS * t, 2.0, 0.0, v1, 0.0, carrying=1.0 <= t <= 3.0)
            rf.cmd(t, "R1", SPEED_MPS, 0.0)
            if k <= 80:  # R2 is dropped at t = 8 s: no postures after that
                # R2: y = 0.2 + 0.4 t on x = 3; an ω spike to 2.0 rad/s at tick 30 (limit 1.5).
                w2 = 2.0 if k == 30 else 0.0
                if clean:
                    rf.posture(t, "R2", 0.5, 4.5, 0.0, 0.0, 0.0, carrying=False)
                else:
                    rf.posture(t, "R2", 3.0, 0.2 + SPEED_MPS * t, math.pi / 2, SPEED_MPS, w2, carrying=False)
                rf.cmd(t, "R2", SPEED_MPS, 0.0)
        for i, ms in enumerate((1.0, 2.0, 3.0, 4.0)):
            rf.nmpc(i * TICK_S, "R1", ms, "ok")
        rf.nmpc(0.0, "R2", 5.0, "ok_slack")
        rf.nmpc(0.1, "R2", 6.0, "failed_braking")
        if not clean:
            rf.event(100.0, "fab/demo/events/plant", ContactEvent(a="R2", b="R1", t_s=4.75, x_m=3.0, y_m=2.0))
        rf.event(101.0, "fab/demo/events/plant", RobotDropped(robot_id="R2", t_s=8.0, reason="killed"))
        for ms in (2.0, 4.0, 6.0):
            rf.event(99.0, "fab/demo/events/O1",
                     AgentEvent(source="O1", t_s=0.0, what="auction", detail={"wall_ms": ms, "bids": 2, "cost": 4}))
        rf.event(102.0, "fab/demo/events/O1", AgentEvent(source="O1", t_s=9.6, what="order_done").model_dump())
        rf.write_tasks(TASKS)
        rf.write_orders([OrderState(order_id="O1", status="done", parts_done=2, quantity=2, spent=50.0,
                                    budget=200.0, t_s=9.6)])
        rf.write_processes(exit_codes if exit_codes is not None else
                           {"router": 0, "blackboard": 0, "plant": 0, "robot-R1": 0, "robot-R2": -15,
                            "machine-M1": 0, "machine-M2": 0, "order-O1": 0})


def assert_not_blank(path: Path) -> None:
    img = np.asarray(imread(path), dtype=float)[..., :3]
    assert img.std() > 0.05, f"{path.name} looks blank (std {img.std():.4f})"
    assert np.mean(img.min(axis=-1) < 0.9) > 0.01, f"{path.name} has almost no ink"


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    write_synthetic_run(run)
    return run



def test_run_dir_format(run_dir: Path) -> None:
    rd = RunDir(run_dir)
    assert rd.postures.read_text().splitlines()[0] == "t_s,robot_id,x_m,y_m,yaw_rad,v_mps,omega_radps,carrying"
    assert rd.cmds.read_text().splitlines()[0] == "t_s,robot_id,v_mps,omega_radps"
    assert rd.nmpc.read_text().splitlines()[0] == "t_s,robot_id,solve_ms,solver_status"
    assert len(rd.postures.read_text().splitlines()) == 1 + 101 + 81
    first = json.loads(rd.events.read_text().splitlines()[0])
    assert first["key"] == "fab/demo/events/plant" and first["event"]["kind"] == "contact"
    assert [TaskRecord.model_validate(t) for t in json.loads(rd.tasks.read_text())] == TASKS
    assert Scenario.model_validate_json(rd.scenario.read_text()) == scenario()
    assert {p.name for p in rd.recorded} == {p.name for p in run_dir.iterdir()}


def test_run_dir_reads_back_typed(run_dir: Path) -> None:
    c = RunDir(run_dir).read()
    assert c.notes == () and c.missing == () and c.malformed_event_lines == 0
    assert c.scenario == scenario() and list(c.tasks) == TASKS
    assert c.orders[0].status == "done" and c.exit_codes["robot-R2"] == -15
    assert len(c.postures) == 101 + 81 and len(c.cmds) == 101 + 81 and len(c.nmpc) == 6
    r1 = [p for p in c.postures if p.robot_id == "R1"]
    assert r1[50].v_mps == 0.8 and r1[10].carrying and not r1[40].carrying
    kinds = [type(e.event) for e in c.events]
    assert kinds == [ContactEvent, RobotDropped, AgentEvent, AgentEvent, AgentEvent, AgentEvent]
    dropped = c.events[1].event
    assert isinstance(dropped, RobotDropped) and dropped.reason == "killed" and c.events[1].wall_s == 101.0


def test_report_metrics_and_plots(run_dir: Path) -> None:
    m = write_report(run_dir)
    assert Metrics.model_validate_json(RunDir(run_dir).metrics.read_text()) == m
    for name in PNGS:
        assert m.plots[name].status == "written"
        assert_not_blank(run_dir / name)

    # The verdict: every order done and no process crashed, but not ok — each failed condition named.
    assert not m.ok and m.all_orders_done and m.processes.crashed == {}
    assert m.verdict == [
        "1 contacts (1 robot-robot): R1|R2 x1",
        f"minimum separation {math.sqrt(0.0208):.4f} m < delta 0.4 m (tolerance 0.005 m)",
        "limit violations (samples): v 2, omega 1, a_x 4, a_y 1",
    ], m.verdict
    assert m.makespan_s == pytest.approx(9.5)
    assert m.tasks.total == 6
    assert m.tasks.by_kind == {"process": {"done": 2}, "transport": {"delivered": 4}}
    assert m.tasks.awarded_once is True

    # R1 drives 100 ticks of 0.04 m, R2 80 ticks (dropped at 8 s).
    assert m.distance_m == {"R1": pytest.approx(4.0), "R2": pytest.approx(3.2)}

    # R² = (0.4t − 2)² + (0.4t − 1.8)²: smallest on the tick grid at t = 4.7 and 4.8 s,
    # where (±0.08, ∓0.12) gives R = sqrt(0.0208).
    assert m.min_separation_m == pytest.approx(math.sqrt(0.0208), abs=1e-4)
    pair = m.separation.per_pair["R1|R2"]
    assert pair.samples == 81 and pair.min_at_t_s in (pytest.approx(4.7), pytest.approx(4.8))
    assert pair.below_delta_samples is not None and pair.below_delta_samples > 0
    assert m.separation.closest_pairs == ["R1|R2"]

    assert m.contacts.model_dump() == {"count": 1, "robot_robot": 1, "by_pair": {"R1|R2": 1}}

    # v: 0.8 > 0.5·1.1 + 0.02 at 2 ticks. a_x: dv/dt = +4 then −4 m/s² two intervals apart; the
    # 3-sample moving average gives ±4/3 on 2 intervals each side (the middle one cancels) -> 4.
    # ω: 2.0 > 1.5·1.1 + 0.05 once; a_y = 0.4·2.0 = 0.8 > 0.5·1.1 + 0.05 once.
    cv = m.constraint_violations
    assert cv.total.model_dump() == {"v": 2, "omega": 1, "a_x": 4, "a_y": 1}
    assert cv.per_robot["R1"].counts.model_dump() == {"v": 2, "omega": 0, "a_x": 4, "a_y": 0}
    assert cv.per_robot["R2"].counts.model_dump() == {"v": 0, "omega": 1, "a_x": 0, "a_y": 1}
    assert cv.per_robot["R1"].peak_abs.v_mps == 0.8 and cv.per_robot["R2"].peak_abs.omega_radps == 2.0
    assert cv.tolerance.rel == 0.10 and cv.rule

    nm = m.nmpc_solve_time
    assert nm.overall.model_dump() == {"p50_ms": 3.5, "p95_ms": pytest.approx(5.75), "max_ms": 6.0, "n": 6}
    assert nm.per_robot["R1"].n == 4 and nm.per_robot["R2"].max_ms == 6.0
    assert m.solver_failures.steps == 1 and m.solver_failures.per_robot == {"R2": 1}
    assert m.auctions.wall_time.model_dump() == {"p50_ms": 4.0, "p95_ms": pytest.approx(5.8), "max_ms": 6.0, "n": 3}
    assert m.auctions.bids_per_auction.max == 2.0
    assert m.orders["O1"].model_dump() == {"status": "done", "parts_done": 2, "quantity": 2, "spent": 50.0,
                                           "budget": 200.0, "reason": "", "finish_s": 9.5}
    assert m.events.robots_dropped[0].robot_id == "R2"
    assert m.events.by_kind == {"agent": 4, "contact": 1, "robot_dropped": 1}
    assert m.processes.crashed == {}
    assert m.missing == []


def test_gantt_segments() -> None:
    segs = {(s.row, s.phase, s.t0_s, s.t1_s, s.complete) for s in gantt_segments(TASKS, 10)}
    assert ("R1", "travel", 0.1, 1.0, True) in segs
    assert ("R1", "carry", 1.0, 3.0, True) in segs
    assert ("M2", "process", 4.0, 7.0, True) in segs
    assert len(segs) == 2 * 4 + 2


def test_reassigned_task_is_not_awarded_once_and_crash_is_not_ok(tmp_path: Path) -> None:
    run = tmp_path / "run"
    write_synthetic_run(run, exit_codes={"plant": 0, "robot-R1": -9})
    tasks = json.loads((run / "tasks.json").read_text())
    tasks[0]["history"] = [[0.1, "awarded", "R1"], [1.0, "picked_up", "R1"], [2.0, "awarded", "R2"],
                           [2.5, "picked_up", "R2"], [3.0, "delivered", "R2"]]
    (run / "tasks.json").write_text(json.dumps(tasks))
    m = write_report(run)
    assert m.tasks.awarded_once is False
    assert m.tasks.held_by_several == ["T0"]
    assert m.tasks.reawarded == ["T0"]
    assert m.processes.crashed == {"robot-R1": -9}
    assert not m.ok
    segs = gantt_segments([TaskRecord.model_validate(t) for t in tasks], 10.0)
    assert any(s.row == "R1" and s.phase == "carry" and not s.complete for s in segs)


def test_missing_files_give_metrics_with_notes(tmp_path: Path) -> None:
    m = write_report(tmp_path / "nothing")
    assert m.ok is False and m.notes
    assert set(m.missing) >= {"scenario.json", "postures.csv", "tasks.json", "orders.json", "processes.json",
                              "events.jsonl"}
    assert m.makespan_s is None and m.min_separation_m is None and m.distance_m == {}
    assert all(o.status == "skipped" for o in m.plots.values()) and len(m.plots) == len(PNGS)
    assert json.loads((tmp_path / "nothing" / "metrics.json").read_text())["ok"] is False


def test_empty_files_and_a_failed_order(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with RunDir(run).writer() as rf:  # headers only: no motion at all
        rf.write_scenario(scenario())
        rf.write_tasks([])
        rf.write_orders([OrderState(order_id="O1", status="failed", quantity=2, budget=1.0, t_s=3.0,
                                    reason="best bid 4.0 exceeds the 1.0 left")])
        rf.write_processes({"plant": 0})
    (run / "nmpc.csv").write_text("")  # an entirely empty CSV, not even a header
    (run / "events.jsonl").write_text("not json\n")
    (run / "gantt.png").write_bytes(b"stale")  # a picture of an earlier report with nothing to draw now
    m = write_report(run)
    assert m.ok is False and m.all_orders_done is False
    assert m.orders["O1"].status == "failed" and "exceeds" in m.orders["O1"].reason
    assert m.makespan_s is None
    assert any("postures.csv has no data rows" in n for n in m.notes)
    assert any("nmpc.csv is empty" in n for n in m.notes)
    assert any("events.jsonl: 1 malformed lines skipped (line 1: not JSON" in n for n in m.notes), m.notes
    assert m.events.malformed_lines == 1
    assert m.plots["trajectories.png"].status == "written"  # the layout alone is still worth drawing
    assert_not_blank(run / "trajectories.png")
    assert m.plots["gantt.png"].status == "skipped" and m.plots["gantt.png"].reason
    assert not (run / "gantt.png").exists()


def test_a_clean_run_is_ok(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path, clean=True)
    m = write_report(tmp_path)
    assert m.ok and m.verdict == [], m.verdict
    assert m.contacts.count == 0 and m.constraint_violations.total.model_dump() == {"v": 0, "omega": 0, "a_x": 0,
                                                                                     "a_y": 0}


def test_report_main(run_dir: Path, tmp_path: Path) -> None:
    out, err = io.StringIO(), io.StringIO()
    assert report_main([str(run_dir)], out=out, err=err) == 1  # contacts, separation, violations: not ok
    assert "NOT OK" in out.getvalue() and "not ok: 1 contacts" in out.getvalue()
    clean = tmp_path / "clean"
    write_synthetic_run(clean, clean=True)
    out = io.StringIO()
    assert report_main([str(clean)], out=out, err=err) == 0
    text = out.getvalue()
    assert "OK" in text and "NOT OK" not in text and "makespan_s: 9.50" in text
    assert "nmpc solve time: p50 3.5 ms" in text
    assert str(RunDir(clean).metrics) in text
    assert report_main([str(run_dir / "absent")], out=out, err=err) == 2
    assert "absent is not a directory" in err.getvalue()
