"""Long-term trajectory optimisation (paper Eq. 1-4) with CasADi, kept inside free-space corridors.

Requires: casadi (ipopt plugin), numpy, ``fabcore.errors``; a grid path as world waypoints (warm start),
the higher-priority robots' trajectories R_j*, and optionally per-step axis-aligned free-space boxes
(``corridor_boxes`` builds them from the grid path and a free-space test).
Provides: ``TrajOptParams``, ``TrajectoryOptimizer.optimise(...) -> Trajectory`` (waypoints r(k),
k = 0..K, and the constant velocity v(k) of each segment), ``corridor_boxes`` and
``resample_path``. A solver failure raises ``SolverFailed`` (this runs outside the control loop).

Problem (robot i, K steps of ΔT):
    min  w_v Σ_k ‖v(k)‖² + w_T ‖r(K) − r_D‖²                       (Eq. 2; w_T > w_v so that the
    s.t. r(k+1) = r(k) + ΔT v(k),  r(0) = r_start                   (Eq. 1)  robot gets there)
         ‖v(k)‖² ≤ v_max²                                           (velocity limits, a norm bound)
         ‖r(k) − r_j*(k)‖² ≥ δ²  for every higher-priority j         (Eq. 3; shorter R_j* held at the end)
         lb(k) ≤ r(k) ≤ ub(k)                                       (free-space boxes, beyond the paper)
The solver is built once per (K, number of higher-priority slots) and reused: start, goal and the
other trajectories are parameters, the boxes are variable bounds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from agents.robot.navigation.symbolic import BUILD_LOCK
from agents.robot.navigation.unicycle import UnicycleModel
from fabcore.errors import ControlError, SolverFailed

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

FAR_M = 1.0e3


@dataclass(frozen=True, kw_only=True)
class TrajOptParams:
    """Tuning of the long-term optimisation."""

    dt_long_s: float = 0.5
    v_max_mps: float = 0.5
    delta_m: float = 0.4
    w_energy: float = 1.0
    w_terminal: float = 100.0
    max_iter: int = 500
    tol: float = 1.0e-6

    @classmethod
    def from_scenario(cls, scenario: Any, robot_id: str, **overrides: Any) -> TrajOptParams:
        """From duck-typed scenario objects (``planning.dt_long_s``, robot limits, ``delta_m``)."""
        kw: dict[str, Any] = dict(
            dt_long_s=float(scenario.planning.dt_long_s),
            v_max_mps=float(scenario.robot(robot_id).limits.v_max_mps),
            delta_m=float(scenario.delta_m),
        )
        kw.update(overrides)
        return cls(**kw)


@dataclass(frozen=True, kw_only=True)
class Trajectory:
    """An optimised long-term trajectory R*, V*."""

    waypoints_xy_m: FloatArray  # (K+1, 2): r(0..K)
    velocities_mps: FloatArray  # (K, 2): v(k), constant on [kΔT, (k+1)ΔT)
    dt_s: float
    solve_time_s: float
    iterations: int
    solver_status: str
    cost: float

    @property
    def steps(self) -> int:
        return len(self.velocities_mps)

    def min_clearance_m(self, others: Sequence[FloatArray]) -> float:
        """Smallest ‖r(k) − r_j(k)‖ over k and the given trajectories (held at their ends)."""
        best = math.inf
        for o in others:
            oo = _hold(np.asarray(o, float), self.steps + 1)
            best = min(best, float(np.min(np.linalg.norm(self.waypoints_xy_m - oo, axis=1))))
        return best

    def check_with_model(self, model: UnicycleModel, *, omega_max_radps: float, substeps: int = 10) -> float:
        """Track the segments with the unicycle (heading turned at ≤ ω_max, speed ‖v(k)‖) and return
        the largest distance from the waypoints: how well a differential-drive robot can follow R*."""
        h = self.dt_s / substeps
        p0 = self.waypoints_xy_m[0]
        v0 = self.velocities_mps[0]
        q = np.array([p0[0], p0[1], math.atan2(v0[1], v0[0]), 0.0, 0.0])
        worst = 0.0
        for k in range(self.steps):
            v = self.velocities_mps[k]
            speed = float(np.hypot(v[0], v[1]))
            heading = math.atan2(v[1], v[0]) if speed > 1e-6 else q[2]
            for _ in range(substeps):
                err = math.atan2(math.sin(heading - q[2]), math.cos(heading - q[2]))
                om = float(np.clip(err / h, -omega_max_radps, omega_max_radps))
                q = model.step_np(q, np.array([speed, om]), 0.0, h)
            worst = max(worst, float(np.linalg.norm(q[:2] - self.waypoints_xy_m[k + 1])))
        return worst


def _hold(traj: FloatArray, n: int) -> FloatArray:
    """The first n points of a trajectory, its last point repeated if it is shorter."""
    traj = traj.reshape(-1, traj.shape[-1])[:, :2]
    if len(traj) == 0:
        raise ControlError("empty trajectory")
    idx = np.minimum(np.arange(n), len(traj) - 1)
    return traj[idx]


def _push_out(points: FloatArray, others: FloatArray, delta_m: float) -> FloatArray:
    """Move warm-start points out of the δ-discs of the others (a point on top of another robot has a
    zero distance gradient, which the NLP cannot leave); coincident points move to the left of the path."""
    pts = points.copy()
    if len(others) == 0:
        return pts
    tangent = np.gradient(pts, axis=0) if len(pts) > 1 else np.array([[1.0, 0.0]])
    for j in range(len(others)):
        diff = pts - others[j]
        dist = np.linalg.norm(diff, axis=1)
        left = np.column_stack([-tangent[:, 1], tangent[:, 0]])
        left /= np.maximum(np.linalg.norm(left, axis=1, keepdims=True), 1e-12)
        away = np.where(dist[:, None] > 1e-3, diff / np.maximum(dist[:, None], 1e-12), left)
        inside = dist < 1.05 * delta_m
        pts[inside] = others[j][inside] + 1.05 * delta_m * away[inside]
    return pts


def resample_path(path_xy_m: FloatArray, steps: int) -> FloatArray:
    """``steps + 1`` points spread evenly by arc length along a polyline (the warm start)."""
    p = np.asarray(path_xy_m, dtype=float).reshape(-1, 2)
    if len(p) == 1:
        return np.repeat(p, steps + 1, axis=0)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], steps + 1)
    return np.column_stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])])


def corridor_boxes(
    points_xy_m: FloatArray,
    is_free: Callable[[float, float], bool],
    *,
    max_half_width_m: float = 1.0,
    resolution_m: float = 0.05,
    free_many: Callable[[FloatArray, FloatArray], BoolArray] | None = None,
    free_rect: Callable[[float, float, float, float], bool] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Grow an axis-aligned free box around each point (one per step) by ``resolution_m`` per side
    while every sample on the new edge is free. Returns (lower (n, 2), upper (n, 2)).

    ``is_free(x, y)`` is the caller's free-space test (e.g. the inflated grid map); ``free_many(xs, ys)``, if
    given, the same test of many points at once (numpy), used instead for the edges' samples; ``free_rect(x0, x1,
    y0, y1)``, if given, the test of a whole edge at once (``GridMap.is_free_rect_xy``: the same answer as the
    samples when ``resolution_m`` is at most half a grid cell). A point that is itself not free gets a
    degenerate box at that point (the optimiser then keeps it there).
    """
    pts = np.asarray(points_xy_m, dtype=float).reshape(-1, 2)
    lo = pts.copy()
    hi = pts.copy()
    steps = int(max_half_width_m / resolution_m)

    def edge_free(x0: float, x1: float, y0: float, y1: float) -> bool:
        if free_rect is not None:
            return free_rect(x0, x1, y0, y1)
        nx = max(2, int((x1 - x0) / resolution_m) + 1)
        ny = max(2, int((y1 - y0) / resolution_m) + 1)
        if free_many is not None:
            xs, ys = np.meshgrid(np.linspace(x0, x1, nx), np.linspace(y0, y1, ny), indexing="ij")
            return bool(np.all(free_many(xs.ravel(), ys.ravel())))
        return all(is_free(x, y) for x in np.linspace(x0, x1, nx) for y in np.linspace(y0, y1, ny))

    for i, (x, y) in enumerate(pts):
        if not is_free(x, y):
            continue
        xl, xh, yl, yh = x, x, y, y
        r = resolution_m
        grow = [True, True, True, True]  # -x, +x, -y, +y
        for _ in range(steps):
            if not any(grow):
                break
            if grow[0]:
                grow[0] = edge_free(xl - r, xl - r, yl, yh)
                xl -= r if grow[0] else 0.0
            if grow[1]:
                grow[1] = edge_free(xh + r, xh + r, yl, yh)
                xh += r if grow[1] else 0.0
            if grow[2]:
                grow[2] = edge_free(xl, xh, yl - r, yl - r)
                yl -= r if grow[2] else 0.0
            if grow[3]:
                grow[3] = edge_free(xl, xh, yh + r, yh + r)
                yh += r if grow[3] else 0.0
        lo[i] = [xl, yl]
        hi[i] = [xh, yh]
    return lo, hi


class TrajectoryOptimizer:
    """Eq. 1-4 for one robot against its higher-priority robots.

    Requires: ``TrajOptParams``. Provides: ``optimise``; solvers cached per (K, number of slots).
    """

    def __init__(self, *, params: TrajOptParams) -> None:
        self.params = params
        self._solvers: dict[tuple[int, int], tuple[ca.Function, FloatArray, FloatArray]] = {}

    def _solver(self, steps: int, slots: int) -> tuple[ca.Function, FloatArray, FloatArray]:
        key = (steps, slots)
        if key in self._solvers:
            return self._solvers[key]
        with BUILD_LOCK:  # CasADi's symbolic layer is not thread-safe (navigation/symbolic.py)
            return self._build(key)

    def _build(self, key: tuple[int, int]) -> tuple[ca.Function, FloatArray, FloatArray]:
        steps, slots = key
        p = self.params
        n = steps
        r = ca.SX.sym("r", 2, n + 1)
        v = ca.SX.sym("v", 2, n)
        par = ca.SX.sym("p", 4 + 2 * slots * n)
        start, goal = par[0:2], par[2:4]
        cost = p.w_energy * ca.sumsqr(v) + p.w_terminal * ca.sumsqr(r[:, n] - goal)
        g = [r[:, 0] - start]
        lbg = [0.0, 0.0]
        ubg = [0.0, 0.0]
        for k in range(n):
            g.append(r[:, k + 1] - r[:, k] - p.dt_long_s * v[:, k])  # Eq. 1
            lbg += [0.0, 0.0]
            ubg += [0.0, 0.0]
            g.append(ca.sumsqr(v[:, k]))  # velocity limit
            lbg.append(0.0)
            ubg.append(p.v_max_mps**2)
            for j in range(slots):  # Eq. 3
                o = 4 + 2 * (j * n + k)
                g.append(ca.sumsqr(r[:, k + 1] - par[o : o + 2]))
                lbg.append(p.delta_m**2)
                ubg.append(ca.inf)
        nlp: dict[str, Any] = {"x": ca.vertcat(ca.vec(r), ca.vec(v)), "p": par, "f": cost, "g": ca.vertcat(*g)}
        opts: dict[str, Any] = {
            "expand": True,
            "print_time": False,
            "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": p.max_iter, "tol": p.tol},
        }
        solver = ca.nlpsol(f"trajopt_{n}_{slots}", "ipopt", nlp, opts)
        entry = (solver, np.array(lbg), np.array(ubg))
        self._solvers[key] = entry
        return entry

    def optimise(
        self,
        *,
        start_xy_m: Sequence[float],
        goal_xy_m: Sequence[float],
        path_xy_m: FloatArray,
        steps: int,
        higher: Sequence[FloatArray] = (),
        boxes: tuple[FloatArray, FloatArray] | None = None,
        slots: int | None = None,
    ) -> Trajectory:
        """Solve Eq. 4 for ``steps`` = K, warm-started from the grid path: taken as timed if it has K+1
        points (one per ΔT, waits included), else resampled evenly by arc length to K+1 points.

        ``higher``: R_j* of the higher-priority robots, each (n_j, 2), aligned in time with this plan.
        ``boxes``: per-step free-space bounds (lower, upper), each (K+1, 2); None = unbounded.
        ``slots``: number of higher-priority slots of the (cached) solver; default ``len(higher)``.
        Raises ``SolverFailed`` if ipopt does not converge.
        """
        n = int(steps)
        if n < 1:
            raise ControlError("steps must be >= 1")
        m = len(higher) if slots is None else int(slots)
        if len(higher) > m:
            raise ControlError(f"{len(higher)} higher-priority robots but only {m} slots")
        solver, lbg, ubg = self._solver(n, m)
        start = np.asarray(start_xy_m, float).reshape(2)
        goal = np.asarray(goal_xy_m, float).reshape(2)
        others = np.empty((m, n, 2))
        for j in range(m):
            if j < len(higher):
                others[j] = _hold(np.asarray(higher[j], float), n + 1)[1:]
            else:
                others[j] = start + FAR_M * (j + 1)
        par = np.concatenate([start, goal, others.ravel()])
        route = np.vstack([start, np.asarray(path_xy_m, float).reshape(-1, 2)[1:]])
        # A timed grid path (one point per step, waits included) is the warm start as it is.
        warm = route.copy() if len(route) == n + 1 else resample_path(route, n)
        warm[1:] = _push_out(warm[1:], others[: len(higher)], self.params.delta_m)
        v0 = np.diff(warm, axis=0) / self.params.dt_long_s
        speed = np.linalg.norm(v0, axis=1, keepdims=True)
        vmax = self.params.v_max_mps
        v0 = np.where(speed > vmax, v0 * vmax / np.maximum(speed, 1e-12), v0)
        x0 = np.concatenate([warm.ravel(), v0.ravel()])  # column-major vec of 2 x n == row-major ravel
        lbx = np.full(x0.shape, -np.inf)
        ubx = np.full(x0.shape, np.inf)
        if boxes is not None:
            lo, hi = (np.asarray(b, float).reshape(n + 1, 2) for b in boxes)
            lo = lo.copy()
            hi = hi.copy()
            lo[0] = np.minimum(lo[0], start)
            hi[0] = np.maximum(hi[0], start)
            lbx[: 2 * (n + 1)] = lo.ravel()
            ubx[: 2 * (n + 1)] = hi.ravel()
            x0[: 2 * (n + 1)] = np.clip(x0[: 2 * (n + 1)], lbx[: 2 * (n + 1)], ubx[: 2 * (n + 1)])
        t0 = time.perf_counter()
        try:
            sol = solver(x0=x0, p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        except RuntimeError as err:
            raise SolverFailed("exception", str(err)) from None
        dt = time.perf_counter() - t0
        stats = solver.stats()
        status = str(stats.get("return_status", "?"))
        if not stats.get("success", False):
            what = f"trajectory optimisation K={n}, {len(higher)} higher-priority robots"
            raise SolverFailed(status, what)
        w = np.asarray(sol["x"], float).ravel()
        r = w[: 2 * (n + 1)].reshape(n + 1, 2)
        v = w[2 * (n + 1) :].reshape(n, 2)
        return Trajectory(
            waypoints_xy_m=r, velocities_mps=v, dt_s=self.params.dt_long_s, solve_time_s=dt,
            iterations=int(stats.get("iter_count", -1)), solver_status=status, cost=float(sol["f"]),
        )
