"""Several robots' legs driven together on an in-process ``SimFloor``, with the cell's own loop.

Requires: a ``SimFloor`` holding the robots, one ``Leg`` per robot (its priority set), the scenario and
``RobotParams``. Provides ``run_legs``: every robot runs ``leg.drive`` — the same steps-A-F loop the
robot agent runs in the cell — against its own ``World``, which is fed here the way the bus feeds it
(every posture after each tick, every published Q* at once, every leg's path with its priority, all
robots alive); and ``LegRunLog``, the per-tick record (postures, applied commands, NMPC results).
Used by the Figure-5 tests and ``bench/mpc.py``; no bus involved.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.robot.drivetrain import SimFloor
from agents.robot.leg import Leg, LegOutcome, drive
from agents.robot.navigation.nmpc import NmpcResult
from agents.robot.params import RobotParams
from agents.robot.world import World
from bus.messages import PathMsg, Posture, PredictionMsg
from fabcore.scenario import Scenario


@dataclass
class LegRunLog:
    """Per-tick record; index 0 of positions is the posture before the first tick."""

    dtau_s: float
    ids: tuple[str, ...]  # by priority, highest first
    paths: dict[str, np.ndarray]
    t_s: list[float] = field(default_factory=list)
    xy_m: dict[str, list[np.ndarray]] = field(default_factory=dict)
    yaw_rad: dict[str, list[float]] = field(default_factory=dict)
    cmd: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    measured_v: dict[str, list[float]] = field(default_factory=dict)
    measured_omega: dict[str, list[float]] = field(default_factory=dict)
    results: dict[str, list[NmpcResult]] = field(default_factory=dict)
    result_t_s: dict[str, list[float]] = field(default_factory=dict)  # when each result was solved
    outcomes: dict[str, LegOutcome] = field(default_factory=dict)
    reached: dict[str, bool] = field(default_factory=dict)

    def positions(self, robot_id: str) -> np.ndarray:
        return np.array(self.xy_m[robot_id])

    def commands(self, robot_id: str) -> np.ndarray:
        """(n, 2) applied v, ω per tick."""
        return np.array(self.cmd[robot_id])

    def distance_m(self, a: str | None = None, b: str | None = None) -> np.ndarray:
        """R_ab at every logged instant (default: the first two robots)."""
        a, b = a or self.ids[0], b or self.ids[1]
        return np.linalg.norm(self.positions(a) - self.positions(b), axis=1)

    def min_separation_m(self) -> float:
        return min(float(np.min(self.distance_m(a, b))) for i, a in enumerate(self.ids) for b in self.ids[i + 1:])

    def accelerations(self, robot_id: str) -> tuple[np.ndarray, np.ndarray]:
        """Commanded a_x = Δv/Δτ (from rest) and a_y = v ω per tick."""
        c = np.vstack([[0.0, 0.0], self.commands(robot_id)])
        return np.diff(c[:, 0]) / self.dtau_s, c[1:, 0] * c[1:, 1]

    def lateral_offsets(self, robot_id: str) -> np.ndarray:
        return np.array([r.d_m for r in self.results[robot_id]])


def leg_path(leg: Leg, task_id: str) -> PathMsg:
    """The path message a world needs of a leg: who drives it and with which priority (``idle``: ended)."""
    end = (float(leg.waypoints_xy_m[-1][0]), float(leg.waypoints_xy_m[-1][1]))
    return PathMsg(robot_id=leg.robot_id, priority=leg.priority, task_id=task_id, t0_s=0.0, dt_s=1.0,
                   resolution_m=1.0, cells=[(0, 0)], waypoints_m=[end])


def idle_path(leg: Leg) -> PathMsg:
    return leg_path(leg, "idle")


async def run_legs(floor: SimFloor, legs: Sequence[Leg], *, scenario: Scenario, params: RobotParams,
                   max_ticks: int, goal_tolerance_m: float = 0.1) -> LegRunLog:
    """Drive every leg to its end (or ``max_ticks``); see the module docstring."""
    ids = tuple(leg.robot_id for leg in sorted(legs, key=lambda lg: lg.priority.key()))
    dtau = legs[0].nmpc.params.dtau_s
    log = LegRunLog(dtau_s=dtau, ids=ids, paths={lg.robot_id: lg.waypoints_xy_m.copy() for lg in legs})
    worlds: dict[str, World] = {}
    for leg in legs:
        keep = leg.nmpc.params.delta_m + leg.nmpc.params.safety_margin_m
        w = World(leg.robot_id, scenario, params=params, keep_m=keep)
        for other in legs:
            w.note_alive(other.robot_id, True)
            w.note_path(leg_path(other, "leg"))
        worlds[leg.robot_id] = w
        for key in ("xy_m", "yaw_rad", "cmd", "measured_v", "measured_omega", "results", "result_t_s"):
            getattr(log, key)[leg.robot_id] = []

    def record(k: int, t_s: float, postures: Mapping[str, Posture]) -> None:
        log.t_s.append(t_s)
        for rid in ids:
            p = postures[rid]
            log.xy_m[rid].append(np.array([p.x_m, p.y_m]))
            log.yaw_rad[rid].append(p.yaw_rad)
            log.measured_v[rid].append(p.v_mps)
            log.measured_omega[rid].append(p.omega_radps)
            if k > 0:
                log.cmd[rid].append(floor.applied[rid])
            for w in worlds.values():
                w.note_posture(p)

    def publish(q: PredictionMsg) -> None:  # the bus, in one process: every world sees it at once
        for w in worlds.values():
            w.note_prediction(q)

    def on_result(rid: str) -> Callable[[Posture, NmpcResult], None]:
        def note(p: Posture, res: NmpcResult) -> None:
            log.results[rid].append(res)
            log.result_t_s[rid].append(p.t_s)
        return note

    drivetrains = {leg.robot_id: floor.drivetrain(leg.robot_id) for leg in legs}

    async def drive_leg(leg: Leg) -> LegOutcome:
        try:
            return await drive(leg, drivetrain=drivetrains[leg.robot_id], world=worlds[leg.robot_id],
                               publish=publish, on_result=on_result(leg.robot_id))
        finally:  # standing still from now on: as the agent does, say so with an idle path
            for w in worlds.values():
                w.note_path(idle_path(leg))

    floor.add_listener(record)
    tasks: dict[str, asyncio.Task[LegOutcome]] = {}
    async with asyncio.TaskGroup() as tg:
        for leg in legs:
            tasks[leg.robot_id] = tg.create_task(drive_leg(leg))
        await floor.run(stop=lambda: all(t.done() for t in tasks.values()), max_ticks=max_ticks,
                        wait_for=[lg.robot_id for lg in legs])
        for t in tasks.values():
            if not t.done():
                t.cancel()
    for leg in legs:
        t = tasks[leg.robot_id]
        if not t.cancelled():
            log.outcomes[leg.robot_id] = t.result()
        goal = np.asarray(leg.goal_xy_m)
        log.reached[leg.robot_id] = bool(np.linalg.norm(log.xy_m[leg.robot_id][-1] - goal) <= goal_tolerance_m)
    return log
