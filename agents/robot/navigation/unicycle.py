"""The unicycle model of the paper (Eq. 5, 8-9): one CasADi description for controller, checks and plant.

Requires: casadi, numpy.
Provides: ``UnicycleModel`` — CasADi SX functions for the continuous dynamics ``f(q, u, phi)``
(Eq. 5), the explicit Euler step ``step(q, u, phi, dtau)`` (Eq. 8-9), the path-frame change
``reframe`` (used at segment corners), and numpy helpers to evaluate them. The NMPC
(``nmpc.Nmpc``), the trajectory checks and the kinematic test plant (``twobot.KinematicPlant``)
all call these same functions (STYLE item 5).

State ``q = [x_m, y_m, theta_rad, s_m, d_m]``: position, heading, progress ``s`` along the path
segment of angle ``phi`` (measured from the segment's anchor, the segment's end point, so ``s <= 0``
before the end) and the signed lateral offset ``d`` (positive to the left of the segment).
Input ``u = [v_mps, omega_radps]``.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

NQ = 5
NU = 2


def _build_functions() -> tuple[ca.Function, ca.Function, ca.Function, ca.Function]:
    q = ca.SX.sym("q", NQ)
    u = ca.SX.sym("u", NU)
    phi = ca.SX.sym("phi")
    dtau = ca.SX.sym("dtau")
    theta, v, omega = q[2], u[0], u[1]
    qdot = ca.vertcat(
        v * ca.cos(theta),
        v * ca.sin(theta),
        omega,
        v * ca.cos(theta - phi),
        v * ca.sin(theta - phi),
    )
    f = ca.Function("unicycle_f", [q, u, phi], [qdot], ["q", "u", "phi"], ["qdot"])
    step = ca.Function(
        "unicycle_euler", [q, u, phi, dtau], [q + dtau * qdot], ["q", "u", "phi", "dtau"], ["q_next"]
    )
    # Frame change of (s, d): from the frame (anchor a0, angle phi0) to (a1, phi1).
    sd = ca.SX.sym("sd", 2)
    a0 = ca.SX.sym("a0", 2)
    a1 = ca.SX.sym("a1", 2)
    phi0 = ca.SX.sym("phi0")
    phi1 = ca.SX.sym("phi1")
    t0 = ca.vertcat(ca.cos(phi0), ca.sin(phi0))
    n0 = ca.vertcat(-ca.sin(phi0), ca.cos(phi0))
    point = a0 + sd[0] * t0 + sd[1] * n0
    rel = point - a1
    sd1 = ca.vertcat(
        rel[0] * ca.cos(phi1) + rel[1] * ca.sin(phi1),
        -rel[0] * ca.sin(phi1) + rel[1] * ca.cos(phi1),
    )
    reframe = ca.Function(
        "reframe", [sd, a0, phi0, a1, phi1], [sd1], ["sd", "a0", "phi0", "a1", "phi1"], ["sd1"]
    )
    # Geometric (s, d) of a point relative to a frame.
    p = ca.SX.sym("p", 2)
    relp = p - a1
    sd_of = ca.Function(
        "path_coords",
        [p, a1, phi1],
        [
            ca.vertcat(
                relp[0] * ca.cos(phi1) + relp[1] * ca.sin(phi1),
                -relp[0] * ca.sin(phi1) + relp[1] * ca.cos(phi1),
            )
        ],
        ["p", "anchor", "phi"],
        ["sd"],
    )
    return f, step, reframe, sd_of


class UnicycleModel:
    """The unicycle with path coordinates, as CasADi functions plus numpy conveniences.

    Requires: nothing (the model has no parameters; Δτ is an argument of ``step``).
    Provides: ``f``, ``step``, ``reframe`` and ``path_coords`` (CasADi ``Function`` objects, SX-based,
    usable symbolically inside an NLP and numerically), and ``step_np`` / ``path_coords_np``.
    """

    nq = NQ
    nu = NU

    def __init__(self) -> None:
        self.f, self.step, self.reframe, self.path_coords = _build_functions()

    def step_np(self, q: FloatArray, u: FloatArray, phi_rad: float, dtau_s: float) -> FloatArray:
        """One explicit Euler step (Eq. 8-9) evaluated numerically."""
        return np.asarray(self.step(q, u, phi_rad, dtau_s), dtype=float).reshape(NQ)

    def path_coords_np(
        self, x_m: float, y_m: float, anchor_xy_m: FloatArray, phi_rad: float
    ) -> tuple[float, float]:
        """(s, d) of the point relative to the segment frame (anchor, phi)."""
        dx, dy = x_m - float(anchor_xy_m[0]), y_m - float(anchor_xy_m[1])
        c, s = math.cos(phi_rad), math.sin(phi_rad)
        return dx * c + dy * s, -dx * s + dy * c
