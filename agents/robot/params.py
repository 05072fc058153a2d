"""All of a robot agent's tuning in one frozen, keyword-only object.

Requires: the scenario (limits, δ, control period, neighbour radius, planning step). Provides
``RobotParams``: the defaults below are the values the cell was measured with (NOTES.md); a scenario
changes what it states (``RobotParams.from_scenario``), a test or benchmark passes its own with
``dataclasses.replace``. Nothing else in ``agents/robot`` holds a tuning constant.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from fabcore.errors import ScenarioError
from fabcore.scenario import Scenario


@dataclass(frozen=True, kw_only=True)
class RobotParams:
    """How a robot bids, plans, drives and gives way.

    Arrival, handling and retries:
      ``arrive_tol_m`` — within this of the goal, slow and commanded to stop, the leg is done;
      ``handling_s`` — simulated seconds to load or unload a pallet at a dock;
      ``replan_pause_s`` — simulated seconds between planning attempts (a busy dock, no path yet);
      ``max_plan_attempts`` — attempts before the leg is given up (the task goes back with a reason);
      ``dead_block_s`` — a goal blocked by a robot without liveliness is given up after this much simulated
      time (a restarted robot comes back within it; a dead one does not).
    Bidding:
      ``max_queue`` — tasks a robot holds at most (the current one included);
      ``queue_price_per_s`` — price of a second of work already queued ahead of the new task.
    Leaving docks and giving way:
      ``back_out_m`` — a robot on a dock first backs out straight this far;
      ``give_way_after`` — after this many failed attempts at a busy goal the robot clears the area;
      ``wait_away_m`` — closer than this to a busy goal, the robot counts as in the way;
      ``dock_clear_m`` — a robot closer than this to a dock makes the dock busy.
    Progress:
      ``stuck_s`` — simulated seconds without ``progress_m`` of movement: the leg is replanned;
      ``max_parking_stuck`` — a parking leg stuck this many times in a row is given up (the robot waits where it
      is); an award ends an idle robot's parking leg at once.
    NMPC neighbours:
      ``neighbour_radius_m`` — robots within this radius are considered at all;
      ``safety_ring_m`` — a lower-priority robot closer than this is avoided along its latest Q* (where it stands
      when that Q* is older than ``ring_prediction_max_age_ticks``);
      ``obstacle_radius_m`` — boxes (machines, stations, walls) within this are NMPC obstacles;
      ``obstacle_clearance_m`` — the chassis keeps this off a box's edge;
      ``max_neighbours`` — NMPC neighbour slots (nearest first);
      ``nmpc_mode`` — ``"rti"`` (default: one QP per tick, solved in full when that QP fails or its result
      breaks a limit or δ; it holds both in the Figure-5 tests, tests/integration/test_fig5.py) or ``"full"``
      (the NLP solved to convergence every tick); ``nmpc.NmpcParams.mode``;
      ``predictions`` — which Q* of a higher-priority robot the NMPC avoids: ``"previous_tick"`` (default) its
      Q* of tick k-1 shifted by one step, so every robot solves tick k at once (no tick waits on a chain of
      solves); ``"same_tick"`` the paper's strict sequence (wait for its Q* of tick k: solves chain along the
      priorities). The bound that makes the default safe: only the first step of a plan is driven, and the
      neighbour's first step of tick k differs from stage 2 of its Q* of tick k-1 (what I avoid at my stage 1) by
      at most 2·a_x·Δτ² (its next input differs from the one it predicted by at most 2·a_x·Δτ: one a_x·Δτ from
      the input it applied, one from its own prediction of the next) + ½·v·(2·ω̇·Δτ)·Δτ² (the heading within the
      step) + its tracking error: 1.0 + 0.15 cm + ~1 mm with the paper's limits (a_x 0.5 m/s², ω̇ 3 rad/s², Δτ
      0.1 s), and the chord between two ticks dips at most (v_rel·Δτ/2)²/(2δ) ≈ 3 mm below the samples — 2.5 cm
      in all, inside ``motion.safety_margin_m`` (5 cm), as long as my stage-1 constraint holds without slack
      (the same condition as in the paper's mode). A robot also avoids the lower-priority robots inside
      ``safety_ring_m`` along their latest Q*. Measured side by side in NOTES.md (``bench/cell.py
      --predictions same_tick,previous_tick``; the six-robot crossing and the Figure-5 tests run both);
      ``prediction_wait_s`` — wall-clock bound on waiting for that Q*.
    Where the solve runs:
      ``solve_off_loop`` — in a worker thread (the loop keeps serving bids and the bus meanwhile) instead of
      on the event loop (the default). CasADi 3.8 gives the GIL back and takes it again many times during one
      solve, so with zenoh's threads and the loop busy a threaded solve costs up to several times an inline one:
      on the paper floor the NMPC's p50 went from 1.1-1.3 to 1.9-2.3 ms threaded, and the cell from 9.1-9.8x to
      5.7-7.7x real time (NOTES.md, fifteenth session). Inline, a bid or a bus answer waits at most one solve
      (an RTI ~1 ms, a full fallback solve tens of ms); in lock-step no deadline runs meanwhile.
    """

    arrive_tol_m: float = 0.12
    handling_s: float = 1.0
    replan_pause_s: float = 1.0
    max_plan_attempts: int = 600
    # A killed robot restarted by the launcher took 14 s of wall time to come back on 2 loaded cores, and the
    # clock runs on without it meanwhile — at up to `microfab run`'s default --max-rtf 20 while the others wait:
    # 280 s of simulated time. Longer only delays the explicit failure when a dead robot blocks a dock for good.
    dead_block_s: float = 300.0
    max_queue: int = 2
    queue_price_per_s: float = 0.1
    back_out_m: float = 0.35
    give_way_after: int = 2
    wait_away_m: float = 1.2
    dock_clear_m: float = 0.8
    stuck_s: float = 15.0
    max_parking_stuck: int = 3
    progress_m: float = 0.1
    stop_speed_mps: float = 0.05
    neighbour_radius_m: float = 3.0
    safety_ring_m: float = 0.8
    ring_prediction_max_age_ticks: int = 2
    obstacle_radius_m: float = 0.6
    obstacle_clearance_m: float = 0.04
    max_neighbours: int = 3
    nmpc_mode: Literal["full", "rti"] = "rti"
    predictions: Literal["same_tick", "previous_tick"] = "previous_tick"
    prediction_wait_s: float = 1.0
    slow_tick_warn_s: float = 1.0
    solve_off_loop: bool = False

    def __post_init__(self) -> None:
        for name in ("arrive_tol_m", "replan_pause_s", "back_out_m", "stuck_s", "progress_m", "stop_speed_mps",
                     "neighbour_radius_m", "prediction_wait_s"):
            if not getattr(self, name) > 0.0:
                raise ScenarioError(f"RobotParams.{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_plan_attempts", "max_queue", "give_way_after", "max_parking_stuck"):
            if getattr(self, name) < 1:
                raise ScenarioError(f"RobotParams.{name} must be >= 1, got {getattr(self, name)}")
        if self.ring_prediction_max_age_ticks < 0:
            raise ScenarioError("RobotParams.ring_prediction_max_age_ticks must be >= 0, "
                                f"got {self.ring_prediction_max_age_ticks}")
        if self.max_neighbours < 0:
            raise ScenarioError(f"RobotParams.max_neighbours must be >= 0, got {self.max_neighbours}")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> RobotParams:
        """The defaults, with what the scenario states (its ``motion.neighbour_radius_m``, ``motion.predictions``
        and ``motion.nmpc_mode``)."""
        return cls(neighbour_radius_m=scenario.motion.neighbour_radius_m, predictions=scenario.motion.predictions,
                   nmpc_mode=scenario.motion.nmpc_mode)
