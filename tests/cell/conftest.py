"""The in-process cell tier: a scenario's agents in one event loop on the memory bus (deploy/inprocess.py)."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from pathlib import Path

import pytest

from deploy.inprocess import Fault, InProcessResult, InProcessSettings, run_in_process
from deploy.invariants import check_dock_claims, check_run
from fabcore.scenario import Scenario


def run_cell(scenario: Scenario, *, timeout_s: float = 600.0, faults: Sequence[Fault] = (),
             db_path: Path | None = None, **settings: object) -> InProcessResult:
    async def bounded() -> InProcessResult:
        async with asyncio.timeout(timeout_s):
            return await run_in_process(scenario, settings=InProcessSettings(**settings),  # type: ignore[arg-type]
                                        faults=faults, db_path=db_path)

    return asyncio.run(bounded())


def assert_cell_ok(res: InProcessResult) -> None:
    """The multiprocess cell test's invariants, and then some (deploy/invariants.py)."""
    summary = (f"sim {res.sim_s:.1f} s, wall {res.wall_s:.1f} s, orders "
               f"{ {k: (v.status, v.reason) for k, v in res.orders.items()} }, failed agents {res.failed_agents}")
    assert not res.timed_out, summary
    assert res.failed_agents == {}, summary
    assert check_run(res.scenario, res.tasks, res.orders) == [], summary
    assert check_dock_claims(res.events) == [], summary
    assert res.agent_events("dock_claimed"), "no robot claimed a dock"
    assert res.robot_contacts == [], summary
    assert res.min_separation_m >= res.scenario.delta_m, (res.min_separation_m, res.min_separation_pair, summary)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = str(__file__).rsplit("/", 1)[0]
    for item in items:
        if str(item.fspath).startswith(here):
            item.add_marker(pytest.mark.cell)
