"""The in-process plant: MuJoCo physics of the factory floor, stepped by (v, ω) commands.

Requires: a validated ``Scenario``; optional ``SimParams`` and ``SceneParams``.
Provides: ``PlantSim`` — set a robot's (v, ω) command, step the physics, read measured postures, the contacts
that started (robot-robot and robot-obstacle), and pallet load state. No bus, no clock of its own: the plant
process (plant/node.py) wraps it for lock-step or real-time pacing.

Determinism: MuJoCo steps single-threaded with no randomness, so the same scenario, parameters and command
sequence give bit-identical postures in two ``PlantSim`` instances (also in two processes on one machine and
build of MuJoCo).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import mujoco
import numpy as np

from bus.messages import Posture
from fabcore.errors import PlantError
from fabcore.scenario import Machine, Scenario, Station, Wall
from plant.scene import (
    SceneParams,
    build_spec,
    compile_spec,
    edge_walls,
    pallet_body,
    robot_part,
    wheel_speed_max_radps,
)


@dataclass(frozen=True, kw_only=True)
class Contact:
    """A contact between two entities that started at ``t_s``.

    ``a`` is a robot, ``b`` a robot or an obstacle (wall, machine, station); ``pos_m`` is the contact point.
    """

    a: str
    b: str
    t_s: float
    pos_m: tuple[float, float]


@dataclass(frozen=True, kw_only=True)
class SimParams:
    """Tuning of the simulator.

    Requires: positive limits where given.
    Provides: ``contact_release_s`` — contact debouncing; ``drive_accel_factor`` — the motor drivers'
    set-point ramp; ``wheel_speed_max_radps`` — the motor speed limit; ``None`` means the speed a wheel needs
    for the robot's own (v_max, ω_max), i.e. (v_max + ω_max · track/2) / wheel radius, so any command within
    the robot's limits is reachable. A command that needs a faster wheel is scaled down on both wheels alike
    (the curvature v/ω is kept).
    """

    wheel_speed_max_radps: float | None = None
    drive_accel_factor: float | None = 2.0
    """Drive-controller ramp: the set-point (v, ω) moves towards the command at most ``factor · a_x_max`` and
    ``factor · ω̇_max`` (the robot's limits); ``None``: set-points jump (a step from +v_max to -v_max then
    pitches the robot onto its nose, as a real one would)."""
    contact_release_s: float = 0.1
    """A contact has ended once the two entities were apart this long (debounces chattering contacts)."""
    scene: SceneParams = field(default_factory=SceneParams)


class PlantSim:
    """MuJoCo plant of one scenario.

    Requires: a validated Scenario (robot ids unique, bodies consistent with δ).
    Provides: ``robot_ids``, ``time_s``, ``set_command``, ``step``, ``step_for``, ``posture``, ``postures``,
    ``attach_pallet`` / ``detach_pallet`` / ``carrying``, ``tilt_rad``, and ``model`` / ``data`` for the
    renderer.
    Raises: PlantError when the model cannot be built, on an unknown robot id, a non-finite command, or when
    the physics diverges.
    """

    def __init__(
        self, scenario: Scenario, *, timestep_s: float | None = None, params: SimParams | None = None
    ) -> None:
        self.scenario = scenario
        self.params = params or SimParams()
        if timestep_s is not None and not (math.isfinite(timestep_s) and timestep_s > 0):
            raise PlantError(f"timestep_s={timestep_s} must be a positive number")
        self.spec = build_spec(scenario, params=self.params.scene, timestep_s=timestep_s)
        self.model: mujoco.MjModel = compile_spec(self.spec)
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self.timestep_s: float = float(self.model.opt.timestep)
        self.robot_ids: tuple[str, ...] = tuple(r.id for r in scenario.robots)
        self._index = {rid: i for i, rid in enumerate(self.robot_ids)}
        m = self.model
        body = scenario.robot_body

        def jid(name: str) -> int:
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if i < 0:
                raise PlantError(f"plant model has no joint {name!r}")
            return i

        def aid(name: str) -> int:
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            if i < 0:
                raise PlantError(f"plant model has no actuator {name!r}")
            return i

        def bid(name: str) -> int:
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            if i < 0:
                raise PlantError(f"plant model has no body {name!r}")
            return i

        def gid(name: str) -> int:
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
            if i < 0:
                raise PlantError(f"plant model has no geom {name!r}")
            return i

        roots = [jid(robot_part(r, "root")) for r in self.robot_ids]
        self._qpos_adr = np.array([m.jnt_qposadr[j] for j in roots], dtype=np.intp)
        self._dof_adr = np.array([m.jnt_dofadr[j] for j in roots], dtype=np.intp)
        self._act_left = np.array([aid(robot_part(r, "motor_left")) for r in self.robot_ids], dtype=np.intp)
        self._act_right = np.array([aid(robot_part(r, "motor_right")) for r in self.robot_ids], dtype=np.intp)
        self._pallet_mocap = np.array(
            [m.body_mocapid[bid(pallet_body(r))] for r in self.robot_ids], dtype=np.intp
        )
        self._pallet_geoms = [(gid(f"{r}/pallet"), gid(f"{r}/cargo")) for r in self.robot_ids]
        self._carrying = np.zeros(len(self.robot_ids), dtype=bool)
        deck_z = self.params.scene.chassis_bottom_m + body.chassis_height_m - body.wheel_radius_m
        self._pallet_offset = np.array([0.0, 0.0, deck_z + self.params.scene.pallet_height_m / 2])

        self._half_track = body.track_m / 2
        self._wheel_radius = body.wheel_radius_m
        lim = [scenario.robot(r).limits for r in self.robot_ids]
        self._v_max = [x.v_max_mps for x in lim]
        self._omega_max = [x.omega_max_radps for x in lim]
        self._wheel_max = [
            self.params.wheel_speed_max_radps
            if self.params.wheel_speed_max_radps is not None
            else wheel_speed_max_radps(scenario, scenario.robot(r))
            for r in self.robot_ids
        ]

        if m.nu != 2 * len(self.robot_ids) or not (
            np.array_equal(self._act_left, np.arange(0, m.nu, 2))
            and np.array_equal(self._act_right, np.arange(1, m.nu, 2))
        ):
            raise PlantError("plant model's actuators are not (left, right) per robot in robot order")
        n_robots = len(self.robot_ids)
        self._vw_target = np.zeros((n_robots, 2))  # commanded (v, ω) after clipping
        self._vw = np.zeros((n_robots, 2))  # the drivers' current set-point (v, ω)
        factor = self.params.drive_accel_factor
        if factor is not None and not (math.isfinite(factor) and factor > 0):
            raise PlantError(f"SimParams.drive_accel_factor={factor} must be positive or None")
        self._ramp: np.ndarray | None = None
        if factor is not None:
            self._ramp = np.array(
                [
                    [
                        factor * x.a_x_max_mps2 * self.timestep_s,
                        factor * x.omega_dot_max_radps2 * self.timestep_s,
                    ]
                    for x in lim
                ]
            )
        self._ramping = False

        # Contact bookkeeping: entity index per geom (-1: not an entity: floor, wheels, visuals, pallets).
        self._entity_names: list[str] = list(self.robot_ids)
        geom_entity = np.full(m.ngeom, -1, dtype=np.intp)
        for i, r in enumerate(self.robot_ids):
            geom_entity[gid(robot_part(r, "chassis"))] = i
        obstacles: list[Wall | Machine | Station] = [*scenario.walls, *edge_walls(scenario), *scenario.machines,
                                                     *scenario.stations]
        for obstacle in obstacles:
            geom_entity[gid(obstacle.id)] = len(self._entity_names)
            self._entity_names.append(obstacle.id)
        self._geom_entity = geom_entity
        self._last_seen: dict[tuple[int, int], int] = {}  # entity pair -> step it was last in contact
        release_s = self.params.contact_release_s
        if not (math.isfinite(release_s) and release_s >= 0):
            raise PlantError(f"SimParams.contact_release_s={release_s} must be >= 0")
        self._release_steps = max(1, round(release_s / self.timestep_s))
        self._step_count = 0
        touch = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, robot_part(r, "touch")) for r in self.robot_ids
        ]
        if min(touch) < 0 or m.nsensordata != len(touch):
            raise PlantError("plant model's sensors are not one chassis contact sensor per robot")
        mujoco.mj_forward(self.model, self.data)

    # Time -------------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Simulated time since the start [s]."""
        return float(self.data.time)

    # Commands ---------------------------------------------------------------------------------------------
    def _robot(self, robot_id: str) -> int:
        try:
            return self._index[robot_id]
        except KeyError:
            raise PlantError(
                f"the plant has no robot {robot_id!r} (robots: {', '.join(self.robot_ids)})"
            ) from None

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None:
        """Set a robot's forward speed and turn rate; held until the next command.

        Clipped to |v| <= v_max, |ω| <= ω_max, then converted to wheel speeds
        ω_wheel = (v ∓ ω · track/2) / wheel radius, both scaled down alike if a wheel would exceed its limit.
        Raises: PlantError on an unknown robot or a non-finite value.
        """
        i = self._robot(robot_id)
        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            raise PlantError(f"non-finite command for {robot_id!r}: v={v_mps}, omega={omega_radps}")
        v = min(max(v_mps, -self._v_max[i]), self._v_max[i])
        w = min(max(omega_radps, -self._omega_max[i]), self._omega_max[i])
        peak = (abs(v) + abs(w) * self._half_track) / self._wheel_radius
        if peak > self._wheel_max[i]:
            scale = self._wheel_max[i] / peak
            v *= scale
            w *= scale
        self._vw_target[i, 0] = v
        self._vw_target[i, 1] = w
        if self._ramp is None:
            self._vw[i] = self._vw_target[i]
            self._set_wheels()
        else:
            self._ramping = True

    def _set_wheels(self) -> None:
        vw, ctrl = self._vw, self.data.ctrl
        turn = vw[:, 1] * self._half_track
        ctrl[0::2] = (vw[:, 0] - turn) / self._wheel_radius
        ctrl[1::2] = (vw[:, 0] + turn) / self._wheel_radius

    # Stepping ---------------------------------------------------------------------------------------------
    def step(self, n: int = 1) -> list[Contact]:
        """Advance ``n`` physics steps; return the contacts that started during them, in order.

        A contact between two entities (robot-robot, robot-wall/machine/station) is reported when it starts;
        it counts as ended (and may be reported again) only after the two have been apart for
        ``SimParams.contact_release_s`` — a robot pushing against a wall chatters in and out of contact.
        Raises: PlantError when the physics state becomes non-finite.
        """
        if n < 0:
            raise PlantError(f"cannot step a negative number of steps ({n})")
        m, d = self.model, self.data
        entity = self._geom_entity
        last_seen = self._last_seen
        release = self._release_steps
        started: list[Contact] = []
        mj_step = mujoco.mj_step
        vw, target = self._vw, self._vw_target
        ramp = self._ramp if self._ramp is not None else np.zeros_like(vw)
        k_step = self._step_count
        touch = d.sensordata
        for _ in range(n):
            if self._ramping:
                # NOTE: the drivers ramp v and ω (not each wheel), so the path's curvature is kept while
                # ramping; clip(target, cur - r, cur + r) lands exactly on the target once within reach.
                np.clip(target, vw - ramp, vw + ramp, out=vw)
                self._set_wheels()
                self._ramping = not np.array_equal(vw, target)
            mj_step(m, d)
            k_step += 1
            if not touch.any():  # no chassis touches anything: the common case, one C-level test
                continue
            ent = entity[d.contact.geom]
            hit = np.flatnonzero((ent[:, 0] >= 0) & (ent[:, 1] >= 0))
            if hit.size == 0:
                continue
            for k in hit.tolist():
                a, b = int(ent[k, 0]), int(ent[k, 1])
                pair = (a, b) if a < b else (b, a)
                seen = last_seen.get(pair)
                last_seen[pair] = k_step
                if seen is None or k_step - seen > release:
                    pos = d.contact.pos[k]
                    started.append(
                        Contact(
                            a=self._entity_names[pair[0]],
                            b=self._entity_names[pair[1]],
                            t_s=float(d.time),
                            pos_m=(float(pos[0]), float(pos[1])),
                        )
                    )
        self._step_count = k_step
        if not np.isfinite(d.qpos).all():
            raise PlantError(f"plant physics diverged at t={d.time:.4f} s")
        if self._carrying.any():
            self._move_pallets()
        return started

    def step_for(self, duration_s: float) -> list[Contact]:
        """Advance ``round(duration_s / timestep)`` steps (see ``step``)."""
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise PlantError(f"duration_s={duration_s} must be a non-negative number")
        return self.step(round(duration_s / self.timestep_s))

    # Postures ---------------------------------------------------------------------------------------------
    def posture(self, robot_id: str, *, k: int = 0) -> Posture:
        """The measured posture of one robot (the wire model; ``k``: the caller's tick index, the physics has
        none). v and ω are the chassis' body-frame velocities (measured, not the command).
        """
        return self._posture(self._robot(robot_id), k)

    def _posture(self, i: int, k: int = 0) -> Posture:
        d = self.data
        a = self._qpos_adr[i]
        x, y = float(d.qpos[a]), float(d.qpos[a + 1])
        qw, qx, qy, qz = (float(c) for c in d.qpos[a + 3 : a + 7])
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        j = self._dof_adr[i]
        # Free joint: linear velocity in the world frame, angular velocity in the body frame.
        vx, vy, vz = (float(c) for c in d.qvel[j : j + 3])
        fx = 1.0 - 2.0 * (qy * qy + qz * qz)
        fy = 2.0 * (qx * qy + qw * qz)
        fz = 2.0 * (qx * qz - qw * qy)
        v = fx * vx + fy * vy + fz * vz
        omega = float(d.qvel[j + 5])
        return Posture(robot_id=self.robot_ids[i], k=k, t_s=float(d.time), x_m=x, y_m=y, yaw_rad=yaw, v_mps=v,
                       omega_radps=omega, carrying=bool(self._carrying[i]))

    def postures(self, *, k: int = 0) -> dict[str, Posture]:
        """Postures of every robot, keyed by id."""
        return {rid: self._posture(i, k) for i, rid in enumerate(self.robot_ids)}

    def positions_m(self) -> np.ndarray:
        """Every robot's (x, y) [m], in ``robot_ids`` order (cheaper than ``postures``)."""
        return np.array([[self.data.qpos[a], self.data.qpos[a + 1]] for a in self._qpos_adr], dtype=float)

    def tilt_rad(self, robot_id: str) -> float:
        """Angle between the chassis' z axis and the world's vertical [rad] (0 upright; > π/2 tipped over)."""
        a = self._qpos_adr[self._robot(robot_id)]
        _, qx, qy, _ = (float(c) for c in self.data.qpos[a + 3 : a + 7])
        return math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (qx * qx + qy * qy))))

    # Resume ------------------------------------------------------------------------------------------------
    def restore(self, postures: Mapping[str, Posture], t_s: float) -> None:
        """Start from stored postures (a restarted plant resuming a run): each listed robot placed at its x, y,
        yaw on the floor, moving with its stored v and ω (chassis, wheels and drivers alike: no jump in speed;
        the robot's next command takes over), carrying its pallet or not; simulated time ``t_s``. Robots not
        listed stay at their starts. Raises: PlantError on an unknown robot or a non-finite posture."""
        d, m = self.data, self.model
        for rid, p in postures.items():
            i = self._robot(rid)
            if not all(math.isfinite(c) for c in (p.x_m, p.y_m, p.yaw_rad, p.v_mps, p.omega_radps)):
                raise PlantError(f"cannot restore robot {rid!r} at a non-finite posture {p}")
            a, j = self._qpos_adr[i], self._dof_adr[i]
            d.qpos[a], d.qpos[a + 1] = p.x_m, p.y_m
            d.qpos[a + 3 : a + 7] = (math.cos(p.yaw_rad / 2), 0.0, 0.0, math.sin(p.yaw_rad / 2))
            d.qvel[j : j + 6] = 0.0
            d.qvel[j] = p.v_mps * math.cos(p.yaw_rad)  # free joint: world-frame linear velocity
            d.qvel[j + 1] = p.v_mps * math.sin(p.yaw_rad)
            d.qvel[j + 5] = p.omega_radps  # body-frame angular velocity (about the vertical)
            self._vw[i] = self._vw_target[i] = (p.v_mps, p.omega_radps)
            turn = p.omega_radps * self._half_track
            for act, wheel_v in ((self._act_left[i], p.v_mps - turn), (self._act_right[i], p.v_mps + turn)):
                d.qvel[m.jnt_dofadr[m.actuator_trnid[act, 0]]] = wheel_v / self._wheel_radius
            if p.carrying != bool(self._carrying[i]):
                (self.attach_pallet if p.carrying else self.detach_pallet)(rid)
        self._set_wheels()
        d.time = float(t_s)
        mujoco.mj_forward(m, d)
        self._move_pallets()

    # Pallets ----------------------------------------------------------------------------------------------
    def attach_pallet(self, robot_id: str) -> None:
        """Pick up: the robot's pallet appears on its deck and moves with it.

        Raises: PlantError if the robot already carries it.
        """
        i = self._robot(robot_id)
        if self._carrying[i]:
            raise PlantError(f"robot {robot_id!r} already carries its pallet")
        self._carrying[i] = True
        for g in self._pallet_geoms[i]:
            self.model.geom_rgba[g, 3] = 1.0
        self._move_pallets()

    def detach_pallet(self, robot_id: str) -> None:
        """Drop off: the pallet stays where it is now, the robot drives on.

        Raises: PlantError if the robot carries no pallet.
        """
        i = self._robot(robot_id)
        if not self._carrying[i]:
            raise PlantError(f"robot {robot_id!r} carries no pallet")
        self._move_pallets()
        self._carrying[i] = False

    def carrying(self, robot_id: str) -> bool:
        """Whether the robot carries its pallet."""
        return bool(self._carrying[self._robot(robot_id)])

    def pallet_position_m(self, robot_id: str) -> tuple[float, float, float]:
        """World position of the robot's pallet (carried or where it was last dropped)."""
        p = self.data.mocap_pos[self._pallet_mocap[self._robot(robot_id)]]
        return (float(p[0]), float(p[1]), float(p[2]))

    def _move_pallets(self) -> None:
        # NOTE: the pallet is visual only, so it is placed once per step() call from the chassis qpos rather
        # than every physics step; renderers call mj_kinematics, which makes xpos agree with mocap_pos.
        d = self.data
        offset = np.empty(3)
        for i in np.flatnonzero(self._carrying).tolist():
            a = self._qpos_adr[i]
            quat = d.qpos[a + 3 : a + 7]
            mujoco.mju_rotVecQuat(offset, self._pallet_offset, quat)
            k = self._pallet_mocap[i]
            d.mocap_pos[k] = d.qpos[a : a + 3] + offset
            d.mocap_quat[k] = quat
