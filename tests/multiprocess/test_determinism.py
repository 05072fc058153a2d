"""Lock-step that does not depend on the machine (issue 14): a cell on real processes twice with one seed, once
on an idle machine and once beside a CPU hog (one busy process per core) — the same task assignment and a makespan
within 1 %. The paper's floor, and a generated one where four orders start at once and robots queue for docks.
What makes it so: holds, alarms (a simulated sleep stops the clock at its tick until the sleeper woke), hand-offs
of records to their readers, bridges from a leg's end to the robot's next step (agents/base.py), the plant taking
in every arrived command and hold change before it steps, turns (the auctions and plans of one tick one at a
time, in key order), and the robots' inputs taken by tick (agents/robot/world.py)."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from fabcore.generate import GenerateParams, generate_toml
from tests.conftest import REPO

pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]

RUN_LIMIT_S = 600.0


def _spin(stop_at: float) -> None:
    x = 0
    while time.monotonic() < stop_at:
        x += 1


CONTENDED = GenerateParams(robots=4, machines=4, orders=4, seed=301, max_quantity=2)


def _run(scenario: Path, out: Path) -> tuple[dict[str, Any], dict[str, str]]:
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", str(scenario),
                          "--out", str(out), "--seed", "7", "--max-rtf", "0", "--max-wall-s", str(RUN_LIMIT_S)],
                         cwd=REPO, capture_output=True, text=True, timeout=RUN_LIMIT_S + 120)
    assert res.returncode == 0, res.stderr[-4000:]
    metrics = json.loads((out / "metrics.json").read_text())
    tasks = json.loads((out / "tasks.json").read_text())
    return metrics, {t["task_id"]: t.get("assignee") or "" for t in tasks}


@pytest.mark.timeout(2 * RUN_LIMIT_S + 400)
@pytest.mark.parametrize("floor", ["paper", "contended"])
def test_the_same_seed_gives_the_same_run_on_an_idle_and_on_a_loaded_machine(floor: str, tmp_path: Path) -> None:
    scenario = REPO / "scenarios" / "paper.toml"
    if floor == "contended":
        scenario = tmp_path / "contended.toml"
        scenario.write_text(generate_toml(CONTENDED))
    idle, idle_assignment = _run(scenario, tmp_path / "idle")
    hogs = [multiprocessing.Process(target=_spin, args=(time.monotonic() + RUN_LIMIT_S,), daemon=True)
            for _ in range(os.cpu_count() or 2)]
    for h in hogs:
        h.start()
    try:
        loaded, loaded_assignment = _run(scenario, tmp_path / "loaded")
    finally:
        for h in hogs:
            h.terminate()
            h.join(5)
    assert idle["ok"] and loaded["ok"], (idle["verdict"], loaded["verdict"])
    assert loaded_assignment == idle_assignment
    ratio = loaded["makespan_s"] / idle["makespan_s"]
    print(f"makespan idle {idle['makespan_s']} s, beside a CPU hog {loaded['makespan_s']} s: ratio {ratio:.4f}")
    assert abs(ratio - 1.0) <= 0.01, (idle["makespan_s"], loaded["makespan_s"])
