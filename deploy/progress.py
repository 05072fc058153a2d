"""What ``microfab run`` shows while the cell runs and when it is done.

Requires: rich (a core dependency), a bus to follow the robots' postures on. Provides:

- ``ProgressFrame``: one reading of the run — orders and tasks done against fixed totals (the tasks the orders
  will create: ``deploy.run``'s ``_tasks_total``), the simulated clock, wall time, real-time factor and the
  smallest robot-robot distance so far; ``line()`` is the plain progress line (the log line of a run whose
  stdout is not a terminal: CI, pipes), ``render()`` the live display's frame;
- ``ProgressDisplay``: on a terminal a rich live display (redrawn every ``LIVE_EVERY_S``, the agents' log lines
  scroll above it); otherwise ``line()`` logged every ``progress_every_s``, as before;
- ``SeparationWatch``: min R_ij over the run so far, from every posture (``deploy.view.SeparationTracker``);
- ``summary_table(metrics)`` / ``print_summary``: the run's summary as a rich table (verdict, makespan, orders,
  tasks, min separation against δ, contacts, limit violations, NMPC solve times, auctions, crashes, notes),
  rendered as plain text where stdout is not a terminal.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sys
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING, Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from bus.messages import Posture
from bus.protocol import MessageBus
from deploy.view import SeparationTracker

if TYPE_CHECKING:
    from deploy.metrics import Metrics

LIVE_EVERY_S = 1.0  # how often the live display reads the blackboard's task records
BAR_WIDTH = 40
PLAIN_WIDTH = 120  # the summary table's width in a log (stdout not a terminal)


@dataclass(frozen=True, kw_only=True)
class ProgressFrame:
    sim_s: float
    wall_s: float
    orders_done: int
    orders_total: int
    tasks_done: int
    tasks_total: int
    min_separation_m: float | None = None
    min_pair: str = ""
    delta_m: float | None = None

    @property
    def rtf(self) -> float:
        return self.sim_s / max(self.wall_s, 1e-9)

    def _separation(self) -> str:
        if self.min_separation_m is None:
            return "min R_ij -"
        delta = "" if self.delta_m is None else f", δ {self.delta_m:g} m"
        return f"min R_ij {self.min_separation_m:.3f} m ({self.min_pair}{delta})"

    def line(self) -> str:
        """The plain progress line (what a run without a terminal logs)."""
        return (f"t={self.sim_s:.1f} s sim, {self.wall_s:.1f} s wall (rtf {self.rtf:.1f}): orders "
                f"{self.orders_done}/{self.orders_total} done, tasks {self.tasks_done}/{self.tasks_total} done, "
                f"{self._separation()}")

    def render(self) -> Group:
        """The live display's frame: a bar for orders and one for tasks, and the clock line below them."""
        grid = Table.grid(padding=(0, 1))
        grid.add_column(style="bold")
        grid.add_column(width=BAR_WIDTH)
        grid.add_column(justify="right")
        for name, done, total in (("orders", self.orders_done, self.orders_total),
                                  ("tasks", self.tasks_done, self.tasks_total)):
            grid.add_row(name, ProgressBar(total=max(total, 1), completed=done, width=BAR_WIDTH),
                         f"{done}/{total} done")
        below = self.delta_m is not None and self.min_separation_m is not None and \
            self.min_separation_m < self.delta_m
        clock = Text(f"t = {self.sim_s:.1f} s simulated · {self.wall_s:.1f} s wall · rtf {self.rtf:.1f}x · ")
        clock.append(self._separation(), style="bold red" if below else "")
        return Group(grid, clock)


class SeparationWatch:
    """min R_ij over every posture so far (``deploy.view.SeparationTracker``), following the bus until ``stop``."""

    def __init__(self, bus: MessageBus) -> None:
        self.bus = bus
        self.min_m: float | None = None
        self.pair = ""
        self._tracker = SeparationTracker()
        self._task: asyncio.Task[None] | None = None

    def take(self, p: Posture) -> None:
        s = self._tracker.update(p)
        if s is not None and (self.min_m is None or s.r_m < self.min_m):
            self.min_m, self.pair = s.r_m, s.pair

    def start(self) -> None:
        self._task = asyncio.create_task(self._follow(), name="separation watch")

    async def _follow(self) -> None:
        async for r in self.bus.subscribe(self.bus.keys.all_robots("posture"), Posture, mode="fifo"):
            self.take(r.v)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None


class ProgressDisplay:
    """A rich live display on a terminal, else the plain line logged (see the module docstring). ``live``:
    force one or the other (default: whether ``console`` writes to a terminal)."""

    def __init__(self, log: logging.Logger, *, console: Console | None = None, live: bool | None = None,
                 progress_every_s: float = 5.0) -> None:
        self.log = log
        self.console = console or Console()
        self.live = self.console.is_terminal if live is None else live
        self.every_s = LIVE_EVERY_S if self.live else progress_every_s
        self._live: Live | None = None
        self._streams: list[tuple[logging.StreamHandler[Any], IO[str]]] = []

    def __enter__(self) -> ProgressDisplay:
        if self.live:
            self._live = Live(console=self.console, refresh_per_second=4, transient=False,
                              redirect_stdout=True, redirect_stderr=True)
            self._live.start()
            # The log handlers hold the stream they were made with: point them at the display's stderr proxy, so
            # that log lines scroll above the display instead of through it.
            for h in logging.getLogger().handlers:
                if isinstance(h, logging.StreamHandler) and h.stream is sys.__stderr__:
                    old = h.setStream(sys.stderr)
                    if old is not None:
                        self._streams.append((h, old))
        return self

    def show(self, frame: ProgressFrame) -> None:
        if self._live is not None:
            self._live.update(frame.render(), refresh=True)
        else:
            self.log.info("%s", frame.line())

    def __exit__(self, *exc: object) -> None:
        for h, stream in self._streams:
            h.setStream(stream)
        self._streams.clear()
        if self._live is not None:
            self._live.stop()
            self._live = None


class RunProgress:
    """``microfab run``'s progress: a ``ProgressDisplay`` and a ``SeparationWatch`` for the time the cell runs
    (``async with``), with the run's fixed totals. ``due(wall_s)``: time for the next frame (the caller then reads
    the task records and calls ``show``)."""

    def __init__(self, bus: MessageBus, log: logging.Logger, *, orders_total: int, tasks_total: int,
                 delta_m: float | None, progress_every_s: float, console: Console | None = None,
                 live: bool | None = None) -> None:
        self.display = ProgressDisplay(log, console=console, live=live, progress_every_s=progress_every_s)
        self.watch = SeparationWatch(bus)
        self.orders_total = orders_total
        self.tasks_total = tasks_total
        self.delta_m = delta_m
        self._last_wall_s = 0.0

    async def __aenter__(self) -> RunProgress:
        self.display.__enter__()
        self.watch.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.watch.stop()
        self.display.__exit__()

    def due(self, wall_s: float) -> bool:
        if wall_s - self._last_wall_s < self.display.every_s:
            return False
        self._last_wall_s = wall_s
        return True

    def show(self, *, sim_s: float, wall_s: float, orders_done: int, tasks_done: int, tasks_seen: int) -> None:
        """One frame; the task total is fixed (a re-routed task beyond it raises it to what exists)."""
        self.display.show(ProgressFrame(
            sim_s=sim_s, wall_s=wall_s, orders_done=orders_done, orders_total=self.orders_total,
            tasks_done=tasks_done, tasks_total=max(self.tasks_total, tasks_seen), min_separation_m=self.watch.min_m,
            min_pair=self.watch.pair, delta_m=self.delta_m))


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} ms"


def summary_table(metrics: Metrics) -> Table:
    """The run's summary (see the module docstring)."""
    ok = metrics.ok
    title = Text(f"microfab run {metrics.scenario_name or ''}: ", style="bold")
    title.append("OK" if ok else "NOT OK", style="bold green" if ok else "bold red")
    t = Table(title=title, show_header=False, title_justify="left", expand=False)
    t.add_column(style="bold", no_wrap=True)
    t.add_column(overflow="fold")
    for reason in metrics.verdict:
        t.add_row("not ok", Text(reason, style="red"))
    t.add_row("makespan", "-" if metrics.makespan_s is None else f"{metrics.makespan_s:.2f} s")
    done = sum(1 for o in metrics.orders.values() if o.status == "done")
    orders = [f"{done}/{len(metrics.orders)} done"]
    orders += [f"{oid} {o.status}" + (f" ({o.reason})" if o.reason else "")
               for oid, o in metrics.orders.items() if o.status != "done"]
    t.add_row("orders", "; ".join(orders))
    tk = metrics.tasks
    kinds = ", ".join(f"{kind} " + " ".join(f"{n} {st}" for st, n in sorted(by.items()))
                      for kind, by in sorted(tk.by_kind.items()))
    t.add_row("tasks", f"{tk.total} ({kinds})" + ("" if tk.awarded_once else f"; held by several: "
                                                                                f"{', '.join(tk.held_by_several)}"))
    sep = "-" if metrics.min_separation_m is None else f"{metrics.min_separation_m:.3f} m"
    delta = "" if metrics.delta_m is None else f" (δ {metrics.delta_m:g} m)"
    below = metrics.delta_m is not None and metrics.min_separation_m is not None and \
        metrics.min_separation_m < metrics.delta_m
    t.add_row("min separation", Text(sep + delta, style="red" if below else ""))
    t.add_row("contacts", Text(str(metrics.contacts.count), style="red" if metrics.contacts.count else ""))
    v = metrics.constraint_violations.total
    n_viol = v.v + v.omega + v.a_x + v.a_y
    t.add_row("limit violations", Text(f"v {v.v}, ω {v.omega}, a_x {v.a_x}, a_y {v.a_y}",
                                       style="red" if n_viol else ""))
    nm = metrics.nmpc_solve_time.overall
    t.add_row("NMPC solve time", f"p50 {_ms(nm.p50_ms)}, p95 {_ms(nm.p95_ms)}, max {_ms(nm.max_ms)} (n {nm.n}); "
              f"solver failures {metrics.solver_failures.steps}")
    au = metrics.auctions.wall_time
    t.add_row("auctions", f"p50 {_ms(au.p50_ms)}, p95 {_ms(au.p95_ms)} (n {au.n})")
    if metrics.processes.crashed:
        t.add_row("crashed", Text(", ".join(f"{k} ({c})" for k, c in metrics.processes.crashed.items()), style="red"))
    for n in metrics.notes:
        t.add_row("note", n)
    t.add_row("report", metrics.run_dir)
    return t


def print_summary(metrics: Metrics, console: Console | None = None) -> None:
    """The summary table on ``console`` (default stdout; where it is not a terminal, plain text ``PLAIN_WIDTH``
    wide rather than rich's 80 columns)."""
    con = console or Console()
    if console is None and not con.is_terminal:
        con = Console(width=PLAIN_WIDTH)
    con.print(summary_table(metrics))
