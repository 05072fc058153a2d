"""Generated floors on the multiprocess tier (`microfab run`: every agent its own process, zenoh over loopback TCP,
the MuJoCo plant): five small floors of fabcore/generate.py that the tests were not tuned on, each must end ok —
every order done, no contact, separation >= δ, no limit violation (deploy/metrics.py's verdict) — with the run's
invariants over the final blackboard. The in-process tier (tests/cell/test_generated.py) covers 33 more."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bus.messages import OrderState, TaskRecord
from deploy.invariants import check_run
from fabcore.generate import GenerateParams, generate_toml
from fabcore.scenario import load_scenario
from tests.conftest import REPO

pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]

FLOORS = [
    GenerateParams(robots=2, machines=3, orders=1, seed=201, max_quantity=1),
    GenerateParams(robots=3, machines=4, orders=2, seed=202, max_quantity=1),
    GenerateParams(robots=2, machines=4, orders=2, seed=203, max_quantity=1),
    GenerateParams(robots=4, machines=3, orders=1, seed=204, max_quantity=1),
    GenerateParams(robots=3, machines=5, orders=2, seed=205, max_quantity=1),
]


@pytest.mark.timeout(960)  # the run's own limit (--max-wall-s 840) plus the report
@pytest.mark.parametrize("params", FLOORS, ids=lambda p: f"r{p.robots}-m{p.machines}-o{p.orders}-s{p.seed}")
def test_a_generated_floor_completes_with_real_processes(params: GenerateParams, tmp_path: Path) -> None:
    path = tmp_path / "floor.toml"
    path.write_text(generate_toml(params))
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", str(path), "--out", str(out),
                          "--max-wall-s", "840"], cwd=REPO, capture_output=True, text=True, timeout=900)
    tail = res.stderr[-4000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert res.returncode == 0 and metrics["ok"], (metrics.get("verdict"), tail)
    scenario = load_scenario(path)
    tasks = {t["task_id"]: TaskRecord.model_validate(t) for t in json.loads((out / "tasks.json").read_text())}
    orders = {o["order_id"]: OrderState.model_validate(o) for o in json.loads((out / "orders.json").read_text())}
    assert check_run(scenario, tasks, orders) == [], tail
