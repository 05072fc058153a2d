"""The command line as a user meets it: a process pointed at a port where no router listens exits, in one line,
within the stated time (deploy/cli.py's ROUTER_WAIT_S), and Ctrl-C meanwhile dumps no stack."""

from __future__ import annotations

import signal
import subprocess
import time

import pytest

from deploy.cli import ROUTER_WAIT_S
from tests.conftest import REPO, cli_argv, free_port

pytestmark = pytest.mark.multiprocess

#: Interpreter start and imports on 2 loaded cores, on top of the stated wait.
START_UP_S = 20.0


def _no_router_argv(port: int) -> list[str]:
    return cli_argv("robot", "--id", "R1", "--scenario", "scenarios/paper.toml", "--connect",
                    f"tcp/127.0.0.1:{port}")


@pytest.mark.timeout(120)
def test_no_router_exits_1_in_one_line_within_the_stated_time() -> None:
    port = free_port()
    t0 = time.monotonic()
    out = subprocess.run(_no_router_argv(port), cwd=REPO, capture_output=True, text=True,
                         timeout=ROUTER_WAIT_S + START_UP_S)
    took_s = time.monotonic() - t0
    assert out.returncode == 1, (out.returncode, out.stderr)
    assert out.stderr.strip() == (f"microfab robot: no zenoh router at tcp/127.0.0.1:{port} (nothing answered within "
                                  f"{ROUTER_WAIT_S:g} s): start one with `microfab router --listen "
                                  f"tcp/127.0.0.1:{port}`"), out.stderr
    assert took_s >= ROUTER_WAIT_S  # it did wait the stated time for a router to come up
    assert out.stdout == ""


def _communicate(proc: subprocess.Popen[str], timeout_s: float) -> str:
    """The process's stderr once it exited; killed (and its pipes closed) if it does not exit within
    ``timeout_s``, so that a failure here leaves nothing running into the next test."""
    try:
        return proc.communicate(timeout=timeout_s)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        _, stderr = proc.communicate(timeout=30)
        raise AssertionError(f"still running {timeout_s} s after SIGINT; stderr: {stderr[-2000:]}") from None


@pytest.mark.timeout(120)
def test_ctrl_c_while_waiting_for_a_router_dumps_no_stack() -> None:
    proc = subprocess.Popen([*_no_router_argv(free_port()), "--router-wait-s", "60"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(6.0)  # past the imports: in the probe
    proc.send_signal(signal.SIGINT)
    stderr = _communicate(proc, 15.0)
    assert proc.returncode == 130, stderr
    assert stderr.strip() == "microfab: interrupted", stderr
    assert "Traceback" not in stderr and "Thread 0x" not in stderr


@pytest.mark.timeout(120)
@pytest.mark.parametrize("after_s", [0.3, 1.0, 2.0])
def test_ctrl_c_during_start_up_dumps_no_stack(after_s: float) -> None:
    """Ctrl-C while the interpreter still imports the project (seconds on a loaded machine) gives the same one
    line and exit code as later."""
    proc = subprocess.Popen([*_no_router_argv(free_port()), "--router-wait-s", "60"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(after_s)
    proc.send_signal(signal.SIGINT)
    stderr = _communicate(proc, 30.0)
    assert proc.returncode == 130, stderr
    assert stderr.strip() == "microfab: interrupted", stderr


@pytest.mark.timeout(120)
def test_a_router_started_within_the_wait_is_joined() -> None:
    """The probe only waits: a router that comes up meanwhile is used (here: `microfab scenario put` then fails
    on the missing blackboard, which is the next thing it needs)."""
    port = free_port()
    client = subprocess.Popen(cli_argv("scenario", "put", "--scenario", "scenarios/paper.toml", "--connect",
                                       f"tcp/127.0.0.1:{port}", "--router-wait-s", "60", "--timeout-s", "2"),
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    router = subprocess.Popen(cli_argv("router", "--listen", f"tcp/127.0.0.1:{port}"), cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _, stderr = client.communicate(timeout=90)
    finally:
        router.terminate()
        router.wait(20)
    assert client.returncode == 1, stderr
    assert "no blackboard of site demo committed the scenario" in stderr, stderr
    assert "no zenoh router" not in stderr
