"""MCAP record -> replay -> report round trip on the memory bus (deploy/record.py).

The cell's traffic here is synthetic but made of the real wire models (postures, commands, NMPC predictions,
paths, task records, order states, events, a delete, liveliness tokens), published on a ``MemoryNetwork``.
The expected report is the one ``microfab run``'s recorder would write from the same samples (its rows are
written straight into a run directory while publishing)."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Sequence
from pathlib import Path

import pytest

from blackboard.client import Blackboard
from blackboard.memory import serving_blackboard
from bus.memory import MemoryNetwork
from bus.messages import (
    PREDICTION_STANDING_STILL,
    AgentEvent,
    Clock,
    ContactEvent,
    OrderState,
    PathMsg,
    Posture,
    PredictionMsg,
    Priority,
    RobotCmd,
    RobotState,
    TaskRecord,
)
from bus.protocol import MessageBus
from deploy.metrics import Metrics, RunSeries, compute_metrics
from deploy.record import (
    McapRecorder,
    RecorderParams,
    RecordingError,
    read_recording,
    recording_info,
    recording_to_run_dir,
    replay,
)
from deploy.report import write_report
from deploy.rundir import RunDir, RunWriter
from fabcore.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"
PROCESSES = {"router": 0, "blackboard": 0, "plant": 0, "robot-R1": 0, "robot-R2": 0, "order-O1": 0}


def _prio(rid: str) -> Priority:
    return Priority(started_s=0.0, tiebreak=0.5, robot_id=rid)


async def publish_cell(bus: MessageBus, scenario: Scenario, expected: RunWriter | None, *, ticks: int = 40) -> int:
    """Publish a small synthetic run of ``scenario`` on ``bus``; write into ``expected`` what ``microfab
    run``'s recorder (deploy/run.py) writes from the same samples. Returns the number of samples put."""
    k = bus.keys
    tick_s = scenario.plant.control_period_s
    n = 0

    def put(key: str, msg: object) -> None:
        nonlocal n
        bus.put(key, msg)  # type: ignore[arg-type]
        n += 1

    put(k.scenario(), scenario)
    if expected is not None:
        expected.write_scenario(scenario)
    robots = [r.id for r in scenario.robots]
    task = TaskRecord(task_id="O1-0-t1", kind="transport", order_id="O1", part=0, status="open",
                      source="IN1", target="M2", history=[(0.0, "open", None)])
    put(k.task(task.task_id), task)
    order = OrderState(order_id="O1", status="running", quantity=1, budget=100.0, t_s=0.0)
    put(k.state("order", "O1"), order)
    for rid in robots:
        put(k.path(rid), PathMsg(robot_id=rid, priority=_prio(rid), t0_s=0.0, dt_s=0.5, resolution_m=0.1,
                                 cells=[(1, 1), (2, 1)], waypoints_m=[(0.1, 0.1), (0.2, 0.1)]))
    events: list[tuple[str, object]] = []
    for i in range(ticks):
        t = i * tick_s
        put(k.clock(), Clock(k=i, t_s=t, mode="lockstep"))
        for j, rid in enumerate(robots):
            start = scenario.robot(rid).start
            x = start.x_m + 0.3 * t * (1 if j == 0 else -1)
            y = start.y_m + 0.05 * math.sin(t)
            p = Posture(robot_id=rid, k=i, t_s=t, x_m=x, y_m=y, yaw_rad=0.1 * j, v_mps=0.3, omega_radps=0.05,
                        carrying=i > ticks // 2 and j == 0)
            put(k.posture(rid), p)
            c = RobotCmd(robot_id=rid, k=i, v_mps=0.3, omega_radps=0.05, active=i != ticks - 1)
            put(k.cmd(rid), c)
            status = PREDICTION_STANDING_STILL if i == 0 else ("ok" if i % 7 else "Infeasible_Problem_Detected")
            q = PredictionMsg(robot_id=rid, priority=_prio(rid), k=i, t0_s=t, dtau_s=0.1,
                              states=[(x, y, 0.0), (x + 0.03, y, 0.0)], solve_ms=5.0 + (i * 13 + j * 7) % 11,
                              solver_status=status)
            put(k.prediction(rid), q)
            if expected is not None:
                expected.posture(p.t_s, p.robot_id, p.x_m, p.y_m, p.yaw_rad, p.v_mps, p.omega_radps, p.carrying)
                if c.active:
                    expected.cmd(c.k * tick_s, c.robot_id, c.v_mps, c.omega_radps)
                if q.solver_status != PREDICTION_STANDING_STILL:
                    expected.nmpc(q.t0_s, q.robot_id, q.solve_ms, q.solver_status)
        if i == 3:
            task = task.transition("awarded", t_s=t, assignee="R1", price=4.2, round=1)
            put(k.task(task.task_id), task)
            put(k.state("robot", "R1"), RobotState(robot_id="R1", status="to_pickup", task_id=task.task_id, t_s=t))
            ev = AgentEvent(source="O1", t_s=t, what="auction", detail={"wall_ms": 12.5 + i, "bids": 2})
            events.append((k.events("O1"), ev))
        if i == 10:
            task = task.transition("picked_up", t_s=t, assignee="R1")
            put(k.task(task.task_id), task)
            events.append((k.events("plant"), ContactEvent(a="R1", b="M2", t_s=t, x_m=1.0, y_m=1.0)))
        if i == 20:
            task = task.transition("delivered", t_s=t, assignee="R1")
            put(k.task(task.task_id), task)
            bus.delete(k.path("R2"))
            n += 1
        for key, ev in events:
            put(key, ev)
            if expected is not None:
                expected.event(0.0, key, ev)  # type: ignore[arg-type]
        events.clear()
        await asyncio.sleep(0)
    order = OrderState(order_id="O1", status="done", parts_done=1, quantity=1, spent=20.0, budget=100.0,
                       t_s=ticks * tick_s)
    put(k.state("order", "O1"), order)
    if expected is not None:
        expected.write_tasks([task])
        expected.write_orders([order])
        expected.write_processes(PROCESSES)
    return n


def metrics_of(run_dir: Path) -> Metrics:
    """The report's metrics of a run directory without drawing its pictures (deploy/report.py's steps)."""
    contents = RunDir(run_dir).read()
    return compute_metrics(contents, RunSeries.from_contents(contents))


def comparable(m: Metrics) -> dict[str, object]:
    """The metrics without where they were written."""
    d = m.model_dump(mode="json", exclude={"run_dir", "plots"})
    d["plot_status"] = {name: o.status for name, o in m.plots.items()}
    return d


async def _record_traffic(out: Path, expected_dir: Path | None, scenario: Scenario) -> int:
    net = MemoryNetwork()
    async with net.bus(scenario.site) as pub, net.bus(scenario.site) as rec_bus:
        rec = McapRecorder(rec_bus, out)
        await rec.start()
        token = pub.declare_token(pub.keys.alive("robot", "R1"))
        expected = RunDir(expected_dir).writer() if expected_dir is not None else None
        n = await publish_cell(pub, scenario, expected)
        if expected is not None:
            expected.close()
        token.undeclare()
        await asyncio.sleep(0)
        summary = await rec.stop(processes=PROCESSES)
    assert summary.messages == n + 2  # every put and delete, and the token appearing and vanishing
    return n


async def _replay_and_record(src: Path, out: Path, site: str, *, speed: float | None) -> None:
    net = MemoryNetwork()
    async with net.bus(site) as pub, net.bus(site) as rec_bus:
        rec = McapRecorder(rec_bus, out)
        await rec.start()
        s = await replay(pub, src, speed=speed, liveliness=True)
        await asyncio.sleep(0)
        await rec.stop(processes=recording_info(src).processes)
    assert s.tokens == 1


def test_record_replay_report_round_trip_on_the_memory_bus(tmp_path: Path) -> None:
    scenario = load_scenario(PAPER)
    first, second = tmp_path / "run.mcap", tmp_path / "replayed.mcap"
    n = asyncio.run(_record_traffic(first, tmp_path / "expected", scenario))

    info = recording_info(first)
    assert info.site == scenario.site
    assert info.processes == PROCESSES
    assert info.messages == n + 2
    samples = list(read_recording(first))
    assert [s.log_ns for s in samples] == sorted(s.log_ns for s in samples)
    posture = next(s for s in samples if s.key.endswith("/robot/R1/posture"))
    assert posture.schema == "microfab.Posture" and posture.publish_ns > 0
    assert Posture.model_validate_json(posture.payload).robot_id == "R1"
    assert [s.kind for s in samples if s.key.endswith("/robot/R2/path")] == ["put", "delete"]
    assert [s.alive for s in samples if s.kind == "liveliness"] == [True, False]
    assert {s.schema for s in samples if "/events/" in s.key} == {"microfab.Event"}

    # The report from the recording is the report microfab run's own recorder would have written.
    expected = metrics_of(tmp_path / "expected")
    original = metrics_of(recording_to_run_dir(first, tmp_path / "from-recording"))
    assert comparable(original) == comparable(expected)
    assert original.tasks.total == 1 and original.all_orders_done and not original.ok  # a contact
    assert original.nmpc_solve_time.overall.n == 2 * 39  # standing-still ticks are not solves
    assert original.solver_failures.steps > 0 and original.contacts.count == 1
    assert original.auctions.wall_time.n == 1
    assert set(original.distance_m) == {"R1", "R2"} and original.distance_m["R1"] > 0

    # Replayed onto another bus and recorded again: the same report.
    asyncio.run(_replay_and_record(first, second, scenario.site, speed=None))
    replayed = write_report(recording_to_run_dir(second, tmp_path / "from-replay"))  # pictures too, this once
    assert comparable(replayed) == {**comparable(original), "plot_status": comparable(replayed)["plot_status"]}
    schemas = json.loads((tmp_path / "from-replay" / "metrics.json").read_text())["plots"]
    assert schemas["gantt.png"]["status"] == "written"


def test_replay_paces_on_the_recorded_times(tmp_path: Path) -> None:
    scenario = load_scenario(PAPER)
    src = tmp_path / "run.mcap"

    async def slow_traffic() -> None:
        net = MemoryNetwork()
        async with net.bus(scenario.site) as pub, net.bus(scenario.site) as rec_bus:
            rec = McapRecorder(rec_bus, src, params=RecorderParams(liveliness=False))
            await rec.start()
            for i in range(5):
                pub.put(pub.keys.clock(), Clock(k=i, t_s=0.1 * i, mode="realtime"))
                await asyncio.sleep(0.1)
            await rec.stop()

    asyncio.run(slow_traffic())
    info = recording_info(src)
    assert info.start_ns is not None and info.end_ns is not None
    recorded_s = (info.end_ns - info.start_ns) / 1e9
    assert recorded_s >= 0.35

    async def timed(speed: float | None) -> float:
        net = MemoryNetwork()
        async with net.bus(scenario.site) as pub:
            got = pub.subscribe(pub.keys.clock(), mode="fifo")
            s = await replay(pub, src, speed=speed)
            ks = [(await got.next(1.0)).v.k for _ in range(5)]
            assert ks == [0, 1, 2, 3, 4]
            return s.wall_s

    assert asyncio.run(timed(2.0)) >= recorded_s / 2.0 * 0.95
    assert asyncio.run(timed(None)) < recorded_s / 2.0


def test_a_file_that_is_not_a_recording_is_a_typed_error(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recording_info(bad)
    with pytest.raises(RecordingError, match="cannot read"):
        list(read_recording(tmp_path / "absent.mcap"))


def _keys(samples: Sequence[object]) -> set[str]:
    return {s.key for s in samples}  # type: ignore[attr-defined]


def test_the_snapshot_holds_what_the_blackboard_stored_before_the_recorder_started(tmp_path: Path) -> None:
    scenario = load_scenario(PAPER)
    out = tmp_path / "late.mcap"

    async def main() -> None:
        net = MemoryNetwork()
        async with net.bus(scenario.site) as bb_bus, net.bus(scenario.site) as pub, \
                net.bus(scenario.site) as rec_bus, serving_blackboard(bb_bus):
            await pub.wait_alive([pub.keys.alive("blackboard", "bb")], timeout_s=5)
            await Blackboard(pub).put_acked(pub.keys.scenario(), scenario)
            rec = McapRecorder(rec_bus, out)
            await rec.start()
            summary = await rec.stop()
            assert summary.snapshot >= 1

    asyncio.run(main())
    samples = list(read_recording(out))
    assert f"fab/{scenario.site}/scenario" in _keys(samples)


def test_stop_after_the_bus_closed_keeps_the_recording(tmp_path: Path) -> None:
    """``microfab run`` stops its recorder after the cell (and its bus) stopped, with the exit codes."""
    out = tmp_path / "run.mcap"

    async def main() -> None:
        net = MemoryNetwork()
        pub = net.open("demo")
        rec_bus = net.open("demo")
        rec = McapRecorder(rec_bus, out)
        await rec.start()
        for i in range(3):
            pub.put(pub.keys.clock(), Clock(k=i, t_s=0.1 * i, mode="lockstep"))
        await asyncio.sleep(0)
        await rec_bus.close()
        await pub.close()
        summary = await rec.stop(processes={"plant": 0, "robot-R1": None})
        assert summary.messages == 3
        assert (await rec.stop()).messages == 3  # idempotent

    asyncio.run(main())
    assert recording_info(out).processes == {"plant": 0, "robot-R1": None}
    assert [Clock.model_validate_json(s.payload).k for s in read_recording(out)] == [0, 1, 2]


def test_render_a_recorded_run(tmp_path: Path) -> None:
    """``microfab render FILE.mcap``: MuJoCo frames with every robot at its recorded posture, the clock written on."""
    import numpy as np
    from PIL import Image

    from deploy.cli import main
    from deploy.record import RenderRecordingParams, load_recorded_run, render_recording

    scenario = load_scenario(PAPER)
    src = tmp_path / "run.mcap"
    asyncio.run(_record_traffic(src, None, scenario))
    run = load_recorded_run(src)
    assert run.span_s == (0.0, pytest.approx(3.9))
    assert run.postures_at(1.05)["R1"].k == 10
    assert any("picked_up R1 (IN1 -> M2)" in ln for ln in run.task_lines(1.5))
    assert not any("picked_up" in ln for ln in run.task_lines(0.5))

    out = tmp_path / "render"
    written = render_recording(src, out, params=RenderRecordingParams(fps=5.0, speed=2.0, video="gif", width=320,
                                                                      height=240))
    assert [p.name for p in written] == ["run_end.png", "run.gif"]
    with Image.open(out / "run.gif") as gif:
        assert gif.n_frames == int(3.9 * 5.0 / 2.0) + 1
        first = np.asarray(gif.convert("RGB"))
        gif.seek(gif.n_frames - 1)
        last = np.asarray(gif.convert("RGB"))
    assert np.abs(first.astype(int) - last.astype(int)).sum() > 0  # the robots moved
    end = np.asarray(Image.open(out / "run_end.png").convert("RGB")).astype(int)
    band = end[:12, :100]
    assert (band.max(axis=-1) < 40).mean() > 0.5 and (band.min(axis=-1) > 200).any()  # the clock's text band
    # the command line takes a recording where it takes a scenario
    assert main(["render", str(src), "--out", str(tmp_path / "cli"), "--video", "none", "--width", "160",
                 "--height", "120"]) == 0
    assert (tmp_path / "cli" / "run_end.png").is_file()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"nope")
    assert main(["render", str(bad), "--out", str(tmp_path / "x"), "--video", "none"]) == 2
