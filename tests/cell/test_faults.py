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


RANDOM_RUNS = int(os.environ.get("MICROFAB_FAULT_RUNS", "10"))
_env_seed = os.environ.get("MICROFAB_FAULT_SEED")
FAULT_SEED = int(_env_seed) if _env_seed else random.SystemRandom().randrange(1_000_000)


def random_runs(seed: int, n: int) -> list[tuple[str, FaultAction, float, float]]:
    """``n`` runs (target, action, duration, moment): every entry of the matrix once in a seeded order (the
    first ``len(MATRIX)`` runs), then entries drawn at random; each at a random simulated time in 5-60 s (the
    fault-free run ends near 70 s)."""
    rng = random.Random(seed)
    entries = rng.sample(MATRIX, len(MATRIX)) + [rng.choice(MATRIX) for _ in range(max(0, n - len(MATRIX)))]
    return [(t, a, d, round(rng.uniform(5.0, 60.0), 1)) for t, a, d in entries[:n]]


@pytest.mark.slow
@pytest.mark.timeout(660)  # run_cell's own bound is 600 s
@pytest.mark.parametrize(("target", "action", "duration_s", "at_s"), random_runs(FAULT_SEED, RANDOM_RUNS),
                         ids=[f"run{i}-{t}-{a}-t{at}-seed{FAULT_SEED}"
                              for i, (t, a, _, at) in enumerate(random_runs(FAULT_SEED, RANDOM_RUNS))])
def test_one_fault_at_a_random_moment(paper: Scenario, tmp_path: Path, target: str, action: FaultAction,
                                      duration_s: float, at_s: float) -> None:
    """The matrix on the in-process tier: each run one fault at a seeded random simulated time (the seed in
    the test id; replay with ``MICROFAB_FAULT_SEED``). Ten runs (``MICROFAB_FAULT_RUNS``) cover every entry
    of the matrix once and one more at random. No retry: a run that fails is a finding."""
    print(f"{action} {target} at t={at_s:.1f} s (MICROFAB_FAULT_SEED={FAULT_SEED})")
    # A robot killed for good is killed off the docks: one killed on a dock blocks it for good (an order that
    # needs it fails with its reason: test_a_robot_killed_while_standing_on_a_dock).
    fault = Fault(at_sim_s=at_s, target=target, action=action, duration_s=duration_s,
                  off_dock=action == "kill" and target.startswith("robot-"))
    res = run_cell(paper, faults=[fault], db_path=tmp_path / "bb.sqlite3")
    assert [f.fault.target for f in res.faults] == [target], "the fault was not applied"
    assert_cell_ok(res)


def test_the_random_runs_cover_the_matrix() -> None:
    runs = random_runs(FAULT_SEED, len(MATRIX) + 1)
    assert {(t, a, d) for t, a, d, _ in runs} == set(MATRIX) and len(runs) == len(MATRIX) + 1
    assert all(5.0 <= at <= 60.0 for *_, at in runs)
    assert random_runs(FAULT_SEED, 10) == random_runs(FAULT_SEED, 10)


@pytest.mark.timeout(360)
def test_a_restart_still_pending_when_the_orders_end_does_not_hold_the_run_open(paper: Scenario) -> None:
    """R1 killed (off a dock) with a restart due long after the last order is done: the run ends when the
    orders do (CI caught the harness starting R1 again while it shut the cell down, and waiting for it for good:
    seed 961423, run 5). At t=40 s: the fault-free run ends near 70 s."""
    res = run_cell(paper, timeout_s=300.0,
                   faults=[Fault(at_sim_s=40.0, target="robot-R1", action="restart", duration_s=3600.0,
                                 off_dock=True)])
    assert [f.fault.target for f in res.faults] == ["robot-R1"], "the fault was not applied"
    assert res.faults[0].ended_wall_s is None, "the restart was not pending when the run ended"
    assert_cell_ok(res)


@pytest.mark.timeout(660)
def test_a_robot_re_awarded_the_transport_it_was_fenced_off_takes_it_up_again(paper: Scenario) -> None:
    """One robot, cut off while it carries a part for longer than the order's grace: the order takes the
    transport over and re-auctions it, the only robot wins it again, is fenced off its old version when it
    writes — and takes the task up again on the new one, from where the part is (CI's secure four-namespace run
    hung on this: the robot dropped the re-award)."""
    one = paper.model_copy(update={"robots": paper.robots[:1],
                                   "auction": paper.auction.model_copy(update={"robot_lost_grace_s": 1.0})})
    res = run_cell(one, faults=[Fault(at_sim_s=5.0, target="robot-R1", action="cut", duration_s=4.0,
                                      carrying=True)])
    assert [f.fault.target for f in res.faults] == ["robot-R1"], "R1 never carried a part"
    reauctioned = {e.detail["task_id"] for e in res.agent_events("task_reauctioned")}
    fenced = {e.detail["task_id"] for e in res.agent_events("fenced")}
    again = {e.detail["task_id"] for e in res.agent_events("taken_up_again")}
    assert reauctioned & fenced, (reauctioned, fenced)  # the situation under test happened
    assert reauctioned & fenced <= again, (reauctioned, fenced, again)
    assert_cell_ok(res)


@pytest.mark.timeout(660)
def test_a_plant_cut_off_the_bus_holds_the_clock_and_drops_no_one(paper: Scenario) -> None:
    """The plant cut off the network for 5 s of wall time while both robots drive (a paused or restarted router:
    every token vanishes for the plant). It sees no other agent, so it drops no robot and holds the clock until
    it sees the cell again: simulated time stands nearly still meanwhile (before, it dropped the robots and ran
    the clock at max_rtf: 5 s x 30 = 150 s of simulated time in which nobody could act)."""
    res = run_cell(paper, faults=[Fault(at_sim_s=15.0, target="plant", action="cut", duration_s=5.0)])
    assert [f.fault.target for f in res.faults] == ["plant"], "the fault was not applied"
    held = res.agent_events("plant_cut_off")
    assert len(held) == 1, held
    assert held[0].detail["held_wall_s"] >= 4.0, held[0]
    sim_during_cut_s = held[0].t_s - res.faults[0].applied_sim_s
    assert 0.0 <= sim_during_cut_s < 2.0, (sim_during_cut_s, held[0], res.faults[0])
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
