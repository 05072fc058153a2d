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


@pytest.mark.timeout(660)  # run_cell's own bound is 600 s
def test_two_steps_in_a_row_on_one_machine_need_no_robot_between_them() -> None:
    """The paper floor with a product milled twice and only M2 milling: the part stays at M2's dock between the
    two steps — the second step's transport is recorded delivered at once, no robot drives it M2 -> M2."""
    paper = load_scenario(ROOT / "scenarios" / "paper.toml")
    machines = [m.model_copy(update={"capabilities": {"assemble": 8.0}}) if m.id == "M3" else m
                for m in paper.machines]
    products = [paper.products[0].model_copy(update={"routing": ["mill", "mill"]})]
    orders = [paper.orders[0].model_copy(update={"quantity": 1, "part_inputs": ["IN1"]})]
    scen = paper.model_copy(update={"machines": machines, "products": products, "orders": orders})
    res = run_cell(scen)
    assert_cell_ok(res)
    moves = {tid: t for tid, t in res.tasks.items() if t.kind == "transport"}
    between = [t for t in moves.values() if t.source == "M2" and t.target == "M2"]
    assert len(between) == 1, moves
    assert between[0].status == "delivered" and between[0].assignee is None
    assert [st for _, st, _ in between[0].history] == ["open", "delivered"]
    done = sorted((t.history[-1][0], t.task_id) for t in res.tasks.values() if t.kind == "process")
    assert len(done) == 2 and all(t.assignee == "M2" for t in res.tasks.values() if t.kind == "process")
    assert {t.source for t in moves.values()} == {"IN1", "M2"}  # IN1 -> M2, M2 -> M2 (no robot), M2 -> OUT
