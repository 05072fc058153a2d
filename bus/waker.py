"""Hand work from zenoh's threads to the event loop, waking the loop with the GIL released.

Requires: a running event loop that supports ``add_reader`` (uvloop, asyncio's selector loops).
Provides ``LoopWaker.call_soon(fn, *args)``, a drop-in for ``loop.call_soon_threadsafe``
from foreign threads.

Why not ``call_soon_threadsafe``: it wakes the loop while the calling zenoh thread still holds
the GIL, so the woken loop thread immediately blocks on the GIL and must be woken a second
time when the callback returns; on a VM each wake of a sleeping thread costs tens of
microseconds. Here the callback queues its work first and its last act is a write to an
eventfd (a pipe where there is none) done by ``os.write``/``os.eventfd_write``, which release
the GIL for the syscall: by the time the loop thread runs, the GIL is free. A burst of calls
costs one wake-up (the fd is written only when no wake-up is pending).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import os
from collections.abc import Callable
from typing import Any

log = logging.getLogger("microfab.bus")


class LoopWaker:
    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._ready: collections.deque[tuple[Callable[..., Any], tuple[Any, ...]]] = collections.deque()
        self._armed = False
        self._closed = False
        self.wakeups = 0  # times the loop was woken (a burst of calls shares one)
        if hasattr(os, "eventfd"):
            self._rfd = self._wfd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        else:  # not Linux
            self._rfd, self._wfd = os.pipe()
            os.set_blocking(self._rfd, False)
            os.set_blocking(self._wfd, False)
        try:
            loop.add_reader(self._rfd, self._run)
            self._use_fd = True
        except NotImplementedError:  # a loop without add_reader (Windows' proactor): plain hand-over
            self._use_fd = False

    def call_soon(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop soon. Safe from any thread; a no-op once closed."""
        if self._closed:
            return
        if not self._use_fd:
            with contextlib.suppress(RuntimeError):  # the loop is closed
                self._loop.call_soon_threadsafe(fn, *args)
            return
        self._ready.append((fn, args))
        if not self._armed:
            self._armed = True
            try:
                if self._rfd == self._wfd:
                    os.eventfd_write(self._wfd, 1)
                else:
                    os.write(self._wfd, b"\0")
            except BlockingIOError:  # the pipe is full: a wake-up is pending anyway
                pass
            except OSError:  # closed under us at shutdown
                pass

    def _run(self) -> None:
        # Order matters. Consume the fd's wake-ups first, then disarm, then take what is queued:
        # a call that saw the flag still armed queued its work before we disarmed, so we take it;
        # a call after the disarm writes the fd again. (Disarming before reading the fd would let
        # the read swallow a fresh wake-up while the flag stays set: a lost wake-up.)
        with contextlib.suppress(BlockingIOError):
            if self._rfd == self._wfd:
                os.eventfd_read(self._rfd)
            else:
                while os.read(self._rfd, 4096):
                    pass
        self._armed = False
        self.wakeups += 1
        ready = self._ready
        for _ in range(len(ready)):  # what was queued so far; later calls re-armed the fd
            fn, args = ready.popleft()
            try:
                fn(*args)
            except Exception:
                log.exception("callback %r handed over from a zenoh thread failed", fn)

    def close(self) -> None:
        """Stop waking the loop. Call after the zenoh session is closed (no more callbacks)."""
        if self._closed:
            return
        self._closed = True
        if self._use_fd:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._rfd)
        self._ready.clear()
        for fd in {self._rfd, self._wfd}:
            with contextlib.suppress(OSError):
                os.close(fd)
