"""PlantSim: command tracking, castor stability, determinism, contacts, pallets, errors."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from bus.messages import Posture
from fabcore.errors import PlantError
from fabcore.scenario import Scenario, load_scenario, parse_scenario
from plant.scene import robot_part
from plant.sim import Contact, PlantSim, SimParams

REPO = Path(__file__).resolve().parents[2]


def open_floor(*robots: dict[str, Any], **extra: Any) -> Scenario:
    """A large empty floor with the given robots (defaults: one robot R1 in the middle, heading +x)."""
    robots = robots or ({"id": "R1", "start": {"x_m": 10.0, "y_m": 10.0}},)
    return parse_scenario(
        {"name": "open", "floor": {"width_m": 20.0, "height_m": 20.0}, "robots": list(robots), **extra}
    )


def run(
    sim: PlantSim, robot_id: str, v: float, w: float, seconds: float, *, every_s: float = 0.02
) -> list[Posture]:
    """Hold a command for ``seconds``; postures sampled every ``every_s``."""
    sim.set_command(robot_id, v, w)
    out = []
    for _ in range(round(seconds / every_s)):
        sim.step_for(every_s)
        out.append(sim.posture(robot_id))
    return out


# Tracking ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("timestep_s", [None, 0.004])
@pytest.mark.parametrize(("v", "w"), [(0.3, 0.6), (0.5, 1.0), (0.2, -1.5), (-0.3, 0.5)])
def test_circle_tracking_within_2_percent(v: float, w: float, timestep_s: float | None) -> None:
    sim = PlantSim(open_floor(), timestep_s=timestep_s)
    run(sim, "R1", v, w, 3.0)  # settle (castor aligns, drive ramp done)
    samples = run(sim, "R1", v, w, 2.0)
    v_err = max(abs(p.v_mps - v) / abs(v) for p in samples)
    w_err = max(abs(p.omega_radps - w) / abs(w) for p in samples)
    assert v_err < 0.02 and w_err < 0.02, (v_err, w_err)
    # The circle itself: radius v/ω about a fixed centre.
    xs = np.array([p.x_m for p in samples])
    ys = np.array([p.y_m for p in samples])
    cx = np.array([p.x_m - v / w * math.sin(p.yaw_rad) for p in samples])
    cy = np.array([p.y_m + v / w * math.cos(p.yaw_rad) for p in samples])
    assert np.ptp(cx) < 0.01 and np.ptp(cy) < 0.01
    assert np.hypot(xs - cx.mean(), ys - cy.mean()) == pytest.approx(abs(v / w), rel=0.02)


def test_commands_are_clipped_to_the_limits() -> None:
    sim = PlantSim(open_floor())
    lim = sim.scenario.robot("R1").limits
    p = run(sim, "R1", 5.0, 0.0, 3.0)[-1]
    assert p.v_mps == pytest.approx(lim.v_max_mps, rel=0.02)
    p = run(sim, "R1", 0.0, -9.0, 3.0)[-1]
    assert p.omega_radps == pytest.approx(-lim.omega_max_radps, rel=0.02)
    # A tighter wheel-speed limit scales v and ω alike: curvature kept.
    w_max = 5.0
    sim = PlantSim(open_floor(), params=SimParams(wheel_speed_max_radps=w_max))
    p = run(sim, "R1", 0.5, 1.5, 3.0)[-1]
    body = sim.scenario.robot_body
    assert (abs(p.v_mps) + abs(p.omega_radps) * body.track_m / 2) / body.wheel_radius_m == pytest.approx(
        w_max, rel=0.02
    )
    assert p.v_mps / p.omega_radps == pytest.approx(0.5 / 1.5, rel=0.02)


def test_measured_velocity_is_the_chassis_body_velocity() -> None:
    sim = PlantSim(open_floor())
    run(sim, "R1", 0.4, 0.8, 2.0)
    p = sim.posture("R1")
    vel = np.zeros(6)  # [angular, linear] in the chassis frame
    mujoco.mj_forward(sim.model, sim.data)
    chassis = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, robot_part("R1", "chassis"))
    mujoco.mj_objectVelocity(sim.model, sim.data, mujoco.mjtObj.mjOBJ_XBODY, chassis, vel, 1)
    assert p.v_mps == pytest.approx(vel[3], abs=1e-9)
    assert p.omega_radps == pytest.approx(vel[2], abs=1e-9)
    assert p.t_s == pytest.approx(2.0)
    assert sim.time_s == pytest.approx(2.0)


# Castor stability ----------------------------------------------------------------------------------------

# Stated bounds: tilt below 0.02 rad (1.1°) in every manoeuvre; on a straight run of 4 m lateral drift below
# 5 mm and heading drift below 2 mrad; driving 2 m out and back returns within 2 cm; idle for 10 s moves < 0.1
# mm.
TILT_MAX_RAD = 0.02


@pytest.mark.parametrize("timestep_s", [None, 0.004])
def test_castor_straight_turn_reverse_no_tipping_no_drift(timestep_s: float | None) -> None:
    sim = PlantSim(open_floor(), timestep_s=timestep_s)
    tilt: list[float] = []

    def hold(v: float, w: float, seconds: float) -> Posture:
        sim.set_command("R1", v, w)
        for _ in range(round(seconds / 0.02)):
            sim.step_for(0.02)
            tilt.append(sim.tilt_rad("R1"))
        return sim.posture("R1")

    start = sim.posture("R1")
    p = hold(0.5, 0.0, 8.0)  # straight, ~4 m
    assert p.x_m - start.x_m == pytest.approx(4.0 - 0.125, abs=0.01)  # minus the 0.5 s drive ramp
    assert abs(p.y_m - start.y_m) < 0.005 and abs(p.yaw_rad) < 0.002
    hold(0.0, 0.0, 1.0)
    hold(-0.5, 0.0, 8.0)  # reverse (the castor flips round) back to the start
    p = hold(0.0, 0.0, 1.0)
    assert math.hypot(p.x_m - start.x_m, p.y_m - start.y_m) < 0.1
    assert abs(p.yaw_rad) < 0.005
    p0 = hold(0.0, 1.5, 4.2)  # turn on the spot
    assert math.hypot(p0.x_m - p.x_m, p0.y_m - p.y_m) < 0.02
    hold(0.3, -1.0, 3.0)  # turn while driving
    for k in range(16):  # abrupt forward / reverse / turn changes
        hold(0.5 * (-1) ** k, 1.5 * (-1) ** (k // 2), 0.25)
    assert max(tilt) < TILT_MAX_RAD


def test_out_and_back_returns_to_start() -> None:
    sim = PlantSim(open_floor())
    start = sim.posture("R1")
    run(sim, "R1", 0.4, 0.0, 5.0)
    run(sim, "R1", 0.0, 0.0, 0.5)
    run(sim, "R1", -0.4, 0.0, 5.0)
    end = run(sim, "R1", 0.0, 0.0, 0.5)[-1]
    assert math.hypot(end.x_m - start.x_m, end.y_m - start.y_m) < 0.02


def test_idle_robot_stays_put() -> None:
    sim = PlantSim(open_floor())
    sim.step_for(10.0)
    p = sim.posture("R1")
    assert math.hypot(p.x_m - 10.0, p.y_m - 10.0) < 1e-4 and abs(p.yaw_rad) < 1e-4
    assert sim.tilt_rad("R1") < 0.005


# Determinism ---------------------------------------------------------------------------------------------


def _scripted(sim: PlantSim) -> tuple[list[tuple[float, ...]], list[Contact], bytes]:
    rng = np.random.default_rng(7)
    trace: list[tuple[float, ...]] = []
    contacts: list[Contact] = []
    for k in range(60):
        for rid in sim.robot_ids:
            sim.set_command(rid, float(rng.uniform(-0.2, 0.5)), float(rng.uniform(-1.5, 1.5)))
        if k == 10:
            sim.attach_pallet("R1")
        contacts += sim.step(50)
        for p in sim.postures().values():
            trace.append((p.x_m, p.y_m, p.yaw_rad, p.v_mps, p.omega_radps, p.t_s))
    return trace, contacts, sim.data.qpos.tobytes() + sim.data.qvel.tobytes()


def test_lockstep_determinism_bit_identical() -> None:
    scenario = load_scenario(REPO / "scenarios" / "paper.toml")
    a = _scripted(PlantSim(scenario))
    b = _scripted(PlantSim(scenario))
    assert a[0] == b[0]  # float equality: bit-identical
    assert a[1] == b[1]
    assert a[2] == b[2]


# Contacts ------------------------------------------------------------------------------------------------


def test_robot_robot_contact_is_reported_once() -> None:
    scenario = open_floor(
        {"id": "R1", "start": {"x_m": 9.0, "y_m": 10.0, "yaw_rad": 0.0}},
        {"id": "R2", "start": {"x_m": 11.0, "y_m": 10.0, "yaw_rad": math.pi}},
    )
    sim = PlantSim(scenario)
    contacts: list[Contact] = []
    min_gap = math.inf
    sim.set_command("R1", 0.3, 0.0)
    sim.set_command("R2", 0.3, 0.0)
    for _ in range(600):  # 6 s: they meet after ~2.8 s and keep pushing
        contacts += sim.step(5)
        p1, p2 = sim.posture("R1"), sim.posture("R2")
        min_gap = min(min_gap, math.hypot(p1.x_m - p2.x_m, p1.y_m - p2.y_m))
    assert [(c.a, c.b) for c in contacts] == [("R1", "R2")]
    c = contacts[0]
    assert 2.0 < c.t_s < 3.5
    assert c.pos_m[0] == pytest.approx(10.0, abs=0.05) and c.pos_m[1] == pytest.approx(10.0, abs=0.05)
    # Chassis touch at 2 x radius, which is what delta (0.4 m) keeps them from.
    r = scenario.robot_body.chassis_radius_m
    assert min_gap == pytest.approx(2 * r, abs=0.01) and min_gap < scenario.delta_m


def test_robot_machine_contact_edge_triggered() -> None:
    sim = PlantSim(load_scenario(REPO / "scenarios" / "paper.toml"))
    # R2 starts heading +x; turn it on the spot towards the station OUT (centre (3.0, 0.3)).
    p0 = sim.posture("R2")
    target = math.atan2(0.3 - p0.y_m, 3.0 - p0.x_m)
    sim.set_command("R2", 0.0, -0.5)
    contacts = []
    while sim.posture("R2").yaw_rad > target:
        contacts += sim.step()
    assert contacts == []
    contacts = run_collect(sim, "R2", 0.4, 0.0, 8.0)
    assert [(c.a, c.b) for c in contacts] == [("R2", "OUT")]
    # Back off and drive in again: a second, separate contact.
    contacts = run_collect(sim, "R2", -0.3, 0.0, 1.0)
    contacts += run_collect(sim, "R2", 0.3, 0.0, 2.0)
    assert [(c.a, c.b) for c in contacts] == [("R2", "OUT")]


def run_collect(sim: PlantSim, rid: str, v: float, w: float, seconds: float) -> list[Contact]:
    sim.set_command(rid, v, w)
    return sim.step_for(seconds)


def test_robot_wall_contact() -> None:
    scenario = open_floor(walls=[{"id": "W1", "x_m": 12.0, "y_m": 10.0, "size_x_m": 0.2, "size_y_m": 4.0}])
    sim = PlantSim(scenario)
    sim.set_command("R1", 0.4, 0.0)
    contacts = sim.step_for(6.0)
    assert [(c.a, c.b) for c in contacts] == [("R1", "W1")]
    assert contacts[0].pos_m[0] == pytest.approx(11.9, abs=0.02)


# Pallets -------------------------------------------------------------------------------------------------


def test_pallet_moves_with_robot_and_stays_where_dropped() -> None:
    sim = PlantSim(open_floor())
    assert not sim.carrying("R1")
    sim.attach_pallet("R1")
    assert sim.carrying("R1")
    run(sim, "R1", 0.4, 0.5, 3.0)
    p = sim.posture("R1")
    px, py, pz = sim.pallet_position_m("R1")
    assert math.hypot(px - p.x_m, py - p.y_m) < 1e-3 and pz > sim.scenario.robot_body.chassis_height_m
    sim.detach_pallet("R1")
    assert not sim.carrying("R1")
    dropped = sim.pallet_position_m("R1")
    run(sim, "R1", 0.4, 0.0, 2.0)
    assert sim.pallet_position_m("R1") == dropped
    q = sim.posture("R1")
    assert math.hypot(q.x_m - dropped[0], q.y_m - dropped[1]) > 0.5
    with pytest.raises(PlantError, match="carries no pallet"):
        sim.detach_pallet("R1")
    sim.attach_pallet("R1")
    with pytest.raises(PlantError, match="already carries"):
        sim.attach_pallet("R1")


# Errors and structure ------------------------------------------------------------------------------------


def test_unknown_robot_and_bad_commands_raise_plant_error() -> None:
    sim = PlantSim(open_floor())
    with pytest.raises(PlantError, match="no robot 'R9'"):
        sim.set_command("R9", 0.1, 0.0)
    with pytest.raises(PlantError, match="non-finite"):
        sim.set_command("R1", math.nan, 0.0)
    with pytest.raises(PlantError):
        sim.posture("nope")
    with pytest.raises(PlantError):
        sim.step(-1)
    with pytest.raises(PlantError):
        PlantSim(open_floor(), timestep_s=0.0)


def test_timestep_and_step_for() -> None:
    sim = PlantSim(open_floor(), timestep_s=0.002)
    assert sim.timestep_s == pytest.approx(0.002)
    sim.step_for(0.1)
    assert sim.time_s == pytest.approx(0.1)
    scenario = open_floor()
    assert PlantSim(scenario).timestep_s == pytest.approx(scenario.plant.timestep_s)


def test_scene_structure_per_robot() -> None:
    scenario = load_scenario(REPO / "scenarios" / "paper.toml")
    sim = PlantSim(scenario)
    m = sim.model
    assert sim.robot_ids == ("R1", "R2")
    body = scenario.robot_body
    for rid in sim.robot_ids:
        chassis = m.body(robot_part(rid, "chassis"))
        assert m.jnt_type[m.body_jntadr[chassis.id]] == mujoco.mjtJoint.mjJNT_FREE
        for part in ("wheel_left", "wheel_right", "castor_swivel", "castor_wheel"):
            j = m.joint(robot_part(rid, part))
            assert m.jnt_type[j.id] == mujoco.mjtJoint.mjJNT_HINGE
        assert m.dof_armature[m.joint(robot_part(rid, "wheel_left")).dofadr[0]] == body.motor_armature_kgm2
        assert tuple(m.joint(robot_part(rid, "castor_swivel")).axis) == (0.0, 0.0, 1.0)
        assert m.actuator(robot_part(rid, "motor_left")).gainprm[0] == body.motor_kv
        geom = m.geom(robot_part(rid, "chassis"))
        assert geom.size[0] == body.chassis_radius_m
    # Centre of mass of the whole robot between the axle (x = 0) and the castor (x = -castor_offset).
    mujoco.mj_forward(m, sim.data)
    r1 = m.body(robot_part("R1", "chassis")).id
    com_x = sim.data.subtree_com[r1][0] - sim.data.xpos[r1][0]
    assert -body.castor_offset_m < com_x < 0.0
    for mid in ("M1", "M2", "M3", "IN1", "IN2", "OUT"):
        assert m.body(mid).id > 0


# Resume (a restarted plant) ------------------------------------------------------------------------------


@pytest.mark.parametrize("body", ["mujoco", "kinematic"])
def test_restore_places_the_robots_moving_as_stored_with_their_pallets_and_the_time(body: str) -> None:
    from plant.kinematic import KinematicSim

    scen = open_floor({"id": "R1", "start": {"x_m": 5.0, "y_m": 5.0}}, {"id": "R2", "start": {"x_m": 9.0, "y_m": 9.0}})
    sim: Any = PlantSim(scen) if body == "mujoco" else KinematicSim(scen)
    sim.set_command("R1", 0.4, 0.0)
    sim.step_for(0.5)
    stored = Posture(robot_id="R1", k=420, t_s=42.0, x_m=12.5, y_m=7.25, yaw_rad=2.0, v_mps=0.3, omega_radps=0.1,
                     carrying=True)
    sim.restore({"R1": stored}, 42.0)
    assert sim.time_s == pytest.approx(42.0)
    p = sim.posture("R1")
    assert (p.x_m, p.y_m) == (pytest.approx(12.5, abs=1e-6), pytest.approx(7.25, abs=1e-6))
    assert p.yaw_rad == pytest.approx(2.0, abs=1e-6) and sim.carrying("R1") and not sim.carrying("R2")
    assert p.v_mps == pytest.approx(0.3, abs=1e-6) and p.omega_radps == pytest.approx(0.1, abs=1e-6)
    # It drives on as it did (no jump in speed): after one tick, about 3 cm further along its heading.
    sim.step_for(0.1)
    q = sim.posture("R1")
    assert q.v_mps == pytest.approx(0.3, abs=0.03) and q.omega_radps == pytest.approx(0.1, abs=0.03), q
    ahead = (q.x_m - 12.5) * math.cos(2.0) + (q.y_m - 7.25) * math.sin(2.0)
    assert ahead == pytest.approx(0.03, abs=0.005), q
    # R2 (not listed) is where it was.
    assert math.hypot(sim.posture("R2").x_m - 9.0, sim.posture("R2").y_m - 9.0) < 0.01
    with pytest.raises(PlantError, match="R9"):
        sim.restore({"R9": stored.model_copy(update={"robot_id": "R9"})}, 43.0)


def test_the_floor_edges_are_walls() -> None:
    """A robot driving at a floor edge stops there and the contact is reported (the planners treat the edges as
    walls; so does the plant)."""
    sim = PlantSim(open_floor({"id": "R1", "start": {"x_m": 1.0, "y_m": 10.0, "yaw_rad": math.pi}}))
    contacts = []
    sim.set_command("R1", 0.5, 0.0)
    for _ in range(60):
        contacts += sim.step_for(0.1)
    p = sim.posture("R1")
    assert p.x_m > 0.0, p
    assert [(c.a, c.b) for c in contacts][:1] == [("R1", "floor-edge-west")], contacts
