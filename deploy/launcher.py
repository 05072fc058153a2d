"""Start a set of processes, prefix their logs, wait for readiness, stop them all together.

Requires: process specs (argv + the liveliness key that says "ready") and a bus to watch
liveliness on. Provides ``Launcher``:

- ``start(spec)`` spawns a process in its own process group, forwards its stdout/stderr
  line by line prefixed with ``[name]``, and waits until its liveliness token appears
  (never by sleeping) — or fails with ``LaunchError`` naming it if it exits first or
  the token does not appear in time;
- ``watch()`` returns when a process exits (a ``LaunchError`` naming it if it failed, or
  if a process marked ``essential`` stopped at all);
- ``revive()`` restarts, with the same argv (so the same id), every process that crashed — killed by a
  signal or exited with ``EXIT_CRASHED`` — while its ``ProcSpec.max_restarts`` allows (a process that
  exits 0 or with a domain failure, 1, is not restarted), after ``restart_delay_s``;
- ``stop()`` sends SIGTERM to every process group in reverse start order, waits, then
  SIGKILLs what is left.

``Launcher(..., secure=DIR)`` (``microfab run --secure DIR``) adds ``--secure DIR`` to the argv of every
child whose spec takes bus flags (``ProcSpec.bus_flags``, true by default: every ``microfab`` subcommand
that joins the bus): each child then authenticates with its own credential from DIR (its kind and id pick
it, see ``bus.session.identity_from_args``).

Children are spawned without ``preexec_fn`` (a fork of a threaded process may deadlock before exec): each
child asks for SIGTERM on the launcher's death itself (``bus.runtime.die_with_parent``).

``Launcher(..., fork_server=True)`` (``microfab run``) forks every ``python -m deploy.cli ...`` child from a warm
fork server instead (deploy/forkserver.py: the imports every agent shares are done once), falling back to exec if
the server cannot start or is lost. A forked child is a grandchild of the launcher, titled with the command line
it stands for: ``cell_processes`` finds the cell's processes either way.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from bus.protocol import MessageBus
from bus.runtime import EXIT_CRASHED, PARENT_PID_ENV
from deploy.forkserver import ForkServer, forkable
from fabcore.errors import BusTimeout, LaunchError

log = logging.getLogger("microfab.launcher")


@dataclass(frozen=True, kw_only=True)
class ProcSpec:
    name: str
    argv: Sequence[str]
    ready_key: str | None = None
    ready_timeout_s: float = 60.0
    essential: bool = True
    infrastructure: bool = False  # router, blackboard: stopped last, after everything that uses them
    env: dict[str, str] = field(default_factory=dict)
    max_restarts: int = 0  # restarts after a crash (0: a crash is final)
    restart_delay_s: float = 1.0
    bus_flags: bool = True  # a microfab subcommand that takes the bus flags (--secure is added to it)


def python_module_argv(*args: str) -> list[str]:
    """argv that runs the microfab CLI with this interpreter (works without the console script)."""
    return [sys.executable, "-m", "deploy.cli", *args]


class ChildProcess(Protocol):
    """What the launcher uses of a child: an ``asyncio.subprocess.Process`` or a ``forkserver.ForkedProcess``."""

    @property
    def pid(self) -> int: ...
    @property
    def returncode(self) -> int | None: ...
    @property
    def stdout(self) -> asyncio.StreamReader | None: ...
    @property
    def stderr(self) -> asyncio.StreamReader | None: ...
    async def wait(self) -> int: ...


def argv_of_pid(pid: int) -> list[str] | None:
    """A process's command line as words: from ``/proc/<pid>/cmdline``, NUL-separated for an exec'd process, one
    title with spaces for a forked one (``setproctitle``); None if it is gone."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    return " ".join(a.decode(errors="replace") for a in raw.split(b"\0") if a).split()


def descendants(root: int) -> list[int]:
    """Every live process below ``root`` (children, their children, ...), from ``/proc``."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [root]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return sorted(out)


def cell_processes(root: int) -> dict[str, int]:
    """The ``microfab`` processes below ``root`` (a ``microfab run``) by role: 'plant', 'router', 'blackboard',
    'robot R1', 'order O1', ... (exec'd or forked alike)."""
    roles = {}
    for c in descendants(root):
        args = argv_of_pid(c)
        if not args or "deploy.cli" not in args[:-1]:
            continue
        role = args[args.index("deploy.cli") + 1]
        roles[f"{role} {args[args.index('--id') + 1]}" if "--id" in args[:-1] else role] = c
    return roles


@dataclass
class Running:
    spec: ProcSpec
    proc: ChildProcess
    pumps: list[asyncio.Task[None]]
    restarts: int = 0
    exits: list[int] = field(default_factory=list)  # exit codes of the earlier, crashed incarnations

    @property
    def crashed(self) -> bool:
        code = self.proc.returncode
        return code is not None and (code < 0 or code == EXIT_CRASHED)


class Launcher:
    def __init__(self, bus: MessageBus | None, *, sink: Callable[[str], None] | None = None,
                 secure: Path | None = None, fork_server: bool = False) -> None:
        self.bus = bus
        self.secure = secure
        self._forks: ForkServer | None = ForkServer() if fork_server else None
        self._forks_tried = False
        self.sink = sink or (lambda line: print(line, file=sys.stderr, flush=True))
        self.running: list[Running] = []
        self._stopping = False

    async def _pump(self, name: str, stream: asyncio.StreamReader) -> None:
        while True:
            line = await stream.readline()
            if not line:
                return
            self.sink(f"[{name}] {line.decode(errors='replace').rstrip()}")

    def argv_of(self, spec: ProcSpec) -> list[str]:
        """The argv ``spec`` is started with: its own, plus ``--secure DIR`` in a secure launch."""
        argv = list(spec.argv)
        if self.secure is not None and spec.bus_flags and "--secure" not in argv:
            argv += ["--secure", str(self.secure)]
        return argv

    async def _fork_server(self) -> ForkServer | None:
        """The fork server, started on first use; None without one (or if it could not start or was lost)."""
        forks = self._forks
        if forks is None:
            return None
        if not self._forks_tried:
            self._forks_tried = True
            try:
                await forks.start(env={**os.environ, PARENT_PID_ENV: str(os.getpid())})
            except OSError as err:
                log.warning("no fork server (%s): starting every process by exec", err)
        return forks if forks.alive else None

    async def _spawn(self, spec: ProcSpec) -> tuple[ChildProcess, list[asyncio.Task[None]]]:
        env = {**os.environ, **spec.env, PARENT_PID_ENV: str(os.getpid())}
        argv = self.argv_of(spec)
        forks = await self._fork_server() if forkable(argv) else None
        proc: ChildProcess | None = None
        if forks is not None:
            try:
                proc = await forks.spawn(argv, env)
            except OSError as err:
                log.warning("%s: fork server: %s; starting it by exec", spec.name, err)
        if proc is None:
            proc = await asyncio.create_subprocess_exec(
                *argv,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
                start_new_session=True,
                env=env,
            )
        assert proc.stdout is not None and proc.stderr is not None
        pumps = [
            asyncio.create_task(self._pump(spec.name, proc.stdout)),
            asyncio.create_task(self._pump(spec.name, proc.stderr)),
        ]
        log.info("started %s (pid %d)", spec.name, proc.pid)
        return proc, pumps

    async def start(self, spec: ProcSpec) -> Running:
        proc, pumps = await self._spawn(spec)
        run = Running(spec, proc, pumps)
        self.running.append(run)
        if spec.ready_key is not None:
            await self._wait_ready(run)
        return run

    async def revive(self) -> list[str]:
        """Restart every crashed process its policy allows (see the module docstring); their names."""
        revived = []
        for run in self.running:
            if self._stopping or not run.crashed or run.restarts >= run.spec.max_restarts:
                continue
            code = run.proc.returncode
            assert code is not None
            run.exits.append(code)
            run.restarts += 1
            log.warning("%s crashed (exit code %d): restarting it (%d of %d)", run.spec.name, code, run.restarts,
                        run.spec.max_restarts)
            await asyncio.sleep(run.spec.restart_delay_s)
            run.proc, run.pumps = await self._spawn(run.spec)
            revived.append(run.spec.name)
        return revived

    async def _wait_ready(self, run: Running) -> None:
        assert self.bus is not None, "readiness by liveliness needs a bus"
        assert run.spec.ready_key is not None
        ready = asyncio.create_task(
            self.bus.wait_alive([run.spec.ready_key], timeout_s=run.spec.ready_timeout_s)
        )
        exited = asyncio.create_task(run.proc.wait())
        done, _ = await asyncio.wait({ready, exited}, return_when=asyncio.FIRST_COMPLETED)
        if ready in done:
            exited.cancel()
            try:
                ready.result()
            except BusTimeout:
                raise LaunchError(
                    f"{run.spec.name} did not become ready within {run.spec.ready_timeout_s} s "
                    f"(no liveliness token {run.spec.ready_key})"
                ) from None
            log.info("%s is ready", run.spec.name)
            return
        ready.cancel()
        raise LaunchError(f"{run.spec.name} exited with code {run.proc.returncode} before it was ready")

    async def watch(self) -> None:
        """Return when any process exits; raise LaunchError naming it if that is a failure."""
        if not self.running:
            return
        waits = {asyncio.create_task(r.proc.wait()): r for r in self.running}
        try:
            done, _ = await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in waits:
                t.cancel()
        run = waits[next(iter(done))]
        code = run.proc.returncode
        if code != 0 or run.spec.essential:
            raise LaunchError(f"process {run.spec.name} exited with code {code}")

    async def wait_for(self, name: str) -> int:
        for r in self.running:
            if r.spec.name == name:
                return await r.proc.wait()
        raise LaunchError(f"no process named {name!r}")

    def failed(self) -> list[tuple[str, int]]:
        out = [(r.spec.name, c) for r in self.running for c in r.exits]
        return out + [(r.spec.name, r.proc.returncode) for r in self.running
                      if r.proc.returncode not in (None, 0, -signal.SIGTERM)]

    async def stop(self, *, grace_s: float = 5.0) -> None:
        """SIGTERM everything but the infrastructure at once (one shared deadline), then the infrastructure
        in reverse start order: a process stopping still has its router and blackboard (a blocking put to a
        router that is already gone would hang it). SIGKILL whatever outlives its grace period."""
        self._stopping = True
        users = [r for r in self.running if not r.spec.infrastructure]
        infra = [r for r in reversed(self.running) if r.spec.infrastructure]
        await self._stop_group(users, grace_s)
        for r in infra:
            await self._stop_group([r], grace_s)
        if self._forks is not None:
            await self._forks.close()
        for run in self.running:
            for p in run.pumps:
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(2.0):
                        await p

    async def _stop_group(self, group: list[Running], grace_s: float) -> None:
        for run in group:
            if run.proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(run.proc.pid, signal.SIGTERM)
        waits = [asyncio.ensure_future(r.proc.wait()) for r in group]
        if waits:
            await asyncio.wait(waits, timeout=grace_s)
        for run in group:
            if run.proc.returncode is None:
                log.warning("%s ignored SIGTERM for %.1f s; killing it", run.spec.name, grace_s)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(run.proc.pid, signal.SIGKILL)
                await run.proc.wait()
