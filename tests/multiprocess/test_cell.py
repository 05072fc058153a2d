"""The whole cell as real processes (`microfab run`): router, blackboard, lock-step plant, agents."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from bus.bridge import Bus
from bus.messages import TaskRecord
from bus.session import BusSettings
from deploy.launcher import cell_processes
from fabcore.scenario import load_scenario
from tests.conftest import REPO, free_port, run

pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]


def microfab_run(scenario: Path, out: Path, *extra: str, timeout_s: float = 900) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deploy.cli", "run", str(scenario), "--out", str(out), *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


def load(out: Path, name: str) -> Any:
    return json.loads((out / name).read_text())


def check_capabilities(scenario_path: Path, tasks: list[dict[str, Any]]) -> None:
    """A machine that cannot do a step is never awarded it."""
    scen = load_scenario(scenario_path)
    for t in tasks:
        if t["kind"] == "process":
            assert t["assignee"] is not None
            assert t["step"] in scen.machine(t["assignee"]).capabilities, t


@pytest.mark.timeout(960)  # the run's own limit (microfab_run: 900 s) plus the report
def test_paper_scenario_completes_safely(tmp_path: Path) -> None:
    scen = REPO / "scenarios" / "paper.toml"
    out = tmp_path / "paper"
    res = microfab_run(scen, out)
    assert res.returncode == 0, res.stderr[-4000:]
    m = load(out, "metrics.json")
    assert m["ok"] and m["all_orders_done"]
    assert m["tasks"]["awarded_once"]
    assert m["min_separation_m"] >= 0.4, m["separation"]
    assert m["contacts"]["count"] == 0
    tasks = load(out, "tasks.json")
    assert {t["status"] for t in tasks} <= {"delivered", "done"}
    # Every transport was carried by exactly one robot (the one that picked it up also delivered it).
    for t in tasks:
        if t["kind"] == "transport":
            carriers = {a for _, s, a in t["history"] if s in ("picked_up", "delivered")}
            assert len(carriers) == 1, t["history"]
    check_capabilities(scen, tasks)
    for png in ("gantt.png", "trajectories.png", "separation.png", "inputs.png"):
        assert (out / png).stat().st_size > 10_000


# scenarios/cell.toml on real processes: tests/multiprocess/test_faults.py (the run has a robot and the blackboard
# killed on the way, and must still end ok).


@pytest.mark.timeout(960)
def test_over_budget_order_fails_with_a_clear_reason(tmp_path: Path) -> None:
    text = (REPO / "scenarios" / "paper.toml").read_text().replace("budget = 200.0", "budget = 15.0")
    scen = tmp_path / "poor.toml"
    scen.write_text(text)
    out = tmp_path / "poor"
    res = microfab_run(scen, out)
    assert res.returncode == 1
    orders = load(out, "orders.json")
    assert orders[0]["status"] == "failed"
    assert "exceeds the budget left" in orders[0]["reason"], orders[0]
    assert orders[0]["spent"] <= 15.0


def _children(pid: int) -> dict[str, int]:
    """Launched processes of a `microfab run` by their CLI role (e.g. 'robot R2'), exec'd or forked."""
    return cell_processes(pid)


@pytest.mark.timeout(960)  # up to 300 s to the kill, then the run's 600 s
def test_killed_robot_is_restarted_its_task_reauctioned_and_the_order_completes(tmp_path: Path) -> None:
    """kill -9 of a robot carrying a part: the order re-auctions the task, the launcher restarts the robot with
    the same id (deploy/run.py RESTARTS), the restarted robot bids again, and the run ends ok."""
    scen = REPO / "scenarios" / "paper.toml"
    out = tmp_path / "kill"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(scen), "--out", str(out),
                             "--port", str(port), "--max-rtf", "2"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    victim: dict[str, Any] = {}

    async def kill_one_mid_task() -> None:
        settings = BusSettings(site="demo", mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        async with Bus.open(settings) as bus:
            sub = bus.subscribe(bus.keys.all_tasks(), TaskRecord, mode="fifo")
            while True:
                rec = (await sub.next(300)).v
                if rec.kind == "transport" and rec.status == "picked_up" and rec.assignee:
                    victim.update(robot=rec.assignee, task=rec.task_id)
                    break
            victim["pid"] = pid = _children(proc.pid)[f"robot {victim['robot']}"]
            key = bus.keys.alive("robot", victim["robot"])
            watch = bus.watch_alive(key, history=False)
            os.kill(pid, signal.SIGKILL)
            victim["killed_wall_s"] = time.time()
            async with asyncio.timeout(60):
                async for _, alive in watch:  # its token goes, then the restarted robot's comes
                    if alive and "gone_wall_s" in victim:
                        break
                    if not alive:
                        victim["gone_wall_s"] = time.time()
            victim["restarted_wall_s"] = time.time()
            victim["new_pid"] = _children(proc.pid).get(f"robot {victim['robot']}")

    try:
        run(kill_one_mid_task(), 360)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        subprocess.run(["pkill", "-f", f"tcp/127.0.0.1:{port}"], check=False)
    assert victim["new_pid"] not in (None, victim["pid"]), "the launcher did not restart the robot"
    assert proc.returncode == 0, err[-3000:]
    orders = load(out, "orders.json")
    assert orders[0]["status"] == "done", (orders, err[-3000:])
    tasks = {t["task_id"]: t for t in load(out, "tasks.json")}
    task = tasks[victim["task"]]
    statuses = [s for _, s, _ in task["history"]]
    assert task["status"] == "delivered"
    records = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    lost = [r for r in records if r["event"].get("what") == "task_reauctioned"]
    i_pick = statuses.index("picked_up")
    if "open" in statuses[i_pick:]:
        # Back after the order's grace: the task was re-opened, awarded again and delivered by the new holder.
        assert lost and lost[0]["event"]["detail"]["lost"] == victim["robot"]
    else:
        # Back within the grace: the restarted robot resumed its task from the blackboard and delivered it.
        assert not lost, lost
        assert task["history"][-1][2] == victim["robot"] and statuses[i_pick:] == ["picked_up", "delivered"], \
            task["history"]
    # The robot that came back bid again.
    later = [r["event"] for r in records if r["event"].get("what") == "auction"
             and r["wall_s"] > victim["restarted_wall_s"] + 3.0 and r["event"]["detail"]["kind"] == "robot"]
    assert later and max(e["detail"]["bids"] for e in later) == 2, later


@pytest.mark.timeout(960)  # the run's own limit (microfab_run: 900 s) plus the report
def test_a_secure_run_completes_and_no_process_doing_its_job_is_denied(tmp_path: Path) -> None:
    """`microfab run --secure DIR`: TLS on loopback, a credential per process, the scenario's ACL (default deny);
    the secure directory is made for the scenario. The router logs every denial: a cell doing its job has none."""
    scen = REPO / "scenarios" / "paper.toml"
    out = tmp_path / "secure-run"
    secure_dir = tmp_path / "secure"
    res = microfab_run(scen, out, "--secure", str(secure_dir))
    assert res.returncode == 0, res.stderr[-4000:]
    assert (secure_dir / "ca").is_dir() and (secure_dir / "credentials" / "robot-R1.json").is_file()
    # Denials while the cell works — up to the first process stopped at the end. Once the launcher stops the
    # processes, zenoh may still route a message towards a session that is closing (seen once in CI: "ACL denied
    # plant: Query (egress) on fab/demo/hold/robot/R2/bridge-13", 8 ms before the router stopped, after the plant
    # had): that is teardown, not a process doing its job.
    lines = res.stderr.splitlines()
    working = next((i for i, ln in enumerate(lines) if "stopped by signal" in ln), len(lines))
    denied = [ln for ln in lines[:working] if "ACL denied" in ln]
    assert denied == [], denied[:5]
    assert "tls/127.0.0.1:" in res.stderr  # the processes were started on TLS endpoints
    m = load(out, "metrics.json")
    assert m["ok"] and m["all_orders_done"], m["verdict"]


@pytest.mark.timeout(960)
def test_a_killed_plant_is_restarted_and_resumes_the_run_where_it_stood(tmp_path: Path) -> None:
    """kill -9 of the plant while a robot carries a part: the launcher restarts it, it resumes from the stored
    postures (tick, time, poses, the pallet on the robot), the robots go on and the run ends ok."""
    scen = REPO / "scenarios" / "paper.toml"
    out = tmp_path / "plant"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(scen), "--out", str(out),
                             "--port", str(port), "--max-rtf", "2"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen: dict[str, Any] = {}

    async def kill_the_plant_mid_carry() -> None:
        settings = BusSettings(site="demo", mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        async with Bus.open(settings) as bus:
            sub = bus.subscribe(bus.keys.all_tasks(), TaskRecord, mode="fifo")
            while True:
                rec = (await sub.next(300)).v
                if rec.kind == "transport" and rec.status == "picked_up" and rec.assignee:
                    seen.update(robot=rec.assignee, task=rec.task_id)
                    break
            await asyncio.sleep(2.0)  # on its way with the part
            clock = bus.subscribe(bus.keys.clock(), mode="latest")
            seen["t_before_s"] = (await clock.next(30)).v.t_s
            seen["pid"] = _children(proc.pid)["plant"]
            watch = bus.watch_alive(bus.keys.alive("plant", "plant"), history=False)
            os.kill(seen["pid"], signal.SIGKILL)
            async with asyncio.timeout(90):
                async for _, alive in watch:  # its token goes, then the restarted plant's comes
                    if alive and "gone" in seen:
                        break
                    if not alive:
                        seen["gone"] = True
            seen["t_after_s"] = (await clock.next(60)).v.t_s
            seen["new_pid"] = _children(proc.pid).get("plant")

    try:
        run(kill_the_plant_mid_carry(), 420)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        subprocess.run(["pkill", "-f", f"tcp/127.0.0.1:{port}"], check=False)
    assert seen["new_pid"] not in (None, seen["pid"]), "the launcher did not restart the plant"
    # Simulated time went on from where it stood (not from 0).
    assert seen["t_after_s"] >= seen["t_before_s"] - 0.5, seen
    assert proc.returncode == 0, err[-3000:]
    records = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    resumed = [r["event"] for r in records if r["event"].get("what") == "plant_resumed"]
    assert resumed and seen["robot"] in resumed[0]["detail"]["carrying"], (resumed, seen)
    tasks = {t["task_id"]: t for t in load(out, "tasks.json")}
    assert tasks[seen["task"]]["status"] == "delivered"
    assert load(out, "orders.json")[0]["status"] == "done"


@pytest.mark.timeout(400)
def test_a_run_stopped_by_a_signal_exits_non_zero_and_still_writes_its_report(tmp_path: Path) -> None:
    scen = REPO / "scenarios" / "paper.toml"
    out = tmp_path / "stopped"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(scen), "--out", str(out),
                             "--port", str(port), "--max-rtf", "2"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    async def first_award() -> None:
        settings = BusSettings(site="demo", mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        async with Bus.open(settings) as bus:
            sub = bus.subscribe(bus.keys.all_tasks(), TaskRecord, mode="fifo")
            while (await sub.next(300)).v.status != "awarded":
                pass

    try:
        run(first_award(), 300)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        subprocess.run(["pkill", "-f", f"tcp/127.0.0.1:{port}"], check=False)
    assert proc.returncode == 1, err[-3000:]
    m = load(out, "metrics.json")
    assert m["ok"] is False and not m["all_orders_done"]
    assert "stopped by a signal" in err
