"""MCAP record -> replay -> report over a real zenoh router on loopback: the recorder in this process, the replay
by the ``microfab replay`` command in another, the report by ``microfab report FILE.mcap``."""

from __future__ import annotations

import asyncio
import subprocess
import time
from pathlib import Path

import pytest

from bus.bridge import Bus
from bus.messages import RobotState
from deploy.cli import main as cli_main
from deploy.metrics import Metrics
from deploy.record import McapRecorder, RecorderParams, recording_info, recording_to_run_dir
from deploy.report import write_report
from deploy.rundir import RunDir
from fabcore.scenario import load_scenario
from tests.conftest import REPO, Cell, cli_argv, run
from tests.unit.test_record import PROCESSES, comparable, publish_cell

pytestmark = pytest.mark.multiprocess


async def _until(pred: object, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not pred():  # type: ignore[operator]
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.05)


async def _routed(pub: Bus, rec: McapRecorder) -> int:
    """Put a probe until the recorder has one (its subscription reached the router); returns the probes put."""
    t_end = time.monotonic() + 20
    probes = 0
    while rec.messages == 0:
        assert time.monotonic() < t_end, "the recorder's subscription never reached the router"
        pub.put(pub.keys.state("robot", "probe"), RobotState(robot_id="probe", status="idle", t_s=0.0))
        probes += 1
        await asyncio.sleep(0.05)
    await _until(lambda: rec.messages >= probes, 5, "every probe recorded")
    return probes


@pytest.mark.timeout(240)
def test_record_replay_report_round_trip_over_zenoh(cell: Cell, tmp_path: Path) -> None:
    scenario = load_scenario(REPO / "scenarios" / "paper.toml").model_copy(update={"site": cell.site})
    first, second = tmp_path / "run.mcap", tmp_path / "replayed.mcap"
    params = RecorderParams(liveliness=False)  # the router's own token is not part of the cell's run

    async def record_original() -> int:
        async with Bus.open(cell.settings()) as pub, Bus.open(cell.settings()) as rec_bus:
            await cell.wait_alive(pub, ("router", "router"))
            rec = McapRecorder(rec_bus, first, params=params)
            await rec.start()
            probes = await _routed(pub, rec)
            expected = RunDir(tmp_path / "expected").writer()
            n = await publish_cell(pub, scenario, expected)
            expected.close()
            await _until(lambda: rec.messages >= probes + n, 30, f"{probes + n} samples recorded")
            summary = await rec.stop(processes=PROCESSES)
            assert summary.messages == probes + n
            return summary.messages

    recorded = run(record_original(), 90)

    async def record_replay() -> int:
        async with Bus.open(cell.settings()) as rec_bus:
            rec = McapRecorder(rec_bus, second, params=params)
            await rec.start()
            await asyncio.sleep(0.5)  # the subscription's declaration reaches the router
            t0 = time.monotonic()
            proc = await asyncio.create_subprocess_exec(
                *cli_argv("replay", str(first), "--connect", cell.endpoint, "--speed", "0"), cwd=REPO,
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            out, _ = await proc.communicate()
            assert proc.returncode == 0, out.decode(errors="replace")
            assert f"replayed {recorded - 1} puts, 1 deletes" in out.decode(), out.decode(errors="replace")
            assert time.monotonic() - t0 < 60
            await _until(lambda: rec.messages >= recorded, 30, f"{recorded} replayed samples recorded")
            return (await rec.stop(processes=recording_info(first).processes)).messages

    assert run(record_replay(), 120) == recorded

    expected = write_report(tmp_path / "expected")
    original = write_report(recording_to_run_dir(first, tmp_path / "from-recording"))
    assert comparable(original) == comparable(expected)
    # `microfab report FILE.mcap --out DIR`, the command line's way.
    code = cli_main(["report", str(second), "--out", str(tmp_path / "from-replay")])
    assert code == (0 if original.ok else 1)
    replayed = RunDir(tmp_path / "from-replay").metrics.read_text()
    assert comparable(Metrics.model_validate_json(replayed)) == comparable(original)
