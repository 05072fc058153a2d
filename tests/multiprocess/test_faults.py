"""The fault matrix on real processes (`microfab run`, zenoh over loopback TCP): in one run of
``scenarios/paper.toml`` each process kind — a robot carrying a part, a machine processing one, the order, the
plant, the blackboard and the router — suffers the same fault, one after another (each once the previous victim
is back), a random 0-2 s after the victim is found (seeded: ``MICROFAB_FAULT_SEED``, printed). Three runs, one
per fault:

- ``kill``: kill -9; the launcher restarts it after 1 s (deploy/run.py's restart policy);
- ``kill-restart-3s``: kill -9; restarted after 3 s (``--restart-delay-s 3``); here the robot is killed the
  moment one is seen loading or unloading, standing on a dock;
- ``stop-5s``: SIGSTOP, 5 s, SIGCONT (a paused process: its lease may lapse, its work must not be lost).

And ``scenarios/cell.toml`` (6 robots) with a robot carrying a part and then the blackboard killed.

Each run must end ok (exit 0: every order done, no contact, separation >= δ, no limit violation, no crash left
unrestarted) with the run's invariants over the final blackboard (deploy/invariants.py), and every fault must
have been applied. A failure prints the tail of the run's log and the faults applied so far.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import re
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from bus.bridge import Bus
from bus.messages import AgentEvent, OrderState, RobotState, TaskRecord
from bus.session import BusSettings
from deploy.invariants import check_run
from deploy.launcher import cell_processes
from fabcore.errors import BusTimeout
from fabcore.scenario import load_scenario
from tests.conftest import REPO, free_port, run

pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]

KINDS = ("robot", "machine", "order", "plant", "blackboard", "router")
RESTART_DELAY_S = {"kill": 1.0, "kill-restart-3s": 3.0, "stop-5s": 1.0}
# Simulated time that may pass from a router fault until the plant sees the cell again: it notices within a probe
# (CUT_OFF_PROBE_S + PROBE_TIMEOUT_S = 0.75 s of wall time; 15 s at 20x if no robot drives, none if one does).
ROUTER_OUTAGE_MAX_SIM_S = 20.0


@dataclass
class Applied:
    kind: str
    victim: str
    pid: int
    t_sim_s: float
    wall_s: float
    back_after_s: float | None = None
    run_over: bool = False  # the run ended before the victim was back (it had done its work already)


class RunOver(Exception):
    """The run's process ended while the test waited for something of it."""


@dataclass
class Log:
    applied: list[Applied] = field(default_factory=list)
    plant_cut_offs: list[AgentEvent] = field(default_factory=list)  # the plant's "plant_cut_off" events

    def __str__(self) -> str:
        return "; ".join(f"{a.kind} {a.victim} at t={a.t_sim_s:.1f} s "
                         + ("(the run ended before it was back)" if a.run_over else f"(back after {a.back_after_s} s)")
                         for a in self.applied) + "".join(
            f"; the plant held the clock {e.detail['held_wall_s']} s while cut off, until t={e.t_s:.1f} s"
            for e in self.plant_cut_offs)


CUT_OFF_LINE = re.compile(r"tick (\d+): the plant saw no other agent for [\d.]+ s \(the clock held\)")


def cut_off_ends_s(log: Log, out: Path, err: str, tick_s: float) -> list[float]:
    """Simulated times at which the plant reported the end of a cut-off: its ``plant_cut_off`` events as this
    test's subscription and the run's recorder got them, and its log lines. The event is put the moment the
    plant sees the cell again, which after a router restart can be before a subscriber's session is back
    (CI: the run was ok, and neither subscriber had the event); the log line always reaches the run's log."""
    ends = [e.t_s for e in log.plant_cut_offs]
    with contextlib.suppress(OSError):
        for line in (out / "events.jsonl").read_text().splitlines():
            with contextlib.suppress(ValueError, KeyError, TypeError):
                ev = json.loads(line)["event"]
                if ev.get("what") == "plant_cut_off":
                    ends.append(float(ev["t_s"]))
    ends += [int(m.group(1)) * tick_s for m in CUT_OFF_LINE.finditer(err)]
    return ends


def children(pid: int) -> dict[str, int]:
    """The run's processes by role: 'plant', 'router', 'blackboard', 'robot R1', 'order O1', ..."""
    return cell_processes(pid)


async def fault_every_kind(proc: subprocess.Popen[str], port: int, mode: str, log: Log,
                           kinds: tuple[str, ...] = KINDS, rng: random.Random | None = None,
                           site: str = "demo", not_before_sim_s: float = 0.0) -> None:
    """Fault each of ``kinds`` in turn (``mode``), each once the previous victim is back; with ``rng``, each
    fault comes a random 0-2 s of wall time after its victim was found (a robot carrying, a machine processing),
    and not before simulated time ``not_before_sim_s``."""
    rng = rng or random.Random(0)
    settings = BusSettings(site=site, mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    async with Bus.open(settings) as bus:
        k = bus.keys
        records: dict[str, TaskRecord] = {}
        robot_status: dict[str, str] = {}
        clock_t = [0.0]

        async def follow_tasks() -> None:
            async for r in bus.subscribe(k.all_tasks(), TaskRecord, mode="fifo"):
                records[r.v.task_id] = r.v

        async def follow_robots() -> None:
            async for r in bus.subscribe(k.all_states("robot"), RobotState, mode="fifo"):
                robot_status[r.v.robot_id] = r.v.status

        async def follow_clock() -> None:
            async for r in bus.subscribe(k.clock(), mode="latest"):
                clock_t[0] = r.v.t_s

        async def follow_plant_events() -> None:
            sub = bus.subscribe_raw(k.events("plant"), mode="fifo")
            while True:
                raw = await sub.next_raw()
                with contextlib.suppress(ValueError):
                    ev = AgentEvent.model_validate_json(raw.payload)
                    if ev.what == "plant_cut_off":
                        log.plant_cut_offs.append(ev)

        async def until(pred: Any, what: str, timeout_s: float = 300.0, interval_s: float = 0.1) -> Any:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                got = pred()
                if got:
                    return got
                if proc.poll() is not None:
                    raise RunOver(f"{mode}: the run ended (exit code {proc.returncode}) while waiting for {what}")
                await asyncio.sleep(interval_s)
            raise AssertionError(f"{mode}: no {what} within {timeout_s} s (applied: {log})")

        async def back_alive(key: str, timeout_s: float = 90.0) -> None:
            """The victim's liveliness token is back; RunOver if the run ends first (a victim faulted just
            before the last order was done: the run is over and checked, the victim is not waited for)."""
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    await bus.wait_alive([key], timeout_s=2.0)
                    return
                except BusTimeout:
                    if proc.poll() is not None:
                        raise RunOver(f"{mode}: the run ended before {key} was back") from None
                    if time.monotonic() >= deadline:
                        raise BusTimeout(f"{mode}: {key} not alive {timeout_s} s after the fault "
                                         f"(applied: {log})") from None

        def carrying_robot() -> str | None:
            return next((r.assignee for r in records.values() if r.kind == "transport" and r.status == "picked_up"
                         and r.assignee), None)

        def processing_machine() -> str | None:
            return next((r.assignee for r in records.values() if r.kind == "process" and r.status == "processing"
                         and r.assignee), None)

        def robot_on_a_dock() -> str | None:
            return next((rid for rid, st in sorted(robot_status.items()) if st in ("loading", "unloading")), None)

        async def signal_victim(pid: int, sig: signal.Signals) -> None:
            """Send ``sig``; a victim already gone because the run has just ended (its last order done while the
            fault waited its random 0-2 s) is RunOver — the run is checked like any other — anything else fails."""
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                for _ in range(50):
                    if proc.poll() is not None:
                        raise RunOver(f"{mode}: the run ended before {sig.name} reached pid {pid}") from None
                    await asyncio.sleep(0.1)
                raise

        async def apply_each() -> None:
            for kind in kinds:
                on_dock = kind == "robot" and mode == "kill-restart-3s"
                if on_dock:  # killed at once while it loads or unloads: its body stands on the dock
                    # Polled every 10 ms: at 12x real time a load of ~1 s simulated lasts ~80 ms of wall time.
                    on = await until(robot_on_a_dock, "robot loading or unloading at a dock", interval_s=0.01)
                    victim = f"robot {on}"
                elif kind == "robot":
                    victim = f"robot {await until(carrying_robot, 'robot carrying a part')}"
                elif kind == "machine":
                    victim = f"machine {await until(processing_machine, 'machine processing a part')}"
                elif kind == "order":
                    victim = "order O1"
                else:
                    victim = kind
                pid = (await until(lambda v=victim: children(proc.pid).get(v), f"process {victim}", 60.0))
                if not on_dock:
                    await asyncio.sleep(rng.uniform(0.0, 2.0))
                alive_key = (k.alive("router", "router") if kind == "router" else
                             k.alive("blackboard", "bb") if kind == "blackboard" else
                             k.alive("plant", "plant") if kind == "plant" else
                             k.alive(kind, victim.split()[1]))
                a = Applied(kind=kind, victim=victim, pid=pid, t_sim_s=clock_t[0], wall_s=time.monotonic())
                log.applied.append(a)
                if mode == "stop-5s":
                    await signal_victim(pid, signal.SIGSTOP)
                    await asyncio.sleep(5.0)
                    os.kill(pid, signal.SIGCONT)
                    await until(lambda p=pid, v=victim: children(proc.pid).get(v) == p or
                                children(proc.pid).get(v) is not None, f"{victim} after SIGCONT", 60.0)
                else:
                    await signal_victim(pid, signal.SIGKILL)
                    await until(lambda p=pid, v=victim: children(proc.pid).get(v) not in (None, p),
                                f"{victim} restarted", 90.0)
                await back_alive(alive_key)
                a.back_after_s = round(time.monotonic() - a.wall_s, 1)
                await asyncio.sleep(2.0)

        followers = [asyncio.create_task(follow_tasks()), asyncio.create_task(follow_clock()),
                     asyncio.create_task(follow_robots()), asyncio.create_task(follow_plant_events())]
        try:
            await until(lambda: clock_t[0] >= not_before_sim_s, f"simulated time {not_before_sim_s} s")
            await apply_each()
        except RunOver:
            if not log.applied or log.applied[-1].back_after_s is not None:
                raise  # the run ended before the next fault: what the test is about did not happen
            log.applied[-1].run_over = True
        finally:
            for f in followers:
                f.cancel()


def faulted_run(scen_path: Path, out: Path, mode: str, kinds: tuple[str, ...], *extra: str,
                bound_s: float = 900.0, not_before_sim_s: float = 0.0, seed: int | None = None) -> None:
    """``microfab run`` of ``scen_path`` with ``kinds`` faulted one after another (``mode``); then every check of
    the module docstring."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(scen_path), "--out", str(out),
                             "--port", str(port), "--restart-delay-s", str(RESTART_DELAY_S[mode]), *extra],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    log = Log()
    err = ""
    if seed is None:
        seed = int(os.environ.get("MICROFAB_FAULT_SEED", random.SystemRandom().randrange(1_000_000)))
    print(f"faults {mode} of {', '.join(kinds)} at random moments: MICROFAB_FAULT_SEED={seed}")
    try:
        try:
            run(fault_every_kind(proc, port, mode, log, kinds, random.Random(seed),
                                 site=load_scenario(scen_path).site, not_before_sim_s=not_before_sim_s), bound_s)
        except BaseException:
            # The faults did not all apply (a wait ran out): stop the run and show the tail of its log, which
            # holds the victim's own lines, before the error propagates.
            proc.send_signal(signal.SIGINT)
            try:
                _, err = proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                _, err = proc.communicate(timeout=30)
            print(f"{log}\nMICROFAB_FAULT_SEED={seed}; the tail of the run's log:\n{err[-6000:]}")
            raise
        _, err = proc.communicate(timeout=bound_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        subprocess.run(["pkill", "-f", f"tcp/127.0.0.1:{port}"], check=False)
    tail = f"MICROFAB_FAULT_SEED={seed}\n" + err[-4000:]
    print(log)
    assert [a.kind for a in log.applied] == list(kinds), (str(log), tail)
    assert proc.returncode == 0, (str(log), tail)
    scenario = load_scenario(scen_path)
    for a in log.applied:
        if a.kind == "router":
            # The plant, seeing no other agent while the router is away, holds the clock (before: it dropped the
            # robots and ran it at max_rtf — 65 s of simulated time in a 5-s pause at 20x).
            held = sorted(t for t in cut_off_ends_s(log, out, err, scenario.plant.control_period_s)
                          if t >= a.t_sim_s - 1.0)
            assert held, ("the plant did not hold the clock while the router was away", str(log), tail)
            assert held[0] - a.t_sim_s < ROUTER_OUTAGE_MAX_SIM_S, (str(log), tail)
    tasks = {t["task_id"]: TaskRecord.model_validate(t) for t in json.loads((out / "tasks.json").read_text())}
    orders = {o["order_id"]: OrderState.model_validate(o) for o in json.loads((out / "orders.json").read_text())}
    assert check_run(scenario, tasks, orders) == [], (str(log), tail)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ok"], (metrics["verdict"], str(log))
    # The blackboard's store survived every kill -9 intact.
    with sqlite3.connect(out / "blackboard.sqlite3") as db:
        assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    # Nothing acknowledged was lost: every task record the blackboard published during the run (it publishes
    # an acknowledged write only after its commit; run.mcap recorded them) is an ancestor of the final record —
    # its history is a prefix of the final history.
    seen = acknowledged_task_records(out / "run.mcap")
    assert seen, "no task record in the recording"
    for tid, histories in seen.items():
        final = [list(h) for h in tasks[tid].history]
        for h in histories:
            assert final[:len(h)] == h, (tid, h, final)


@pytest.mark.timeout(1500)
@pytest.mark.parametrize("mode", ["kill", "kill-restart-3s", "stop-5s"])
def test_every_process_kind_survives_the_fault(mode: str, tmp_path: Path) -> None:
    faulted_run(REPO / "scenarios" / "paper.toml", tmp_path / mode, mode, KINDS, "--max-rtf", "0.7")


@pytest.mark.timeout(1800)  # the run's bound (1500 s) plus the report
def test_cell_scenario_survives_a_robot_carrying_a_part_and_the_blackboard_killed(tmp_path: Path) -> None:
    """``scenarios/cell.toml`` (6 robots, 3 orders) on real processes, kill -9 of a robot carrying a part and
    then of the blackboard (each restarted by the launcher after 1 s): every order done, ok, invariants, store
    intact, nothing acknowledged lost. (This is also the multiprocess tier's cell.toml run.)"""
    faulted_run(REPO / "scenarios" / "cell.toml", tmp_path / "cell", "kill", ("robot", "blackboard"),
                bound_s=1500.0)


MP_RANDOM_RUNS = int(os.environ.get("MICROFAB_MP_FAULT_RUNS", "10"))
_env_seed = os.environ.get("MICROFAB_FAULT_SEED")
MP_FAULT_SEED = int(_env_seed) if _env_seed else random.SystemRandom().randrange(1_000_000)


def mp_random_runs(seed: int, n: int) -> list[tuple[str, str, float]]:
    """``n`` runs (kind, mode, moment): distinct (process kind, fault) pairs in a seeded order while they last,
    each not before a random simulated time in 5-30 s (a machine still processes, a robot still carries)."""
    rng = random.Random(seed)
    pairs = rng.sample([(k, m) for k in KINDS for m in RESTART_DELAY_S], len(KINDS) * len(RESTART_DELAY_S))
    return [(*pairs[i % len(pairs)], round(rng.uniform(5.0, 30.0), 1)) for i in range(n)]


@pytest.mark.timeout(1100)  # faulted_run's bound (900 s) plus the report
@pytest.mark.parametrize(("kind", "mode", "at_s"), mp_random_runs(MP_FAULT_SEED, MP_RANDOM_RUNS),
                         ids=[f"run{i}-{k}-{m}-t{at}-seed{MP_FAULT_SEED}"
                              for i, (k, m, at) in enumerate(mp_random_runs(MP_FAULT_SEED, MP_RANDOM_RUNS))])
def test_one_fault_at_a_random_moment_on_real_processes(kind: str, mode: str, at_s: float, tmp_path: Path) -> None:
    """One process kind, one fault, at a seeded random moment of the paper run (the seed in the test id; replay
    with ``MICROFAB_FAULT_SEED``). The slow tier (CI included) runs ten, ~40 s each; ``MICROFAB_MP_FAULT_RUNS``
    sets how many."""
    print(f"{mode} of the {kind} not before t={at_s} s (MICROFAB_FAULT_SEED={MP_FAULT_SEED})")
    faulted_run(REPO / "scenarios" / "paper.toml", tmp_path / "run", mode, (kind,), not_before_sim_s=at_s,
                seed=MP_FAULT_SEED)


def acknowledged_task_records(path: Path) -> dict[str, list[list[list[Any]]]]:
    """The histories of every task record value recorded in ``path`` (an MCAP file of the run), per task."""
    from mcap.reader import make_reader

    out: dict[str, list[list[list[Any]]]] = {}
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if "/task/" not in channel.topic or not message.data:
                continue
            try:
                rec = json.loads(message.data)
            except ValueError:
                continue
            if isinstance(rec, dict) and "history" in rec and "task_id" in rec:
                out.setdefault(rec["task_id"], []).append([list(h) for h in rec["history"]])
    return out
