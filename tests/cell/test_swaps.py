"""Swap rounds in a running cell (agents/order.py, agents/robot/agent.py; the algorithm: agents/allocation.py).

A generated floor where robots hold two tasks at once (3 robots, 4 orders of up to 2 parts; generator seed 402,
found by trying seeds 400-411: 6 of them have swaps) runs on the in-process tier with every invariant of the cell
(``assert_cell_ok``: each task delivered once, by the robot that picked it up under the award it was working to,
no contact, δ kept). What is checked besides: a swap was made, and the records tell it as the protocol does — the
swapped task re-awarded from its holder to the taker, who delivered it; the task given back went ``open`` from the
taker with its reason, was auctioned again by its own order and delivered. With ``swap_rounds = false`` no swap
round is held.
"""

from __future__ import annotations

import pytest

from fabcore.generate import GenerateParams, generate_scenario
from fabcore.scenario import Scenario
from tests.cell.conftest import assert_cell_ok, run_cell

FLOOR = GenerateParams(robots=3, machines=3, orders=4, seed=402, max_quantity=2)


def _floor(swap_rounds: bool) -> Scenario:
    sc = generate_scenario(FLOOR)
    return sc.model_copy(update={"auction": sc.auction.model_copy(update={"swap_rounds": swap_rounds})})


@pytest.mark.timeout(660)  # run_cell's own bound is 600 s
def test_a_swap_reawards_one_task_and_its_robot_gives_the_other_back_for_its_order_to_auction_again() -> None:
    res = run_cell(_floor(True))
    assert_cell_ok(res)
    swaps = res.agent_events("task_swapped")
    assert swaps, "no swap on a floor that had swaps"
    for ev in swaps:
        tid, holder, taker, released = (ev.detail[k] for k in ("task_id", "holder", "taker", "release"))
        assert ev.detail["gain"] > res.scenario.auction.swap_min_gain
        steps = [(st, who) for _, st, who in res.tasks[tid].history]
        assert ("awarded", holder) in steps and ("awarded", taker) in steps, steps
        i = steps.index(("awarded", holder))
        assert ("awarded", taker) in steps[i:], f"{tid}: not re-awarded from {holder} to {taker}: {steps}"
        back = res.tasks[released]
        given = [(t, st, who) for t, st, who in back.history if st == "open"]
        assert len(given) >= 2, f"{released} never went back to open: {back.history}"
        assert back.status == "delivered"
        gave = [e for e in res.agent_events("gave_back") if e.detail["task_id"] == released
                and e.detail["robot_id"] == taker and e.detail["for_task"] == tid]
        assert gave, f"{taker} did not report giving {released} back for {tid}"
        reauctioned = [e for e in res.agent_events("task_given_back") if e.detail["task_id"] == released]
        assert reauctioned and reauctioned[0].detail["order_id"] == back.order_id
        assert reauctioned[0].detail["robot_id"] == taker


@pytest.mark.timeout(660)
def test_without_swap_rounds_no_task_changes_hands() -> None:
    res = run_cell(_floor(False))
    assert_cell_ok(res)
    assert res.agent_events("task_swapped") == [] and res.agent_events("gave_back") == []
    for rec in res.tasks.values():
        if rec.kind == "transport":
            awarded = [who for _, st, who in rec.history if st == "awarded"]
            assert len(set(awarded)) <= 1, f"{rec.task_id} changed hands: {rec.history}"
