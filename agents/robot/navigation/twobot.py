"""The paper's steps A-F for two robots, the plant interface and a kinematic unicycle plant.

Requires: numpy; ``UnicycleModel``; two ``Nmpc`` controllers with their paths set; a ``Plant``.
Provides:

* ``Posture`` — a plant's measurement of one robot (x, y, yaw, v, ω, t).
* ``Plant`` — the drivetrain interface (STYLE item 1): ``set_command``, ``advance``, ``posture``,
  ``time_s``. ``KinematicPlant`` is the simulated side built from the same CasADi unicycle step as the
  NMPC; ``agents.robot.mujoco_plant.MujocoPlant`` adapts the MuJoCo plant.
* ``TwoRobotRoutine`` — steps A-F: (A) read both postures; (B) each NMPC computes s, d to its path;
  (C) robot 2 (higher priority) solves Eq. 12; (D) publishes Q2*; (E) robot 1 solves Eq. 13 with
  Q2*; (F) both apply u*(0); the plant advances Δτ; repeat. ``run`` returns a ``TwoRobotLog``.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from agents.robot.navigation.nmpc import NeighbourPrediction, Nmpc, NmpcResult
from agents.robot.navigation.unicycle import UnicycleModel
from fabcore.errors import ControlError


@dataclass(frozen=True, kw_only=True)
class Posture:
    """One robot's measured posture (the paper's global localisation system)."""

    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float = 0.0
    omega_radps: float = 0.0
    t_s: float = 0.0


class Plant(abc.ABC):
    """The drivetrain side of the control loop: commands in, postures out.

    Requires: robot ids known to the plant. Provides: a command per robot held until the next
    ``set_command``, ``advance(duration_s)`` of simulated time, and measured postures.
    """

    @abc.abstractmethod
    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None: ...

    @abc.abstractmethod
    def advance(self, duration_s: float) -> None: ...

    @abc.abstractmethod
    def posture(self, robot_id: str) -> Posture: ...

    @property
    @abc.abstractmethod
    def time_s(self) -> float: ...


class KinematicPlant(Plant):
    """A kinematic unicycle plant: the model's Euler step applied to the commanded (v, ω).

    Requires: the shared ``UnicycleModel`` and the initial postures. Provides: the ``Plant`` interface;
    ``substeps`` Euler sub-steps per ``advance`` (1 = exactly the NMPC's prediction model).
    """

    def __init__(self, model: UnicycleModel, initial: Mapping[str, Posture], *, substeps: int = 1) -> None:
        if substeps < 1:
            raise ControlError("substeps must be >= 1")
        self._model = model
        self._substeps = substeps
        self._q = {rid: np.array([p.x_m, p.y_m, p.yaw_rad, 0.0, 0.0]) for rid, p in initial.items()}
        self._u = {rid: np.zeros(2) for rid in initial}
        self._t = 0.0

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None:
        if robot_id not in self._q:
            raise ControlError(f"unknown robot {robot_id!r}")
        self._u[robot_id] = np.array([v_mps, omega_radps], dtype=float)

    def advance(self, duration_s: float) -> None:
        h = duration_s / self._substeps
        for rid, q in self._q.items():
            for _ in range(self._substeps):
                q = self._model.step_np(q, self._u[rid], 0.0, h)
            self._q[rid] = q
        self._t += duration_s

    def posture(self, robot_id: str) -> Posture:
        q, u = self._q[robot_id], self._u[robot_id]
        yaw = math.atan2(math.sin(q[2]), math.cos(q[2]))
        return Posture(x_m=float(q[0]), y_m=float(q[1]), yaw_rad=yaw, v_mps=float(u[0]),
                       omega_radps=float(u[1]), t_s=self._t)

    @property
    def time_s(self) -> float:
        return self._t


@dataclass(frozen=True, kw_only=True)
class TwoRobotParams:
    """Tuning of the two-robot routine."""

    max_steps: int = 400
    goal_tolerance_m: float = 0.1
    stop_speed_mps: float = 0.02


@dataclass(frozen=True, kw_only=True)
class RobotSpec:
    """One robot of the routine: its id, its controller (path already set) and its planned path."""

    robot_id: str
    nmpc: Nmpc
    path_xy_m: np.ndarray


@dataclass
class TwoRobotLog:
    """Per-tick record of a run; index 0 is the initial posture. Arrays are filled by ``finish``."""

    dtau_s: float
    ids: tuple[str, str]  # (high, low)
    paths: dict[str, np.ndarray]
    t_s: list[float] = field(default_factory=list)
    xy_m: dict[str, list[np.ndarray]] = field(default_factory=dict)
    yaw_rad: dict[str, list[float]] = field(default_factory=dict)
    cmd: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    measured_v: dict[str, list[float]] = field(default_factory=dict)
    measured_omega: dict[str, list[float]] = field(default_factory=dict)
    results: dict[str, list[NmpcResult]] = field(default_factory=dict)
    reached: dict[str, bool] = field(default_factory=dict)

    def positions(self, robot_id: str) -> np.ndarray:
        return np.array(self.xy_m[robot_id])

    def commands(self, robot_id: str) -> np.ndarray:
        """(n, 2) commanded v, ω; the command before the first tick is (0, 0)."""
        return np.array(self.cmd[robot_id])

    def distance_m(self) -> np.ndarray:
        """R12 at every logged instant."""
        a, b = self.ids
        return np.linalg.norm(self.positions(a) - self.positions(b), axis=1)

    def accelerations(self, robot_id: str) -> tuple[np.ndarray, np.ndarray]:
        """Commanded a_x = Δv/Δτ (from rest) and a_y = v ω per tick."""
        c = np.vstack([[0.0, 0.0], self.commands(robot_id)])
        return np.diff(c[:, 0]) / self.dtau_s, c[1:, 0] * c[1:, 1]

    def lateral_offsets(self, robot_id: str) -> np.ndarray:
        return np.array([r.d_m for r in self.results[robot_id]])


class TwoRobotRoutine:
    """Steps A-F of the paper for a higher-priority robot 2 and a lower-priority robot 1.

    Requires: a ``Plant`` holding both robots, two ``RobotSpec`` (controllers with paths set), and
    ``TwoRobotParams``. Provides: ``tick()`` (one cycle A-F) and ``run()`` (until both reach their goals
    or ``max_steps``), logging into ``log``.
    """

    def __init__(self, plant: Plant, high: RobotSpec, low: RobotSpec, *, params: TwoRobotParams) -> None:
        if abs(high.nmpc.params.dtau_s - low.nmpc.params.dtau_s) > 1e-12:
            raise ControlError("both controllers must use the same Δτ")
        self.plant = plant
        self.high = high
        self.low = low
        self.params = params
        self.dtau_s = high.nmpc.params.dtau_s
        ids = (high.robot_id, low.robot_id)
        self.log = TwoRobotLog(
            dtau_s=self.dtau_s, ids=ids,
            paths={
                high.robot_id: np.asarray(high.path_xy_m, float),
                low.robot_id: np.asarray(low.path_xy_m, float),
            },
        )
        for rid in ids:
            self.log.xy_m[rid] = []
            self.log.yaw_rad[rid] = []
            self.log.cmd[rid] = []
            self.log.measured_v[rid] = []
            self.log.measured_omega[rid] = []
            self.log.results[rid] = []
        self._record()

    def _record(self) -> None:
        self.log.t_s.append(self.plant.time_s)
        for rid in self.log.ids:
            p = self.plant.posture(rid)
            self.log.xy_m[rid].append(np.array([p.x_m, p.y_m]))
            self.log.yaw_rad[rid].append(p.yaw_rad)
            self.log.measured_v[rid].append(p.v_mps)
            self.log.measured_omega[rid].append(p.omega_radps)

    def tick(self) -> tuple[NmpcResult, NmpcResult]:
        # (A) postures; (B) s, d inside Nmpc.step; (C) robot 2 solves Eq. 12.
        ph = self.plant.posture(self.high.robot_id)
        pl = self.plant.posture(self.low.robot_id)
        rh = self.high.nmpc.step(ph.x_m, ph.y_m, ph.yaw_rad)
        # (D) publish Q2*; (E) robot 1 solves Eq. 13 against it.
        q2 = NeighbourPrediction(robot_id=self.high.robot_id, xy_m=rh.predicted_states[:, :2])
        rl = self.low.nmpc.step(pl.x_m, pl.y_m, pl.yaw_rad, neighbours=[q2])
        # (F) both apply u*(0).
        for spec, r in ((self.high, rh), (self.low, rl)):
            self.plant.set_command(spec.robot_id, r.v_mps, r.omega_radps)
            self.log.cmd[spec.robot_id].append((r.v_mps, r.omega_radps))
            self.log.results[spec.robot_id].append(r)
        self.plant.advance(self.dtau_s)
        self._record()
        return rh, rl

    def done(self) -> bool:
        for rid in self.log.ids:
            res = self.log.results[rid]
            if not res:
                return False
            xy = self.log.xy_m[rid][-1]
            goal = self.log.paths[rid][-1]
            if np.linalg.norm(xy - goal) > self.params.goal_tolerance_m:
                return False
            if abs(res[-1].v_mps) > self.params.stop_speed_mps:
                return False
        return True

    def run(self) -> TwoRobotLog:
        for _ in range(self.params.max_steps):
            self.tick()
            if self.done():
                break
        for rid in self.log.ids:
            goal = self.log.paths[rid][-1]
            dist = float(np.linalg.norm(self.log.xy_m[rid][-1] - goal))
            self.log.reached[rid] = dist <= self.params.goal_tolerance_m
        return self.log
