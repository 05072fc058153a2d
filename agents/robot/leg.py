"""One leg of a robot's drive, and the one loop of the paper's steps A-F.

Requires: the robot's ``Nmpc`` (built once per robot), the waypoints to follow, a ``Drivetrain``, the
robot's ``World`` and ``RobotParams``. Provides:

- ``Leg``: one leg's state — path, goal, priority, progress — with ``solve`` (steps B and C/E: the
  NMPC from the measured posture against the neighbours) and ``decide`` (arrival, stuck detection and
  the command of step F; the leg tells the NMPC which input was really applied). ``abort()`` ends it
  at the next tick. Nothing here raises for a domain outcome: ``LegOutcome`` says how a leg ended.
- ``drive(leg, ...)``: the steps-A-F loop every robot runs, in the cell and in the tests — (A) the
  tick's posture from the drivetrain; wait (bounded) until every higher-priority robot nearby has
  published its Q* of this tick; (B, C/E) solve against their Q*; (D) publish this robot's Q*;
  (F) command u*(0). The first tick joins the lock-step standing still; the leg's end leaves it.
- ``back_out_waypoints``: the straight reverse out of a dock a leg starts with.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from agents.robot.drivetrain import Drivetrain, Pallet
from agents.robot.navigation.nmpc import NeighbourPrediction, Nmpc, NmpcResult, NmpcStatus
from agents.robot.params import RobotParams
from agents.robot.world import World
from bus.messages import PREDICTION_STANDING_STILL, Posture, PredictionMsg, Priority

log = logging.getLogger("microfab.robot")

XY = tuple[float, float]


class LegOutcome(enum.Enum):
    ARRIVED = "arrived"
    STUCK = "stuck"  # no progress for ``stuck_s`` of simulated time
    ABORTED = "aborted"  # ``abort()`` was called (the task is no longer this robot's)


@dataclass(frozen=True, kw_only=True)
class Decision:
    v_mps: float
    omega_radps: float
    outcome: LegOutcome | None  # None: the leg goes on


class Leg:
    """One leg: follow ``waypoints_xy_m`` to ``goal_xy_m`` with ``priority`` (see the module docstring)."""

    def __init__(self, nmpc: Nmpc, *, robot_id: str, goal_xy_m: XY, waypoints_xy_m: np.ndarray,
                 priority: Priority, params: RobotParams, start: Posture | None,
                 purpose: str = "drive", task_id: str | None = None) -> None:
        self.nmpc = nmpc
        self.robot_id = robot_id
        self.goal_xy_m = goal_xy_m
        self.priority = priority
        self.params = params
        self.purpose = purpose
        self.task_id = task_id
        self.waypoints_xy_m = np.asarray(waypoints_xy_m, dtype=float)
        nmpc.set_path(self.waypoints_xy_m)
        nmpc.reset(v_mps=0.0)  # the leg's first tick commands a stand-still (joining the lock-step)
        self._progress = (start.t_s, start.x_m, start.y_m) if start is not None else (0.0, math.nan, math.nan)
        self._aborted = False
        self.results: list[NmpcResult] = []
        self._last_v_mps: float | None = None  # the last command decided (None: none yet this leg)

    def abort(self) -> None:
        self._aborted = True

    @property
    def aborted(self) -> bool:
        return self._aborted

    def solve(self, p: Posture, neighbours: Sequence[NeighbourPrediction]) -> NmpcResult:
        """Steps B and C/E. Pure computation (runs off the event loop); never raises for solver trouble.

        The NMPC's a_x and ω̇ limits bound the change from the previous input. When the measured speed is more
        than half a step's change (a_x·Δτ / 2) away from the last command, that command was not applied as the
        controller assumed (a tick that passed before the plant counted this robot in, a command that came
        late): the measured motion becomes the previous input, so the next command is one step from what
        the wheels really do (else the robot jumps from standing to two steps' speed: a_x twice its limit)."""
        step_v = self.nmpc.params.a_x_max_mps2 * self.nmpc.params.dtau_s
        if self._last_v_mps is not None and abs(p.v_mps - self._last_v_mps) > 0.5 * step_v:
            self.nmpc.note_applied(p.v_mps, p.omega_radps)
        return self.nmpc.step(p.x_m, p.y_m, p.yaw_rad, neighbours=neighbours, mode=self.params.nmpc_mode)

    def decide(self, p: Posture, res: NmpcResult) -> Decision:
        """Step F's command, and whether the leg is over (arrived, or stuck)."""
        self.results.append(res)
        t_prog, x_prog, y_prog = self._progress
        stuck = False
        if not math.isfinite(x_prog) or math.hypot(p.x_m - x_prog, p.y_m - y_prog) > self.params.progress_m:
            self._progress = (p.t_s, p.x_m, p.y_m)
        elif p.t_s - t_prog > self.params.stuck_s:
            stuck = True
        dist_goal = math.hypot(p.x_m - self.goal_xy_m[0], p.y_m - self.goal_xy_m[1])
        slow = self.params.stop_speed_mps
        if dist_goal < self.params.arrive_tol_m and abs(p.v_mps) < slow and abs(res.v_mps) < slow:
            self.nmpc.reset()
            return Decision(v_mps=0.0, omega_radps=0.0, outcome=LegOutcome.ARRIVED)
        v_mps, omega_radps = quantised(res.v_mps), quantised(res.omega_radps)
        self.nmpc.note_applied(v_mps, omega_radps)
        self._last_v_mps = v_mps
        return Decision(v_mps=v_mps, omega_radps=omega_radps, outcome=LegOutcome.STUCK if stuck else None)


# The drive's command resolution (m/s, rad/s; far below what a wheel controller resolves, and below every limit's
# tolerance in deploy/metrics.py). A solve's last bits differ between runs of the same inputs (seen from t = 42 s
# of cell.toml on; the solver's internal state diverges at 1e-15 and the plant amplifies it): a command rounded
# to this is the same command, so the run stays the same run.
COMMAND_RESOLUTION = 1e-6


def quantised(x: float) -> float:
    return round(x / COMMAND_RESOLUTION) * COMMAND_RESOLUTION


def standing_still(leg: Leg, p: Posture, horizon_steps: int, dtau_s: float) -> PredictionMsg:
    """A Q* of "here" for tick ``p.k``, for a tick the robot stands still without a solve."""
    return PredictionMsg(robot_id=leg.robot_id, priority=leg.priority, k=p.k, t0_s=p.t_s, dtau_s=dtau_s,
                         states=[(p.x_m, p.y_m, p.yaw_rad)] * (horizon_steps + 1), solve_ms=0.0,
                         solver_status=PREDICTION_STANDING_STILL)


PublishPrediction = Callable[[PredictionMsg], None]
OnResult = Callable[[Posture, NmpcResult], None]


async def drive(leg: Leg, *, drivetrain: Drivetrain, world: World, publish: PublishPrediction,
                on_result: OnResult | None = None, then: Pallet = "keep",
                joined: Callable[[int], None] | None = None,
                leaving: Callable[[Posture], str | None] | None = None) -> LegOutcome:
    """Run ``leg`` tick by tick (steps A-F) until it ends; leave the lock-step with ``then`` done. ``joined`` is
    called with the tick once the robot has commanded its first tick (it is in the lock-step wait from then on),
    ``leaving`` with the leg's last posture just before it leaves (a bridge of the clock to what the robot does
    next; it returns the bridge's key, which the leg's last commands name)."""
    params, nmpc = leg.params, leg.nmpc
    n, dtau = nmpc.params.horizon_steps, nmpc.params.dtau_s
    loop = asyncio.get_running_loop()
    here = drivetrain.posture
    if here is not None:
        # My path is out from now on, but this tick I stand still without a solve: say so, or a lower-
        # priority robot that already sees the path waits for a Q* of this tick that never comes.
        publish(standing_still(leg, here, n, dtau))
    # Join the lock-step wait set standing still: from the next tick on the plant waits for every command
    # of this leg, so each command lasts exactly one tick. Joined at the newest posture (the clock is held
    # while the leg is planned: no newer one may come); a join for a tick already stepped is waited for from
    # the next (plant.node.TickGate), so the first moving command is for the same tick either way.
    p = await drivetrain.newest_posture()
    publish(standing_still(leg, p, n, dtau))
    drivetrain.command(p.k, 0.0, 0.0)
    if joined is not None:
        joined(p.k)
    bridge: str | None = None  # the bridge to what the robot does next, once the leg ends (``leaving``)
    try:
        while True:
            p = await drivetrain.next_posture()  # (A)
            if leg.aborted:
                return LegOutcome.ABORTED
            t_tick = loop.time()
            k_needed = p.k - 1 if params.predictions == "previous_tick" else p.k
            missing = await _await_higher(world, p, k_needed, leg.priority, params.prediction_wait_s)
            if missing:
                last = {rid: (world.predictions[rid].k if rid in world.predictions else None) for rid in missing}
                log.warning("%s: waited %.2f s at k=%d; no Q* of tick %d from %s (their last: %s); going on "
                            "with what I have", leg.robot_id, loop.time() - t_tick, p.k, k_needed, missing, last)
            world.take_arrived()
            nbs = world.neighbours(p.k, leg.priority, (p.x_m, p.y_m), k_higher=k_needed)
            if params.solve_off_loop:
                res = await asyncio.to_thread(leg.solve, p, nbs)  # (B, C/E)
            else:
                res = leg.solve(p, nbs)
            publish(PredictionMsg(  # (D)
                robot_id=leg.robot_id, priority=leg.priority, k=p.k, t0_s=p.t_s, dtau_s=dtau,
                states=[(float(s[0]), float(s[1]), float(s[2])) for s in res.predicted_states],
                solve_ms=res.solve_time_s * 1e3, solver_status=res.status.value))
            if on_result is not None:
                on_result(p, res)
            d = leg.decide(p, res)
            if d.outcome is not None and leaving is not None:
                # The leg ends with this tick: the bridge goes out first and this tick's command names it, so that
                # the plant never steps this tick without it (a declaration and a command can reach the plant in
                # either order) — the robot's next step starts at this tick on an idle and on a loaded machine.
                bridge = leaving(p)
                leaving = None
            drivetrain.command(p.k, d.v_mps, d.omega_radps, after_hold=bridge)  # (F)
            took = loop.time() - t_tick
            if took > params.slow_tick_warn_s:
                log.warning("%s: tick %d took %.2f s of wall time", leg.robot_id, p.k, took)
            if d.outcome is not None:
                return d.outcome
    finally:
        # Out of the wait set (also when cancelled): a robot that stops answering must not hold the clock.
        if leaving is not None:
            bridge = leaving(p)
        drivetrain.leave(p.k, pallet=then, after_hold=bridge)


async def _await_higher(world: World, p: Posture, k: int, me: Priority, bound_s: float) -> list[str]:
    """Steps C-E: wait (at most ``bound_s`` of wall time) for a Q* of tick ``k`` or later of the higher-priority
    robots nearby (``k`` is this tick, or the one before: ``RobotParams.predictions``); returns those still
    missing (empty when all arrived)."""
    deadline = asyncio.get_running_loop().time() + bound_s
    xy = (p.x_m, p.y_m)
    while True:
        world.take_arrived()
        missing = world.missing_predictions(k, me, xy)
        if not missing or asyncio.get_running_loop().time() >= deadline:
            return missing
        await world.wait_changed(deadline)


def failed(res: NmpcResult) -> bool:
    return res.status is NmpcStatus.FAILED_BRAKING


def back_out_waypoints(p: Posture, waypoints: np.ndarray, *, back_out_m: float,
                       is_free: Callable[[float, float], bool]) -> np.ndarray:
    """Leaving a dock (facing its machine) the robot first backs out straight, as a real one would: a
    forward arc out of a dock would graze the machine. ``waypoints`` unchanged if the spot behind is not free."""
    here = np.array([p.x_m, p.y_m])
    back = here - back_out_m * np.array([math.cos(p.yaw_rad), math.sin(p.yaw_rad)])
    if not is_free(float(back[0]), float(back[1])):
        return waypoints
    rest = np.asarray(waypoints, dtype=float)
    j = int(np.argmin(np.linalg.norm(rest - back, axis=1)))
    tail = rest[j + 1:] if j + 1 < len(rest) else rest[-1:]
    return np.vstack([here, back, tail])
