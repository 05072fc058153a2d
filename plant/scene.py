"""Scene generation: a MuJoCo model of the factory floor built from a Scenario with ``mujoco.MjSpec``.

Requires: a validated ``fabcore.scenario.Scenario``; ``SceneParams`` for everything the scenario does not say
(masses of the small parts, heights of the machines, contact tuning, colours).
Provides: ``build_spec`` (the whole floor, not compiled), ``build_robot_spec`` (one robot, attached once per
robot with the prefix ``"<robot id>/"``), the name conventions (``robot_part``, ``pallet_body``) and the
colour of every entity (``entity_rgba``).

The robot (its body frame = the chassis frame, origin at the midpoint of the drive axle at axle height, x
forward, z up): a chassis disc of ``chassis_radius_m`` centred on the axle midpoint, so that the posture point
is both the unicycle reference point and the centre of the disc the safety distance δ is measured between; two
drive wheels on hinge joints with velocity servos (``motor_kv``, ``motor_torque_max_nm``,
``motor_armature_kgm2`` reflected rotor inertia); a castor behind the axle (vertical swivel hinge, a trailing
fork and a wheel hinge); the centre of mass between the axle and the castor. Collision geometry: the wheels
are spheres (one contact point each on the floor, cheap and smooth), the chassis a cylinder that collides with
other chassis and with walls, machines and stations.

Collision bits (contype / conaffinity): floor 1, chassis 2, static obstacles 4, wheels 8. Wheels touch only
the floor; a chassis touches other chassis, obstacles and (only if it tips over) the floor; obstacles never
touch each other. Visual-only geoms have contype = conaffinity = 0.

The pallet of each robot is a mocap body ``"<robot id>/pallet"``: visual only (no collision, no mass), hidden
until it is first picked up; the simulator moves it with its robot while carried and leaves it where it was
dropped.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from fabcore.errors import PlantError
from fabcore.scenario import Box, Robot, RobotBody, RobotLimits, Scenario, Wall

FLOOR_BIT = 1
CHASSIS_BIT = 2
OBSTACLE_BIT = 4
WHEEL_BIT = 8

#: Geom groups: 0 collision-and-visual, 1 visual detail, 3 hidden collision proxies.
VISUAL_GROUP = 1
COLLISION_PROXY_GROUP = 3

PART_NAMES = ("chassis", "wheel_left", "wheel_right", "castor_swivel", "castor_wheel")


@dataclass(frozen=True, kw_only=True)
class SceneParams:
    """Tuning of the generated scene that the scenario does not describe.

    Requires: positive sizes and masses; ``0 < com_behind_axle_frac < 1``.
    Provides: the parameters ``build_spec`` reads.
    """

    wheel_mass_kg: float = 0.15
    castor_swivel_mass_kg: float = 0.1
    castor_wheel_mass_kg: float = 0.1
    castor_trail_m: float = 0.018
    castor_swivel_damping_nms: float = 0.0005
    castor_armature_kgm2: float = 2e-5
    chassis_bottom_m: float = 0.045
    com_behind_axle_frac: float = 0.35
    """Chassis centre of mass behind the axle, as a fraction of the castor offset."""
    com_height_m: float = 0.075
    drive_wheel_friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    castor_wheel_friction: tuple[float, float, float] = (0.8, 0.005, 0.0001)
    chassis_friction: tuple[float, float, float] = (0.3, 0.005, 0.0001)
    contact_solref: tuple[float, float] = (0.01, 1.0)
    solver: str = "cg"
    solver_iterations: int = 30
    solver_ls_iterations: int = 10
    cone: str = "pyramidal"
    impratio: float = 1.0
    machine_height_m: float = 0.6
    station_height_m: float = 0.35
    wall_height_m: float = 0.5
    pallet_size_m: float = 0.2
    pallet_height_m: float = 0.03
    cargo_height_m: float = 0.06
    offscreen_width_px: int = 1920
    offscreen_height_px: int = 1440


def robot_part(robot_id: str, part: str) -> str:
    """The compiled name of a robot part, e.g. ``robot_part("R1", "chassis") == "R1/chassis"``."""
    return f"{robot_id}/{part}"


def pallet_body(robot_id: str) -> str:
    """The name of the pallet mocap body of ``robot_id``."""
    return f"{robot_id}/pallet"


def _distinct_rgba(
    i: int, *, saturation: float, value: float, hue0: float
) -> tuple[float, float, float, float]:
    # NOTE: golden-angle hue steps keep any number of ids distinct (neighbours far apart on the colour wheel).
    hue = (hue0 + i * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, saturation, value)
    return (r, g, b, 1.0)


EDGE_THICKNESS_M = 0.1
EDGE_RGBA = (0.55, 0.55, 0.58, 1.0)


def edge_walls(scenario: Scenario) -> list[Wall]:
    """Four walls just outside the floor's rectangle, ``EDGE_THICKNESS_M`` thick: a robot cannot leave the floor,
    and touching an edge is a contact like any wall (ids ``floor-edge-{west,east,south,north}``)."""
    w, h, t = scenario.floor.width_m, scenario.floor.height_m, EDGE_THICKNESS_M
    return [
        Wall(id="floor-edge-west", x_m=-t / 2, y_m=h / 2, size_x_m=t, size_y_m=h + 2 * t),
        Wall(id="floor-edge-east", x_m=w + t / 2, y_m=h / 2, size_x_m=t, size_y_m=h + 2 * t),
        Wall(id="floor-edge-south", x_m=w / 2, y_m=-t / 2, size_x_m=w, size_y_m=t),
        Wall(id="floor-edge-north", x_m=w / 2, y_m=h + t / 2, size_x_m=w, size_y_m=t),
    ]


def entity_rgba(scenario: Scenario) -> dict[str, tuple[float, float, float, float]]:
    """A distinct colour per robot, machine, station and wall id (a robot's own ``rgba`` wins).

    Robots are saturated and bright, machines mid-tone, stations and walls pale, so that kinds are told apart
    too.
    """
    colours: dict[str, tuple[float, float, float, float]] = {}
    kinds = [
        ([r.id for r in scenario.robots], 0.85, 0.95),
        ([m.id for m in scenario.machines], 0.6, 0.75),
        ([x.id for x in scenario.stations], 0.45, 0.9),
        ([w.id for w in scenario.walls], 0.12, 0.6),
    ]
    i = 0  # one hue sequence over all entities, so no two ids share a hue
    for ids, saturation, value in kinds:
        for ident in ids:
            colours[ident] = _distinct_rgba(i, saturation=saturation, value=value, hue0=0.0)
            i += 1
    for r in scenario.robots:
        if r.rgba is not None:
            colours[r.id] = r.rgba
    return colours


def _yaw_quat(yaw_rad: float) -> list[float]:
    return [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]


def _look_at_quat(pos: np.ndarray, target: np.ndarray) -> list[float]:
    forward = target - pos
    forward /= np.linalg.norm(forward)
    x_cam = np.cross(forward, [0.0, 0.0, 1.0])
    x_cam /= np.linalg.norm(x_cam)
    y_cam = np.cross(x_cam, forward)
    mat = np.column_stack([x_cam, y_cam, -forward]).reshape(-1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat)
    return quat.tolist()


def _check_params(body: RobotBody, params: SceneParams) -> None:
    if not 0.0 < params.com_behind_axle_frac < 1.0:
        raise PlantError(f"SceneParams.com_behind_axle_frac={params.com_behind_axle_frac} must be in (0, 1)")
    if params.chassis_bottom_m <= 2 * body.castor_wheel_radius_m:
        raise PlantError(
            f"SceneParams.chassis_bottom_m={params.chassis_bottom_m} leaves no room for the castor wheel "
            f"(diameter {2 * body.castor_wheel_radius_m})"
        )
    if (
        body.castor_offset_m + params.castor_trail_m + body.castor_wheel_radius_m
        > body.chassis_radius_m + 0.03
    ):
        raise PlantError(
            "castor_offset_m + castor trail + castor wheel radius reaches far beyond the chassis"
        )


def build_robot_spec(
    body: RobotBody,
    limits: RobotLimits,
    *,
    rgba: tuple[float, float, float, float],
    params: SceneParams,
) -> mujoco.MjSpec:
    """One differential-drive robot with a castor, as a spec whose world body holds the body ``chassis``.

    Requires: a RobotBody validated by the scenario; the robot's limits (they bound the wheel servo's
    ctrlrange).
    Provides: bodies ``chassis``, ``wheel_left``, ``wheel_right``, ``castor_swivel``, ``castor_wheel``; joints
    ``root`` (free) and the four hinges of the same names as their bodies; velocity actuators ``motor_left``
    and ``motor_right``; collision geom ``chassis``. Meant to be attached with a prefix (see ``build_spec``).
    """
    _check_params(body, params)
    spec = mujoco.MjSpec()
    r_w = body.wheel_radius_m
    z_bottom = params.chassis_bottom_m - r_w  # chassis bottom relative to the body frame (at axle height)
    h = body.chassis_height_m
    R = body.chassis_radius_m
    m = body.chassis_mass_kg
    dark = [0.12, 0.12, 0.12, 1.0]
    light = [min(1.0, c * 0.5 + 0.5) for c in rgba[:3]] + [1.0]

    _add_matte(spec)
    chassis = spec.worldbody.add_body(name="chassis")
    chassis.add_freejoint(name="root")
    # NOTE: an unset ipos (NaN) makes the compiler put the centre of mass at the body's pos in its parent;
    # every body here sets ipos explicitly.
    chassis.explicitinertial = True
    chassis.mass = m
    chassis.ipos = [-params.com_behind_axle_frac * body.castor_offset_m, 0.0, params.com_height_m - r_w]
    chassis.inertia = [m * (3 * R * R + h * h) / 12, m * (3 * R * R + h * h) / 12, m * R * R / 2]
    chassis.add_geom(
        name="chassis",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[R, h / 2, 0.0],
        pos=[0.0, 0.0, z_bottom + h / 2],
        rgba=list(rgba),
        material="matte",
        contype=CHASSIS_BIT,
        conaffinity=CHASSIS_BIT | OBSTACLE_BIT | FLOOR_BIT,
        friction=list(params.chassis_friction),
        solref=list(params.contact_solref),
        mass=0.0,
    )
    # Heading marker: a light wedge on the deck pointing forward (visual only).
    chassis.add_geom(
        name="heading",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.35 * R, 0.12 * R, 0.004],
        pos=[0.45 * R, 0.0, z_bottom + h + 0.004],
        rgba=light,
        contype=0,
        conaffinity=0,
        group=VISUAL_GROUP,
        mass=0.0,
    )
    chassis.add_site(
        name="deck", pos=[0.0, 0.0, z_bottom + h], size=[0.005, 0.0, 0.0], rgba=[0.1, 0.1, 0.1, 1.0]
    )

    i_wheel_axis = params.wheel_mass_kg * r_w * r_w / 2
    i_wheel_dia = params.wheel_mass_kg * (3 * r_w * r_w + body.wheel_width_m**2) / 12
    w_max = _wheel_speed_max_radps(body, limits)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        wheel = chassis.add_body(name=f"wheel_{side}", pos=[0.0, sign * body.track_m / 2, 0.0])
        wheel.explicitinertial = True
        wheel.mass = params.wheel_mass_kg
        wheel.ipos = [0.0, 0.0, 0.0]
        wheel.inertia = [i_wheel_dia, i_wheel_axis, i_wheel_dia]
        wheel.add_joint(
            name=f"wheel_{side}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0.0, 1.0, 0.0],
            armature=body.motor_armature_kgm2,
        )
        wheel.add_geom(
            name=f"wheel_{side}",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[r_w, 0.0, 0.0],
            contype=WHEEL_BIT,
            conaffinity=FLOOR_BIT,
            friction=list(params.drive_wheel_friction),
            solref=list(params.contact_solref),
            group=COLLISION_PROXY_GROUP,
            rgba=dark,
            mass=0.0,
        )
        wheel.add_geom(
            name=f"tyre_{side}",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[r_w, body.wheel_width_m / 2, 0.0],
            quat=[math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0],
            contype=0,
            conaffinity=0,
            rgba=dark,
            mass=0.0,
        )
        # A hub spoke makes wheel rotation visible in videos.
        wheel.add_geom(
            name=f"spoke_{side}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.8 * r_w, body.wheel_width_m / 2 + 0.001, 0.15 * r_w],
            contype=0,
            conaffinity=0,
            rgba=light,
            group=VISUAL_GROUP,
            mass=0.0,
        )
        act = spec.add_actuator(
            name=f"motor_{side}", target=f"wheel_{side}", trntype=mujoco.mjtTrn.mjTRN_JOINT
        )
        act.set_to_velocity(kv=body.motor_kv)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-body.motor_torque_max_nm, body.motor_torque_max_nm]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-w_max, w_max]

    r_c = body.castor_wheel_radius_m
    swivel = chassis.add_body(name="castor_swivel", pos=[-body.castor_offset_m, 0.0, z_bottom])
    swivel.explicitinertial = True
    swivel.mass = params.castor_swivel_mass_kg
    swivel.ipos = [-params.castor_trail_m / 2, 0.0, -(params.chassis_bottom_m - r_c) / 2]
    i_sw = params.castor_swivel_mass_kg * r_c * r_c / 2
    swivel.inertia = [i_sw, i_sw, i_sw]
    swivel.add_joint(
        name="castor_swivel",
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=[0.0, 0.0, 1.0],
        damping=params.castor_swivel_damping_nms,
        armature=params.castor_armature_kgm2,
    )
    fork_drop = params.chassis_bottom_m - r_c
    swivel.add_geom(
        name="fork",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0.0, 0.0, 0.0, -params.castor_trail_m, 0.0, -fork_drop],
        size=[0.004, 0.0, 0.0],
        contype=0,
        conaffinity=0,
        rgba=[0.6, 0.6, 0.6, 1.0],
        mass=0.0,
    )
    castor = swivel.add_body(name="castor_wheel", pos=[-params.castor_trail_m, 0.0, -fork_drop])
    castor.explicitinertial = True
    castor.mass = params.castor_wheel_mass_kg
    castor.ipos = [0.0, 0.0, 0.0]
    i_cw = params.castor_wheel_mass_kg * r_c * r_c / 2
    castor.inertia = [i_cw, i_cw, i_cw]
    castor.add_joint(
        name="castor_wheel",
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=[0.0, 1.0, 0.0],
        armature=params.castor_armature_kgm2,
    )
    castor.add_geom(
        name="castor_wheel",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[r_c, 0.0, 0.0],
        contype=WHEEL_BIT,
        conaffinity=FLOOR_BIT,
        friction=list(params.castor_wheel_friction),
        solref=list(params.contact_solref),
        rgba=dark,
        group=COLLISION_PROXY_GROUP,
        mass=0.0,
    )
    castor.add_geom(
        name="castor_tyre",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[r_c, 0.006, 0.0],
        quat=[math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0],
        contype=0,
        conaffinity=0,
        rgba=dark,
        mass=0.0,
    )
    return spec


def _add_matte(spec: mujoco.MjSpec) -> None:
    # Low specular so that flat tops seen from the top camera keep their colour under the headlight.
    spec.add_material(name="matte", specular=0.05, shininess=0.1, reflectance=0.0)


def _wheel_speed_max_radps(body: RobotBody, limits: RobotLimits) -> float:
    """The fastest a wheel needs to turn for any (v, ω) within the limits."""
    return (limits.v_max_mps + limits.omega_max_radps * body.track_m / 2) / body.wheel_radius_m


def wheel_speed_max_radps(scenario: Scenario, robot: Robot) -> float:
    """Wheel speed limit of ``robot`` [rad/s]: (v_max + ω_max · track/2) / wheel radius."""
    return _wheel_speed_max_radps(scenario.robot_body, robot.limits)


def _add_static(
    spec: mujoco.MjSpec, box: Box, *, ident: str, height_m: float, rgba: tuple[float, float, float, float]
) -> None:
    body = spec.worldbody.add_body(name=ident, pos=[box.x_m, box.y_m, 0.0])
    body.add_geom(
        name=ident,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[box.size_x_m / 2, box.size_y_m / 2, height_m / 2],
        pos=[0.0, 0.0, height_m / 2],
        rgba=list(rgba),
        material="matte",
        contype=OBSTACLE_BIT,
        conaffinity=CHASSIS_BIT,
    )
    # A darker top plate reads well from the top camera; the site carries the id as its render label.
    darker = [c * 0.85 for c in rgba[:3]] + [1.0]
    body.add_geom(
        name=f"{ident}/top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[box.size_x_m / 2 * 0.8, box.size_y_m / 2 * 0.8, 0.003],
        pos=[0.0, 0.0, height_m + 0.003],
        rgba=darker,
        material="matte",
        contype=0,
        conaffinity=0,
        group=VISUAL_GROUP,
    )
    body.add_site(
        name=ident, pos=[0.0, 0.0, height_m + 0.05], size=[0.005, 0.0, 0.0], rgba=[0.1, 0.1, 0.1, 1.0]
    )


def build_spec(
    scenario: Scenario, *, params: SceneParams | None = None, timestep_s: float | None = None
) -> mujoco.MjSpec:
    """The whole factory floor as an (uncompiled) spec.

    Requires: a validated scenario. ``timestep_s`` defaults to ``scenario.plant.timestep_s``.
    Provides: the floor plane, walls / machines / stations as static bodies named by their ids, one robot per
    scenario robot attached with the prefix ``"<id>/"`` at its start pose, one pallet mocap body per robot,
    sites named by entity ids (render labels), a contact sensor ``"<id>/touch"`` per robot chassis, cameras
    ``top`` (orthographic) and ``perspective``, a light.
    Raises: PlantError if the scene cannot be built.
    """
    params = params or SceneParams()
    colours = entity_rgba(scenario)
    body = scenario.robot_body
    spec = mujoco.MjSpec()
    spec.modelname = f"microfab_{scenario.name}"
    opt = spec.option
    opt.timestep = scenario.plant.timestep_s if timestep_s is None else timestep_s
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    solvers = {
        "newton": mujoco.mjtSolver.mjSOL_NEWTON,
        "cg": mujoco.mjtSolver.mjSOL_CG,
        "pgs": mujoco.mjtSolver.mjSOL_PGS,
    }
    if params.solver not in solvers:
        raise PlantError(f"SceneParams.solver={params.solver!r} must be one of {', '.join(solvers)}")
    opt.solver = solvers[params.solver]
    opt.iterations = params.solver_iterations
    opt.ls_iterations = params.solver_ls_iterations
    if params.cone == "elliptic":
        opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    elif params.cone == "pyramidal":
        opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    else:
        raise PlantError(f"SceneParams.cone={params.cone!r} must be 'elliptic' or 'pyramidal'")
    opt.impratio = params.impratio
    # A diverging model must raise (PlantError in the simulator), never silently reset to the start.
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    spec.visual.global_.offwidth = params.offscreen_width_px
    spec.visual.global_.offheight = params.offscreen_height_px
    spec.visual.quality.shadowsize = 2048
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.05, 0.05, 0.05]
    _add_matte(spec)
    spec.stat.extent = max(scenario.floor.width_m, scenario.floor.height_m)

    w, h = scenario.floor.width_m, scenario.floor.height_m
    spec.add_texture(
        name="floor_grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.82, 0.82, 0.80],
        rgb2=[0.76, 0.76, 0.74],
        width=64,
        height=64,
    )
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.55, 0.6, 0.68],
        rgb2=[0.2, 0.22, 0.26],
        width=64,
        height=64,
    )
    floor_mat = spec.add_material(name="floor", texrepeat=[w / 0.5, h / 0.5], reflectance=0.0)
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor_grid"
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[w / 2, h / 2, 0.05],
        pos=[w / 2, h / 2, 0.0],
        material="floor",
        contype=FLOOR_BIT,
        conaffinity=WHEEL_BIT | CHASSIS_BIT,
        solref=list(params.contact_solref),
    )
    spec.worldbody.add_light(
        name="sun",
        pos=[w / 2, h / 2, 2.5 * max(w, h)],
        dir=[0.2, 0.3, -1.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        diffuse=[0.45, 0.45, 0.45],
        specular=[0.05, 0.05, 0.05],
        castshadow=True,
    )
    spec.worldbody.add_camera(
        name="top",
        pos=[w / 2, h / 2, 2.0 * max(w, h)],
        quat=[1.0, 0.0, 0.0, 0.0],
        proj=mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC,
        fovy=1.05 * h,
    )
    cam_pos = np.array([w * 0.5, -0.5 * max(w, h), 0.72 * max(w, h)])
    spec.worldbody.add_camera(
        name="perspective",
        pos=cam_pos.tolist(),
        quat=_look_at_quat(cam_pos, np.array([w / 2, h * 0.42, 0.0])),
        fovy=50.0,
    )

    for wall in scenario.walls:
        _add_static(spec, wall, ident=wall.id, height_m=params.wall_height_m, rgba=colours[wall.id])
    for edge in edge_walls(scenario):  # the floor's edges are walls (as the planners assume)
        _add_static(spec, edge, ident=edge.id, height_m=params.wall_height_m, rgba=EDGE_RGBA)
    for machine in scenario.machines:
        _add_static(
            spec, machine, ident=machine.id, height_m=params.machine_height_m, rgba=colours[machine.id]
        )
    for station in scenario.stations:
        _add_static(
            spec, station, ident=station.id, height_m=params.station_height_m, rgba=colours[station.id]
        )

    deck_z = params.chassis_bottom_m + body.chassis_height_m
    for robot in scenario.robots:
        rgba = colours[robot.id]
        child = build_robot_spec(body, robot.limits, rgba=rgba, params=params)
        frame = spec.worldbody.add_frame(
            pos=[robot.start.x_m, robot.start.y_m, body.wheel_radius_m], quat=_yaw_quat(robot.start.yaw_rad)
        )
        try:
            frame.attach_body(child.body("chassis"), f"{robot.id}/", "")
        except Exception as err:  # MuJoCo raises plain ValueError / mujoco.FatalError
            raise PlantError(f"cannot attach robot {robot.id!r}: {err}") from err
        chassis = spec.body(robot_part(robot.id, "chassis"))
        # Contact sensor: number of contacts of the chassis this step (the simulator's cheap "any touch?"
        # test).
        spec.add_sensor(
            name=robot_part(robot.id, "touch"),
            type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=mujoco.mjtObj.mjOBJ_GEOM,
            objname=robot_part(robot.id, "chassis"),
            intprm=[1, 0, 1],
        )
        chassis.add_site(
            name=robot.id,
            pos=[0.0, 0.0, deck_z - body.wheel_radius_m + 0.12],
            size=[0.005, 0.0, 0.0],
            rgba=[0.1, 0.1, 0.1, 1.0],
        )

        pallet = spec.worldbody.add_body(
            name=pallet_body(robot.id),
            mocap=True,
            pos=[robot.start.x_m, robot.start.y_m, deck_z + params.pallet_height_m / 2],
            quat=_yaw_quat(robot.start.yaw_rad),
        )
        half = params.pallet_size_m / 2
        pallet.add_geom(
            name=f"{robot.id}/pallet",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[half, half, params.pallet_height_m / 2],
            rgba=[0.62, 0.45, 0.25, 0.0],
            contype=0,
            conaffinity=0,
        )
        pallet.add_geom(
            name=f"{robot.id}/cargo",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.7 * half, 0.7 * half, params.cargo_height_m / 2],
            pos=[0.0, 0.0, (params.pallet_height_m + params.cargo_height_m) / 2],
            rgba=[*[min(1.0, c * 0.6 + 0.4) for c in rgba[:3]], 0.0],
            contype=0,
            conaffinity=0,
        )
    return spec


def compile_spec(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """Compile a spec; a MuJoCo compile error becomes a PlantError."""
    try:
        return spec.compile()
    except Exception as err:  # MuJoCo raises ValueError with the compiler's message
        raise PlantError(f"cannot compile the plant model: {err}") from err
