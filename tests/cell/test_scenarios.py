"""The shipped scenarios complete on the in-process tier with the multiprocess cell test's invariants."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from fabcore.scenario import load_scenario
from tests.cell.conftest import assert_cell_ok, run_cell

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(660)  # run_cell's own bound is 600 s
def test_paper_scenario_completes_in_process() -> None:
    res = run_cell(load_scenario(ROOT / "scenarios" / "paper.toml"))
    assert_cell_ok(res)
    # Both robots worked: the paper's crossing (R2 -> M2, R1 -> M3) happened.
    carriers = {t.assignee for t in res.tasks.values() if t.kind == "transport"}
    assert carriers == {"R1", "R2"}


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("MICROFAB_CELL_SOAK") != "1",
                    reason="soak: set MICROFAB_CELL_SOAK=1 (6 robots in one process: 5-10 min on 2 cores; the "
                           "multiprocess tier runs this scenario in CI)")
@pytest.mark.timeout(1260)
def test_cell_scenario_completes_in_process() -> None:
    res = run_cell(load_scenario(ROOT / "scenarios" / "cell.toml"), timeout_s=1200.0)
    assert_cell_ok(res)
