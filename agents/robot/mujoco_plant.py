"""Adapter: the MuJoCo plant (``plant.sim.PlantSim``) as the navigation ``Plant`` interface.

Requires: an object with PlantSim's API — ``set_command(robot_id, v_mps, omega_radps)``,
``step_for(duration_s) -> list[Contact]``, ``posture(robot_id) -> RobotPosture`` (x_m, y_m, yaw_rad,
v_mps, omega_radps, t_s) and ``time_s``. It is passed in (duck-typed), so agents never import the
plant package (the layering of DESIGN.md); tests and benchmarks build the ``PlantSim``.
Provides: ``MujocoPlant`` (a ``navigation.twobot.Plant``) and the contacts seen so far.
"""

from __future__ import annotations

from typing import Any, Protocol

from agents.robot.navigation.twobot import Plant, Posture


class SimLike(Protocol):
    """The part of ``plant.sim.PlantSim`` the adapter uses."""

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None: ...

    def step_for(self, duration_s: float) -> list[Any]: ...

    def posture(self, robot_id: str) -> Any: ...

    @property
    def time_s(self) -> float: ...


class MujocoPlant(Plant):
    """The MuJoCo plant behind the ``Plant`` interface.

    Requires: a ``PlantSim``-like object. Provides: ``set_command``, ``advance`` (``step_for``),
    ``posture`` (measured, incl. the measured body velocities), ``time_s`` and ``contacts``
    (every contact the plant reported, in order).
    """

    def __init__(self, sim: SimLike) -> None:
        self.sim = sim
        self.contacts: list[Any] = []

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None:
        self.sim.set_command(robot_id, float(v_mps), float(omega_radps))

    def advance(self, duration_s: float) -> None:
        self.contacts.extend(self.sim.step_for(duration_s))

    def posture(self, robot_id: str) -> Posture:
        p = self.sim.posture(robot_id)
        return Posture(
            x_m=float(p.x_m), y_m=float(p.y_m), yaw_rad=float(p.yaw_rad),
            v_mps=float(p.v_mps), omega_radps=float(p.omega_radps), t_s=float(p.t_s),
        )

    @property
    def time_s(self) -> float:
        return float(self.sim.time_s)
