"""KinematicSim's geometric contacts (vectorised): robot-robot once per touch, robot-box and robot-edge with the
box's id and the touching point, edge-triggered (a contact that lasts is reported once)."""

from __future__ import annotations

import math

import pytest

from plant.kinematic import KinematicSim
from tests.unit.test_plant_sim import open_floor


def test_robot_robot_contact_reported_once_where_they_meet() -> None:
    sim = KinematicSim(open_floor(
        {"id": "R1", "start": {"x_m": 9.0, "y_m": 10.0, "yaw_rad": 0.0}},
        {"id": "R2", "start": {"x_m": 11.0, "y_m": 10.0, "yaw_rad": math.pi}},
        {"id": "R3", "start": {"x_m": 3.0, "y_m": 3.0, "yaw_rad": 0.0}},
    ))
    sim.set_command("R1", 0.3, 0.0)
    sim.set_command("R2", 0.3, 0.0)
    contacts = []
    for _ in range(40):  # 4 s: they meet after ~2.9 s and drive through each other (no physics)
        contacts += sim.step_for(0.1)
    assert [(c.a, c.b) for c in contacts] == [("R1", "R2")]
    r = sim.scenario.robot_body.chassis_radius_m
    assert contacts[0].t_s == pytest.approx((2.0 - 2 * r) / 0.6, abs=0.03)
    assert contacts[0].pos_m == pytest.approx((10.0, 10.0), abs=0.02)


def test_robot_box_and_edge_contacts_name_the_box_and_the_point() -> None:
    sim = KinematicSim(open_floor(
        {"id": "R1", "start": {"x_m": 10.0, "y_m": 10.0, "yaw_rad": 0.0}},
        {"id": "R2", "start": {"x_m": 1.0, "y_m": 5.0, "yaw_rad": math.pi}},
        walls=[{"id": "W1", "x_m": 12.0, "y_m": 10.0, "size_x_m": 0.2, "size_y_m": 4.0}]))
    sim.set_command("R1", 0.4, 0.0)
    sim.set_command("R2", 0.4, 0.0)
    contacts = sim.step_for(6.0)
    got = {(c.a, c.b): c for c in contacts}
    assert set(got) == {("R1", "W1"), ("R2", "floor-edge-west")}, contacts
    assert got[("R1", "W1")].pos_m == pytest.approx((11.9, 10.0), abs=1e-6)
    assert got[("R2", "floor-edge-west")].pos_m[1] == pytest.approx(5.0, abs=1e-6)
    assert sim.step_for(1.0) == []  # still touching: not reported again


def test_a_step_out_of_reach_of_everything_moves_as_its_sub_steps_and_misses_no_contact() -> None:
    """A step in which no chassis can reach another body is integrated in one go (the exact arc): the same pose
    as sub-stepping; a step that could end in a contact is still sub-stepped, so the contact's start time holds."""
    def pair() -> KinematicSim:
        return KinematicSim(open_floor(
            {"id": "R1", "start": {"x_m": 5.0, "y_m": 5.0, "yaw_rad": 0.3}},
            {"id": "R2", "start": {"x_m": 9.0, "y_m": 10.0, "yaw_rad": math.pi}}))

    one, many = pair(), pair()
    for sim in (one, many):
        sim.set_command("R1", 0.5, 0.8)
        sim.set_command("R2", 0.5, 0.0)
    assert one._out_of_reach(0.1)
    for _ in range(10):
        one.step_for(0.1)
        many._substep_s = 0.1 / 50  # fifty sub-steps each: what the shortcut must agree with
        many._touching = {("x", "y")}  # (keeps the sub-steps on)
        many.step_for(0.1)
    for rid in ("R1", "R2"):
        a, b = one.posture(rid), many.posture(rid)
        assert (a.x_m, a.y_m, a.yaw_rad) == pytest.approx((b.x_m, b.y_m, b.yaw_rad), abs=1e-9)
    # Heading for a wall: the last steps before it are sub-stepped and the contact starts on time.
    sim = KinematicSim(open_floor(
        {"id": "R1", "start": {"x_m": 10.0, "y_m": 10.0, "yaw_rad": 0.0}},
        walls=[{"id": "W1", "x_m": 12.0, "y_m": 10.0, "size_x_m": 0.2, "size_y_m": 4.0}]))
    sim.set_command("R1", 0.4, 0.0)
    contacts = []
    for _ in range(60):
        contacts += sim.step_for(0.1)
    r = sim.scenario.robot_body.chassis_radius_m
    assert [(c.a, c.b) for c in contacts] == [("R1", "W1")]
    assert contacts[0].t_s == pytest.approx((1.9 - r) / 0.4, abs=0.021)
