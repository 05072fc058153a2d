"""``microfab run [SCENARIO] [--out DIR] [--realtime]``: the whole cell on one machine.

Requires: a scenario file (default ``scenarios/paper.toml``). Provides: router, blackboard, plant
and every machine, robot and order started as separate OS processes (each waited for by its
liveliness token), the scenario published on the blackboard, a recording of the run (postures,
commands, NMPC solve times, events, final task and order records), progress (deploy/progress.py: a
live display on a terminal, log lines otherwise — orders and tasks done of fixed totals, simulated time,
real-time factor, min R_ij so far), everything stopped at the end, a summary table, and the report in
DIR (deploy/report.py): the Gantt chart, trajectories, R_ij(t) against δ, inputs against their
limits, metrics.json and the events log. Exit code 1 if any order failed or any process crashed.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from blackboard.client import Blackboard
from bus.bridge import Bus
from bus.messages import PREDICTION_STANDING_STILL, Clock, OrderState, Posture, PredictionMsg, RobotCmd, TaskRecord
from bus.runtime import EXIT_FAILED, run_process
from bus.session import BusSettings
from deploy.launcher import Launcher, ProcSpec, Running, python_module_argv
from fabcore.errors import LaunchError
from fabcore.scenario import Scenario, load_scenario

if TYPE_CHECKING:
    from deploy.progress import RunProgress

log = logging.getLogger("microfab.run")

DEFAULT_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
# Restart policy of the cell's processes: a process that crashes (killed by a signal, or an uncaught error:
# exit code 70) is started again with the same id, at most this often; they resume from the blackboard (the
# plant from the robots' stored postures: tick, simulated time, where each robot stands and what it carries).
RESTARTS = 3


@dataclass(frozen=True, kw_only=True)
class RunSettings:
    scenario_path: Path
    out_dir: Path
    realtime: bool = False
    port: int | None = None
    max_rtf: float = 20.0
    max_sim_s: float | None = None
    max_wall_s: float = 1800.0
    seed: int = 0
    progress_every_s: float = 5.0
    record_video: Path | None = None
    agent_log_level: str = "INFO"
    resume: bool = False  # keep the run directory's blackboard (else every run starts from a fresh one)
    view_port: int | None = None  # serve the live view (deploy/view.py) on this local port while the cell runs
    # A secure directory (microfab secure init): every process on TLS with its own credentials under the ACL. Made
    # for the scenario (host localhost) if it does not exist yet.
    secure: Path | None = None
    start_concurrency: int = 4  # agent processes started at once (each waited for by its liveliness token)
    fork_server: bool = True  # fork the processes from a warm, pre-imported server (deploy/forkserver.py)
    restart_delay_s: float = 1.0  # a crashed process is started again after this long (wall time)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Recorder:
    """Subscribes to the streams the report needs and writes them into the run directory."""

    def __init__(self, bus: Bus, files: object, *, tick_s: float) -> None:
        self.bus = bus
        self.files = files
        self.tick_s = tick_s
        self.t_s = 0.0
        self.k = 0
        self.postures = 0
        # The first and last clock tick seen: (t_s, epoch wall seconds) — the clock's pace for clock.json.
        self.first_tick: tuple[float, float] | None = None
        self.last_tick: tuple[float, float] | None = None

    async def run(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._postures())
            tg.create_task(self._cmds())
            tg.create_task(self._nmpc())
            tg.create_task(self._events())
            tg.create_task(self._clock())

    async def _clock(self) -> None:
        async for r in self.bus.subscribe(self.bus.keys.clock(), Clock, mode="latest"):
            self.t_s, self.k = r.v.t_s, r.v.k
            self.last_tick = (r.v.t_s, time.time())
            if self.first_tick is None:
                self.first_tick = self.last_tick

    async def _postures(self) -> None:
        f = self.files
        async for r in self.bus.subscribe(self.bus.keys.all_robots("posture"), Posture, mode="fifo"):
            p = r.v
            self.postures += 1
            f.posture(p.t_s, p.robot_id, p.x_m, p.y_m, p.yaw_rad, p.v_mps, p.omega_radps, p.carrying)  # type: ignore[attr-defined]

    async def _cmds(self) -> None:
        f = self.files
        async for r in self.bus.subscribe(self.bus.keys.all_robots("cmd"), RobotCmd, mode="fifo"):
            c = r.v
            if c.active:
                f.cmd(c.k * self.tick_s, c.robot_id, c.v_mps, c.omega_radps)  # type: ignore[attr-defined]

    async def _nmpc(self) -> None:
        f = self.files
        async for r in self.bus.subscribe(self.bus.keys.all_robots("prediction"), PredictionMsg, mode="fifo"):
            p = r.v
            if p.solver_status == PREDICTION_STANDING_STILL:
                continue  # no solve this tick (a leg's first tick)
            f.nmpc(p.t0_s, p.robot_id, p.solve_ms, p.solver_status)  # type: ignore[attr-defined]

    async def _events(self) -> None:
        sub = self.bus.subscribe_raw(self.bus.keys.all_events())  # raw samples: any event kind
        while True:
            raw = await sub.next_raw()
            try:
                ev = json.loads(raw.payload)
            except ValueError:
                continue
            self.files.event(time.time(), raw.key, ev)  # type: ignore[attr-defined]


async def run_cell(settings: RunSettings) -> int:
    from deploy.report import write_report
    from deploy.rundir import RunDir

    scenario: Scenario = load_scenario(settings.scenario_path)
    out = settings.out_dir
    out.mkdir(parents=True, exist_ok=True)
    port = settings.port or free_port()
    endpoint = f"{'tls' if settings.secure is not None else 'tcp'}/127.0.0.1:{port}"
    secure = None
    if settings.secure is not None:
        from bus.session import load_secure
        from deploy.secure import init_secure

        if not (settings.secure / "ca").exists():
            init_secure(scenario, settings.secure, hosts={"localhost": []})
            log.info("secure directory made for %s in %s", scenario.name, settings.secure)
        secure = load_secure(settings.secure, username="launcher")
    site = scenario.site
    scen = str(settings.scenario_path)
    common = ["--connect", endpoint, "--site", site]
    launcher = Launcher(None, secure=settings.secure, fork_server=settings.fork_server)
    run_dir = RunDir(out)
    if not settings.resume:
        # A fresh blackboard: an earlier run's records in the same folder would be taken for this run's.
        for stale in run_dir.blackboard_db.parent.glob(run_dir.blackboard_db.name + "*"):  # + -wal, -shm
            stale.unlink()
    files = run_dir.writer()
    files.write_scenario(scenario)
    ok = True
    t_wall0 = time.monotonic()
    failure = ""
    recording = None
    view = None
    codes: dict[str, int | None] = {}
    try:
        await launcher.start(ProcSpec(name="router", infrastructure=True, max_restarts=RESTARTS,
                                      restart_delay_s=settings.restart_delay_s,
                                      argv=python_module_argv("router", "--listen", endpoint, "--site", site)))
        async with Bus.open(BusSettings(site=site, mode="client", connect=(endpoint,), secure=secure)) as bus:
            launcher.bus = bus
            k = bus.keys
            await bus.wait_alive([k.alive("router", "router")], timeout_s=30)
            from deploy.record import McapRecorder

            # Every key with its timestamps, for `microfab replay` / `report run.mcap` / `render run.mcap`.
            recording = McapRecorder(bus, run_dir.root / "run.mcap")
            await recording.start()
            await launcher.start(ProcSpec(
                name="blackboard", ready_key=k.alive("blackboard", "bb"), infrastructure=True, max_restarts=RESTARTS,
                restart_delay_s=settings.restart_delay_s,
                argv=python_module_argv("blackboard", *common, "--db", str(run_dir.blackboard_db))))
            bb = Blackboard(bus, writer="launcher")
            await bb.put_acked(k.scenario(), scenario)
            if settings.view_port is not None:
                from deploy.view import LiveView, ViewSettings

                view = LiveView(bus, settings=ViewSettings(port=settings.view_port), scenario=scenario)
                await view.start()
                log.info("live view: %s", view.url)
            recorder = Recorder(bus, files, tick_s=scenario.plant.control_period_s)
            rec_task = asyncio.create_task(recorder.run())
            plant_args = ["plant", *common, "--scenario", scen, "--max-rtf", str(settings.max_rtf),
                          "--wait-for-agents"]
            if settings.realtime:
                plant_args.append("--realtime")
            if settings.record_video is not None:
                plant_args += ["--record", str(settings.record_video)]
            await launcher.start(ProcSpec(name="plant", ready_key=k.alive("plant", "plant"), max_restarts=RESTARTS,
                                          restart_delay_s=settings.restart_delay_s,
                                          argv=python_module_argv(*plant_args)))
            # Machines and robots, then orders, started a few at a time (each waited for by its token); the plant's
            # clock starts when every one of them is up.
            gate = asyncio.Semaphore(max(1, settings.start_concurrency))
            ready_timeout_s = 60.0 + 5.0 * len(scenario.robots)

            async def start(spec: ProcSpec) -> None:
                async with gate:
                    await launcher.start(spec)

            agents = ([("machine", m.id) for m in scenario.machines] + [("robot", r.id) for r in scenario.robots])
            # A robot may die: its tasks are re-auctioned and the cell goes on (the run still exits non-zero at the
            # end). Infrastructure and machines are essential.
            await asyncio.gather(*(start(ProcSpec(
                name=f"{kind}-{aid}", ready_key=k.alive(kind, aid), essential=kind != "robot",
                max_restarts=RESTARTS, ready_timeout_s=ready_timeout_s, restart_delay_s=settings.restart_delay_s,
                argv=python_module_argv(kind, "--id", aid, *common, "--scenario", scen,
                                        "--seed", str(settings.seed), "--log-level", settings.agent_log_level)))
                for kind, aid in agents))
            orders = [o.id for o in scenario.orders]
            await asyncio.gather(*(start(ProcSpec(
                name=f"order-{oid}", ready_key=k.alive("order", oid), essential=False, max_restarts=RESTARTS,
                ready_timeout_s=ready_timeout_s, restart_delay_s=settings.restart_delay_s,
                argv=python_module_argv("order", "--id", oid, *common, "--scenario", scen))) for oid in orders))
            log.info("cell up: %d machines, %d robots, %d orders", len(scenario.machines), len(scenario.robots),
                     len(orders))
            from deploy.progress import RunProgress

            async with RunProgress(bus, log, orders_total=len(orders), tasks_total=_tasks_total(scenario),
                                   delta_m=scenario.delta_m, progress_every_s=settings.progress_every_s) as progress:
                failure = await _supervise(launcher, bus, bb, recorder, orders, settings, t_wall0, progress=progress)
            if view is not None:
                await view.stop()
                view = None
            tasks = await bb.get_many(k.all_tasks(), TaskRecord)
            order_states = await bb.get_many(k.all_states("order"), OrderState)
            files.write_tasks([r.v for r in tasks.values()])
            files.write_orders([r.v for r in order_states.values()])
            ok = not failure and all(r.v.status == "done" for r in order_states.values()) and \
                len(order_states) == len(orders)
            rec_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await rec_task
            if recorder.first_tick is not None and recorder.last_tick is not None:
                files.write_clock(first_t_s=recorder.first_tick[0], first_wall_s=recorder.first_tick[1],
                                  last_t_s=recorder.last_tick[0], last_wall_s=recorder.last_tick[1])
    except LaunchError as err:
        failure = str(err)
        ok = False
    except asyncio.CancelledError:
        # Stopped by a signal: stop the cell, write what there is, and say so with a non-zero exit.
        task = asyncio.current_task()
        if task is not None:
            task.uncancel()
        failure = "stopped by a signal before the orders were done"
        ok = False
    finally:
        await launcher.stop()
        if view is not None:
            await view.stop()
        codes = {r.spec.name: r.proc.returncode for r in launcher.running}
        files.write_processes(codes)
        files.close()
        if recording is not None:
            await recording.stop(processes=codes)
    if failure:
        log.error("run failed: %s", failure)
    metrics = write_report(out)
    log.info("report written to %s (ok=%s)", out, metrics.ok)
    from deploy.progress import print_summary

    print_summary(metrics)  # the console ends with the run's summary table and verdict
    if ok and not metrics.ok:
        log.error("the run is not ok: %s", "; ".join(metrics.verdict or metrics.notes))
    return 0 if ok and metrics.ok else EXIT_FAILED


def _tasks_total(scenario: Scenario) -> int:
    """Every task the orders will create (without re-routes): per part a process and a transport per step, and the
    transport to the output — the progress line's fixed denominator."""
    return sum(o.quantity * (2 * len(scenario.product(o.product).routing) + 1) for o in scenario.orders)


async def _supervise(launcher: Launcher, bus: Bus, bb: Blackboard, recorder: Recorder, orders: list[str],
                     settings: RunSettings, t_wall0: float, *, progress: RunProgress) -> str:
    """Until every order process exited; returns a failure description or ''."""
    order_procs = [r for r in launcher.running if r.spec.name.startswith("order-")]
    essential = [r for r in launcher.running if r.spec.essential]

    def final(r: Running) -> bool:  # exited, and not to be restarted
        return r.proc.returncode is not None and not (r.crashed and r.restarts < r.spec.max_restarts)

    while True:
        await launcher.revive()
        crashed = [r for r in essential if final(r)]
        if crashed:
            return "; ".join(f"process {r.spec.name} exited with code {r.proc.returncode}" for r in crashed)
        if all(final(r) for r in order_procs):
            failed = [f"orders failed: {r.spec.name}" for r in order_procs if r.proc.returncode != 0]
            failed += [f"process {r.spec.name} exited with code {r.proc.returncode}" for r in launcher.running
                       if not r.spec.essential and not r.spec.name.startswith("order-")
                       and r.proc.returncode is not None]
            return "; ".join(failed)
        wall = time.monotonic() - t_wall0
        if wall > settings.max_wall_s:
            return f"wall-clock limit {settings.max_wall_s} s reached"
        if settings.max_sim_s is not None and recorder.t_s > settings.max_sim_s:
            return f"simulated-time limit {settings.max_sim_s} s reached"
        if progress.due(wall):
            tasks = await bb.get_many(bus.keys.all_tasks(), TaskRecord)
            done = sum(1 for t in tasks.values() if t.v.status in ("delivered", "done"))
            orders_done = sum(1 for r in order_procs if r.proc.returncode == 0)
            progress.show(sim_s=recorder.t_s, wall_s=wall, orders_done=orders_done, tasks_done=done,
                          tasks_seen=len(tasks))
        await asyncio.sleep(0.2)


def _run(args: argparse.Namespace) -> int:
    load_scenario(args.scenario)  # ScenarioError -> exit 2 naming the file and field
    settings = RunSettings(
        scenario_path=args.scenario, out_dir=args.out or Path("out") / args.scenario.stem,
        realtime=args.realtime, port=args.port, max_rtf=args.max_rtf, max_sim_s=args.max_sim_s,
        max_wall_s=args.max_wall_s, seed=args.seed, record_video=args.record,
        agent_log_level=args.agent_log_level, resume=args.resume, restart_delay_s=args.restart_delay_s,
        view_port=args.view, secure=args.secure, fork_server=not args.no_fork_server,
    )
    # A stopped run still stops its processes (one shared grace period each for users and infrastructure) and
    # writes its report before the watchdog would exit hard; it exits non-zero.
    return run_process(lambda: run_cell(settings), name="run", stop_watchdog_s=90.0, exit_on_signal=EXIT_FAILED)


def _report(args: argparse.Namespace) -> int:
    from deploy.report import report_main

    return report_main([str(args.run_dir)])


def build_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the whole cell (router, blackboard, plant, agents) and write a report")
    p.add_argument("scenario", type=Path, nargs="?", default=DEFAULT_SCENARIO)
    p.add_argument("--out", type=Path, default=None, help="report directory (default out/<scenario name>)")
    p.add_argument("--realtime", action="store_true", help="pace the plant to the wall clock (default lock-step)")
    p.add_argument("--port", type=int, default=None, help="router port (default: a free one)")
    p.add_argument("--max-rtf", type=float, default=20.0, help="lock-step pace cap (0: unlimited)")
    p.add_argument("--max-sim-s", type=float, default=None, help="stop after this much simulated time")
    p.add_argument("--max-wall-s", type=float, default=1800.0, help="stop after this much wall time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--record", type=Path, default=None, help="also write a video of the run (.mp4/.gif)")
    p.add_argument("--restart-delay-s", type=float, default=1.0,
                   help=f"a crashed process is restarted (same id, at most {RESTARTS} times) after this many seconds")
    p.add_argument("--view", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                   help="serve the live view on http://127.0.0.1:PORT/ while the cell runs (default port 8765)")
    p.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="TLS, a credential per process and the scenario's ACL (DIR from microfab secure init; made "
                        "for this scenario if absent)")
    p.add_argument("--resume", action="store_true",
                   help="keep the blackboard of an earlier run in --out (default: every run starts from a fresh one)")
    p.add_argument("--no-fork-server", action="store_true",
                   help="start every process by exec (default: forked from a warm, pre-imported server)")
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--agent-log-level", default="INFO", help="log level of the machine and robot processes")
    p.set_defaults(func=_run, proc="run")

    p = sub.add_parser("report", help="rewrite the report of a run directory")
    p.add_argument("run_dir", type=Path, help="run directory or FILE.mcap")
    p.set_defaults(func=_report, proc="report")

