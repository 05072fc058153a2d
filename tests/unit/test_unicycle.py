"""The shared unicycle model: Eq. 5 dynamics, Euler step, path frames (the kinematic plant: test_drivetrain.py)."""

from __future__ import annotations

import math

import numpy as np

from agents.robot.navigation.unicycle import UnicycleModel


def test_dynamics_match_eq5() -> None:
    m = UnicycleModel()
    q = np.array([1.0, 2.0, 0.3, -1.0, 0.1])
    u = np.array([0.4, 0.7])
    phi = 0.5
    qdot = np.asarray(m.f(q, u, phi)).ravel()
    expected = [
        0.4 * math.cos(0.3), 0.4 * math.sin(0.3), 0.7, 0.4 * math.cos(0.3 - phi), 0.4 * math.sin(0.3 - phi)
    ]
    np.testing.assert_allclose(qdot, expected, atol=1e-12)
    np.testing.assert_allclose(m.step_np(q, u, phi, 0.1), q + 0.1 * np.array(expected), atol=1e-12)


def test_euler_path_coordinates_stay_geometric() -> None:
    """Integrated (s, d) equal the geometric coordinates of the integrated (x, y) in a fixed frame."""
    m = UnicycleModel()
    anchor, phi = np.array([3.0, 1.0]), 0.4
    s0, d0 = m.path_coords_np(0.5, 0.2, anchor, phi)
    q = np.array([0.5, 0.2, 0.1, s0, d0])
    for k in range(50):
        q = m.step_np(q, np.array([0.3, 0.5 * math.sin(0.2 * k)]), phi, 0.1)
    s, d = m.path_coords_np(q[0], q[1], anchor, phi)
    assert abs(s - q[3]) < 1e-9 and abs(d - q[4]) < 1e-9


def test_reframe_is_identity_in_one_frame_and_consistent_across_frames() -> None:
    m = UnicycleModel()
    a0, phi0 = np.array([2.0, 0.0]), 0.0
    a1, phi1 = np.array([2.0, 2.0]), math.pi / 2
    sd = np.array([-0.5, 0.3])
    np.testing.assert_allclose(np.asarray(m.reframe(sd, a0, phi0, a0, phi0)).ravel(), sd, atol=1e-12)
    point = a0 + sd[0] * np.array([1.0, 0.0]) + sd[1] * np.array([0.0, 1.0])
    expected = m.path_coords_np(point[0], point[1], a1, phi1)
    np.testing.assert_allclose(np.asarray(m.reframe(sd, a0, phi0, a1, phi1)).ravel(), expected, atol=1e-12)
