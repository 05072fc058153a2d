"""What `microfab run` prints when its output is a pipe (CI, a log file): the plain progress lines on stderr
(fixed denominators; deploy/progress.py) and the summary table in plain text on stdout — no live display, no
terminal escapes. A short run of the paper cell (stopped by --max-sim-s, so it is "not ok")."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO, free_port

pytestmark = pytest.mark.multiprocess

PROGRESS = re.compile(r"microfab\.run: t=(?P<t>\d+\.\d) s sim, \d+\.\d s wall \(rtf \d+\.\d\): orders (?P<o>\d+)/1 "
                      r"done, tasks (?P<k>\d+)/6 done, min R_ij (?:-|\d\.\d{3} m \(R1-R2, δ 0\.4 m\))$")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_run_into_a_pipe_prints_plain_progress_lines_and_the_summary_table(tmp_path: Path) -> None:
    out_dir = tmp_path / "paper"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "run", str(REPO / "scenarios" / "paper.toml"),
                           "--out", str(out_dir), "--port", str(free_port()), "--max-sim-s", "12",
                           # at most 1.5x real time: 12 s simulated last 8 s of wall time or more, so the progress
                           # line (every 5 s of wall time) comes however fast the machine is
                           "--max-rtf", "1.5", "--agent-log-level", "WARNING"],
                          cwd=REPO, capture_output=True, text=True, timeout=540)
    tail = f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-4000:]}"
    assert proc.returncode == 1, tail  # the simulated-time limit: the order is not done
    lines = [m for ln in proc.stderr.splitlines() if (m := PROGRESS.search(ln))]
    assert lines, f"no progress line: {tail}"
    assert all(m["o"] == "0" for m in lines), tail
    assert [float(m["t"]) for m in lines] == sorted(float(m["t"]) for m in lines), tail
    assert "\x1b[" not in proc.stdout and "\x1b[" not in proc.stderr, "terminal escapes in a pipe"
    table = proc.stdout[proc.stdout.index("microfab run paper: NOT OK"):]
    for row in ("not ok", "makespan", "orders", "tasks", "min separation", "contacts", "limit violations",
                "NMPC solve time", "report"):
        assert re.search(rf"│ {re.escape(row)} +│", table), f"{row!r} missing:\n{table}"
    assert "0/1 done; O1 running" in table, table
    assert (out_dir / "metrics.json").is_file()
    # clock.json: the clock's pace between the first and the last tick the launcher saw — here capped at 1.5x.
    clock = json.loads((out_dir / "clock.json").read_text())
    assert clock["first_t_s"] < 1.0 and 11.0 < clock["last_t_s"] < 13.0, clock  # --max-sim-s 12
    pace = (clock["last_t_s"] - clock["first_t_s"]) / (clock["last_wall_s"] - clock["first_wall_s"])
    assert 0.3 < pace <= 1.5 * 1.05, (pace, clock)
