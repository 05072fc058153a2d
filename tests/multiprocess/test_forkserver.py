"""The launcher's fork server (deploy/forkserver.py) with real processes: a forked child runs the command it
stands for, shows it as its command line, reports its exit code (a signal as a negative one), is restarted
after a crash, and is reported ended when the server itself is lost."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys
from pathlib import Path

import pytest

from bus.runtime import EXIT_CRASHED, PARENT_PID_ENV
from deploy.forkserver import ForkServer, forkable
from deploy.launcher import Launcher, ProcSpec, argv_of_pid, cell_processes, python_module_argv
from tests.conftest import REPO

pytestmark = pytest.mark.multiprocess

PAPER = str(REPO / "scenarios" / "paper.toml")


async def _drain(stream: asyncio.StreamReader | None) -> str:
    assert stream is not None
    return (await stream.read()).decode()


def test_a_forked_child_runs_its_command_and_reports_its_exit() -> None:
    async def main() -> None:
        forks = ForkServer()
        await forks.start(env=dict(os.environ))
        try:
            ok_argv = python_module_argv("scenario", "check", PAPER)
            assert forkable(ok_argv) and not forkable(["sh", "-c", "true"])
            ok = await forks.spawn(ok_argv, dict(os.environ))
            out, err = await asyncio.gather(_drain(ok.stdout), _drain(ok.stderr))
            assert await ok.wait() == 0, err
            assert "paper" in out + err
            bad = await forks.spawn(python_module_argv("scenario", "check", "/nonexistent.toml"), dict(os.environ))
            _, err = await asyncio.gather(_drain(bad.stdout), _drain(bad.stderr))
            assert await bad.wait() == 2, err  # the CLI's exit code for a bad scenario file, not a crash
            usage = await forks.spawn(python_module_argv("no-such-command"), dict(os.environ))
            await asyncio.gather(_drain(usage.stdout), _drain(usage.stderr))
            assert await usage.wait() == 2  # argparse's SystemExit becomes the exit code
        finally:
            await forks.close()

    asyncio.run(main())


def test_a_forked_child_is_titled_killed_and_restarted_by_the_launcher() -> None:
    async def main() -> None:
        lines: list[str] = []
        launcher = Launcher(None, sink=lines.append, fork_server=True)
        # A router: a long-running microfab process that needs nothing else.
        spec = ProcSpec(name="router", argv=python_module_argv("router", "--listen", "tcp/127.0.0.1:0"),
                        max_restarts=1, restart_delay_s=0.1)
        try:
            run = await launcher.start(spec)
            first = run.proc.pid
            assert int(Path(f"/proc/{first}/stat").read_text().rsplit(")", 1)[1].split()[1]) != os.getpid()
            for _ in range(100):  # the title is set first thing in the child
                args = argv_of_pid(first)
                if args and "router" in args:
                    break
                await asyncio.sleep(0.05)
            assert argv_of_pid(first) == [sys.executable, "-m", "deploy.cli", "router", "--listen", "tcp/127.0.0.1:0"]
            assert cell_processes(os.getpid()) == {"router": first}  # a grandchild, found through the server
            os.kill(first, signal.SIGKILL)
            assert await asyncio.wait_for(run.proc.wait(), 10.0) == -signal.SIGKILL
            assert await launcher.revive() == ["router"]
            assert run.proc.pid != first and run.proc.returncode is None
        finally:
            await launcher.stop()
        assert run.proc.returncode is not None

    asyncio.run(main())


def test_children_are_reported_ended_when_the_server_is_lost() -> None:
    async def main() -> None:
        env = {**os.environ, PARENT_PID_ENV: str(os.getpid())}  # as the launcher starts them
        forks = ForkServer()
        await forks.start(env=env)
        child = await forks.spawn(python_module_argv("router", "--listen", "tcp/127.0.0.1:0"), env)
        assert forks._proc is not None
        try:
            os.kill(forks._proc.pid, signal.SIGKILL)  # the child gets SIGTERM from its parent's death
            assert await asyncio.wait_for(child.wait(), 20.0) == EXIT_CRASHED
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.pid, signal.SIGKILL)
        assert not forks.alive
        with pytest.raises(OSError, match="not running"):
            await forks.spawn(python_module_argv("router"), dict(os.environ))
        await forks.close()

    asyncio.run(main())
