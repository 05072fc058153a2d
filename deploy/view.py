"""``microfab view --connect ...``: a live view of a running (or replayed) cell in the browser.

Requires: a ``bus.protocol.MessageBus`` (read only: the view subscribes and gets, it never puts), the standard
library's HTTP server and a browser. Provides:

- ``ViewState``: the latest of everything the page draws, fed from bus samples (thread-safe: the HTTP threads
  read it while the loop writes it) — the scenario (floor, walls, machines, stations, docks, δ), the clock,
  every robot's posture, planned path, long-term trajectory, NMPC prediction and state, machine and order
  states, the task records (the page draws their Gantt chart) and the minimum robot-robot distance R_ij over
  time (against δ);
- ``SeparationTracker``: min R_ij over time from a stream of postures (the page's chart, the rerun recording's
  series, ``microfab run``'s progress);
- ``CellSink`` and ``apply_sample(sink, keys, key, value)``: what follows the cell's samples, and the one dispatch
  of a sample (or a delete) to it — ``ViewState`` and ``deploy.rrd.RerunSink`` are sinks;
- ``LiveView(bus, host=..., port=..., sinks=...)``: ``await start()`` / ``await stop()`` (in-process, e.g. next to
  ``microfab run``'s cell) or ``await run()``; serves the page on ``url``:
  ``/`` the page (``deploy/view.html``: a canvas drawn by its own script, polling ``/state.json`` every
  ``POLL_MS``), ``/state.json``; every sample its state takes also goes to each of ``sinks`` (with sinks it
  subscribes to postures, paths, trajectories and predictions in order, not just the latest of each);
- ``build_subcommands``: ``microfab view`` (``--rrd OUT.rrd``: a rerun recording of what it sees;
  ``--recording FILE.mcap --rrd OUT.rrd``: a recording converted, no bus; deploy/rrd.py).

Why a page of our own rather than rerun's web viewer: rerun's viewer is a WebGPU/WebGL2 application; the page
here is a 2-D canvas, which every browser draws (headless Chromium included, with no GPU), needs no extra
package, and is tested by a screenshot in headless Chromium (tests/multiprocess/test_view.py).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import logging
import math
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Protocol

from pydantic import BaseModel

from bus.keys import Keys
from bus.messages import (
    Clock,
    MachineState,
    OrderState,
    PathMsg,
    Posture,
    PredictionMsg,
    RobotState,
    TaskRecord,
    TrajectoryMsg,
)
from bus.protocol import MessageBus, Mode, Subscription
from fabcore.errors import BlackboardUnavailable, BusTimeout, KeyExprError, MicrofabError
from fabcore.scenario import Scenario

log = logging.getLogger("microfab.view")

POLL_MS = 250
DEFAULT_PORT = 8765
SEPARATION_POINTS = 4000  # R_ij(t) samples kept for the chart


class ViewError(MicrofabError):
    """The view cannot serve (its port is taken, the address cannot be bound)."""


def _dump(msg: BaseModel) -> dict[str, Any]:
    return msg.model_dump(mode="json", exclude={"schema_version"})


@dataclass(frozen=True, slots=True)
class SeparationSample:
    """The smallest robot-robot distance R_ij at ``t_s`` and the pair it is between (``"R1-R2"``: ids sorted)."""

    t_s: float
    r_m: float
    pair: str


class SeparationTracker:
    """min R_ij over time from a stream of postures: every robot's latest posture, and one sample per simulated
    time once every robot's posture of that time arrived (robots seen so far; fewer than two: no sample)."""

    def __init__(self) -> None:
        self._latest: dict[str, Posture] = {}
        self._last_t_s = -math.inf

    def update(self, p: Posture) -> SeparationSample | None:
        self._latest[p.robot_id] = p
        t_s = p.t_s
        if t_s <= self._last_t_s:
            return None
        pts = list(self._latest.items())
        if len(pts) < 2 or any(abs(q.t_s - t_s) > 1e-9 for _, q in pts):
            return None  # wait until every robot's posture of this time arrived
        best = (math.inf, "")
        for i, (a, pa) in enumerate(pts):
            for b, pb in pts[i + 1:]:
                d = math.hypot(pa.x_m - pb.x_m, pa.y_m - pb.y_m)
                if d < best[0]:
                    best = (d, "-".join(sorted((a, b))))
        self._last_t_s = t_s
        return SeparationSample(t_s=t_s, r_m=best[0], pair=best[1])


class CellSink(Protocol):
    """What follows the cell's samples (``apply_sample``): the page's ``ViewState``, the rerun recording
    (``deploy.rrd.RerunSink``)."""

    def set_scenario(self, sc: Scenario) -> None: ...
    def set_clock(self, c: Clock) -> None: ...
    def set_posture(self, p: Posture) -> None: ...
    def set_path(self, m: PathMsg) -> None: ...
    def set_trajectory(self, m: TrajectoryMsg) -> None: ...
    def set_prediction(self, m: PredictionMsg) -> None: ...
    def set_robot_state(self, m: RobotState) -> None: ...
    def set_machine(self, m: MachineState) -> None: ...
    def set_order(self, m: OrderState) -> None: ...
    def set_task(self, m: TaskRecord) -> None: ...
    def drop(self, what: str, entity: str, leaf: str | None = None) -> None: ...


#: The ``CellSink`` method that takes each model (a key's model: ``bus.messages.KEY_SPECS``).
_SETTERS: dict[type[BaseModel], str] = {
    Scenario: "set_scenario", Clock: "set_clock", Posture: "set_posture", PathMsg: "set_path",
    TrajectoryMsg: "set_trajectory", PredictionMsg: "set_prediction", RobotState: "set_robot_state",
    MachineState: "set_machine", OrderState: "set_order", TaskRecord: "set_task",
}


def apply_sample(sink: CellSink, keys: Keys, key: str, value: BaseModel | None) -> bool:
    """Hand one sample (``value`` None: a delete) of ``key`` to ``sink``; False for what a sink does not follow
    (other keys, a delete of anything but a task or a robot's leaf: path, trajectory, prediction, ...)."""
    if value is None:
        try:
            parsed = keys.parse(key)
        except KeyExprError:
            return False
        if parsed.kind == "task" and parsed.entity is not None:
            sink.drop("task", parsed.entity)
        elif parsed.kind == "robot" and parsed.entity is not None and parsed.leaf is not None:
            sink.drop("robot", parsed.entity, parsed.leaf)
        else:
            return False
        return True
    setter = _SETTERS.get(type(value))
    if setter is None:
        return False
    getattr(sink, setter)(value)
    return True


class ViewState:
    """The latest state of the cell, as the page draws it (see the module docstring). Thread-safe."""

    def __init__(self, *, separation_points: int = SEPARATION_POINTS) -> None:
        self._lock = threading.Lock()
        self._version = 0
        self._json_version = -1
        self._json = b"{}"
        self.scenario: dict[str, Any] | None = None
        self.clock: dict[str, Any] | None = None
        self.robots: dict[str, dict[str, Any]] = {}
        self.machines: dict[str, dict[str, Any]] = {}
        self.orders: dict[str, dict[str, Any]] = {}
        self.tasks: dict[str, dict[str, Any]] = {}
        self.separation: collections.deque[tuple[float, float, str]] = collections.deque(maxlen=separation_points)
        self._separation = SeparationTracker()
        # |v|, |ω|, |a_x| (dv/dt between a robot's postures), |a_y| (v·ω) over their limits, the most of any robot
        # per simulated time: [t_s, v, ω, a_x, a_y] (1.0 is the limit)
        self.limits: collections.deque[list[float]] = collections.deque(maxlen=separation_points)
        self._limits_of: dict[str, tuple[float, float, float, float]] = {}
        self._prev_v: dict[str, tuple[float, float]] = {}

    def _robot(self, rid: str) -> dict[str, Any]:
        return self.robots.setdefault(rid, {"id": rid})

    def set_scenario(self, sc: Scenario) -> None:
        with self._lock:
            self.scenario = sc.model_dump(mode="json")
            for r in sc.robots:
                self._robot(r.id)
                lim = r.limits
                self._limits_of[r.id] = (lim.v_max_mps, lim.omega_max_radps, lim.a_x_max_mps2, lim.a_y_max_mps2)
            self._version += 1

    def set_clock(self, c: Clock) -> None:
        with self._lock:
            self.clock = _dump(c)
            self._version += 1

    def set_posture(self, p: Posture) -> None:
        with self._lock:
            self._robot(p.robot_id)["posture"] = _dump(p)
            sample = self._separation.update(p)
            if sample is not None:
                self.separation.append((round(sample.t_s, 3), round(sample.r_m, 4), sample.pair))
            self._note_limits(p)
            self._version += 1

    def _note_limits(self, p: Posture) -> None:
        lim = self._limits_of.get(p.robot_id)
        prev = self._prev_v.get(p.robot_id)
        self._prev_v[p.robot_id] = (p.t_s, p.v_mps)
        if lim is None or prev is None or p.t_s <= prev[0]:
            return
        a_x = (p.v_mps - prev[1]) / (p.t_s - prev[0])
        ratios = [abs(p.v_mps) / lim[0], abs(p.omega_radps) / lim[1], abs(a_x) / lim[2],
                  abs(p.v_mps * p.omega_radps) / lim[3]]
        t_s = round(p.t_s, 3)
        if self.limits and self.limits[-1][0] == t_s:
            last = self.limits[-1]
            last[1:] = [round(max(a, b), 3) for a, b in zip(last[1:], ratios, strict=True)]
        else:
            self.limits.append([t_s, *(round(r, 3) for r in ratios)])

    def set_path(self, m: PathMsg) -> None:
        with self._lock:
            self._robot(m.robot_id)["path"] = {"t0_s": m.t0_s, "dt_s": m.dt_s, "waypoints_m": m.waypoints_m,
                                               "task_id": m.task_id}
            self._version += 1

    def set_trajectory(self, m: TrajectoryMsg) -> None:
        with self._lock:
            self._robot(m.robot_id)["trajectory"] = {"t0_s": m.t0_s, "points_m": m.points_m}
            self._version += 1

    def set_prediction(self, m: PredictionMsg) -> None:
        with self._lock:
            self._robot(m.robot_id)["prediction"] = {"t0_s": m.t0_s, "states": m.states,
                                                     "status": m.solver_status, "solve_ms": m.solve_ms}
            self._version += 1

    def set_robot_state(self, m: RobotState) -> None:
        with self._lock:
            self._robot(m.robot_id)["state"] = _dump(m)
            self._version += 1

    def set_machine(self, m: MachineState) -> None:
        with self._lock:
            self.machines[m.machine_id] = _dump(m)
            self._version += 1

    def set_order(self, m: OrderState) -> None:
        with self._lock:
            self.orders[m.order_id] = _dump(m)
            self._version += 1

    def set_task(self, m: TaskRecord) -> None:
        with self._lock:
            self.tasks[m.task_id] = _dump(m)
            self._version += 1

    def drop(self, what: str, entity: str, leaf: str | None = None) -> None:
        """A delete: a robot's path/trajectory/prediction, or a task record."""
        with self._lock:
            if what == "task":
                self.tasks.pop(entity, None)
            elif what == "robot" and leaf is not None and entity in self.robots:
                self.robots[entity].pop(leaf, None)
            self._version += 1

    def to_json(self) -> bytes:
        """The page's ``/state.json`` (serialised once per change)."""
        with self._lock:
            if self._json_version != self._version:
                self._json = json.dumps({
                    "version": self._version, "scenario": self.scenario, "clock": self.clock,
                    "robots": self.robots, "machines": self.machines, "orders": self.orders, "tasks": self.tasks,
                    "separation": list(self.separation), "limits": list(self.limits),
                }, separators=(",", ":")).encode()
                self._json_version = self._version
            return self._json


@dataclass(frozen=True, kw_only=True)
class ViewSettings:
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT  # 0: a free port
    scenario_timeout_s: float = 3.0


class LiveView:
    """The page's server and the bus subscriptions feeding its ``ViewState`` (see the module docstring).

    Requires: an open bus; ``start``/``stop``/``run`` on its loop. Provides ``url`` once started."""

    def __init__(self, bus: MessageBus, *, settings: ViewSettings | None = None,
                 scenario: Scenario | None = None, sinks: Sequence[CellSink] = ()) -> None:
        self.bus = bus
        self.settings = settings or ViewSettings()
        self.state = ViewState()
        self.sinks = tuple(sinks)  # fed with every sample the page's state takes (e.g. a rerun recording)
        self._scenario = scenario
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._task: asyncio.Task[None] | None = None

    @property
    def url(self) -> str:
        if self._server is None:
            raise ViewError("the view is not started")
        host, port = self._server.server_address[:2]
        return f"http://{host!s}:{port}/"

    async def start(self) -> None:
        """Serve the page and follow the bus until ``stop``."""
        self._serve()
        if self._scenario is not None:
            self._apply(self.bus.keys.scenario(), self._scenario)
        subs = self._subscribe()
        self._task = asyncio.create_task(self._follow(subs), name="live view")
        if self._scenario is None:
            await self._fetch_scenario()
        log.info("live view on %s", self.url)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    async def run(self) -> None:
        """``start`` (unless started), then follow the bus until cancelled; stops on the way out."""
        if self._task is None:
            await self.start()
        try:
            assert self._task is not None
            await self._task
        finally:
            await self.stop()

    # --- the page's server ------------------------------------------------------------------------------------
    def _serve(self) -> None:
        state = self.state
        html = page().encode()

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                if path in ("/", "/index.html"):
                    self._send(200, "text/html; charset=utf-8", html)
                elif path == "/state.json":
                    self._send(200, "application/json", state.to_json())
                else:
                    self._send(404, "text/plain", b"not found\n")

            def _send(self, code: int, ctype: str, body: bytes) -> None:
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                    self.wfile.write(body)

            def log_message(self, format: str, *args: Any) -> None:
                log.debug("%s " + format, self.address_string(), *args)

        try:
            self._server = ThreadingHTTPServer((self.settings.host, self.settings.port), Handler)
        except OSError as err:
            raise ViewError(f"cannot serve the view on {self.settings.host}:{self.settings.port}: "
                            f"{err.strerror} (another view? pick one with --port)") from None
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, name="view http", daemon=True)
        self._thread.start()

    # --- the bus -----------------------------------------------------------------------------------------------
    def _subscribe(self) -> list[Subscription[Any]]:
        k = self.bus.keys
        b = self.bus
        # The page draws the latest of each key; a recording (a sink) keeps every posture and prediction.
        stream: Mode = "fifo" if self.sinks else "latest"
        return [
            b.subscribe(k.scenario(), mode="latest"),
            b.subscribe(k.clock(), mode="latest"),
            b.subscribe(k.all_robots("posture"), mode=stream),
            b.subscribe(k.all_robots("path"), mode=stream, include_deletes=True),
            b.subscribe(k.all_robots("trajectory"), mode=stream, include_deletes=True),
            b.subscribe(k.all_robots("prediction"), mode=stream, include_deletes=True),
            b.subscribe(k.all_states("robot"), mode="latest"),
            b.subscribe(k.all_states("machine"), mode="latest"),
            b.subscribe(k.all_states("order"), mode="latest"),
            b.subscribe(k.all_tasks(), mode="fifo", include_deletes=True),
        ]

    async def _fetch_scenario(self) -> None:
        """The scenario and the stored state from the blackboard (a view joining a running cell)."""
        from blackboard.client import Blackboard

        bb = Blackboard(self.bus)
        k = self.bus.keys
        try:
            got = await bb.get(k.scenario())
            if got is not None and got.value is not None:
                self._apply(got.key, got.value)
            for sel in (k.all_tasks(), k.all_states("order"), k.all_states("machine"), k.all_robots("posture"),
                        k.all_robots("path")):
                for r in (await bb.get_many(sel)).values():
                    if r.value is not None:
                        self._apply(r.key, r.value)
        except (BlackboardUnavailable, BusTimeout):
            log.info("no blackboard answered: the scenario will come from the bus when it is put")

    async def _follow(self, subs: Iterable[Subscription[Any]]) -> None:
        async with asyncio.TaskGroup() as tg:
            for sub in subs:
                tg.create_task(self._pump(sub))

    async def _pump(self, sub: Subscription[Any]) -> None:
        async for r in sub:
            self._apply(r.key, None if r.deleted else r.value)

    def _apply(self, key: str, v: BaseModel | None) -> None:
        keys = self.bus.keys
        if not apply_sample(self.state, keys, key, v):
            log.debug("view: %s not drawn (%s)", key, type(v).__name__)
            return
        for sink in self.sinks:
            apply_sample(sink, keys, key, v)


# --- CLI ----------------------------------------------------------------------------------------------------------
def _view(args: argparse.Namespace) -> int:
    from fabcore.scenario import load_scenario

    scenario = None if args.scenario is None else load_scenario(args.scenario)
    if args.from_recording is not None:
        return _convert(args.from_recording, args.rrd, scenario)
    from bus.bridge import Bus
    from bus.runtime import run_process
    from bus.session import bus_settings_from_args

    bus_settings = bus_settings_from_args(args, site=scenario.site if scenario else None)
    settings = ViewSettings(host=args.host, port=args.port)
    if args.rrd is not None:
        from deploy.rrd import import_rerun

        import_rerun()  # RerunMissing (exit 2, naming the extra) before any bus is joined

    async def main() -> int:
        sinks: list[CellSink] = []
        rrd = None
        if args.rrd is not None:
            from deploy.rrd import RerunSink

            rrd = RerunSink(args.rrd)
            sinks.append(rrd)
        try:
            async with Bus.open(bus_settings) as bus:
                view = LiveView(bus, settings=settings, scenario=scenario, sinks=sinks)
                await view.start()
                also = f"; recording it into {args.rrd} (open with `rerun {args.rrd}`)" if rrd is not None else ""
                print(f"live view of site {bus.keys.site}: {view.url}{also}  (Ctrl-C stops it)", flush=True)
                await view.run()
        finally:
            if rrd is not None:
                done = rrd.close()
                print(f"rerun recording {done.path}: {sum(done.logged.values())} samples, up to "
                      f"t = {done.end_s:.1f} s", flush=True)
        return 0

    return run_process(main, name="view")


def _convert(recording: Path, rrd: Path | None, scenario: Scenario | None) -> int:
    """``microfab view --recording FILE.mcap --rrd OUT.rrd``: no bus, no page."""
    from deploy.rrd import recording_to_rrd

    if rrd is None:
        raise ViewError("--recording converts a recording: give the rerun file to write with --rrd OUT.rrd")
    done = recording_to_rrd(recording, rrd, scenario=scenario)
    print(f"rerun recording {done.path}: {len(done.robots)} robots, {len(done.tasks)} tasks, "
          f"{sum(done.logged.values())} samples, up to t = {done.end_s:.1f} s (open with `rerun {done.path}`)")
    return 0


def build_subcommands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from bus.session import add_bus_arguments

    p = sub.add_parser(
        "view", help="a live view of the cell in the browser (floor, robots, paths, tasks, R_ij against δ)",
        description="Serve a live view of a cell on a local port: open the printed URL in a browser. It only reads "
        "the bus (works on a replay too). With --rrd it also writes what it sees as a rerun recording (the floor, "
        "robots, paths, NMPC predictions, task states and Gantt lanes, R_ij and the inputs against their limits, "
        "on simulated time; needs `pip install 'microfab[view]'`); with --recording it converts an MCAP recording "
        "(microfab run's run.mcap) into one, without a bus.",
        epilog="examples:\n  microfab view --connect tcp/127.0.0.1:7447\n"
        "  microfab view --connect tcp/127.0.0.1:7447 --site demo --port 8080\n"
        "  microfab view --connect tcp/ROUTER:7447 --host 0.0.0.0   # reachable from other hosts\n"
        "  microfab view --connect tcp/127.0.0.1:7447 --rrd cell.rrd   # and record it for rerun\n"
        "  microfab view --recording out/paper/run.mcap --rrd out/paper/run.rrd   # then: rerun out/paper/run.rrd",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--scenario", type=Path, default=None, help="scenario TOML (default: read it from the bus)")
    p.add_argument("--host", default="127.0.0.1", help="address the page is served on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port of the page (default {DEFAULT_PORT}; 0: any)")
    p.add_argument("--rrd", type=Path, default=None, metavar="OUT.rrd",
                   help="also write a rerun recording of what the view sees (until Ctrl-C)")
    p.add_argument("--recording", type=Path, default=None, dest="from_recording", metavar="FILE.mcap",
                   help="convert this MCAP recording into --rrd OUT.rrd and exit (no bus, no page)")
    p.set_defaults(func=_view, proc="view")


def page() -> str:
    """The page (``deploy/view.html``, package data), with its poll period."""
    from importlib.resources import files

    return files("deploy").joinpath("view.html").read_text(encoding="utf-8").replace("__POLL_MS__", str(POLL_MS))
