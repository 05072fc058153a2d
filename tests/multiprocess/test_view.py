"""The live view (deploy/view.py) in a real browser: headless Chromium opens the page while the paper's cell runs
(every agent in this process on the memory bus: deploy/inprocess.py), and the screenshot must show the floor and
both robots. Also: what the page reads (``/state.json``) while synthetic traffic flows."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import os
import shutil
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import deploy.inprocess
from bus.memory import MemoryNetwork
from deploy.inprocess import InProcessSettings, run_in_process
from deploy.view import LiveView, ViewSettings
from fabcore.scenario import load_scenario
from tests.conftest import REPO, Cell
from tests.unit.test_record import publish_cell

pytestmark = pytest.mark.multiprocess

WINDOW = (1400, 900)
SIDE_PX, CHARTS_PX = 360, 230  # deploy/view.html: the side panel's width, the charts' height
FLOOR_RGB = (0xE8, 0xE6, 0xDC)
ROBOT_RGB = {"R1": (0x1F, 0x77, 0xB4), "R2": (0xD6, 0x27, 0x28)}  # the page's palette, in scenario order


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs the Debian package)")
        pytest.skip("chromium is not installed (apt-get install -y chromium)")
    return exe


async def screenshot(url: str, out: Path) -> None:
    proc = await asyncio.create_subprocess_exec(
        chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
        f"--window-size={WINDOW[0]},{WINDOW[1]}", "--virtual-time-budget=4000", f"--screenshot={out}", url,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
    log, _ = await asyncio.wait_for(proc.communicate(), 120)
    assert proc.returncode == 0 and out.is_file(), log.decode(errors="replace")[-2000:]


def read_rgb(path: Path) -> np.ndarray[Any, Any]:
    from matplotlib.image import imread

    img = imread(str(path))
    return np.round(img[..., :3] * 255).astype(np.int16)


def pixels_of(img: np.ndarray[Any, Any], rgb: tuple[int, int, int], tol: int = 3) -> np.ndarray[Any, Any]:
    return np.all(np.abs(img - np.array(rgb)) <= tol, axis=-1)


def fetch_state(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(url + "state.json", timeout=10) as r:
        data: dict[str, Any] = json.loads(r.read())
    return data


@pytest.mark.timeout(120)
def test_the_page_reads_the_bus_state() -> None:
    scenario = load_scenario(REPO / "scenarios" / "paper.toml")

    async def main() -> dict[str, Any]:
        net = MemoryNetwork()
        async with net.bus(scenario.site) as pub, net.bus(scenario.site) as vb:
            view = LiveView(vb, settings=ViewSettings(port=0))
            await view.start()
            try:
                await publish_cell(pub, scenario, None, ticks=30)
                for _ in range(50):
                    await asyncio.sleep(0.01)
                page = await asyncio.to_thread(lambda: urllib.request.urlopen(view.url, timeout=10).read())
                assert b"<canvas id=\"floor\">" in page and b"__POLL_MS__" not in page
                return await asyncio.to_thread(fetch_state, view.url)
            finally:
                await view.stop()

    state = asyncio.run(main())
    assert state["scenario"]["name"] == "paper"
    assert state["clock"]["k"] == 29
    assert set(state["robots"]) == {"R1", "R2"}
    assert state["robots"]["R1"]["posture"]["k"] == 29
    assert "path" in state["robots"]["R1"] and "path" not in state["robots"]["R2"]  # R2's path was deleted
    assert state["tasks"]["O1-0-t1"]["status"] == "delivered"
    assert state["orders"]["O1"]["status"] == "done"
    assert len(state["separation"]) == 30 and state["separation"][-1][2] == "R1-R2"
    # v, ω, a_x, a_y over their limits, per simulated time after each robot's first posture: v 0.3 of 0.5 m/s,
    # ω 0.05 of 1.5 rad/s, no acceleration, a_y 0.015 of 0.5 m/s².
    lim = scenario.robot("R1").limits
    assert len(state["limits"]) == 29
    assert state["limits"][-1][1:] == pytest.approx([0.3 / lim.v_max_mps, 0.05 / lim.omega_max_radps, 0.0,
                                                     0.015 / lim.a_y_max_mps2], abs=1e-3)


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_the_live_view_in_headless_chromium_while_the_paper_cell_runs(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    chromium()
    scenario = load_scenario(REPO / "scenarios" / "paper.toml")
    nets: list[MemoryNetwork] = []

    class Network(MemoryNetwork):  # the in-process cell's network, so that the view can join it
        def __init__(self) -> None:
            super().__init__()
            nets.append(self)

    monkeypatch.setattr(deploy.inprocess, "MemoryNetwork", Network)
    shot = tmp_path / "view.png"
    rrd_path = tmp_path / "view.rrd"
    sinks: list[Any] = []
    if importlib.util.find_spec("rerun") is None and os.environ.get("CI"):
        pytest.fail("rerun-sdk is not installed (.ci/run installs the [view] extra)")
    if importlib.util.find_spec("rerun") is not None:  # the [view] extra: the view records what it sees
        from deploy.rrd import RerunSink

        sinks.append(RerunSink(rrd_path))

    async def main() -> dict[str, Any]:
        cell = asyncio.create_task(run_in_process(scenario, settings=InProcessSettings(max_rtf=5.0)))
        try:
            while not nets:
                await asyncio.sleep(0.05)
            async with nets[0].bus(scenario.site) as vb:
                # the in-process tier hands the scenario to its agents (no blackboard copy): `microfab view --scenario`
                view = LiveView(vb, settings=ViewSettings(port=0), scenario=scenario, sinks=sinks)
                await view.start()
                try:
                    async with asyncio.timeout(240):  # until both robots drive
                        while True:
                            st = await asyncio.to_thread(fetch_state, view.url)
                            moving = [r for r in st["robots"].values()
                                      if r.get("posture") and abs(r["posture"]["v_mps"]) > 0.05]
                            if st["clock"] and len(moving) >= 1 and all("posture" in r for r in st["robots"].values()):
                                break
                            await asyncio.sleep(0.5)
                    await screenshot(view.url, shot)
                    return await asyncio.to_thread(fetch_state, view.url)
                finally:
                    await view.stop()
                    for sink in sinks:
                        sink.close()
        finally:
            cell.cancel()
            with pytest.raises(asyncio.CancelledError):
                await cell

    state = asyncio.run(main())
    img = read_rgb(shot)
    assert img.shape[:2] == (WINDOW[1], WINDOW[0])
    floor_area = img[: WINDOW[1] - CHARTS_PX, : WINDOW[0] - SIDE_PX]
    floor = pixels_of(floor_area, FLOOR_RGB)
    assert floor.mean() > 0.4, f"the floor covers {floor.mean():.0%} of its canvas"
    fy, fx = np.nonzero(floor)
    for rid, rgb in ROBOT_RGB.items():
        mask = pixels_of(floor_area, rgb)
        assert mask.sum() > 300, f"robot {rid} is not drawn ({mask.sum()} px of its colour)"
        ys, xs = np.nonzero(mask)
        assert fx.min() <= xs.mean() <= fx.max() and fy.min() <= ys.mean() <= fy.max(), rid
    assert state["clock"]["t_s"] > 0 and state["tasks"], state["clock"]
    # Where the page puts R1 and R2 follows the scenario's floor: their order along x is the postures'.
    xs_px = {rid: float(np.nonzero(pixels_of(floor_area, rgb))[1].mean()) for rid, rgb in ROBOT_RGB.items()}
    x_m = {rid: state["robots"][rid]["posture"]["x_m"] for rid in ROBOT_RGB}
    if abs(x_m["R1"] - x_m["R2"]) > 1.0:  # clearly apart (they move between the shot and this read)
        assert (xs_px["R1"] < xs_px["R2"]) == (x_m["R1"] < x_m["R2"]), (xs_px, x_m)
    if sinks:
        check_rrd_of_the_cell(rrd_path, scenario, state)


def check_rrd_of_the_cell(path: Path, scenario: Any, state: dict[str, Any]) -> None:
    """The rerun recording the view made of the real cell (read back with rerun's reader): the floor, every robot
    driving within it, their NMPC predictions, the machines and every task the page showed."""
    from tests.unit.test_rrd import Rrd

    rrd = Rrd(path)
    assert "/cell/floor" in rrd.static
    assert rrd.entities("/cell/machines/") == {f"/cell/machines/{m.id}" for m in scenario.machines}
    w, h = scenario.floor.width_m, scenario.floor.height_m
    for r in scenario.robots:
        track = rrd.series(f"/cell/robots/{r.id}", "Points3D:positions")
        assert len(track) > 10, r.id
        times = [t for t, _ in track]
        assert times == sorted(times)
        assert all(0 <= p[0][0] <= w and 0 <= p[0][1] <= h for _, p in track), r.id
        assert max(abs(v[0]) for _, v in rrd.series(f"/plots/v_mps/{r.id}", "Scalars:scalars")) > 0.05
    assert any(rrd.series(f"/cell/robots/{r.id}/prediction", "LineStrips3D:strips") for r in scenario.robots)
    assert {f"/tasks/{t}" for t in state["tasks"]} <= rrd.entities("/tasks/")
    assert rrd.series("/plots/separation/min_r_ij", "Scalars:scalars")


@pytest.mark.timeout(120)
def test_microfab_view_serves_what_the_bus_carries(cell: Cell, tmp_path: Path) -> None:
    """`microfab view --connect … --rrd` as its own process on a zenoh router: the page's state follows the puts,
    and on Ctrl-C the rerun recording holds them (when rerun-sdk, the [view] extra, is installed)."""
    import signal
    import time
    import urllib.error

    from bus.bridge import Bus
    from bus.messages import Clock
    from tests.conftest import free_port, run

    port = free_port()
    rrd = tmp_path / "view.rrd"
    with_rrd = importlib.util.find_spec("rerun") is not None or bool(os.environ.get("CI"))
    proc = cell.spawn("view", "view", "--connect", cell.endpoint, "--site", cell.site, "--port", str(port),
                      *(["--rrd", str(rrd)] if with_rrd else []))
    url = f"http://127.0.0.1:{port}/"
    scenario = load_scenario(REPO / "scenarios" / "paper.toml").model_copy(update={"site": cell.site})

    def state() -> dict[str, Any] | None:
        try:
            return fetch_state(url)
        except (urllib.error.URLError, ConnectionError):
            return None

    async def publish() -> None:
        async with Bus.open(cell.settings()) as bus:
            t_end = time.monotonic() + 60
            while True:  # until the view's subscriptions are routed and it saw both
                bus.put(bus.keys.scenario(), scenario)
                bus.put(bus.keys.clock(), Clock(k=7, t_s=0.7, mode="lockstep"))
                st = await asyncio.to_thread(state)
                if st is not None and st["scenario"] is not None and st["clock"] is not None:
                    return
                assert time.monotonic() < t_end, f"the view never showed the bus's state: {cell.logs()}"
                await asyncio.sleep(0.3)

    run(publish(), 90)
    st = state()
    assert st is not None and st["scenario"]["name"] == "paper" and st["clock"]["k"] == 7
    assert proc.popen is not None
    proc.popen.send_signal(signal.SIGINT)
    assert proc.popen.wait(20) == 0, proc.log()
    assert "Traceback" not in proc.log()
    if with_rrd:
        from tests.unit.test_rrd import Rrd

        assert f"rerun recording {rrd}" in proc.log()
        rec = Rrd(rrd)
        assert "/cell/floor" in rec.static
        assert rec.entities("/cell/machines/") == {f"/cell/machines/{m.id}" for m in scenario.machines}
