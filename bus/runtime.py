"""Process lifecycle shared by every microfab process (router, blackboard, plant, agents).

Requires: a coroutine ``main()`` that opens its bus with ``async with Bus.open(...)`` (which
closes the zenoh session on every exit path). Provides ``run_process``: logging set up
once, SIGINT/SIGTERM cancel ``main`` cleanly, an uncaught exception is logged with its
traceback and turns into exit code 70 (``EXIT_CRASHED``: a supervisor may restart it) — after
the session was closed, so the process never hangs in zenoh's thread shutdown and its liveliness token vanishes at once
(zenoh-python #434).
"""

from __future__ import annotations

import asyncio
import contextlib
import faulthandler
import logging
import os
import signal
import sys
import threading
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, TypeVar

from fabcore.errors import MicrofabError

T = TypeVar("T")

# Cancel-safe waits: microfab code waits with ``async with asyncio.timeout(...)``, never with
# ``asyncio.wait_for``. On Python 3.11, ``wait_for`` loses a cancellation that arrives while the
# awaited thing completes (CPython gh-86296, fixed in 3.12): a plant woken by a robot's drop in the
# same instant as its SIGTERM went on ticking until the stop watchdog killed it.

STOP_WATCHDOG_S = 4.0
EXIT_OK = 0
EXIT_FAILED = 1  # a domain outcome (an order failed, a run was not ok): restarting would not help
EXIT_USAGE = 2
EXIT_CRASHED = 70  # an uncaught error (EX_SOFTWARE): a supervisor may restart the process
PARENT_PID_ENV = "MICROFAB_PARENT_PID"


def die_with_parent() -> None:
    """If started by a launcher (``MICROFAB_PARENT_PID`` in the environment), get SIGTERM when it dies
    (Linux ``PR_SET_PDEATHSIG``), set here in the process itself: a launcher spawns without ``preexec_fn``,
    which can deadlock a threaded parent between fork and exec. If the launcher is already gone, exit."""
    want = os.environ.get(PARENT_PID_ENV)
    if not want or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    if str(os.getppid()) != want:  # the parent died before the prctl took effect
        os._exit(EXIT_FAILED)


def _hard_exit(loop: asyncio.AbstractEventLoop | None = None, after_s: float = STOP_WATCHDOG_S) -> None:
    log = logging.getLogger("microfab.process")
    log.error("still running %.0f s after a stop signal: exiting hard; where every thread was:", after_s)
    with contextlib.suppress(Exception):
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    if loop is not None:  # and what every task still waits in (read from this thread: best effort)
        with contextlib.suppress(Exception):
            for t in list(asyncio.all_tasks(loop)):
                t.print_stack(file=sys.stderr)
    sys.stderr.flush()
    os._exit(EXIT_FAILED)


def setup_logging(name: str, *, level: str = "INFO") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
        force=True,
    )


def run_loop(coro: Coroutine[Any, Any, T]) -> T:
    """Run ``coro`` on uvloop where available (its cross-thread wake-up, which every zenoh
    sample takes through ``call_soon_threadsafe``, is about twice as fast as asyncio's: see
    bench/bus.py), else on the standard asyncio loop."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return uvloop.run(coro)


def run_process(main: Callable[[], Awaitable[int | None]], *, name: str, stop_watchdog_s: float = STOP_WATCHDOG_S,
                exit_on_signal: int = EXIT_OK) -> int:
    """Run ``main`` in a fresh event loop; return the process exit code: ``main``'s, ``exit_on_signal`` when a
    signal stopped it, ``EXIT_CRASHED`` for an uncaught error (a ``MicrofabError`` is logged in one line).
    ``stop_watchdog_s``: after a stop signal the process exits hard this much later whatever it is doing."""
    log = logging.getLogger("microfab.process")
    die_with_parent()

    async def guarded() -> int:
        task = asyncio.current_task()
        loop = asyncio.get_running_loop()
        assert task is not None
        def on_signal() -> None:
            task.cancel()
            # A process must stop when told to, even if a zenoh call in its shutdown path hangs.
            watchdog = threading.Timer(stop_watchdog_s, _hard_exit, args=(loop, stop_watchdog_s))
            watchdog.daemon = True
            watchdog.start()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal)
        try:
            code = await main()
            return EXIT_OK if code is None else code
        except asyncio.CancelledError:
            log.info("%s: stopped by signal", name)
            return exit_on_signal
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    try:
        return run_loop(guarded())
    except MicrofabError as err:
        log.error("%s failed: %s", name, err)
        return EXIT_CRASHED
    except Exception:
        log.exception("%s crashed with an uncaught exception", name)
        return EXIT_CRASHED
