"""``microfab run``'s progress display and summary table (deploy/progress.py), rendered by rich into a recording
console and read back as text; and the plain progress line a run without a terminal logs instead."""

from __future__ import annotations

import asyncio
import io
import logging
from pathlib import Path

import pytest
from rich.console import Console

from bus.memory import MemoryNetwork
from bus.messages import Posture
from deploy.progress import ProgressDisplay, ProgressFrame, RunProgress, SeparationWatch, summary_table
from tests.unit.test_record import metrics_of
from tests.unit.test_report import write_synthetic_run

FRAME = ProgressFrame(sim_s=12.34, wall_s=4.9, orders_done=1, orders_total=2, tasks_done=5, tasks_total=14,
                      min_separation_m=0.4521, min_pair="R1-R2", delta_m=0.4)
LOG = logging.getLogger("microfab.run")


def rendered(renderable: object, *, width: int = 110) -> str:
    con = Console(record=True, width=width, file=io.StringIO(), color_system=None)
    con.print(renderable)
    return con.export_text()


def test_one_progress_frame() -> None:
    text = rendered(FRAME.render())
    rows = [ln.rstrip() for ln in text.splitlines() if ln.strip()]
    assert len(rows) == 3, text
    assert rows[0].startswith("orders ") and rows[0].endswith("1/2 done")
    assert rows[1].startswith("tasks ") and rows[1].endswith("5/14 done")
    assert rows[2] == "t = 12.3 s simulated · 4.9 s wall · rtf 2.5x · min R_ij 0.452 m (R1-R2, δ 0.4 m)"
    # the bars start in the same column, filled in proportion (40 wide: 1/2 is 20, 5/14 is 14 whole cells)
    assert rows[0].index("━") == rows[1].index("━")
    assert rows[0].count("━") == 20 and rows[1].count("━") == 14
    before = ProgressFrame(sim_s=0.0, wall_s=0.0, orders_done=0, orders_total=2, tasks_done=0, tasks_total=14)
    assert "min R_ij -" in rendered(before.render())


def test_the_plain_line_is_the_old_progress_line_with_the_separation() -> None:
    assert FRAME.line() == ("t=12.3 s sim, 4.9 s wall (rtf 2.5): orders 1/2 done, tasks 5/14 done, "
                            "min R_ij 0.452 m (R1-R2, δ 0.4 m)")


def test_without_a_terminal_the_display_logs_plain_lines(caplog: pytest.LogCaptureFixture) -> None:
    out = io.StringIO()
    display = ProgressDisplay(LOG, console=Console(file=out), progress_every_s=5.0)
    assert not display.live and display.every_s == 5.0
    with caplog.at_level(logging.INFO, logger="microfab.run"), display:
        display.show(FRAME)
    assert [r.getMessage() for r in caplog.records] == [FRAME.line()]
    assert out.getvalue() == ""  # nothing drawn on stdout


def test_on_a_terminal_the_display_draws_the_frame(caplog: pytest.LogCaptureFixture) -> None:
    out = io.StringIO()
    display = ProgressDisplay(LOG, console=Console(file=out, force_terminal=True, width=110, color_system=None))
    assert display.live and display.every_s == 1.0
    with caplog.at_level(logging.INFO, logger="microfab.run"), display:
        display.show(FRAME)
    assert not caplog.records
    drawn = out.getvalue()
    assert "5/14 done" in drawn and "rtf 2.5x" in drawn and "min R_ij 0.452 m" in drawn


def test_run_progress_fixed_totals_and_separation_from_the_bus(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with net.bus("demo") as pub, net.bus("demo") as run_bus:
            async with RunProgress(run_bus, LOG, orders_total=2, tasks_total=14, delta_m=0.4, progress_every_s=5.0,
                                   console=Console(file=io.StringIO())) as progress:
                await asyncio.sleep(0)
                for k, dx in enumerate((1.0, 0.45, 0.8)):  # closest at k=1
                    for rid, x in (("R1", 0.0), ("R2", dx)):
                        pub.put(pub.keys.posture(rid), Posture(robot_id=rid, k=k, t_s=k * 0.1, x_m=x, y_m=1.0,
                                                               yaw_rad=0.0, v_mps=0.0, omega_radps=0.0))
                for _ in range(100):
                    await asyncio.sleep(0.01)
                    if progress.watch.min_m is not None and progress.watch._tracker._last_t_s >= 0.2:
                        break
                assert not progress.due(4.9) and progress.due(5.0) and not progress.due(9.0)
                progress.show(sim_s=12.34, wall_s=4.9, orders_done=1, tasks_done=5, tasks_seen=9)
                progress.show(sim_s=12.34, wall_s=4.9, orders_done=1, tasks_done=5, tasks_seen=15)  # a re-route

    with caplog.at_level(logging.INFO, logger="microfab.run"):
        asyncio.run(main())
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "t=12.3 s sim, 4.9 s wall (rtf 2.5): orders 1/2 done, tasks 5/14 done, min R_ij 0.450 m (R1-R2, δ 0.4 m)",
        "t=12.3 s sim, 4.9 s wall (rtf 2.5): orders 1/2 done, tasks 5/15 done, min R_ij 0.450 m (R1-R2, δ 0.4 m)",
    ]


def test_separation_watch_takes_a_sample_once_every_robot_reported() -> None:
    w = SeparationWatch(bus=None)  # type: ignore[arg-type]  # take() only: no bus followed
    w.take(Posture(robot_id="R1", k=0, t_s=0.0, x_m=0.0, y_m=0.0, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0))
    assert w.min_m is None  # one robot: no pair yet
    w.take(Posture(robot_id="R2", k=0, t_s=0.0, x_m=3.0, y_m=4.0, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0))
    assert w.min_m == pytest.approx(5.0) and w.pair == "R1-R2"
    w = SeparationWatch(bus=None)  # type: ignore[arg-type]
    for rid in ("R2", "R1"):  # the pair is named by sorted ids, whoever reported first
        w.take(Posture(robot_id=rid, k=0, t_s=0.0, x_m=0.0, y_m=float(rid == "R1"), yaw_rad=0.0, v_mps=0.0,
                       omega_radps=0.0))
    assert w.min_m == pytest.approx(1.0) and w.pair == "R1-R2"


def test_the_summary_table_of_a_clean_and_of_a_failed_run(tmp_path: Path) -> None:
    clean = tmp_path / "clean"
    write_synthetic_run(clean, clean=True)
    m = metrics_of(clean)
    assert m.ok
    text = rendered(summary_table(m), width=160)
    assert text.splitlines()[0].strip() == f"microfab run {m.scenario_name}: OK"
    rows = {ln.split("│")[1].strip(): ln.split("│")[2].strip() for ln in text.splitlines() if ln.count("│") == 3}
    assert rows["makespan"] == "9.50 s"
    assert rows["orders"] == f"{len(m.orders)}/{len(m.orders)} done"
    assert rows["tasks"].startswith(f"{m.tasks.total} (")
    assert rows["min separation"] == f"{m.min_separation_m:.3f} m (δ {m.delta_m:g} m)"
    assert rows["contacts"] == "0" and rows["limit violations"] == "v 0, ω 0, a_x 0, a_y 0"
    nm = m.nmpc_solve_time.overall
    assert nm.p95_ms is not None
    assert rows["NMPC solve time"].startswith(f"p50 {nm.p50_ms:.1f} ms, p95 {nm.p95_ms:.1f} ms")
    assert rows["report"] == str(clean) and "not ok" not in rows

    failed = tmp_path / "failed"
    write_synthetic_run(failed)  # contacts, a separation below δ, limit violations
    m = metrics_of(failed)
    assert not m.ok
    text = rendered(summary_table(m), width=160)
    assert text.splitlines()[0].strip() == f"microfab run {m.scenario_name}: NOT OK"
    reasons = [ln.split("│")[2].strip() for ln in text.splitlines() if ln.count("│") == 3 and "not ok" in ln]
    assert reasons == m.verdict
    assert f"{m.contacts.count}" in text and m.contacts.count > 0
