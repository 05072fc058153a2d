"""The interface between a robot's controller and its wheels, with a bus side and simulated sides.

STYLE item 1 (rosys ``Wheels``): the leg controller talks to a ``Drivetrain`` and does not know
what is behind it. Requires: a robot id. Provides:

- ``Drivetrain``: ``posture`` / ``next_posture()`` (the measured posture, one per plant tick),
  ``command(k, v, ω)`` (the command for tick ``k``; the first one joins the lock-step wait set),
  ``leave(k)`` (out of the wait set, standing still), ``attach_pallet(k)`` / ``detach_pallet(k)``;
- ``BusDrivetrain``: the plant process over the bus (``robot/<id>/posture`` in, ``robot/<id>/cmd``
  out; the robot takes its own posture only from its own posture key);
- ``SimFloor``: an in-process lock-step plant for tests and benchmarks: tick ``k`` advances once every
  joined robot commanded it, then the bodies move by one control period. Its bodies are
  ``KinematicBodies`` (the NMPC's own CasADi unicycle step, optionally sub-stepped: STYLE item 5) or
  ``SimBodies`` around a ``plant.sim.PlantSim``-like MuJoCo plant (passed in: agents never import the
  plant package). ``SimFloor.drivetrain(id)`` gives each robot its ``SimDrivetrain``.
"""

from __future__ import annotations

import abc
import asyncio
import math
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from agents.robot.navigation.unicycle import UnicycleModel
from bus.messages import Posture, RobotCmd
from fabcore.errors import ControlError

if TYPE_CHECKING:
    from bus.protocol import MessageBus

Pallet = Literal["keep", "attach", "detach"]


class Drivetrain(abc.ABC):
    """Posture in, command out, for one robot (see the module docstring).

    Subclasses deliver each measured posture with ``_deliver`` and send commands in ``_send``; ``run``
    is whatever keeps postures coming (a bus subscription), run by the owner in its task group.
    """

    robot_id: str

    def __init__(self, robot_id: str) -> None:
        self.robot_id = robot_id
        self.odometer_m = 0.0
        self._posture: Posture | None = None
        self._new: Posture | None = None
        self._event = asyncio.Event()
        self.on_posture: Callable[[Posture], None] | None = None  # told of each measured posture as it comes

    @property
    def posture(self) -> Posture | None:
        """The newest measured posture (None before the first one)."""
        return self._new if self._new is not None else self._posture

    def _deliver(self, p: Posture) -> None:
        last = self.posture
        if last is not None:
            self.odometer_m += math.hypot(p.x_m - last.x_m, p.y_m - last.y_m)
        self._new = p
        self._event.set()
        if self.on_posture is not None:
            self.on_posture(p)

    async def next_posture(self) -> Posture:
        """Wait for a posture newer than the last one returned; the newest if several arrived."""
        while self._new is None:
            self._event.clear()
            await self._event.wait()
        p, self._new = self._new, None
        self._posture = p
        return p

    async def newest_posture(self) -> Posture:
        """The newest posture without waiting for another one (``next_posture`` if none came yet). To join the
        lock-step at: a robot that holds the clock while it plans its leg must not wait for a tick that its own
        hold keeps from coming (the last leg's last posture is the newest when the clock was held throughout)."""
        if self._new is None and self._posture is not None:
            return self._posture
        return await self.next_posture()

    async def run(self) -> None:
        """Keep postures coming (nothing to do for an in-process floor, which delivers them itself)."""
        await asyncio.Event().wait()

    @abc.abstractmethod
    def _send(self, cmd: RobotCmd) -> None: ...

    def command(self, k: int, v_mps: float, omega_radps: float, *, after_hold: str | None = None) -> None:
        """Drive with (v, ω) during tick ``k``; the first command joins the lock-step wait set. ``after_hold``: a
        hold of this robot's the plant must have seen before it steps tick ``k`` (``RobotCmd.after_hold``)."""
        self._send(RobotCmd(robot_id=self.robot_id, k=k, v_mps=v_mps, omega_radps=omega_radps, active=True,
                            after_hold=after_hold))

    def leave(self, k: int, *, pallet: Pallet = "keep", after_hold: str | None = None) -> None:
        """Stand still and leave the lock-step wait set from tick ``k`` on."""
        self._send(RobotCmd(robot_id=self.robot_id, k=k, v_mps=0.0, omega_radps=0.0, pallet=pallet, active=False,
                            after_hold=after_hold))

    def attach_pallet(self, k: int) -> None:
        self.leave(k, pallet="attach")

    def detach_pallet(self, k: int) -> None:
        self.leave(k, pallet="detach")


class BusDrivetrain(Drivetrain):
    """The plant process on the bus: postures from ``robot/<id>/posture``, commands to ``robot/<id>/cmd``."""

    def __init__(self, bus: MessageBus, robot_id: str) -> None:
        super().__init__(robot_id)
        self._bus = bus
        self._key_cmd = bus.keys.cmd(robot_id)
        self._sub = bus.subscribe(bus.keys.posture(robot_id), Posture, mode="latest")
        self._last_cmd: RobotCmd | None = None

    async def run(self) -> None:
        async for r in self._sub:
            if r.v.robot_id != self.robot_id:  # payloads cannot lie: the key's id must be the payload's
                continue
            p, last, cmd = r.v, self.posture, self._last_cmd
            if last is not None and p.k == last.k and p.t_s == last.t_s:
                # The same tick again: the plant asks once more after it was cut off (a command sent meanwhile
                # may be lost). Repeat the answer already given, if any; the tick is not a new one to solve.
                if cmd is not None and cmd.k == p.k:
                    self._bus.put(self._key_cmd, cmd, block=True)
                continue
            self._deliver(p)

    def _send(self, cmd: RobotCmd) -> None:
        # Lock-step: every command is a tick the plant waits for, never dropped under congestion.
        self._last_cmd = cmd
        self._bus.put(self._key_cmd, cmd, block=True)


# --- in-process plants -------------------------------------------------------------------------
class Bodies(Protocol):
    """What ``SimFloor`` moves: robots commanded per control period."""

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None: ...

    def advance(self, duration_s: float) -> list[Any]:
        """Move every body; returns the contacts seen (plant-specific objects)."""
        ...

    def state(self, robot_id: str) -> Posture:
        """The body's measured posture (its ``k`` is the caller's to set)."""
        ...

    def set_carrying(self, robot_id: str, carrying: bool) -> None: ...

    def carrying(self, robot_id: str) -> bool: ...


class KinematicBodies:
    """Kinematic unicycles: the model's Euler step applied to the commanded (v, ω).

    Requires: the shared ``UnicycleModel`` and the start poses (x, y, yaw). ``substeps`` Euler sub-steps per
    period (1 = exactly the NMPC's prediction model; more = a model mismatch)."""

    def __init__(self, model: UnicycleModel, starts: Mapping[str, tuple[float, float, float]], *,
                 substeps: int = 1) -> None:
        if substeps < 1:
            raise ControlError("substeps must be >= 1")
        self._model = model
        self._substeps = substeps
        self._q = {rid: np.array([x, y, yaw, 0.0, 0.0]) for rid, (x, y, yaw) in starts.items()}
        self._u = {rid: np.zeros(2) for rid in starts}
        self._carrying: dict[str, bool] = dict.fromkeys(starts, False)
        self._t = 0.0

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None:
        if robot_id not in self._q:
            raise ControlError(f"unknown robot {robot_id!r}")
        self._u[robot_id] = np.array([v_mps, omega_radps], dtype=float)

    def advance(self, duration_s: float) -> list[Any]:
        h = duration_s / self._substeps
        for rid, q in self._q.items():
            for _ in range(self._substeps):
                q = self._model.step_np(q, self._u[rid], 0.0, h)
            self._q[rid] = q
        self._t += duration_s
        return []

    def state(self, robot_id: str) -> Posture:
        q, u = self._q[robot_id], self._u[robot_id]
        return Posture(robot_id=robot_id, k=0, t_s=self._t, x_m=float(q[0]), y_m=float(q[1]),
                       yaw_rad=math.atan2(math.sin(q[2]), math.cos(q[2])), v_mps=float(u[0]), omega_radps=float(u[1]),
                       carrying=self._carrying[robot_id])

    def set_carrying(self, robot_id: str, carrying: bool) -> None:
        self._carrying[robot_id] = carrying

    def carrying(self, robot_id: str) -> bool:
        return self._carrying[robot_id]


class SimBodies:
    """A ``plant.sim.PlantSim``-like MuJoCo plant as ``Bodies`` (duck-typed: agents never import plant)."""

    def __init__(self, sim: Any) -> None:
        self.sim = sim
        self.contacts: list[Any] = []

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None:
        self.sim.set_command(robot_id, float(v_mps), float(omega_radps))

    def advance(self, duration_s: float) -> list[Any]:
        seen: list[Any] = list(self.sim.step_for(duration_s))
        self.contacts.extend(seen)
        return seen

    def state(self, robot_id: str) -> Posture:
        p: Posture = self.sim.posture(robot_id)
        return p

    def set_carrying(self, robot_id: str, carrying: bool) -> None:
        if carrying and not self.sim.carrying(robot_id):
            self.sim.attach_pallet(robot_id)
        elif not carrying and self.sim.carrying(robot_id):
            self.sim.detach_pallet(robot_id)

    def carrying(self, robot_id: str) -> bool:
        return bool(self.sim.carrying(robot_id))


TickListener = Callable[[int, float, Mapping[str, Posture]], None]


class SimFloor:
    """An in-process lock-step plant: tick ``k`` advances once every joined robot answered it.

    Requires: ``Bodies`` holding the robots and the control period. Provides ``drivetrain(id)`` per robot,
    ``add_listener(fn)`` (called with k, t and every posture after each tick, e.g. to feed worlds or a
    log) and ``run(...)``: the clock, until ``stop()`` returns True or ``max_ticks`` passed.
    """

    def __init__(self, bodies: Bodies, robot_ids: Iterable[str], *, period_s: float) -> None:
        self.bodies = bodies
        self.period_s = period_s
        self.k = 0
        self.t_s = 0.0
        self._ids = tuple(robot_ids)
        self._drivetrains: dict[str, SimDrivetrain] = {}
        self._joined: set[str] = set()
        self._answered: set[str] = set()
        self._latest: dict[str, RobotCmd] = {}
        self._listeners: list[TickListener] = []
        self._wake = asyncio.Event()
        self.applied: dict[str, tuple[float, float]] = dict.fromkeys(self._ids, (0.0, 0.0))
        """The (v, ω) each robot drove with during the last tick."""

    def drivetrain(self, robot_id: str) -> SimDrivetrain:
        if robot_id not in self._ids:
            raise ControlError(f"unknown robot {robot_id!r}")
        if robot_id not in self._drivetrains:
            dt = SimDrivetrain(self, robot_id)
            dt._deliver(self.posture(robot_id))  # the current tick's posture: a new drivetrain answers it
            self._drivetrains[robot_id] = dt
        return self._drivetrains[robot_id]

    def add_listener(self, fn: TickListener) -> None:
        self._listeners.append(fn)

    def posture(self, robot_id: str) -> Posture:
        return self.bodies.state(robot_id).model_copy(update={"k": self.k, "t_s": self.t_s})

    def offer(self, cmd: RobotCmd) -> None:
        rid = cmd.robot_id
        if cmd.pallet != "keep":
            self.bodies.set_carrying(rid, cmd.pallet == "attach")
        if not cmd.active:
            self._joined.discard(rid)
            self._answered.discard(rid)
            self._latest[rid] = cmd
        elif cmd.k >= self.k:
            if rid not in self._answered:
                self._latest[rid] = cmd  # the first command of a tick is the one applied
            self._joined.add(rid)
            self._answered.add(rid)
        self._wake.set()

    def _publish(self) -> None:
        postures = {rid: self.posture(rid) for rid in self._ids}
        for rid, dt in self._drivetrains.items():
            last = dt.posture
            if last is None or last.k < self.k:  # a drivetrain made this tick already has its posture
                dt._deliver(postures[rid])
        for fn in self._listeners:
            fn(self.k, self.t_s, postures)

    async def run(self, *, stop: Callable[[], bool], max_ticks: int, wait_for: Iterable[str] = ()) -> int:
        """Tick until ``stop()`` or ``max_ticks``; the first tick waits until ``wait_for`` joined. Returns ticks."""
        first = set(wait_for)
        self._publish()
        for _ in range(max_ticks):
            while not (first <= self._joined and self._joined <= self._answered):
                self._wake.clear()
                await self._wake.wait()
            first = set()
            for rid in self._ids:
                cmd = self._latest.get(rid)
                vw = (cmd.v_mps, cmd.omega_radps) if cmd is not None and cmd.active else (0.0, 0.0)
                self.bodies.set_command(rid, *vw)
                self.applied[rid] = vw
            self.bodies.advance(self.period_s)
            self.k += 1
            self.t_s = self.k * self.period_s
            self._answered.clear()
            self._publish()
            await asyncio.sleep(0)  # let the robots see this tick
            if stop():
                break
        return self.k


class SimDrivetrain(Drivetrain):
    """One robot's drivetrain on a ``SimFloor``."""

    def __init__(self, floor: SimFloor, robot_id: str) -> None:
        super().__init__(robot_id)
        self._floor = floor

    def _send(self, cmd: RobotCmd) -> None:
        self._floor.offer(cmd)
