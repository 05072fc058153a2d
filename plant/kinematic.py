"""A kinematic plant with ``PlantSim``'s interface: unicycles on the floor, no physics.

Requires: a validated ``Scenario``. Provides ``KinematicSim``: the same methods ``plant.node.PlantNode``
uses of ``PlantSim`` (``robot_ids``, ``time_s``, ``set_command``, ``step_for``, ``posture(s)``, pallets),
with the command clipped to the robot's limits like the MuJoCo plant and the pose advanced by the exact
unicycle motion over each sub-step. Contacts are geometric: two chassis closer than two radii, or a
chassis overlapping a wall, machine or station (reported when they start). It is what the in-process
test tier runs on: deterministic, ~1000x faster than MuJoCo, no castor or wheel dynamics.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from bus.messages import Posture
from fabcore.errors import PlantError
from fabcore.scenario import Scenario
from plant.scene import edge_walls
from plant.sim import Contact


class KinematicSim:
    """Kinematic unicycles with ``PlantSim``'s interface (see the module docstring)."""

    def __init__(self, scenario: Scenario, *, substep_s: float = 0.02) -> None:
        self.scenario = scenario
        self.robot_ids: tuple[str, ...] = tuple(r.id for r in scenario.robots)
        self._index = {rid: i for i, rid in enumerate(self.robot_ids)}
        n = len(self.robot_ids)
        self._pose = np.array([[r.start.x_m, r.start.y_m, r.start.yaw_rad] for r in scenario.robots], dtype=float)
        self._u = np.zeros((n, 2))
        self._limits = np.array([[r.limits.v_max_mps, r.limits.omega_max_radps] for r in scenario.robots])
        self._carrying = [False] * n
        self._t = 0.0
        self._substep_s = substep_s
        self._radius_m = scenario.robot_body.chassis_radius_m
        self._boxes = [*scenario.obstacles(), *edge_walls(scenario)]  # the floor's edges are walls too
        self._box_ids = [str(getattr(b, "id", "wall")) for b in self._boxes]
        self._box_lo = np.array([[b.x_min_m, b.y_min_m] for b in self._boxes], dtype=float).reshape(-1, 2)
        self._box_hi = np.array([[b.x_max_m, b.y_max_m] for b in self._boxes], dtype=float).reshape(-1, 2)
        self._touching: set[tuple[str, str]] = set()

    @property
    def time_s(self) -> float:
        return self._t

    def _robot(self, robot_id: str) -> int:
        try:
            return self._index[robot_id]
        except KeyError:
            raise PlantError(f"the plant has no robot {robot_id!r} (robots: {', '.join(self.robot_ids)})") from None

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None:
        i = self._robot(robot_id)
        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            raise PlantError(f"non-finite command for {robot_id!r}: v={v_mps}, omega={omega_radps}")
        self._u[i] = np.clip([v_mps, omega_radps], -self._limits[i], self._limits[i])

    def restore(self, postures: Mapping[str, Posture], t_s: float) -> None:
        """As ``PlantSim.restore``: listed robots at their stored x, y, yaw, moving with their stored v and ω,
        carrying or not; time ``t_s``."""
        for rid, p in postures.items():
            i = self._robot(rid)
            if not all(math.isfinite(c) for c in (p.x_m, p.y_m, p.yaw_rad, p.v_mps, p.omega_radps)):
                raise PlantError(f"cannot restore robot {rid!r} at a non-finite posture {p}")
            self._pose[i] = (p.x_m, p.y_m, p.yaw_rad)
            self._u[i] = np.clip([p.v_mps, p.omega_radps], -self._limits[i], self._limits[i])
            self._carrying[i] = p.carrying
        self._t = float(t_s)
        self._touching.clear()

    def step_for(self, duration_s: float) -> list[Contact]:
        n_sub = max(1, round(duration_s / self._substep_s))
        if n_sub > 1 and not self._touching and self._out_of_reach(duration_s):
            # No contact can start this step (every robot is farther from every other body than both can
            # travel in it): the exact motion over the whole step is the same as over its sub-steps.
            n_sub = 1
        h = duration_s / n_sub
        started: list[Contact] = []
        for _ in range(n_sub):
            v, w = self._u[:, 0], self._u[:, 1]
            th = self._pose[:, 2]
            small = np.abs(w) < 1e-9
            w_safe = np.where(small, 1.0, w)
            dx = np.where(small, v * h * np.cos(th), v / w_safe * (np.sin(th + w * h) - np.sin(th)))
            dy = np.where(small, v * h * np.sin(th), -v / w_safe * (np.cos(th + w * h) - np.cos(th)))
            self._pose[:, 0] += dx
            self._pose[:, 1] += dy
            self._pose[:, 2] = np.arctan2(np.sin(th + w * h), np.cos(th + w * h))
            self._t += h
            started.extend(self._contacts())
        return started

    def _out_of_reach(self, duration_s: float) -> bool:
        """True if within ``duration_s`` no chassis can reach another chassis or a box (each robot moves at most
        |v|·duration along its arc)."""
        reach = np.abs(self._u[:, 0]) * duration_s
        r = self._radius_m
        xy = self._pose[:, :2]
        n = len(self.robot_ids)
        if n > 1:
            d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
            room = d - 2 * r - reach[:, None] - reach[None, :]
            np.fill_diagonal(room, np.inf)
            if float(room.min()) <= 0.0:
                return False
        if len(self._boxes):
            near = np.clip(xy[:, None, :], self._box_lo[None, :, :], self._box_hi[None, :, :])
            gap = np.hypot(near[..., 0] - xy[:, None, 0], near[..., 1] - xy[:, None, 1])
            if float((gap - r - reach[:, None]).min()) <= 0.0:
                return False
        return True

    def _contacts(self) -> list[Contact]:
        """The contacts that started in this sub-step (vectorised: every robot pair and robot-box pair at once;
        Python only for the pairs that touch)."""
        now: set[tuple[str, str]] = set()
        where: dict[tuple[str, str], tuple[float, float]] = {}
        r = self._radius_m
        xy = self._pose[:, :2]
        n = len(self.robot_ids)
        if n > 1:
            d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
            for i, j in zip(*np.nonzero(np.triu(d < 2 * r, k=1)), strict=True):
                pair = (self.robot_ids[i], self.robot_ids[j])
                now.add(pair)
                where[pair] = (float((xy[i, 0] + xy[j, 0]) / 2), float((xy[i, 1] + xy[j, 1]) / 2))
        if len(self._boxes):
            near = np.clip(xy[:, None, :], self._box_lo[None, :, :], self._box_hi[None, :, :])  # n x B x 2
            gap = np.hypot(near[..., 0] - xy[:, None, 0], near[..., 1] - xy[:, None, 1])
            for i, b in zip(*np.nonzero(gap < r), strict=True):
                pair = (self.robot_ids[i], self._box_ids[b])
                now.add(pair)
                where[pair] = (float(near[i, b, 0]), float(near[i, b, 1]))
        started = [Contact(a=p[0], b=p[1], t_s=self._t, pos_m=where[p]) for p in sorted(now - self._touching)]
        self._touching = now
        return started

    def posture(self, robot_id: str, *, k: int = 0) -> Posture:
        i = self._robot(robot_id)
        x, y, th = self._pose[i]
        return Posture(robot_id=robot_id, k=k, t_s=self._t, x_m=float(x), y_m=float(y), yaw_rad=float(th),
                       v_mps=float(self._u[i, 0]), omega_radps=float(self._u[i, 1]), carrying=self._carrying[i])

    def postures(self, *, k: int = 0) -> dict[str, Posture]:
        return {rid: self.posture(rid, k=k) for rid in self.robot_ids}

    def positions_m(self) -> np.ndarray:
        """Every robot's (x, y) [m], in ``robot_ids`` order (a copy; cheaper than ``postures``)."""
        return self._pose[:, :2].copy()

    def attach_pallet(self, robot_id: str) -> None:
        self._carrying[self._robot(robot_id)] = True

    def detach_pallet(self, robot_id: str) -> None:
        self._carrying[self._robot(robot_id)] = False

    def carrying(self, robot_id: str) -> bool:
        return self._carrying[self._robot(robot_id)]
