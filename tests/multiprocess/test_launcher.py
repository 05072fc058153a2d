"""`microfab up` as a real process: readiness by liveliness, failure of a child named, clean stop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO, free_port, wait_until

pytestmark = pytest.mark.multiprocess


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def _start_up(tmp: str, port: int) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "up", "--listen", f"tcp/127.0.0.1:{port}", "--site", "t",
         "--db", os.path.join(tmp, "bb.sqlite3")],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )


def test_up_names_the_child_that_failed_and_exits_nonzero(tmp_path: object) -> None:
    port = free_port()
    up = _start_up(str(tmp_path), port)
    lines: list[str] = []
    assert up.stdout is not None
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        line = up.stdout.readline()
        lines.append(line)
        if "router and blackboard are up" in line:
            break
    else:
        raise AssertionError("".join(lines))
    assert any("[blackboard]" in ln for ln in lines), "child output is not prefixed with its name"
    kids = _children(up.pid)
    assert len(kids) == 2
    # The blackboard is the second child started; kill it hard.
    os.kill(kids[1], signal.SIGKILL)
    out, _ = up.communicate(timeout=30)
    assert up.returncode == 1
    assert "process blackboard exited with code -9" in out
    wait_until(lambda: all(not os.path.exists(f"/proc/{k}") or _zombie(k) for k in kids), 10,
               "children to stop")


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"
    except FileNotFoundError:
        return True


def test_up_stops_all_children_on_sigint(tmp_path: object) -> None:
    port = free_port()
    up = _start_up(str(tmp_path), port)
    assert up.stdout is not None
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and "are up" not in up.stdout.readline():
        pass
    kids = _children(up.pid)
    os.kill(up.pid, signal.SIGINT)
    out, _ = up.communicate(timeout=30)
    assert up.returncode == 0, out
    wait_until(lambda: all(_zombie(k) for k in kids), 10, "children to stop")
