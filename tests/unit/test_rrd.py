"""The cell as a rerun recording (deploy/rrd.py), read back with rerun's own reader (``rerun.chunk.RrdReader``).

Two ways in, the same contents out: the live view following a bus (``LiveView(..., sinks=[RerunSink])``) and an
MCAP recording converted (``recording_to_rrd``, ``microfab view --recording … --rrd …``). The traffic is
tests/unit/test_record.py's synthetic cell of the paper scenario (real wire models on a memory bus); the
assertions compare what rerun read back with what was published."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from bus.memory import MemoryNetwork
from bus.messages import Posture, TaskRecord
from deploy.cli import main as cli_main
from deploy.rrd import TIMELINE, RerunMissing, RerunSink, import_rerun, recording_to_rrd
from deploy.view import LiveView, ViewSettings
from fabcore.scenario import Scenario, load_scenario
from tests.unit.test_record import PAPER, ROOT, _record_traffic, publish_cell

pytest.importorskip("rerun", reason="rerun-sdk is the [view] extra (CI installs it)")


class Rrd:
    """A .rrd file read back with ``rerun.chunk.RrdReader``: its chunks' Arrow batches by entity path."""

    def __init__(self, path: Path) -> None:
        from rerun.chunk import RrdReader

        reader = RrdReader(path)
        assert len(reader.recordings()) == 1
        self.batches: dict[str, list[Any]] = {}
        self.static: set[str] = set()
        for chunk in reader.stream():
            self.batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
            if chunk.is_static:
                self.static.add(chunk.entity_path)
        self.blueprints = len(reader.blueprints())

    def entities(self, prefix: str) -> set[str]:
        return {e for e in self.batches if e.startswith(prefix)}

    def rows(self, entity: str, column: str) -> Iterator[tuple[float | None, Any]]:
        """(simulated time in s, or None for static data; the value) of every row that has ``column``."""
        import pyarrow as pa

        for b in self.batches.get(entity, []):
            if column not in b.schema.names:
                continue
            times = (b.column(TIMELINE).cast(pa.int64()).to_pylist() if TIMELINE in b.schema.names
                     else [None] * b.num_rows)
            for t_ns, v in zip(times, b.column(column).to_pylist(), strict=True):
                if v is not None:  # null: this row logged other components
                    yield (None if t_ns is None else t_ns / 1e9), v

    def series(self, entity: str, column: str) -> list[tuple[float, Any]]:
        return sorted((t, v) for t, v in self.rows(entity, column) if t is not None)


def check_cell(rrd: Rrd, scenario: Scenario, postures: list[Posture], tasks: dict[str, TaskRecord]) -> None:
    """The floor, every robot (positions equal to the postures published), the machines and the tasks."""
    w, h = scenario.floor.width_m, scenario.floor.height_m
    assert "/cell/floor" in rrd.static
    [(_, strips)] = list(rrd.rows("/cell/floor", "LineStrips3D:strips"))
    assert [tuple(round(c, 6) for c in p[:2]) for p in strips[0]] == [(0, 0), (w, 0), (w, h), (0, h), (0, 0)]
    [(_, labels)] = list(rrd.rows("/cell/stations", "Boxes3D:labels"))
    assert labels == [s.id for s in scenario.stations]
    [(_, docks)] = list(rrd.rows("/cell/docks", "Points3D:labels"))
    assert len(docks) == len(scenario.machines) + len(scenario.stations)
    assert rrd.entities("/cell/machines/") == {f"/cell/machines/{m.id}" for m in scenario.machines}
    assert rrd.blueprints == 1
    for r in scenario.robots:
        mine = sorted((p.t_s, p.x_m, p.y_m) for p in postures if p.robot_id == r.id)
        assert mine, r.id
        got = [(t, v[0][0], v[0][1]) for t, v in rrd.series(f"/cell/robots/{r.id}", "Points3D:positions")]
        assert len(got) == len(mine), r.id
        for (t_want, x_want, y_want), (t_got, x_got, y_got) in zip(mine, got, strict=True):
            assert t_got == pytest.approx(t_want, abs=1e-6)
            assert (x_got, y_got) == pytest.approx((x_want, y_want), abs=1e-5)  # float32 in rerun
        heading = rrd.series(f"/cell/robots/{r.id}", "Arrows3D:vectors")
        assert len(heading) == len(mine)
        yaw = [p.yaw_rad for p in sorted(postures, key=lambda p: p.t_s) if p.robot_id == r.id]
        assert [math.atan2(v[0][1], v[0][0]) for _, v in heading] == pytest.approx(yaw, abs=1e-5)
        circles = rrd.series(f"/cell/robots/{r.id}", "LineStrips3D:strips")
        assert len(circles) == len(mine)
        x0, y0 = mine[0][1], mine[0][2]
        radii = [math.hypot(px - x0, py - y0) for px, py, _ in circles[0][1][0]]
        assert radii == pytest.approx([scenario.delta_m / 2] * len(radii), abs=1e-5)
        v = rrd.series(f"/plots/v_mps/{r.id}", "Scalars:scalars")
        assert [x[1][0] for x in v] == pytest.approx([p.v_mps for p in postures if p.robot_id == r.id])
        limit = rrd.series(f"/plots/v_mps/{r.id}/limit", "Scalars:scalars")
        assert limit[0][1] == pytest.approx([r.limits.v_max_mps, -r.limits.v_max_mps])
        assert limit[0][0] == pytest.approx(mine[0][0]) and limit[-1][0] == pytest.approx(mine[-1][0])
        assert rrd.series(f"/plots/a_x_mps2/{r.id}", "Scalars:scalars")
    # R_ij: one sample per tick where both robots have a posture of that time, against δ
    sep = rrd.series("/plots/separation/min_r_ij", "Scalars:scalars")
    ticks = sorted({p.t_s for p in postures})
    assert [t for t, _ in sep] == pytest.approx(ticks)
    by_t: dict[float, dict[str, Posture]] = {}
    for p in postures:
        by_t.setdefault(p.t_s, {})[p.robot_id] = p
    a, b = by_t[ticks[-1]]["R1"], by_t[ticks[-1]]["R2"]
    assert sep[-1][1][0] == pytest.approx(((a.x_m - b.x_m) ** 2 + (a.y_m - b.y_m) ** 2) ** 0.5, abs=1e-9)
    assert rrd.series("/plots/separation/delta", "Scalars:scalars")[0][1] == [scenario.delta_m]
    # the tasks: every one with its status history (time, status) and its fields
    assert rrd.entities("/tasks/") == {f"/tasks/{t}" for t in tasks}
    for tid, t in tasks.items():
        states = rrd.series(f"/tasks/{tid}", "StateChange:state")
        assert [(round(when, 6), s[0]) for when, s in states] == [(round(h[0], 6), h[1]) for h in t.history]
        assert [v for _, v in rrd.rows(f"/tasks/{tid}", "assignee")][-1] == [t.assignee or ""]
    # the Gantt lane of R1: travelling after the award, carrying after the pick-up, idle once delivered
    lane = [(round(t, 6), s) for t, s in rrd.series("/gantt/R1", "StateChange:state")]
    label = "IN1 → M2"
    hist = {h[1]: round(h[0], 6) for h in tasks["O1-0-t1"].history}
    assert lane == [(hist["awarded"], [f"travel {label}"]), (hist["picked_up"], [f"carry {label}"]),
                    (hist["delivered"], [])], lane
    # R2's path was deleted: cleared on rerun's timeline too
    assert any("Clear" in c for b in rrd.batches["/cell/robots/R2/path"] for c in b.schema.names)
    log_text = " | ".join(v[0] for _, v in rrd.rows("/log", "TextLog:text"))
    assert "O1-0-t1: delivered by R1 (IN1 → M2)" in log_text and "O1: done" in log_text


async def _live(path: Path, scenario: Scenario) -> tuple[list[Posture], dict[str, TaskRecord]]:
    """The live view with a rerun sink while publish_cell runs; what was published, as a fifo subscriber saw it."""
    net = MemoryNetwork()
    postures: list[Posture] = []
    tasks: dict[str, TaskRecord] = {}
    async with net.bus(scenario.site) as pub, net.bus(scenario.site) as vb, net.bus(scenario.site) as seen:
        sink = RerunSink(path)
        view = LiveView(vb, settings=ViewSettings(port=0), sinks=[sink])
        await view.start()
        p_sub = seen.subscribe(seen.keys.all_robots("posture"), Posture, mode="fifo")
        t_sub = seen.subscribe(seen.keys.all_tasks(), TaskRecord, mode="fifo")

        async def drain() -> None:
            async with asyncio.TaskGroup() as tg:
                async def ps() -> None:
                    async for r in p_sub:
                        postures.append(r.v)

                async def ts() -> None:
                    async for r in t_sub:
                        tasks[r.v.task_id] = r.v
                tg.create_task(ps())
                tg.create_task(ts())

        collector = asyncio.create_task(drain())
        try:
            await publish_cell(pub, scenario, None, ticks=30)
            for _ in range(100):  # until the view took the last order state
                await asyncio.sleep(0.01)
                if view.state.orders.get("O1", {}).get("status") == "done":
                    break
        finally:
            collector.cancel()
            await view.stop()
            summary = sink.close()
    assert summary.robots == ("R1", "R2") and summary.tasks == ("O1-0-t1",)
    assert summary.logged["posture"] == 60
    return postures, tasks


@pytest.mark.timeout(120)
def test_the_live_views_rerun_recording_holds_the_floor_every_robot_and_the_tasks(tmp_path: Path) -> None:
    scenario = load_scenario(PAPER)
    out = tmp_path / "live.rrd"
    postures, tasks = asyncio.run(_live(out, scenario))
    assert len(postures) == 60 and set(tasks) == {"O1-0-t1"}
    check_cell(Rrd(out), scenario, postures, tasks)


@pytest.mark.timeout(120)
def test_an_mcap_recording_converts_into_the_same_rerun_recording(tmp_path: Path) -> None:
    from deploy.record import read_recording

    scenario = load_scenario(PAPER)
    mcap = tmp_path / "run.mcap"
    asyncio.run(_record_traffic(mcap, None, scenario))
    postures = [Posture.model_validate_json(s.payload) for s in read_recording(mcap)
                if s.kind == "put" and s.key.endswith("/posture")]
    tasks: dict[str, TaskRecord] = {}
    for s in read_recording(mcap):
        if s.kind == "put" and "/task/" in s.key:
            t = TaskRecord.model_validate_json(s.payload)
            tasks[t.task_id] = t
    out = tmp_path / "run.rrd"
    summary = recording_to_rrd(mcap, out)
    assert summary.robots == ("R1", "R2") and summary.end_s == pytest.approx(40 * 0.1)  # the final order state
    check_cell(Rrd(out), scenario, postures, tasks)
    # the command line: no router is needed (none runs here), and the same file comes out
    again = tmp_path / "cli.rrd"
    assert cli_main(["view", "--recording", str(mcap), "--rrd", str(again)]) == 0
    check_cell(Rrd(again), scenario, postures, tasks)
    assert cli_main(["view", "--recording", str(mcap)]) == 2  # nothing to write: a usage error


def test_without_rerun_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    with pytest.raises(RerunMissing, match=r"pip install 'microfab\[view\]'"):
        import_rerun()
    with pytest.raises(RerunMissing):
        RerunSink(tmp_path / "never.rrd")
    assert not (tmp_path / "never.rrd").exists()


def test_the_core_commands_do_not_import_rerun() -> None:
    code = ("import sys; import deploy.cli, deploy.view, deploy.run, deploy.rrd; deploy.cli.build_parser(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rerun', 'rerun_bindings')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
