"""A warm fork server: the launcher's ``microfab`` children forked from one interpreter that has already
imported what every one of them imports (issue 14: a 42-process cell up in seconds, not minutes).

Why: each agent process spent ~0.25 s of CPU importing the same modules (zenoh, pydantic and the wire models,
the blackboard client, the scenario models) before doing anything of its own, and a robot as much again for
its own (casadi, the navigation stack); 42 processes on 2 cores are ~8 s of start-up in imports alone. The
server imports the common part once (``PRELOAD``: nothing of casadi or mujoco, so orders and machines still
import neither) and forks a child per request; the child runs ``deploy.cli.main`` with its argv, as
``python -m deploy.cli ...`` would.

Requires: Linux (``SOCK_SEQPACKET`` Unix sockets, ``PR_SET_PDEATHSIG``), the ``setproctitle`` package (a child's
``/proc/<pid>/cmdline`` and ``ps`` line read as the command it stands for). Provides:

- the server (``python -c SERVER_CODE FD``, or ``python -m deploy.forkserver FD`` by hand): single-threaded
  (no thread exists when it forks: numpy is imported with one BLAS thread), serves requests on the control
  socket ``FD``: each is one JSON datagram ``{"id", "argv", "env"}`` with the child's stdin, stdout and stderr
  as passed file descriptors; it answers ``{"id", "pid"}`` (or ``{"id", "error"}``), and ``{"exit": pid,
  "code": c}`` when a child ends (``c`` as ``asyncio``'s ``returncode``: negative for a signal). It exits when
  the control socket closes; its children get SIGTERM when it dies (``bus.runtime.die_with_parent``: their
  parent is the server).
- ``ForkServer`` (the launcher's side): ``start()``, ``spawn(argv, env) -> ForkedProcess`` and ``close()``.
  ``ForkedProcess`` has what the launcher uses of ``asyncio.subprocess.Process``: ``pid``, ``returncode``,
  ``stdout``/``stderr`` (``StreamReader``) and ``wait()``. Each child is in its own session (``setsid``), so
  ``os.killpg(pid, …)`` reaches it and what it starts, as before.

A child's exit is known only through the server; if the server itself is lost, every child it had is reported
ended with ``EXIT_CRASHED`` once it is gone from ``/proc`` or a zombie (they get SIGTERM from the server's death),
and the launcher falls back to exec for what it starts or restarts from then on.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import selectors
import signal
import socket
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger("microfab.forkserver")

#: What every ``microfab`` agent, plant, blackboard and router process imports anyway (no casadi, no mujoco).
PRELOAD: tuple[str, ...] = ("numpy", "zenoh", "pydantic", "deploy.cli", "agents.cli", "agents.base",
                            "blackboard.scenario", "bus.runtime")
#: One request or answer (a JSON datagram) is at most this long.
MAX_DATAGRAM = 1 << 20
READY = b'{"ready": true}'
#: How the launcher starts the server (``python -c SERVER_CODE FD``).
SERVER_CODE = "import sys; from deploy.forkserver import server_main; sys.exit(server_main(sys.argv[1:]))"


# --------------------------------------------------------------------------------------------- the server
def _serve(sock: socket.socket) -> int:
    for name in PRELOAD:
        __import__(name)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler (not SIG_IGN) so that the wakeup fd is written
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the launcher; it stops the children itself
    sel = selectors.DefaultSelector()
    sel.register(sock, selectors.EVENT_READ, "sock")
    sel.register(wake_r, selectors.EVENT_READ, "wake")
    sock.sendall(READY)
    while True:
        for key, _ in sel.select():
            if key.data == "wake":
                with contextlib.suppress(BlockingIOError):
                    while os.read(wake_r, 4096):
                        pass
                _reap(sock)
                continue
            try:
                msg, fds, _, _ = socket.recv_fds(sock, MAX_DATAGRAM, 3)
            except ConnectionError:
                msg, fds = b"", []
            if not msg:  # the launcher is gone
                return 0
            _fork_one(sock, msg, fds, (wake_r, wake_w))


def _reap(sock: socket.socket) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        with contextlib.suppress(OSError):
            sock.sendall(json.dumps({"exit": pid, "code": os.waitstatus_to_exitcode(status)}).encode())


def _fork_one(sock: socket.socket, msg: bytes, fds: list[int], own: tuple[int, int]) -> None:
    req: Any = None
    try:
        req = json.loads(msg)
        rid, argv, env = int(req["id"]), [str(a) for a in req["argv"]], {str(k): str(v) for k, v in req["env"].items()}
        if len(fds) != 3:
            raise ValueError(f"expected 3 file descriptors (stdin, stdout, stderr), got {len(fds)}")
    except (ValueError, KeyError, TypeError) as err:
        for fd in fds:
            os.close(fd)
        sock.sendall(json.dumps({"id": req.get("id", -1) if isinstance(req, dict) else -1,
                                 "error": f"bad request: {err}"}).encode())
        return
    server_pid = os.getpid()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        _child(argv, env, fds, [sock.fileno(), *own], server_pid)
    for fd in fds:
        os.close(fd)
    sock.sendall(json.dumps({"id": rid, "pid": pid}).encode())


def _child(argv: list[str], env: dict[str, str], fds: list[int], close: list[int], server_pid: int) -> None:
    from bus.runtime import EXIT_CRASHED, PARENT_PID_ENV

    code = EXIT_CRASHED
    try:
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGCHLD, signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        os.setsid()
        for i, fd in enumerate(fds):
            os.dup2(fd, i)
        for fd in {*fds, *close}:
            if fd > 2:
                with contextlib.suppress(OSError):
                    os.close(fd)
        import setproctitle

        # Before the environment changes: setproctitle takes the argv and environment strings' memory over (it
        # copies the environment away first) and finds none to take once the environment was changed.
        setproctitle.setproctitle(" ".join(argv))
        os.environ.clear()
        os.environ.update(env)
        if PARENT_PID_ENV in env:  # the parent whose death stops me is the server (bus.runtime.die_with_parent;
            os.environ[PARENT_PID_ENV] = str(server_pid)  # not getppid(): the server may be gone already)
        from deploy.cli import main

        sys.argv = ["microfab", *argv[3:]]
        code = main(argv[3:])
    except SystemExit as exc:  # argparse's usage errors and --help
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # whatever happens, the child must not return into the server's loop
        traceback.print_exc()
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def server_main(args: Sequence[str]) -> int:
    if len(args) != 1:
        print("usage: python -m deploy.forkserver CONTROL_FD", file=sys.stderr)
        return 2
    from bus.runtime import die_with_parent

    die_with_parent()
    sock = socket.socket(fileno=int(args[0]))
    try:
        return _serve(sock)
    finally:
        sock.close()


# ------------------------------------------------------------------------------------------ the launcher's side
def forkable(argv: Sequence[str]) -> bool:
    """Whether ``argv`` is a ``microfab`` command this interpreter would run (``python -m deploy.cli ...``)."""
    return len(argv) >= 3 and argv[0] == sys.executable and argv[1] == "-m" and argv[2] == "deploy.cli"


class ForkedProcess:
    """A child of the fork server, as much of ``asyncio.subprocess.Process`` as the launcher uses."""

    def __init__(self, pid: int, stdout: asyncio.StreamReader, stderr: asyncio.StreamReader) -> None:
        self.pid = pid
        self.stdout = stdout
        self.stderr = stderr
        self.returncode: int | None = None
        self._done = asyncio.get_running_loop().create_future()

    def _ended(self, code: int) -> None:
        if self.returncode is None:
            self.returncode = code
            if not self._done.done():
                self._done.set_result(code)

    async def wait(self) -> int:
        return await asyncio.shield(self._done)


class ForkServer:
    """The launcher's handle on one fork server process (see the module docstring)."""

    def __init__(self) -> None:
        self._sock: socket.socket | None = None
        self._proc: asyncio.subprocess.Process | None = None
        self._replies: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._children: dict[int, ForkedProcess] = {}
        self._early_exits: dict[int, int] = {}
        self._next_id = 0
        self._reaper: asyncio.Task[None] | None = None
        self.alive = False

    async def start(self, *, env: dict[str, str], timeout_s: float = 60.0) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            # One BLAS thread: the server must have no thread but its own when it forks.
            self._proc = await asyncio.create_subprocess_exec(
                # NOTE: -c, not -m: setproctitle finds no argv to rewrite in an interpreter started with -m.
                sys.executable, "-c", SERVER_CODE, str(theirs.fileno()), pass_fds=[theirs.fileno()],
                stdin=asyncio.subprocess.DEVNULL, start_new_session=True,
                env={**env, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
        finally:
            theirs.close()
        ours.setblocking(False)
        self._sock = ours
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(timeout_s):
                first = await loop.sock_recv(ours, MAX_DATAGRAM)
        except TimeoutError:
            await self.close()
            raise OSError(f"the fork server did not come up within {timeout_s} s") from None
        if first != READY:
            await self.close()
            raise OSError(f"the fork server did not come up (it said {first!r})")
        self.alive = True
        loop.add_reader(ours.fileno(), self._on_readable)
        log.info("fork server up (pid %d)", self._proc.pid)

    def _on_readable(self) -> None:
        assert self._sock is not None
        while True:
            try:
                data = self._sock.recv(MAX_DATAGRAM)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if not data:
                self._lost()
                return
            msg = json.loads(data)
            if "exit" in msg:
                pid, code = int(msg["exit"]), int(msg["code"])
                child = self._children.pop(pid, None)
                if child is None:
                    self._early_exits[pid] = code
                else:
                    child._ended(code)
            else:
                fut = self._replies.pop(int(msg["id"]), None)
                if fut is not None and not fut.done():
                    fut.set_result(msg)

    def _lost(self) -> None:
        """The server is gone: its children got SIGTERM; report each ended once it has left ``/proc``."""
        if not self.alive:
            return
        self.alive = False
        log.error("the fork server is gone: its children are stopping; starting processes by exec from now on")
        loop = asyncio.get_running_loop()
        if self._sock is not None:
            loop.remove_reader(self._sock.fileno())
        for fut in self._replies.values():
            if not fut.done():
                fut.set_exception(OSError("the fork server is gone"))
        self._replies.clear()
        children, self._children = self._children, {}

        async def reap() -> None:
            from bus.runtime import EXIT_CRASHED

            while children:
                for pid in [p for p in children if _gone(p)]:
                    children.pop(pid)._ended(EXIT_CRASHED)
                await asyncio.sleep(0.2)

        self._reaper = loop.create_task(reap())

    async def spawn(self, argv: Sequence[str], env: dict[str, str]) -> ForkedProcess:
        """Fork ``argv`` (a ``forkable`` one) with ``env`` as its whole environment; its output on two pipes."""
        if self._sock is None or not self.alive:
            raise OSError("the fork server is not running")
        loop = asyncio.get_running_loop()
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        null = os.open(os.devnull, os.O_RDONLY)
        rid = self._next_id = self._next_id + 1
        fut: asyncio.Future[dict[str, Any]] = loop.create_future()
        self._replies[rid] = fut
        try:
            req = json.dumps({"id": rid, "argv": list(argv), "env": env}).encode()
            socket.send_fds(self._sock, [req], [null, out_w, err_w])
        except OSError:
            self._replies.pop(rid, None)
            for fd in (out_r, err_r):
                os.close(fd)
            raise
        finally:
            for fd in (null, out_w, err_w):
                os.close(fd)
        try:
            reply = await fut
        except BaseException:
            for fd in (out_r, err_r):
                os.close(fd)
            raise
        if "pid" not in reply:
            for fd in (out_r, err_r):
                os.close(fd)
            raise OSError(f"the fork server refused {argv[3:4]}: {reply.get('error')}")
        pid = int(reply["pid"])
        stdout, stderr = await _reader(out_r), await _reader(err_r)
        child = ForkedProcess(pid, stdout, stderr)
        if pid in self._early_exits:
            child._ended(self._early_exits.pop(pid))
        else:
            self._children[pid] = child
        return child

    async def close(self) -> None:
        """Close the control socket (the server exits) and wait for the server."""
        self.alive = False
        if self._sock is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None
        if self._proc is not None and self._proc.returncode is None:
            try:
                async with asyncio.timeout(5.0):
                    await self._proc.wait()
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    self._proc.kill()
                await self._proc.wait()


def _gone(pid: int) -> bool:
    """Exited: not in ``/proc``, or a zombie (an orphan's new parent need not reap it: pid 1 of a container)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True


async def _reader(fd: int) -> asyncio.StreamReader:
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), os.fdopen(fd, "rb", 0))
    return reader


if __name__ == "__main__":
    sys.exit(server_main(sys.argv[1:]))
