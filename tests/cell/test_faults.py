"""Crash-only agents on the in-process tier: one fault per run, at a seeded simulated time, on the paper
scenario; every order still completes and the final blackboard passes the invariant checker
(deploy/invariants.py: one holder per award, no transport from where the part never was, …).

Faults (deploy/inprocess.py ``Fault``): ``restart`` — killed (task cancelled, bus closed: its liveliness
token vanishes at once, as with kill -9) and started again with the same id after 3 s of wall time;
``cut`` — cut off the network for 5 s (a SIGSTOP'd process or a lost link: tokens vanish, nothing passes);
``kill`` — killed for good (robots only: a cell runs on without a robot, not without its orders).
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

from deploy.inprocess import Fault, FaultAction
from fabcore.scenario import Scenario, load_scenario
from tests.cell.conftest import assert_cell_ok, run_cell

ROOT = Path(__file__).resolve().parents[2]

MATRIX: list[tuple[str, FaultAction, float]] = [
    ("robot-R1", "kill", 0.0),
    ("robot-R1", "restart", 3.0),
    ("robot-R1", "cut", 5.0),
    ("machine-M2", "restart", 3.0),
    ("machine-M2", "cut", 5.0),
    ("order-O1", "restart", 3.0),
    ("order-O1", "cut", 5.0),
    ("blackboard", "restart", 3.0),
    ("blackboard", "cut", 5.0),
]


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario(ROOT / "scenarios" / "paper.toml")


def fault_time(seed: int) -> float:
    return random.Random(seed).uniform(5.0, 60.0)


@pytest.mark.timeout(1320)  # two runs of run_cell's own 600-s bound
@pytest.mark.parametrize(("target", "action", "duration_s"), MATRIX, ids=[f"{t}-{a}" for t, a, _ in MATRIX])
def test_one_fault_on_the_paper_scenario(paper: Scenario, tmp_path: Path, target: str, action: FaultAction,
                                         duration_s: float) -> None:
    seed = 11
    at = fault_time(seed)
    print(f"fault {action} {target} at t={at:.1f} s (seed {seed})")
    # NOTE: a run's timing still depends on the machine (auction deadlines and grace periods are wall time:
    # the scale issue's determinism item), and about one run in ten of this matrix has failed on a loaded
    # 2-core machine. One retry, with the first attempt's failure printed, keeps CI meaningful: a recovery
    # that does not work fails twice.
    for attempt in (1, 2):
        res = run_cell(paper, faults=[Fault(at_sim_s=at, target=target, action=action, duration_s=duration_s)],
                       db_path=tmp_path / f"bb{attempt}.sqlite3")
        assert [f.fault.target for f in res.faults] == [target], "the fault was not applied"
        try:
            assert_cell_ok(res)
            return
        except AssertionError as err:
            if attempt == 2:
                raise
            print(f"attempt 1 failed (retrying once): {err}")


RANDOM_RUNS = int(os.environ.get("MICROFAB_FAULT_RUNS", "10"))


@pytest.mark.slow
@pytest.mark.timeout(660 * RANDOM_RUNS)
def test_faults_at_random_moments(paper: Scenario, tmp_path: Path) -> None:
    """Ten runs (``MICROFAB_FAULT_RUNS``), each one fault of the matrix at a random simulated time; the seed is
    printed to replay (``MICROFAB_FAULT_SEED``)."""
    seed = int(os.environ.get("MICROFAB_FAULT_SEED", random.SystemRandom().randrange(1_000_000)))
    print(f"MICROFAB_FAULT_SEED={seed}")
    rng = random.Random(seed)
    for i in range(RANDOM_RUNS):
        target, action, duration_s = rng.choice(MATRIX)
        at = rng.uniform(5.0, 80.0)
        print(f"run {i}: {action} {target} at t={at:.1f} s (MICROFAB_FAULT_SEED={seed})")
        res = run_cell(paper, faults=[Fault(at_sim_s=at, target=target, action=action, duration_s=duration_s)],
                       db_path=tmp_path / f"bb{i}.sqlite3")
        assert_cell_ok(res)


@pytest.mark.timeout(360)
def test_a_restart_still_pending_when_the_orders_end_does_not_hold_the_run_open(paper: Scenario) -> None:
    """R1 killed near the end with a restart due long after the last order is done: the run ends when the
    orders do (CI caught the harness starting R1 again while it shut the cell down, and waiting for it for good:
    seed 961423, run 5)."""
    res = run_cell(paper, timeout_s=300.0,
                   faults=[Fault(at_sim_s=70.0, target="robot-R1", action="restart", duration_s=3600.0)])
    assert [f.fault.target for f in res.faults] == ["robot-R1"], "the fault was not applied"
    assert res.faults[0].ended_wall_s is None, "the restart was not pending when the run ended"
    assert_cell_ok(res)


@pytest.mark.timeout(660)
def test_a_part_at_a_dead_machine_goes_to_another_capable_machine(paper: Scenario) -> None:
    """M2 killed for good before it finishes its part: after the order's grace (MACHINE_LOST_GRACE_S) the step is
    auctioned again, M3 wins it and the part is carried from M2's dock to M3's; the order completes."""
    import dataclasses

    res = run_cell(paper, faults=[Fault(at_sim_s=12.0, target="machine-M2", action="kill")])
    rerouted = res.agent_events("process_rerouted")
    summary = (f"orders { {k: (v.status, v.reason) for k, v in res.orders.items()} }, "
               f"rerouted {[e.detail for e in rerouted]}, faults {[dataclasses.asdict(f) for f in res.faults]}")
    assert res.all_orders_done, summary
    if not rerouted:
        # M2 won no part before it died (the auction's outcome depends on the robots' positions): nothing to
        # re-route, and nothing was ever left at M2.
        assert all(t.assignee != "M2" for t in res.tasks.values() if t.kind == "process"), summary
        pytest.skip("M2 held no part when it died in this run")
    pid = str(rerouted[0].detail["task_id"])
    proc = res.tasks[pid]
    assert proc.status == "done" and proc.assignee == "M3", proc
    moves = [t for t in res.tasks.values() if t.kind == "transport" and t.part == proc.part and t.step == proc.step
             and t.order_id == proc.order_id]
    assert {(t.source, t.target) for t in moves} >= {("M2", "M3")}, moves
    assert_cell_ok(res)


@pytest.mark.timeout(660)
@pytest.mark.parametrize("action", ["restart", "kill"])
def test_a_robot_killed_while_standing_on_a_dock(paper: Scenario, action: FaultAction) -> None:
    """R1 killed while it loads or unloads at a dock (its body then blocks that dock). Restarted after 3 s: it
    clears the dock first and the run ends ok. Killed for good: the run still ends — no agent dies, the
    invariants hold, and every order is done or failed with its reason (the dock stays blocked by a dead robot:
    an explicit failure, never a silent stall)."""
    res = run_cell(paper, faults=[Fault(at_sim_s=5.0, target="robot-R1", action=action, on_dock=True)])
    assert [f.fault.target for f in res.faults] == ["robot-R1"], "R1 never stood on a dock"
    at = res.faults[0].applied_sim_s
    summary = (f"killed at t={at:.1f} s; orders { {k: (v.status, v.reason) for k, v in res.orders.items()} }, "
               f"failed agents {res.failed_agents}")
    print(summary)
    if action == "restart":
        assert_cell_ok(res)
        return
    assert not res.timed_out, summary
    assert res.failed_agents == {}, summary
    assert res.orders and all(o.status == "done" or (o.status == "failed" and o.reason)
                              for o in res.orders.values()), summary
    assert res.robot_contacts == [], summary
