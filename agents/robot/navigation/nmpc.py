"""Real-time NMPC for path following with collision avoidance (paper Eq. 5-13).

Requires: casadi (fatrop and/or ipopt plugins), numpy, ``fabcore.errors``; a ``UnicycleModel``.
Provides: ``NmpcParams`` (frozen tuning), ``Nmpc`` (solver built once per robot; ``set_path`` then
``step`` each tick), ``NmpcResult`` (command, status, predicted states Q*, solve time),
``NmpcStatus``, and ``NeighbourPrediction`` (a higher-priority robot's predicted positions).

Formulation (one tick, horizon N, step Δτ):

* stage variables interleaved ``[X_0, U_0, X_1, U_1, ..., X_N]`` (fatrop's stage structure);
  ``X_k = [x, y, θ, s, d, v_prev, ω_prev]`` — the paper's ``q`` plus the previously applied input,
  so that the input-rate limits (Eq. 10) are path constraints of one stage;
  ``U_k = [v, ω, σ]`` with ``σ >= 0`` the collision slack of the next position.
* dynamics: the model's Euler step (Eq. 8-9) with the stage's segment angle ``φ_k``, followed by a
  frame change of (s, d) to stage k+1's segment (identity when both stages follow the same
  segment): multi-segment paths and corners are handled by assigning each stage a segment
  (parameters), re-anchored every tick from the shifted previous prediction.
* cost: ``Σ w_v (v cos(θ−φ_k) − v_D,k)² + w_d d_k²`` (Eq. 11 with the progress speed ṡ projected
  on the path) plus small input-rate and turn-rate regularisation and the slack penalty.
  ``v_D,k`` tapers to zero at the path's end (braking within ``a_x``).
* constraints: ``|v| <= v_max``, ``|ω| <= ω_max`` (bounds), ``|Δv/Δτ| <= a_x,max``,
  ``|Δω/Δτ| <= ω̇_max``, ``|v ω| <= a_y,max`` (Eq. 7, 10) and, for each neighbour slot j and
  k = 1..N, ``‖p_k − p_j*(k)‖² + σ_{k−1} >= (δ + margin)²`` (Eq. 13, softened).
  Unused neighbour slots are parked far away.

A solver failure (after the ipopt fallback) never raises: ``step`` returns
``NmpcStatus.FAILED_BRAKING`` and a braking command within the a_x and ω̇ limits.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from agents.robot.navigation.unicycle import UnicycleModel
from fabcore.errors import ControlError

FloatArray = NDArray[np.float64]

NX = 7  # x, y, θ, s, d, v_prev, ω_prev
NU = 3  # v, ω, σ
NSTAGE_P = 4  # anchor x, anchor y, φ, v_D
FAR_M = 1.0e3


@dataclass(frozen=True, kw_only=True)
class NmpcParams:
    """Tuning of the NMPC. Units in the names; limits are the robot's (Eq. 7, 10)."""

    horizon_steps: int = 30
    dtau_s: float = 0.1
    v_max_mps: float = 0.5
    omega_max_radps: float = 1.5
    a_x_max_mps2: float = 0.5
    a_y_max_mps2: float = 0.5
    omega_dot_max_radps2: float = 3.0
    v_desired_mps: float = 0.4
    allow_reverse: bool = True
    delta_m: float = 0.4
    safety_margin_m: float = 0.05
    neighbour_radius_m: float = 3.0
    max_neighbours: int = 1
    solver: Literal["fatrop", "ipopt"] = "fatrop"
    fallback_ipopt: bool = True
    w_progress: float = 10.0
    w_lateral: float = 5.0
    w_input_rate: float = 0.1
    w_omega: float = 0.05
    w_slack_l1: float = 1.0e3
    w_slack_l2: float = 1.0e4
    goal_decel_fraction: float = 0.6
    max_iter: int = 50
    tol: float = 1.0e-4
    mu_init: float = 1.0e-6
    bound_push: float = 1.0e-6
    fatrop_options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if self.horizon_steps < 2:
            raise ControlError("horizon_steps must be >= 2")
        if self.max_neighbours < 0:
            raise ControlError("max_neighbours must be >= 0")
        if self.dtau_s <= 0:
            raise ControlError("dtau_s must be positive")

    @classmethod
    def from_scenario(
        cls, scenario: Any, robot_id: str, *, max_neighbours: int = 1, **overrides: Any
    ) -> NmpcParams:
        """Build from duck-typed scenario objects (``scenario.motion``, ``scenario.robot(id).limits``,
        ``scenario.delta_m``) without importing their models."""
        motion = scenario.motion
        limits = scenario.robot(robot_id).limits
        kw: dict[str, Any] = dict(
            horizon_steps=int(motion.horizon_steps),
            dtau_s=float(motion.dtau_s),
            v_max_mps=float(limits.v_max_mps),
            omega_max_radps=float(limits.omega_max_radps),
            a_x_max_mps2=float(limits.a_x_max_mps2),
            a_y_max_mps2=float(limits.a_y_max_mps2),
            omega_dot_max_radps2=float(getattr(limits, "omega_dot_max_radps2", 3.0)),
            v_desired_mps=float(motion.v_desired_mps),
            delta_m=float(scenario.delta_m),
            safety_margin_m=float(motion.safety_margin_m),
            neighbour_radius_m=float(motion.neighbour_radius_m),
            solver=str(motion.solver),
            max_neighbours=max_neighbours,
        )
        kw.update(overrides)
        return cls(**kw)


def _status_of(stats: dict[str, Any]) -> str:
    return str(stats.get("unified_return_status", stats.get("return_status", "exception")))


class NmpcStatus(enum.Enum):
    """Outcome of one NMPC tick."""

    OK = "ok"  # converged, collision constraints met without slack
    OK_SLACK = "ok_slack"  # converged but a collision slack is active (model mismatch)
    OK_FALLBACK = "ok_fallback"  # the primary solver failed, ipopt solved it
    FAILED_BRAKING = "failed_braking"  # no solution: the command brakes within limits


@dataclass(frozen=True, kw_only=True)
class NeighbourPrediction:
    """A higher-priority robot's predicted positions Q_j*(k), k = 0..len-1.

    ``shift_steps``: how many ticks ago the prediction was made (0 = this tick, as in steps C-E; a
    prediction read from the blackboard one tick late has 1) — its first ``shift_steps`` points are
    skipped. Shorter predictions are held at their last point.
    """

    robot_id: str
    xy_m: FloatArray  # shape (n, 2) (extra columns such as θ are ignored)
    shift_steps: int = 0


@dataclass(frozen=True, kw_only=True)
class NmpcResult:
    """One tick of the NMPC: the command u*(0), the predicted states Q*, and diagnostics."""

    status: NmpcStatus
    v_mps: float
    omega_radps: float
    predicted_states: FloatArray  # (N+1, 5): x, y, θ, s, d (s, d in each stage's segment frame)
    predicted_inputs: FloatArray  # (N, 2): v, ω
    solve_time_s: float
    iterations: int
    solver: str
    solver_status: str
    slack_max_m2: float
    segment_index: int
    s_m: float
    d_m: float
    remaining_m: float
    neighbours_used: tuple[str, ...] = ()
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status is not NmpcStatus.FAILED_BRAKING


@dataclass(frozen=True, kw_only=True)
class Prepared:
    """The numeric data of one tick's NLP (see ``Nmpc.prepare``)."""

    par: FloatArray  # the packed parameter vector
    x_init: FloatArray  # [x, y, θ, s, d, v_prev, ω_prev]
    nb_xy: FloatArray  # (max_neighbours, N, 2) neighbour positions for k = 1..N
    neighbours_used: tuple[str, ...]
    s_m: float
    d_m: float
    xy_m: FloatArray


@dataclass
class _Path:
    waypoints: FloatArray  # (M, 2)
    anchors: FloatArray  # (M-1, 2): end point of each segment
    starts: FloatArray  # (M-1, 2)
    phi: FloatArray  # (M-1,)
    length: FloatArray  # (M-1,)
    tail: FloatArray = field(default_factory=lambda: np.zeros(0))  # length of the segments after i

    @classmethod
    def from_waypoints(cls, waypoints: FloatArray) -> _Path:
        w = np.asarray(waypoints, dtype=float).reshape(-1, 2)
        keep = [0]
        for i in range(1, len(w)):
            if np.linalg.norm(w[i] - w[keep[-1]]) > 1e-6:
                keep.append(i)
        w = w[keep]
        if len(w) < 2:
            raise ControlError("a path needs at least two distinct waypoints")
        d = np.diff(w, axis=0)
        length = np.linalg.norm(d, axis=1)
        tail = np.concatenate([np.cumsum(length[::-1])[::-1][1:], [0.0]])
        return cls(
            waypoints=w, anchors=w[1:].copy(), starts=w[:-1].copy(),
            phi=np.arctan2(d[:, 1], d[:, 0]), length=length, tail=tail,
        )

    @property
    def n_seg(self) -> int:
        return len(self.phi)

    def sd(self, i: int, xy: FloatArray) -> tuple[float, float]:
        dx, dy = xy[0] - self.anchors[i, 0], xy[1] - self.anchors[i, 1]
        c, s = math.cos(self.phi[i]), math.sin(self.phi[i])
        return dx * c + dy * s, -dx * s + dy * c

    def seg_dist(self, i: int, xy: FloatArray) -> float:
        a, b = self.starts[i], self.anchors[i]
        t = float(np.clip(np.dot(xy - a, b - a) / (self.length[i] ** 2), 0.0, 1.0))
        return float(np.linalg.norm(xy - (a + t * (b - a))))

    def advance(self, i: int, xy: FloatArray) -> int:
        """Segment index for a point, never going back from ``i``."""
        while i < self.n_seg - 1:
            s, _ = self.sd(i, xy)
            if s >= 0.0 or self.seg_dist(i + 1, xy) < self.seg_dist(i, xy):
                i += 1
            else:
                break
        return i

    def remaining(self, i: int, xy: FloatArray) -> float:
        s, _ = self.sd(i, xy)
        return -s + float(self.tail[i])


class Nmpc:
    """Path-following NMPC with soft collision constraints against higher-priority robots.

    Requires: a ``UnicycleModel`` and ``NmpcParams``; a path via ``set_path`` before ``step``.
    Provides: ``step(x_m, y_m, yaw_rad, neighbours=...) -> NmpcResult``; the solver is built once in
    the constructor and reused (every changing quantity is a parameter); warm start from the shifted
    previous solution.
    """

    def __init__(self, model: UnicycleModel, *, params: NmpcParams) -> None:
        self.model = model
        self.params = params
        self._n = params.horizon_steps
        self._m = params.max_neighbours
        self._build()
        self._path: _Path | None = None
        self._seg = 0
        self._u_prev = np.zeros(2)
        self._x_warm: FloatArray | None = None
        self._lam_g_warm: FloatArray | None = None
        self._lam_x_warm: FloatArray | None = None

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        p, n, m = self.params, self._n, self._m
        model = self.model
        nvar = (n + 1) * NX + n * NU
        w = ca.SX.sym("w", nvar)
        np_par = (n + 1) * NSTAGE_P + 2 * m * n + NX
        par = ca.SX.sym("p", np_par)

        def xk(k: int) -> ca.SX:
            o = k * (NX + NU)
            return w[o : o + NX]

        def uk(k: int) -> ca.SX:
            o = k * (NX + NU) + NX
            return w[o : o + NU]

        def stage_p(k: int) -> ca.SX:
            o = k * NSTAGE_P
            return par[o : o + NSTAGE_P]

        def nb_xy(k: int, j: int) -> ca.SX:  # k = 1..n
            o = (n + 1) * NSTAGE_P + 2 * (j * n + (k - 1))
            return par[o : o + 2]

        x_init = par[np_par - NX :]
        r2 = (p.delta_m + p.safety_margin_m) ** 2
        g: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        eq: list[bool] = []
        cost: ca.SX = ca.SX(0)
        for k in range(n + 1):
            x = xk(k)
            sp = stage_p(k)
            if k > 0:
                cost += p.w_lateral * x[4] ** 2
            if k == n:
                break
            u = uk(k)
            v, om, sig = u[0], u[1], u[2]
            # Eq. 11: projected speed on the path tracks v_D; d is kept small (d_k for k >= 1 above).
            cost += p.w_progress * (v * ca.cos(x[2] - sp[2]) - sp[3]) ** 2
            cost += p.w_input_rate * ((v - x[5]) ** 2 + (om - x[6]) ** 2) + p.w_omega * om**2
            cost += p.w_slack_l1 * sig + p.w_slack_l2 * sig**2
            # Eq. 8-9 then the frame change to the next stage's segment.
            q_next = model.step(x[:5], u[:2], sp[2], p.dtau_s)
            spn = stage_p(k + 1)
            sd_next = model.reframe(q_next[3:5], sp[0:2], sp[2], spn[0:2], spn[2])
            x_next = ca.vertcat(q_next[:3], sd_next, v, om)
            g.append(xk(k + 1) - x_next)
            lbg += [0.0] * NX
            ubg += [0.0] * NX
            eq += [True] * NX
            # Stage-0 path constraint: the measured initial state (after stage 0's dynamics rows,
            # as fatrop's stage layout requires).
            if k == 0:
                g.append(x - x_init)
                lbg += [0.0] * NX
                ubg += [0.0] * NX
                eq += [True] * NX
            # Eq. 10 (a_x, ω̇) and Eq. 7 (a_y) as path constraints of stage k.
            g.append(ca.vertcat((v - x[5]) / p.dtau_s, (om - x[6]) / p.dtau_s, v * om))
            lbg += [-p.a_x_max_mps2, -p.omega_dot_max_radps2, -p.a_y_max_mps2]
            ubg += [p.a_x_max_mps2, p.omega_dot_max_radps2, p.a_y_max_mps2]
            eq += [False] * 3
            # Eq. 13, softened: position at k+1 expressed through (x_k, u_k) keeps it a stage-k constraint.
            for j in range(m):
                dxy = q_next[0:2] - nb_xy(k + 1, j)
                g.append(ca.sumsqr(dxy) + sig)
                lbg.append(r2)
                ubg.append(ca.inf)
                eq.append(False)
        gg = ca.vertcat(*g)
        nlp: dict[str, Any] = {"x": w, "p": par, "f": cost, "g": gg}
        self._lbg = np.array(lbg)
        self._ubg = np.array(ubg)
        v_min = -p.v_max_mps if p.allow_reverse else 0.0
        lbx = np.full(nvar, -np.inf)
        ubx = np.full(nvar, np.inf)
        for k in range(n):
            o = k * (NX + NU) + NX
            lbx[o : o + NU] = [v_min, -p.omega_max_radps, 0.0]
            ubx[o : o + NU] = [p.v_max_mps, p.omega_max_radps, np.inf]
        self._lbx, self._ubx = lbx, ubx
        self._nvar = nvar
        self._np = np_par
        self._solvers: dict[str, ca.Function] = {}
        self._nlp = nlp
        self._eq = eq
        self._solvers[p.solver] = self._make_solver(p.solver)
        if p.solver == "fatrop":
            self._solvers["fatrop_warm"] = self._make_solver("fatrop_warm")
        if p.fallback_ipopt and p.solver != "ipopt":
            self._solvers["ipopt"] = self._make_solver("ipopt")

    def _make_solver(self, name: str) -> ca.Function:
        p, n = self.params, self._n
        if name in ("fatrop", "fatrop_warm"):
            mu, push = (p.mu_init, p.bound_push) if name == "fatrop_warm" else (1e-1, 1e-2)
            ng = []
            per = 3 + self._m
            for k in range(n + 1):
                ng.append((NX if k == 0 else 0) + (per if k < n else 0))
            opts: dict[str, Any] = {
                "structure_detection": "manual",
                "nx": [NX] * (n + 1),
                "nu": [NU] * n + [0],
                "ng": ng,
                "N": n,
                "equality": self._eq,
                "expand": True,
                "print_time": False,
                "error_on_fail": False,
                "fatrop": {
                    "print_level": 0,
                    "max_iter": p.max_iter if name == "fatrop_warm" else 4 * p.max_iter,
                    "tol": p.tol,
                    "mu_init": mu,
                    "bound_push": push,
                    **dict(p.fatrop_options),
                },
            }
            return ca.nlpsol(f"nmpc_{name}", "fatrop", self._nlp, opts)
        opts_ipopt: dict[str, Any] = {
            "expand": True,
            "print_time": False,
            "error_on_fail": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": max(p.max_iter, 100),
                "tol": p.tol,
                "mu_init": 1e-2,
                "warm_start_init_point": "yes",
                "warm_start_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
                "mu_strategy": "adaptive",
                "hessian_approximation": "exact",
            },
        }
        return ca.nlpsol("nmpc_ipopt", "ipopt", self._nlp, opts_ipopt)

    # ------------------------------------------------------------------ path and state
    def set_path(self, waypoints_xy_m: FloatArray | Sequence[Sequence[float]]) -> None:
        """Set the path to follow (world waypoints, last one the goal); resets the warm start."""
        self._path = _Path.from_waypoints(np.asarray(waypoints_xy_m, dtype=float))
        self._seg = 0
        self._x_warm = None
        self._lam_g_warm = None
        self._lam_x_warm = None

    def reset(self, *, v_mps: float = 0.0, omega_radps: float = 0.0) -> None:
        """Forget the warm start and set the previously applied command."""
        self._u_prev = np.array([v_mps, omega_radps], dtype=float)
        self._x_warm = None
        self._lam_g_warm = None
        self._lam_x_warm = None

    @property
    def path_waypoints(self) -> FloatArray:
        if self._path is None:
            raise ControlError("no path set")
        return self._path.waypoints.copy()

    @property
    def horizon_steps(self) -> int:
        return self._n

    @property
    def parameter_size(self) -> int:
        """Length of the packed parameter vector (``Prepared.par``)."""
        return self._np

    # ------------------------------------------------------------------ step
    def step(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        *,
        neighbours: Sequence[NeighbourPrediction] = (),
        solver: str | None = None,
    ) -> NmpcResult:
        """One tick (steps B-C/E): solve from the measured posture, return u*(0) and Q*.

        ``neighbours``: predictions of higher-priority robots aligned with this tick; those within
        ``neighbour_radius_m`` (nearest first, at most ``max_neighbours``) become constraints.
        Never raises for solver trouble: a failure returns ``FAILED_BRAKING`` with a braking command.
        """
        if self._path is None:
            raise ControlError("Nmpc.step called before set_path")
        p, n, path = self.params, self._n, self._path
        if not all(math.isfinite(float(a)) for a in (x_m, y_m, yaw_rad)):
            bad = np.array([x_m, y_m, yaw_rad, 0.0, 0.0, self._u_prev[0], self._u_prev[1]], dtype=float)
            return self._brake(bad, 0.0, solver or p.solver, {}, "non-finite posture", math.nan,
                               math.nan, math.nan, ())
        pr = self.prepare(x_m, y_m, yaw_rad, neighbours=neighbours)
        par, x_init, nb_xy, used = pr.par, pr.x_init, pr.nb_xy, pr.neighbours_used
        s0, d0, xy0, u_prev = pr.s_m, pr.d_m, pr.xy_m, x_init[5:7]
        name = solver or p.solver
        warm = self._x_warm is not None
        t0 = time.perf_counter()
        # The primary solver (fatrop: a warm-start variant with a small initial barrier); on failure
        # the cold variant from a cold guess, then ipopt (cold) if the fallback is enabled.
        first = name + "_warm" if (name == "fatrop" and warm) else name
        sol, stats, msg = self._solve(first, self._initial_guess(x_init, nb_xy, par), par)
        fallback = False
        if sol is None and first != name:
            sol, stats, msg2 = self._solve(name, self._initial_guess(x_init, nb_xy, par, cold=True), par)
            msg = msg if sol is None else msg + "; cold retry ok"
            msg = msg + "; " + msg2 if msg2 else msg
        if sol is None and p.fallback_ipopt and name != "ipopt":
            sol, stats, msg2 = self._solve("ipopt", self._initial_guess(x_init, nb_xy, par, cold=True), par)
            fallback = sol is not None
            msg = msg + ("; ipopt: " + msg2 if sol is None else "")
            name = "ipopt"
        dt = time.perf_counter() - t0
        rem0 = path.remaining(self._seg, xy0)
        if sol is None:
            return self._brake(x_init, dt, name, stats, msg, rem0, s0, d0, used)
        wopt = np.asarray(sol["x"], dtype=float).ravel()
        self._x_warm = wopt
        self._lam_g_warm = np.asarray(sol["lam_g"], dtype=float).ravel()
        self._lam_x_warm = np.asarray(sol["lam_x"], dtype=float).ravel()
        states = self._x_warm_states()
        inputs = self._warm_inputs()
        v_cmd, om_cmd = float(inputs[0, 0]), float(inputs[0, 1])
        # Clip to the bounds (solver tolerance) so the model-side limits hold to 1e-9.
        dv, dom = p.a_x_max_mps2 * p.dtau_s, p.omega_dot_max_radps2 * p.dtau_s
        v_cmd = float(np.clip(v_cmd, u_prev[0] - dv, u_prev[0] + dv))
        om_cmd = float(np.clip(om_cmd, u_prev[1] - dom, u_prev[1] + dom))
        v_cmd = float(np.clip(v_cmd, -p.v_max_mps, p.v_max_mps))
        om_cmd = float(np.clip(om_cmd, -p.omega_max_radps, p.omega_max_radps))
        if abs(v_cmd * om_cmd) > p.a_y_max_mps2:
            om_cmd = math.copysign(p.a_y_max_mps2 / max(abs(v_cmd), 1e-9), om_cmd)
        self._u_prev = np.array([v_cmd, om_cmd])
        slack = float(np.max(inputs[:, 2])) if n > 0 else 0.0
        status = NmpcStatus.OK_SLACK if slack > 1e-4 else NmpcStatus.OK
        if fallback:
            status = NmpcStatus.OK_FALLBACK
        return NmpcResult(
            status=status, v_mps=v_cmd, omega_radps=om_cmd,
            predicted_states=states[:, :5].copy(), predicted_inputs=inputs[:, :2].copy(),
            solve_time_s=dt, iterations=int(stats.get("iter_count", -1)), solver=name,
            solver_status=_status_of(stats),
            slack_max_m2=slack, segment_index=self._seg, s_m=s0, d_m=d0, remaining_m=rem0,
            neighbours_used=used, message=msg,
        )

    def prepare(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        *,
        neighbours: Sequence[NeighbourPrediction] = (),
        estimate_xy_m: FloatArray | None = None,
    ) -> Prepared:
        """Step B: path coordinates, per-stage segments and v_D, neighbour slots -> the parameter vector.

        Advances the active segment. The stage segments come from ``estimate_xy_m`` (a previous
        prediction, (N+1, 2)) if given, else from this controller's shifted last solution.
        Public so that a baseline can solve the very same problem.
        """
        if self._path is None:
            raise ControlError("Nmpc.prepare called before set_path")
        p, n, path = self.params, self._n, self._path
        xy0 = np.array([x_m, y_m], dtype=float)
        self._seg = path.advance(self._seg, xy0)
        # Position estimates per stage: the shifted previous prediction (the current posture first).
        est = np.repeat(xy0[None, :], n + 1, axis=0)
        if estimate_xy_m is not None:
            pred = np.asarray(estimate_xy_m, dtype=float)[:, :2]
            est[1:n] = pred[2 : n + 1]
            est[n] = pred[n]
        elif self._x_warm is not None:
            xs = self._x_warm_states()
            est[1:n] = xs[2 : n + 1, :2]
            est[n] = xs[n, :2]
        segs = np.empty(n + 1, dtype=int)
        i = self._seg
        stage = np.empty((n + 1, NSTAGE_P))
        a_dec = p.goal_decel_fraction * p.a_x_max_mps2
        for k in range(n + 1):
            i = path.advance(i, est[k]) if k > 0 else i
            segs[k] = i
            rem = path.remaining(i, est[k])
            vd = min(p.v_desired_mps, math.sqrt(2.0 * a_dec * abs(rem)))
            stage[k] = [path.anchors[i, 0], path.anchors[i, 1], path.phi[i], vd if rem > 0 else 0.0]
        s0, d0 = path.sd(self._seg, xy0)
        u_prev = np.clip(
            self._u_prev,
            [-p.v_max_mps if p.allow_reverse else 0.0, -p.omega_max_radps],
            [p.v_max_mps, p.omega_max_radps],
        )
        # The measured heading, unwrapped near the path angle so that cos/sin stay smooth.
        phi0 = path.phi[self._seg]
        th0 = phi0 + math.atan2(math.sin(yaw_rad - phi0), math.cos(yaw_rad - phi0))
        x_init = np.array([x_m, y_m, th0, s0, d0, u_prev[0], u_prev[1]])
        nb_par, used = self._neighbour_params(xy0, neighbours)
        par = np.concatenate([stage.ravel(), nb_par, x_init])
        return Prepared(
            par=par, x_init=x_init, nb_xy=nb_par.reshape(self._m, n, 2), neighbours_used=used,
            s_m=s0, d_m=d0, xy_m=xy0,
        )


    def note_applied(self, v_mps: float, omega_radps: float) -> None:
        """Tell the controller that a different command was applied (e.g. an override)."""
        self._u_prev = np.array([v_mps, omega_radps], dtype=float)

    # ------------------------------------------------------------------ internals
    def _solve(self, name: str, x0: FloatArray, par: FloatArray) -> tuple[dict[str, Any] | None, dict[str, Any], str]:
        solver = self._solvers.get(name)
        if solver is None:
            solver = self._solvers[name] = self._make_solver(name)
        kw: dict[str, Any] = dict(x0=x0, p=par, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        if self._lam_g_warm is not None and name == "ipopt":
            kw["lam_g0"] = self._lam_g_warm
            kw["lam_x0"] = self._lam_x_warm
        try:
            sol = solver(**kw)
        except RuntimeError as err:  # CasADi raises RuntimeError on evaluation errors
            return None, {}, f"{name}: {err}"
        stats = solver.stats()
        wopt = np.asarray(sol["x"], dtype=float).ravel()
        if not stats.get("success", False) or not np.all(np.isfinite(wopt)):
            return None, stats, f"{name}: {_status_of(stats)}"
        return sol, stats, ""

    def _x_warm_states(self) -> FloatArray:
        assert self._x_warm is not None
        n = self._n
        idx = np.arange(n + 1)[:, None] * (NX + NU) + np.arange(NX)[None, :]
        states: FloatArray = self._x_warm[idx]
        return states

    def _warm_inputs(self) -> FloatArray:
        assert self._x_warm is not None
        n = self._n
        idx = np.arange(n)[:, None] * (NX + NU) + NX + np.arange(NU)[None, :]
        inputs: FloatArray = self._x_warm[idx]
        return inputs

    def _initial_guess(
        self, x_init: FloatArray, nb_xy: FloatArray, par: FloatArray, *, cold: bool = False
    ) -> FloatArray:
        n, p = self._n, self.params
        w0 = np.zeros(self._nvar)
        if self._x_warm is not None and not cold:
            xs = self._x_warm_states()
            us = self._warm_inputs()
            xs = np.vstack([xs[1:], xs[-1:]])
            us = np.vstack([us[1:], us[-1:]])
            xs[0] = x_init
        else:
            # Cold: roll the model out straight ahead, speeding up within a_x towards each stage's v_D.
            stage = par[: (n + 1) * NSTAGE_P].reshape(n + 1, NSTAGE_P)
            xs = np.empty((n + 1, NX))
            us = np.zeros((n, NU))
            xs[0] = x_init
            v = float(x_init[5])
            dv = 0.9 * p.a_x_max_mps2 * p.dtau_s
            r_m = p.delta_m + p.safety_margin_m
            for k in range(n):
                v_try = float(np.clip(stage[k, 3], v - dv, v + dv))
                q = self.model.step_np(xs[k, :5], np.array([v_try, 0.0]), float(stage[k, 2]), p.dtau_s)
                if self._m > 0:
                    d_now = float(np.min(np.linalg.norm(nb_xy[:, k] - xs[k, :2], axis=1)))
                    d_next = float(np.min(np.linalg.norm(nb_xy[:, k] - q[:2], axis=1)))
                    if d_next < r_m and d_next < d_now:  # do not guess a path into a neighbour: brake
                        v_try = float(np.clip(0.0, v - dv, v + dv))
                        q = self.model.step_np(xs[k, :5], np.array([v_try, 0.0]), float(stage[k, 2]), p.dtau_s)
                v = v_try
                us[k, 0] = v
                sd = self.model.path_coords_np(q[0], q[1], stage[k + 1, :2], float(stage[k + 1, 2]))
                xs[k + 1] = [q[0], q[1], q[2], sd[0], sd[1], v, 0.0]
        # Slack guess that makes every collision constraint hold at the guessed positions.
        if self._m > 0:
            r2 = (self.params.delta_m + self.params.safety_margin_m) ** 2
            d2 = np.min(np.sum((xs[None, 1:, :2] - nb_xy) ** 2, axis=2), axis=0)
            us[:, 2] = np.maximum(r2 - d2, 0.0) * 1.01
        for k in range(n + 1):
            o = k * (NX + NU)
            w0[o : o + NX] = xs[k]
            if k < n:
                w0[o + NX : o + NX + NU] = us[k]
        return w0

    def _neighbour_params(
        self, xy0: FloatArray, neighbours: Sequence[NeighbourPrediction]
    ) -> tuple[FloatArray, tuple[str, ...]]:
        n, m = self._n, self._m
        out = np.empty((m, n, 2))
        cand = []
        for nb in neighbours:
            xy = np.asarray(nb.xy_m, dtype=float)
            if xy.ndim != 2 or xy.shape[0] == 0 or not np.all(np.isfinite(xy[:, :2])):
                continue
            xy = xy[min(max(int(nb.shift_steps), 0), len(xy) - 1) :]
            dist = float(np.linalg.norm(xy[0, :2] - xy0))
            if dist <= self.params.neighbour_radius_m:
                cand.append((dist, nb.robot_id, xy[:, :2]))
        cand.sort(key=lambda c: c[0])
        used = []
        for j in range(m):
            if j < len(cand):
                xy = cand[j][2]
                idx = np.minimum(np.arange(1, n + 1), len(xy) - 1)
                out[j] = xy[idx]
                used.append(cand[j][1])
            else:
                out[j] = xy0 + FAR_M * (j + 1)
        return out.ravel(), tuple(used)

    def _brake(
        self, x_init: FloatArray, dt: float, name: str, stats: dict[str, Any], msg: str,
        rem: float, s0: float, d0: float, used: tuple[str, ...],
    ) -> NmpcResult:
        p, n = self.params, self._n
        v_prev, om_prev = float(x_init[5]), float(x_init[6])
        dv = p.a_x_max_mps2 * p.dtau_s
        dom = p.omega_dot_max_radps2 * p.dtau_s
        q = x_init[:5].copy()
        phi = float(self._path.phi[self._seg]) if self._path is not None else 0.0
        states = [q.copy()]
        inputs = []
        v, om = v_prev, om_prev
        for _ in range(n):
            v = math.copysign(max(abs(v) - dv, 0.0), v)
            om = math.copysign(max(abs(om) - dom, 0.0), om)
            inputs.append([v, om])
            q = self.model.step_np(q, np.array([v, om]), phi, p.dtau_s)
            states.append(q.copy())
        v_cmd, om_cmd = inputs[0]
        self._u_prev = np.array([v_cmd, om_cmd])
        self._x_warm = None
        self._lam_g_warm = None
        self._lam_x_warm = None
        return NmpcResult(
            status=NmpcStatus.FAILED_BRAKING, v_mps=v_cmd, omega_radps=om_cmd,
            predicted_states=np.array(states), predicted_inputs=np.array(inputs),
            solve_time_s=dt, iterations=int(stats.get("iter_count", -1)), solver=name,
            solver_status=_status_of(stats),
            slack_max_m2=float("nan"), segment_index=self._seg, s_m=s0, d_m=d0, remaining_m=rem,
            neighbours_used=used, message=msg or "solver failed",
        )
