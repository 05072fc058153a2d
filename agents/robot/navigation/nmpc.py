"""Real-time NMPC for path following with collision avoidance (paper Eq. 5-13).

Requires: casadi (fatrop, ipopt and hpipm plugins), numpy, ``fabcore.errors``; a ``UnicycleModel``.
Provides: ``NmpcParams`` (frozen tuning; ``mode`` selects the full solve or the real-time iteration),
``Nmpc`` (solvers built once per robot; ``set_path`` then ``step`` each tick), ``NmpcResult`` (command,
status, predicted states Q*, solve time, which mode produced it), ``NmpcStatus``, ``NeighbourPrediction``
(a higher-priority robot's predicted positions) and ``Prepared`` (one tick's numeric problem data).

The optimal control problem is ``nmpc_ocp.build_ocp`` (its docstring has the formulation): stage
variables ``X_k = [x, y, θ, v_prev, ω_prev]``, ``U_k = [v, ω, σ_r, σ_b]`` (the collision slacks of robot and
box slots); each stage follows the path segment assigned to it (its anchor, angle φ_k and desired speed v_D,k
are parameters), re-assigned every tick from the shifted previous prediction, so multi-segment paths and
corners need no rebuild.

Two modes (``NmpcParams.mode``, or ``step(mode=...)``):

* ``"full"``: the NLP solved to convergence by fatrop (warm-started from the shifted previous solution with
  a small initial barrier; on failure the cold variant, then ipopt if ``fallback_ipopt``).
* ``"rti"``: one real-time iteration per tick — the Gauss-Newton QP of the NLP linearised at the shifted
  previous solution, solved by hpipm, all in one CasADi call (``Ocp.make_rti``). Its result is accepted
  only if the QP solved, used no collision slack, its predicted inputs keep ``|v ω| <= a_y,max`` within
  ``rti_ay_tol_mps2``, and the nonlinear rollout of its inputs keeps at least ``δ + rti_min_clearance_m``
  from every neighbour; otherwise (and whenever there is no previous solution to linearise at) the tick is
  solved in full, and ``NmpcResult.rti_fallback`` says why. The input bounds and the rate limits are
  linear, so the QP holds them exactly (up to its tolerance; the command is clipped to them in both modes).

A solver failure (after the fallbacks) never raises: ``step`` returns ``NmpcStatus.FAILED_BRAKING`` and a
braking command within the a_x and ω̇ limits.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from agents.robot.navigation.nmpc_ocp import (
    FAR_D2,
    NSTAGE_P,
    NU,
    NX,
    Buffered,
    Layout,
    Ocp,
    RtiOut,
    build_ocp,
)
from agents.robot.navigation.symbolic import BUILD_LOCK
from agents.robot.navigation.unicycle import UnicycleModel
from fabcore.errors import ControlError

__all__ = [
    "NSTAGE_P", "NU", "NX", "NeighbourPrediction", "Nmpc", "NmpcMode", "NmpcParams", "NmpcResult", "NmpcStatus",
    "Prepared",
]

FloatArray = NDArray[np.float64]
NmpcMode = Literal["full", "rti"]
#: Unused neighbour slots are parked this far from the robot on both axes: beyond any position reachable
#: within a horizon, and near enough to keep the QP well scaled (its squared distance well below
#: ``nmpc_ocp.QP_BOUND``).
FAR_M = 10.0
#: A real-time iteration whose QP solution violates the QP's own constraints by more is taken as failed
#: (hpipm runs to 1e-5 absolute residuals; an infeasible or unfinished QP is far above this).
RTI_QP_FEAS_TOL = 1e-4
#: A neighbour without a slot closer than δ + margin − this to a solution makes ``Nmpc.step`` choose the slots again
#: (the solver's own tolerance on the slotted constraints is far below it).
UNSEEN_TOL_M = 1e-3


@dataclass(frozen=True, kw_only=True)
class NmpcParams:
    """Tuning of the NMPC. Units in the names; limits are the robot's (Eq. 7, 10).

    ``mode``: ``"full"`` (solve every tick to convergence) or ``"rti"`` (one QP per tick with a full-solve
    fallback; see the module docstring). ``rti_ay_tol_mps2``: how far the linearised QP's predicted
    ``|v ω|`` may exceed ``a_y_max_mps2`` before the tick is solved in full (the command itself is always
    clipped to the limit). ``rti_min_clearance_m``: the nonlinear rollout of an accepted RTI keeps at least
    ``δ`` plus this from every neighbour (at most ``safety_margin_m``: the rest of the margin absorbs the
    linearisation error of the later stages).
    """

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
    mode: NmpcMode = "full"
    rti_qp_solver: str = "hpipm"
    rti_qp_options: tuple[tuple[str, Any], ...] = ()
    rti_ay_tol_mps2: float = 0.02
    rti_min_clearance_m: float = 0.025
    w_progress: float = 10.0
    w_lateral: float = 5.0
    w_input_rate: float = 0.1
    w_omega: float = 0.05
    w_slack_l1: float = 1.0e3
    w_slack_l2: float = 1.0e4
    # The slack of the slots that hold a box (machine, station, wall) costs more than a robot slot's: squeezed
    # between both, a robot gives up clearance to the robot (which sees it too, and moves) before the station's.
    w_box_slack_l1: float = 1.0e4
    w_box_slack_l2: float = 1.0e5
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
        if self.mode not in ("full", "rti"):
            raise ControlError(f"mode must be 'full' or 'rti', got {self.mode!r}")
        if not 0.0 <= self.rti_min_clearance_m <= self.safety_margin_m:
            raise ControlError("rti_min_clearance_m must be within [0, safety_margin_m]")
        if self.rti_ay_tol_mps2 < 0.0:
            raise ControlError("rti_ay_tol_mps2 must be >= 0")
        if not (self.w_slack_l1 > 0.0 and self.w_box_slack_l1 > 0.0):
            raise ControlError("w_slack_l1 and w_box_slack_l1 must be positive")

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

    OK = "ok"  # converged (or an accepted real-time iteration), collision constraints met without slack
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
    # A machine's, station's or wall's rectangle (x_min, y_min, x_max, y_max) and inset make this a box: its slot is
    # relaxed by the box slack only, and the NMPC takes, at each stage, the box's point nearest to where it expects
    # to be at that stage, moved ``box_inset_m`` into the box — one point for the whole horizon, nearest to where
    # the robot is now, lies behind a robot driving along a box's side, so the stages ahead saw the box farther
    # than it is and a robot giving way swerved into it.
    box_rect_m: tuple[float, float, float, float] | None = None
    box_inset_m: float = 0.0

    @property
    def box(self) -> bool:
        return self.box_rect_m is not None


@dataclass(frozen=True, kw_only=True)
class NmpcResult:
    """One tick of the NMPC: the command u*(0), the predicted states Q*, and diagnostics.

    ``mode``: what produced the command — ``"rti"`` (an accepted real-time iteration) or ``"full"``;
    ``rti_fallback``: why a tick asked for in RTI mode was solved in full ("" if it was not);
    ``solve_time_s``: wall time of the whole step (step B's preparation, the solve or solves, the result).
    """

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
    mode: NmpcMode = "full"
    rti_fallback: str = ""
    # More neighbours within the radius than slots: the closest any of them without a slot at a stage comes to
    # this solution's position at that stage (inf when every neighbour had a slot at every stage), and whether
    # the slots were chosen again along a first solution that came within δ + margin of one without a slot.
    unseen_min_m: float = math.inf
    slots_rechosen: bool = False

    @property
    def ok(self) -> bool:
        return self.status is not NmpcStatus.FAILED_BRAKING


@dataclass(frozen=True, kw_only=True)
class Prepared:
    """The numeric data of one tick's NLP (see ``Nmpc.prepare``)."""

    par: FloatArray  # the packed parameter vector (``Layout``)
    x_init: FloatArray  # [x, y, θ, v_prev, ω_prev]
    stage: FloatArray  # (N+1, NSTAGE_P): anchor x, anchor y, φ, v_D per stage
    nb_xy: FloatArray  # (max_neighbours, N, 2) neighbour positions for k = 1..N
    nb_box: FloatArray  # (max_neighbours, N): 1.0 where the slot holds a box, else 0.0
    neighbours_used: tuple[str, ...]
    s_m: float
    d_m: float
    xy_m: FloatArray
    # Every neighbour within the radius (when there are more of them than slots): ids, positions for k = 1..N
    # (C, N, 2) and whether each holds a slot at each stage (C, N) — what ``Nmpc.step`` checks a solution against.
    cand_ids: tuple[str, ...] = ()
    cand_xy: FloatArray | None = None
    cand_in_slot: NDArray[np.bool_] | None = None


@dataclass
class _Path:
    waypoints: FloatArray  # (M, 2)
    anchors: FloatArray  # (M-1, 2): end point of each segment
    starts: FloatArray  # (M-1, 2)
    phi: FloatArray  # (M-1,)
    length: FloatArray  # (M-1,)
    tail: FloatArray = field(default_factory=lambda: np.zeros(0))  # length of the segments after i
    cos_phi: FloatArray = field(default_factory=lambda: np.zeros(0))
    sin_phi: FloatArray = field(default_factory=lambda: np.zeros(0))
    cum_start: FloatArray = field(default_factory=lambda: np.zeros(0))  # path length up to segment i
    table: FloatArray = field(default_factory=lambda: np.zeros((0, 6)))  # anchor x, y, φ, cos φ, sin φ, tail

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
        phi = np.arctan2(d[:, 1], d[:, 0])
        c, s = np.cos(phi), np.sin(phi)
        return cls(
            waypoints=w, anchors=w[1:].copy(), starts=w[:-1].copy(), phi=phi, length=length, tail=tail,
            cos_phi=c, sin_phi=s, cum_start=np.concatenate([[0.0], np.cumsum(length)[:-1]]),
            table=np.column_stack([w[1:], phi, c, s, tail]),
        )

    @property
    def n_seg(self) -> int:
        return len(self.phi)

    def sd(self, i: int, xy: FloatArray) -> tuple[float, float]:
        dx, dy = float(xy[0] - self.anchors[i, 0]), float(xy[1] - self.anchors[i, 1])
        c, s = float(self.cos_phi[i]), float(self.sin_phi[i])
        return dx * c + dy * s, -dx * s + dy * c

    def advance(self, i: int, xy: FloatArray) -> int:
        """Segment index for a point, never going back from ``i``."""
        return int(self.walk(i, xy[None, :])[0])

    def walk(self, i0: int, pts: FloatArray) -> NDArray[np.int64]:
        """Segment index of each point of ``pts`` (K, 2) in order, starting at ``i0`` and never going back:
        move on while the point is past a segment's end or nearer to the next segment."""
        n_seg = self.n_seg
        if i0 >= n_seg - 1:  # the last segment (or the only one): nowhere further to go
            return np.full(len(pts), i0, dtype=np.int64)
        # Only the segments within reach of the points can be entered (vectorised over that window; twice
        # the straight-line reach covers zigzagging paths).
        far = float(np.max(np.linalg.norm(pts - self.starts[i0], axis=1)))
        reach = 2.0 * (far + float(self.length[i0])) + 1.0
        i_end = int(np.searchsorted(self.cum_start, self.cum_start[i0] + reach, side="right")) + 1
        i_end = min(max(i_end, i0 + 2), n_seg)
        a, b = self.starts[i0:i_end], self.anchors[i0:i_end]
        rel = pts[:, None, :] - b[None, :, :]
        s_all = (rel[..., 0] * self.cos_phi[i0:i_end] + rel[..., 1] * self.sin_phi[i0:i_end]).tolist()
        ab = b - a
        t = np.clip(np.einsum("kij,ij->ki", pts[:, None, :] - a[None, :, :], ab) / (self.length[i0:i_end] ** 2),
                    0.0, 1.0)
        near = a[None, :, :] + t[..., None] * ab[None, :, :]
        dist = np.linalg.norm(pts[:, None, :] - near, axis=2).tolist()
        out = np.empty(len(pts), dtype=np.int64)
        j, last = 0, i_end - i0 - 1
        for k in range(len(pts)):
            sk, dk = s_all[k], dist[k]
            while j < last and (sk[j] >= 0.0 or dk[j + 1] < dk[j]):
                j += 1
            out[k] = i0 + j
        return out

    def remaining(self, i: int, xy: FloatArray) -> float:
        s, _ = self.sd(i, xy)
        return -s + float(self.tail[i])


@dataclass
class _Built:
    """The symbolic OCP and the CasADi functions built from it, for one (model type, params). CasADi Functions
    are immutable and each ``Buffered`` checks out its own memory, so controllers share them: a process with
    many robots (the in-process tier) builds each solver once, not once per robot. (Three controllers sharing
    them, solving in three threads at once, 2,700 solves: no fault. The ipopt fallback is not shared.)"""

    ocp: Ocp
    functions: dict[str, ca.Function] = field(default_factory=dict)


_BUILT: dict[tuple[type, NmpcParams], _Built] = {}


@dataclass(frozen=True, kw_only=True)
class _State:
    seg: int
    u_prev: FloatArray
    w_warm: FloatArray | None
    lam_g_warm: FloatArray | None
    lam_x_warm: FloatArray | None


@dataclass(frozen=True, kw_only=True)
class _Slots:
    """How ``Nmpc._neighbour_params`` filled the slots (see ``Prepared`` for the candidate fields)."""

    used: tuple[str, ...]
    cand_ids: tuple[str, ...] = ()
    cand_xy: FloatArray | None = None
    in_slot: NDArray[np.bool_] | None = None


def _box_points_along(rect: tuple[float, float, float, float], inset_m: float, xy: FloatArray,
                      held: FloatArray) -> FloatArray:
    """For each position of ``xy`` (N, 2): the rectangle's point nearest to it, moved ``inset_m`` into the
    rectangle along the direction from the position to it; ``held`` where a position is inside the rectangle."""
    x_min, y_min, x_max, y_max = rect
    near = np.empty_like(xy)
    near[:, 0] = np.clip(xy[:, 0], x_min, x_max)
    near[:, 1] = np.clip(xy[:, 1], y_min, y_max)
    rel = near - xy
    d = np.hypot(rel[:, 0], rel[:, 1])
    inside = d < 1e-9
    scale = inset_m / np.where(inside, 1.0, d)
    out = near + rel * scale[:, None]
    out[inside] = held
    return out


def _built_for(model: UnicycleModel, params: NmpcParams) -> _Built:
    key = (type(model), params)
    try:
        hash(key)
    except TypeError:  # an unhashable option value (say a dict in fatrop_options): built for this controller only
        with BUILD_LOCK:
            return _Built(ocp=build_ocp(model, params))
    with BUILD_LOCK:
        built = _BUILT.get(key)
        if built is None:
            built = _BUILT[key] = _Built(ocp=build_ocp(model, params))
        return built


class Nmpc:
    """Path-following NMPC with soft collision constraints against higher-priority robots.

    Requires: a ``UnicycleModel`` and ``NmpcParams``; a path via ``set_path`` before ``step``.
    Provides: ``step(x_m, y_m, yaw_rad, neighbours=..., mode=...) -> NmpcResult``; the solvers are built once
    in the constructor (the RTI function on first use) and reused (every changing quantity is a
    parameter); warm start from the shifted previous solution.
    """

    def __init__(self, model: UnicycleModel, *, params: NmpcParams) -> None:
        self.model = model
        self.params = params
        self._n = params.horizon_steps
        self._m = params.max_neighbours
        self._built = _built_for(model, params)  # shared by every controller of this process with these params
        self._ocp: Ocp = self._built.ocp
        self._lay: Layout = self._ocp.layout
        # Every solver and function is evaluated on preallocated numpy buffers (``Buffered``).
        self._solvers: dict[str, Buffered] = {}
        self._solver(params.solver)
        if params.solver == "fatrop":
            self._solver("fatrop_warm")
        if params.fallback_ipopt and params.solver != "ipopt":
            self._solver("ipopt")
        self._guess = Buffered(self._ocp.warm_guess)
        self._rti: Buffered | None = Buffered(self._make_rti()) if params.mode == "rti" else None
        self._path: _Path | None = None
        self._seg = 0
        self._u_prev = np.zeros(2)
        self._w_warm: FloatArray | None = None
        self._lam_g_warm: FloatArray | None = None
        self._lam_x_warm: FloatArray | None = None
        lay = self._lay
        # Positions of the shifted previous prediction used as stage estimates 1..N (X_2..X_N, X_N again).
        self._est_idx = lay.x_idx[np.r_[2 : self._n + 1, self._n], 0:2]
        self._theta1_idx = int(lay.x_idx[1, 2])
        self._k1 = np.arange(1, self._n + 1)
        self._k0 = np.arange(self._n)

    # ------------------------------------------------------------------ build
    def _make_solver(self, name: str) -> ca.Function:
        with BUILD_LOCK:
            if name == "ipopt":
                # Not shared: ipopt solvers evaluated from two threads at once crashed the process (seen with the
                # trajectory optimiser's); fatrop's and the RTI's run concurrently on their own memories (tested).
                return self._make_solver_locked(name)
            fn = self._built.functions.get(name)
            if fn is None:
                fn = self._built.functions[name] = self._make_solver_locked(name)
            return fn

    def _make_solver_locked(self, name: str) -> ca.Function:
        p, ocp = self.params, self._ocp
        if name in ("fatrop", "fatrop_warm"):
            mu, push = (p.mu_init, p.bound_push) if name == "fatrop_warm" else (1e-1, 1e-2)
            opts: dict[str, Any] = {
                "structure_detection": "manual",
                **ocp.structure,
                "equality": ocp.equality,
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
            return ca.nlpsol(f"nmpc_{name}", "fatrop", ocp.nlp, opts)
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
        return ca.nlpsol("nmpc_ipopt", "ipopt", ocp.nlp, opts_ipopt)

    def _make_rti(self) -> ca.Function:
        p = self.params
        qp_opts = dict(p.rti_qp_options)
        if p.rti_qp_solver == "hpipm" and "hpipm" not in qp_opts:
            # Absolute-residual speed mode with tolerances a real-time iteration needs (not 1e-8): 1e-4 (0.1 mm,
            # the acceptance test's own RTI_QP_FEAS_TOL) is ~10 % faster than 1e-5 at the same acceptance share
            # and closest approach (bench/mpc.py's scene, K = 30, 3 neighbours; NOTES.md).
            tol = RTI_QP_FEAS_TOL
            qp_opts["hpipm"] = {"mode": "speed_abs", "res_g_max": tol, "res_b_max": tol, "res_d_max": tol,
                                "res_m_max": tol}
        with BUILD_LOCK:
            fn = self._built.functions.get("rti")
            if fn is None:
                fn = self._built.functions["rti"] = self._ocp.make_rti(p.rti_qp_solver, qp_options=qp_opts)
            return fn

    # ------------------------------------------------------------------ path and state
    def set_path(self, waypoints_xy_m: FloatArray | Sequence[Sequence[float]]) -> None:
        """Set the path to follow (world waypoints, last one the goal); resets the warm start."""
        self._path = _Path.from_waypoints(np.asarray(waypoints_xy_m, dtype=float))
        self._seg = 0
        self._forget()

    def reset(self, *, v_mps: float = 0.0, omega_radps: float = 0.0) -> None:
        """Forget the warm start and set the previously applied command."""
        self._u_prev = np.array([v_mps, omega_radps], dtype=float)
        self._forget()

    def _forget(self) -> None:
        self._w_warm = None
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
        return self._lay.npar

    @property
    def ocp(self) -> Ocp:
        """The optimal control problem this controller solves (for baselines that solve the same one)."""
        return self._ocp

    # ------------------------------------------------------------------ step
    def step(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        *,
        neighbours: Sequence[NeighbourPrediction] = (),
        solver: str | None = None,
        mode: NmpcMode | None = None,
    ) -> NmpcResult:
        """One tick (steps B-C/E): solve from the measured posture, return u*(0) and Q*.

        ``neighbours``: predictions of higher-priority robots aligned with this tick; those within
        ``neighbour_radius_m`` (nearest first, at most ``max_neighbours``) become constraints.
        ``mode`` overrides ``NmpcParams.mode`` for this tick. Never raises for solver trouble: a failure
        returns ``FAILED_BRAKING`` with a braking command.
        """
        if self._path is None:
            raise ControlError("Nmpc.step called before set_path")
        if mode is not None and mode not in ("full", "rti"):
            raise ControlError(f"mode must be 'full' or 'rti', got {mode!r}")
        p = self.params
        if not all(math.isfinite(float(a)) for a in (x_m, y_m, yaw_rad)):
            bad = np.array([x_m, y_m, yaw_rad, self._u_prev[0], self._u_prev[1]], dtype=float)
            return self._brake(bad, 0.0, solver or p.solver, {}, "non-finite posture", math.nan,
                               math.nan, math.nan, ())
        t0 = time.perf_counter()
        before = self._state()
        pr = self.prepare(x_m, y_m, yaw_rad, neighbours=neighbours)
        res = self._solve_prepared(pr, t0, mode or p.mode, solver or p.solver)
        keep, delta = p.delta_m + p.safety_margin_m, p.delta_m
        unseen, gap = self._unseen(pr, res)
        if gap(keep) >= -UNSEEN_TOL_M:
            return replace(res, unseen_min_m=unseen) if math.isfinite(unseen) else res
        # A neighbour without a slot at some stage is within δ + margin of this solution: choose the slots again,
        # stage by stage, along this solution, and solve once more from the same state (the warm start, the
        # previous input and the segment as they were before this tick).
        first = self._state()
        self._restore(before)
        pr2 = self.prepare(x_m, y_m, yaw_rad, neighbours=neighbours, slot_ref_xy_m=res.predicted_states[:, :2])
        res2 = self._solve_prepared(pr2, t0, mode or p.mode, solver or p.solver)
        unseen2, gap2 = self._unseen(pr2, res2)
        if res2.ok and gap2(keep) >= gap(keep):
            best, best_unseen, best_gap = res2, unseen2, gap2
        else:  # the first solution comes less close: keep it (and the controller's state after it)
            self._restore(first)
            best, best_unseen, best_gap = res, unseen, gap
        if best_gap(delta) < -UNSEEN_TOL_M:
            # More neighbours within reach than slots, and each choice of slots leaves one that the solution
            # takes within δ (or closer than it is now, if it is within δ already): brake.
            self._restore(before)
            miss = sorted({pr.cand_ids[i] for i in np.flatnonzero(~pr.cand_in_slot.all(axis=1))}) \
                if pr.cand_in_slot is not None else []
            assert self._path is not None
            return replace(self._brake(pr.x_init, time.perf_counter() - t0, best.solver, {},
                                       f"{len(pr.cand_ids)} neighbours within reach for {self._m} slots: every "
                                       f"choice comes within delta of one without a slot ({', '.join(miss)})",
                                       self._path.remaining(self._seg, pr.xy_m), pr.s_m, pr.d_m,
                                       pr.neighbours_used),
                           unseen_min_m=best_unseen, slots_rechosen=True)
        return replace(best, unseen_min_m=best_unseen, slots_rechosen=True, solve_time_s=time.perf_counter() - t0)

    def _state(self) -> _State:
        """What one tick changes in the controller (segment, previous input, warm start), to go back to."""
        return _State(seg=self._seg, u_prev=self._u_prev.copy(), w_warm=self._w_warm, lam_g_warm=self._lam_g_warm,
                      lam_x_warm=self._lam_x_warm)

    def _restore(self, st: _State) -> None:
        self._seg, self._u_prev, self._w_warm = st.seg, st.u_prev, st.w_warm
        self._lam_g_warm, self._lam_x_warm = st.lam_g_warm, st.lam_x_warm

    def _solve_prepared(self, pr: Prepared, t0: float, mode: NmpcMode, solver: str) -> NmpcResult:
        fallback_reason = ""
        if mode == "rti":
            if self._w_warm is None:
                fallback_reason = "no previous solution"
            else:
                res, fallback_reason = self._step_rti(pr, t0)
                if res is not None:
                    return res
        return self._step_full(pr, t0, solver, fallback_reason)

    def _unseen(self, pr: Prepared, res: NmpcResult) -> tuple[float, Callable[[float], float]]:
        """How close ``res`` comes to the neighbours without a slot: the least distance at any stage where one had
        no slot (inf if none), and ``gap(r)``: the least of that distance minus ``min(r, where the neighbour is
        now)`` — negative when the solution takes one within ``r`` of it (or, already within ``r``, closer)."""
        if pr.cand_xy is None or pr.cand_in_slot is None or not res.ok:
            return math.inf, lambda r: math.inf
        pred = res.predicted_states[1 : self._n + 1, :2]
        cand = pr.cand_xy
        d = np.hypot(cand[:, :, 0] - pred[None, :, 0], cand[:, :, 1] - pred[None, :, 1])
        d[pr.cand_in_slot] = math.inf
        now = np.hypot(cand[:, 0, 0] - pr.xy_m[0], cand[:, 0, 1] - pr.xy_m[1])[:, None]
        return float(np.min(d)), lambda r: float(np.min(d - np.minimum(r, now)))

    def _step_full(self, pr: Prepared, t0: float, name: str, rti_fallback: str) -> NmpcResult:
        p, path = self.params, self._path
        assert path is not None
        par, x_init, used = pr.par, pr.x_init, pr.neighbours_used
        warm = self._w_warm is not None
        # The primary solver (fatrop: a warm-start variant with a small initial barrier); on failure
        # the cold variant from a cold guess, then ipopt (cold) if the fallback is enabled.
        first = name + "_warm" if (name == "fatrop" and warm) else name
        sol, stats, msg = self._solve(first, self._initial_guess(pr), par)
        fallback = False
        if sol is None and first != name:
            sol, stats, msg2 = self._solve(name, self._initial_guess(pr, cold=True), par)
            msg = msg if sol is None else msg + "; cold retry ok"
            msg = msg + "; " + msg2 if msg2 else msg
        if sol is None and p.fallback_ipopt and name != "ipopt":
            sol, stats, msg2 = self._solve("ipopt", self._initial_guess(pr, cold=True), par)
            fallback = sol is not None
            msg = msg + ("; ipopt: " + msg2 if sol is None else "")
            name = "ipopt"
        if rti_fallback:
            msg = f"rti fallback: {rti_fallback}" + ("; " + msg if msg else "")
        if sol is None:
            dt = time.perf_counter() - t0
            rem0 = path.remaining(self._seg, pr.xy_m)
            return self._brake(x_init, dt, name, stats, msg, rem0, pr.s_m, pr.d_m, used, rti_fallback)
        wopt = sol["x"]
        self._w_warm = wopt
        self._lam_g_warm = sol["lam_g"]  # only an ipopt fallback reads them
        self._lam_x_warm = sol["lam_x"]
        inputs = self._lay.inputs(wopt)
        slack = max(float(np.max(inputs[:, 2])), self._ocp.box_slack_scale * float(np.max(inputs[:, 3])))
        status = NmpcStatus.OK_SLACK if slack > 1e-4 else NmpcStatus.OK
        if fallback:
            status = NmpcStatus.OK_FALLBACK
        return self._result(pr, t0, self._lay.states(wopt)[:, :3], inputs, status=status,
                            iterations=int(stats.get("iter_count", -1)), solver=name,
                            solver_status=_status_of(stats), slack=slack, message=msg, mode="full",
                            rti_fallback=rti_fallback)

    def _step_rti(self, pr: Prepared, t0: float) -> tuple[NmpcResult | None, str]:
        """One real-time iteration; ``(None, reason)`` when its result is not accepted."""
        p = self.params
        if self._rti is None:
            self._rti = Buffered(self._make_rti())
        assert self._w_warm is not None
        rti = self._rti
        rti.args[0][:] = self._w_warm
        rti.args[1][:] = pr.par
        if not rti.eval():
            return None, "qp failed (evaluation error)"
        it = RtiOut.unpack(self._lay, rti.res[0])
        w_new, roll, slack = it.w.copy(), it.rollout.copy(), it.slack
        ay_excess, clearance, violation = it.ay_excess, it.clearance, it.qp_violation
        # One sum sees any NaN or infinity in the iterate and its rollout (it is NaN or infinite then).
        if not (math.isfinite(violation) and math.isfinite(float(w_new.sum()) + float(roll.sum()))):
            return None, "qp failed (non-finite result)"
        if violation > RTI_QP_FEAS_TOL:
            return None, f"qp failed (its solution violates its constraints by {violation:.2g})"
        if slack > 1e-4:
            return None, f"collision slack {slack:.2g} m^2 needed"
        if ay_excess > p.rti_ay_tol_mps2:
            return None, f"|v w| exceeds a_y by {ay_excess:.3f} m/s^2"
        if clearance < p.rti_min_clearance_m:
            return None, f"rollout clearance {clearance:.3f} m beyond delta"
        inputs = self._lay.inputs(w_new)
        states = self._lay.states(w_new)
        states[:, :3] = roll  # the iterate made consistent with the model (its own linearisation defects)
        w_new[self._lay.x_idx] = states
        self._w_warm = w_new
        self._lam_g_warm = self._lam_x_warm = None  # an ipopt fallback must not start from stale multipliers
        return self._result(pr, t0, roll, inputs, status=NmpcStatus.OK, iterations=1,
                            solver=f"rti-{p.rti_qp_solver}", solver_status="SOLVER_RET_SUCCESS",
                            slack=slack, message="", mode="rti", rti_fallback=""), ""

    def _result(self, pr: Prepared, t0: float, xyth: FloatArray, inputs: FloatArray, *, status: NmpcStatus,
                iterations: int, solver: str, solver_status: str, slack: float, message: str,
                mode: NmpcMode, rti_fallback: str) -> NmpcResult:
        p = self.params
        assert self._path is not None
        u_prev = pr.x_init[3:5]
        v_cmd, om_cmd = float(inputs[0, 0]), float(inputs[0, 1])
        # Clip to the bounds (solver tolerance) so the model-side limits hold to 1e-9.
        dv, dom = p.a_x_max_mps2 * p.dtau_s, p.omega_dot_max_radps2 * p.dtau_s
        v_cmd = min(max(v_cmd, u_prev[0] - dv), u_prev[0] + dv)
        om_cmd = min(max(om_cmd, u_prev[1] - dom), u_prev[1] + dom)
        v_cmd = min(max(v_cmd, -p.v_max_mps), p.v_max_mps)
        om_cmd = min(max(om_cmd, -p.omega_max_radps), p.omega_max_radps)
        if abs(v_cmd * om_cmd) > p.a_y_max_mps2:
            om_cmd = math.copysign(p.a_y_max_mps2 / max(abs(v_cmd), 1e-9), om_cmd)
        self._u_prev = np.array([v_cmd, om_cmd])
        # (s, d) of each predicted position in its stage's segment frame.
        st = pr.stage
        rel_x, rel_y = xyth[:, 0] - st[:, 0], xyth[:, 1] - st[:, 1]
        c, s = np.cos(st[:, 2]), np.sin(st[:, 2])
        states = np.empty((len(xyth), 5))  # (np.column_stack costs ~20 µs here)
        states[:, :3] = xyth
        states[:, 3] = rel_x * c + rel_y * s
        states[:, 4] = rel_y * c - rel_x * s
        rem0 = self._path.remaining(self._seg, pr.xy_m)
        return NmpcResult(
            status=status, v_mps=v_cmd, omega_radps=om_cmd, predicted_states=states,
            predicted_inputs=inputs[:, :2].copy(), solve_time_s=time.perf_counter() - t0, iterations=iterations,
            solver=solver, solver_status=solver_status, slack_max_m2=slack, segment_index=self._seg,
            s_m=pr.s_m, d_m=pr.d_m, remaining_m=rem0, neighbours_used=pr.neighbours_used, message=message,
            mode=mode, rti_fallback=rti_fallback,
        )

    def prepare(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        *,
        neighbours: Sequence[NeighbourPrediction] = (),
        estimate_xy_m: FloatArray | None = None,
        slot_ref_xy_m: FloatArray | None = None,
    ) -> Prepared:
        """Step B: path coordinates, per-stage segments and v_D, neighbour slots -> the parameter vector.

        Advances the active segment. The stage segments come from ``estimate_xy_m`` (a previous
        prediction, (N+1, 2)) if given, else from this controller's shifted last solution; the neighbour slots
        are chosen along the same estimate, or along ``slot_ref_xy_m`` ((N+1, 2), this tick's positions) if given.
        Public so that a baseline can solve the very same problem.
        """
        if self._path is None:
            raise ControlError("Nmpc.prepare called before set_path")
        p, n, path, lay = self.params, self._n, self._path, self._lay
        xy0 = np.array([x_m, y_m], dtype=float)
        # Position estimates per stage: the shifted previous prediction (the current posture first).
        est = np.empty((n + 1, 2))
        est[0] = xy0
        prev_theta: float | None = None
        if estimate_xy_m is not None:
            pred = np.asarray(estimate_xy_m, dtype=float)[:, :2]
            est[1:n] = pred[2 : n + 1]
            est[n] = pred[n]
        elif self._w_warm is not None:
            est[1:] = self._w_warm[self._est_idx]
            prev_theta = float(self._w_warm[self._theta1_idx])
        else:
            est[1:] = xy0
        segs = path.walk(self._seg, est)
        self._seg = seg0 = int(segs[0])
        tab = path.table[segs]
        rel = est - tab[:, 0:2]
        rem = tab[:, 5] - (rel[:, 0] * tab[:, 3] + rel[:, 1] * tab[:, 4])
        a_dec = p.goal_decel_fraction * p.a_x_max_mps2
        par = np.empty(lay.npar)
        stage = par[: lay.nb_offset].reshape(n + 1, NSTAGE_P)
        stage[:, 0:3] = tab[:, 0:3]
        stage[:, 3] = np.minimum(p.v_desired_mps, np.sqrt(2.0 * a_dec * np.abs(rem))) * (rem > 0.0)
        s0, d0 = path.sd(seg0, xy0)
        v_lo = -p.v_max_mps if p.allow_reverse else 0.0
        u_prev = (min(max(float(self._u_prev[0]), v_lo), p.v_max_mps),
                  min(max(float(self._u_prev[1]), -p.omega_max_radps), p.omega_max_radps))
        # The measured heading, unwrapped near the previous prediction's (continuity of the warm start), or
        # near the path angle, so that cos/sin stay smooth.
        ref = prev_theta if prev_theta is not None else float(path.phi[seg0])
        th0 = ref + math.atan2(math.sin(yaw_rad - ref), math.cos(yaw_rad - ref))
        x_init = par[lay.x_init_offset :]
        x_init[:] = (x_m, y_m, th0, u_prev[0], u_prev[1])
        nb = par[lay.nb_offset : lay.box_offset].reshape(self._m, n, 2)
        nb_box = par[lay.box_offset : lay.x_init_offset].reshape(self._m, n)
        slot_ref = est if slot_ref_xy_m is None else np.asarray(slot_ref_xy_m, dtype=float)[: n + 1, :2]
        slots = self._neighbour_params(xy0, neighbours, nb, nb_box, slot_ref)
        return Prepared(par=par, x_init=x_init, stage=stage, nb_xy=nb, nb_box=nb_box, neighbours_used=slots.used,
                        s_m=s0, d_m=d0, xy_m=xy0, cand_ids=slots.cand_ids, cand_xy=slots.cand_xy,
                        cand_in_slot=slots.in_slot)

    def note_applied(self, v_mps: float, omega_radps: float) -> None:
        """Tell the controller that a different command was applied (e.g. an override)."""
        self._u_prev = np.array([v_mps, omega_radps], dtype=float)

    # ------------------------------------------------------------------ internals
    def _solve(
        self, name: str, x0: FloatArray, par: FloatArray
    ) -> tuple[dict[str, FloatArray] | None, dict[str, Any], str]:
        b = self._solver(name)
        b.arg("x0")[:] = x0
        b.arg("p")[:] = par
        warm_duals = name == "ipopt" and self._lam_g_warm is not None and self._lam_x_warm is not None
        b.arg("lam_g0")[:] = self._lam_g_warm if warm_duals else 0.0
        b.arg("lam_x0")[:] = self._lam_x_warm if warm_duals else 0.0
        if not b.eval():
            return None, {}, f"{name}: evaluation error"
        stats = b.stats()
        x = b.out("x")
        if not stats.get("success", False) or not np.all(np.isfinite(x)):
            return None, stats, f"{name}: {_status_of(stats)}"
        return {"x": x.copy(), "lam_g": b.out("lam_g").copy(), "lam_x": b.out("lam_x").copy()}, stats, ""

    def _solver(self, name: str) -> Buffered:
        """The named solver on its buffers (built on first use; the constant bounds are set once)."""
        b = self._solvers.get(name)
        if b is None:
            b = self._solvers[name] = Buffered(self._make_solver(name))
            ocp = self._ocp
            for key, val in (("lbx", ocp.lbx), ("ubx", ocp.ubx), ("lbg", ocp.lbg), ("ubg", ocp.ubg)):
                b.arg(key)[:] = val
        return b

    def _initial_guess(self, pr: Prepared, *, cold: bool = False) -> FloatArray:
        n, p, lay = self._n, self.params, self._lay
        r2 = (p.delta_m + p.safety_margin_m) ** 2
        if self._w_warm is not None and not cold:
            # The previous solution shifted by one stage, X_0 measured, slacks that fit (one CasADi call).
            g = self._guess
            g.args[0][:] = self._w_warm
            g.args[1][:] = pr.par
            g.eval()
            return g.res[0]
        else:
            # Cold: roll the model out straight ahead, speeding up within a_x towards each stage's v_D.
            stage = pr.stage
            xs = np.empty((n + 1, NX))
            us = np.zeros((n, NU))
            xs[0] = pr.x_init
            v = float(pr.x_init[3])
            dv = 0.9 * p.a_x_max_mps2 * p.dtau_s
            r_m = p.delta_m + p.safety_margin_m
            nb_xy = pr.nb_xy
            for k in range(n):
                x, y, th = float(xs[k, 0]), float(xs[k, 1]), float(xs[k, 2])
                v_try = min(max(float(stage[k, 3]), v - dv), v + dv)
                nxt = np.array([x + p.dtau_s * v_try * math.cos(th), y + p.dtau_s * v_try * math.sin(th)])
                if self._m > 0:
                    d_now = float(np.min(np.linalg.norm(nb_xy[:, k] - xs[k, :2], axis=1)))
                    d_next = float(np.min(np.linalg.norm(nb_xy[:, k] - nxt, axis=1)))
                    if d_next < r_m and d_next < d_now:  # do not guess a path into a neighbour: brake
                        v_try = min(max(0.0, v - dv), v + dv)
                        nxt = np.array([x + p.dtau_s * v_try * math.cos(th), y + p.dtau_s * v_try * math.sin(th)])
                v = v_try
                us[k, 0] = v
                xs[k + 1] = [nxt[0], nxt[1], th, v, 0.0]
        # Slack guesses that make every collision constraint hold at the guessed positions (robot and box slots).
        if self._m > 0:
            d2 = np.sum((xs[None, 1:, :2] - pr.nb_xy) ** 2, axis=2)  # (m, N)
            us[:, 2] = np.maximum(r2 - np.min(d2 + FAR_D2 * pr.nb_box, axis=0), 0.0) * 1.01
            us[:, 3] = np.maximum(r2 - np.min(d2 + FAR_D2 * (1.0 - pr.nb_box), axis=0), 0.0) * (
                1.01 / self._ocp.box_slack_scale)
        return lay.pack(xs, us)

    def _neighbour_params(
        self, xy0: FloatArray, neighbours: Sequence[NeighbourPrediction], out: FloatArray, out_box: FloatArray,
        est: FloatArray | None = None,
    ) -> _Slots:
        """Fill ``out`` (max_neighbours, N, 2) with the neighbours' positions for k = 1..N (unused slots parked
        far away) and ``out_box`` (max_neighbours, N) with 1.0 where the slot holds a box. Every neighbour within
        ``neighbour_radius_m`` is a candidate. With no more of them than slots,
        each gets a slot for the whole horizon. With more, the slots are chosen *stage by stage*: at stage k the
        ``max_neighbours`` candidates nearest to ``est[k]`` (this robot's estimate of where it will be: the
        shifted previous prediction, or this tick's first solution) — a robot heading for where I will be comes
        before one beside me that leaves, and three slots cover the three nearest at every stage, not the same
        three for the whole horizon. ``Nmpc.step`` then checks the solution against every candidate."""
        n, m = self._n, self._m
        radius = self.params.neighbour_radius_m
        x0, y0 = float(xy0[0]), float(xy0[1])
        ids: list[str] = []
        rows: list[FloatArray] = []
        boxes: list[float] = []
        ahead = est[1 : n + 1] if est is not None else np.broadcast_to(xy0, (n, 2))
        for nb in neighbours:
            xy = np.asarray(nb.xy_m, dtype=float)
            if xy.ndim != 2 or xy.shape[0] == 0:
                continue
            xy = xy[min(max(int(nb.shift_steps), 0), len(xy) - 1) :, :2]
            dist = math.hypot(float(xy[0, 0]) - x0, float(xy[0, 1]) - y0)
            if dist <= radius and math.isfinite(float(xy.sum())):
                ids.append(nb.robot_id)
                boxes.append(1.0 if nb.box_rect_m is not None else 0.0)
                if nb.box_rect_m is not None:
                    rows.append(_box_points_along(nb.box_rect_m, nb.box_inset_m, ahead, xy[0]))
                else:
                    rows.append(xy[1 : n + 1] if len(xy) > n else xy[np.minimum(self._k1, len(xy) - 1)])
        out[:] = (x0 + FAR_M, y0 + FAR_M)
        out_box[:] = 0.0
        if not rows or m == 0:
            return _Slots(used=())
        cand = np.empty((len(rows), n, 2))  # (C, N, 2) (a loop of row copies: np.stack costs ~20 µs here)
        for i, row in enumerate(rows):
            cand[i] = row
        ref = est[1 : n + 1] if est is not None else np.broadcast_to(xy0, (n, 2))
        d = np.hypot(cand[:, :, 0] - ref[None, :, 0], cand[:, :, 1] - ref[None, :, 1])  # (C, N)
        closest = np.minimum(d.min(axis=1), np.hypot(cand[:, 0, 0] - x0, cand[:, 0, 1] - y0))
        if len(rows) <= m:
            near = closest.tolist()
            order_l = sorted(range(len(rows)), key=near.__getitem__)  # stable, as argsort(kind="stable")
            for j, i in enumerate(order_l):
                out[j] = cand[i]
                out_box[j] = boxes[i]
            return _Slots(used=tuple([ids[i] for i in order_l]))
        pick = np.argsort(d, axis=0, kind="stable")[:m]  # (m, N): the candidate in slot j at stage k
        out[:] = cand[pick, self._k0[None, :]]
        out_box[:] = np.asarray(boxes)[pick]
        in_slot = np.zeros(d.shape, dtype=bool)
        in_slot[pick, self._k0[None, :]] = True
        chosen = np.flatnonzero(in_slot.any(axis=1))
        used = tuple(ids[i] for i in chosen[np.argsort(closest[chosen], kind="stable")])
        return _Slots(used=used, cand_ids=tuple(ids), cand_xy=cand, in_slot=in_slot)

    def _brake(
        self, x_init: FloatArray, dt: float, name: str, stats: dict[str, Any], msg: str,
        rem: float, s0: float, d0: float, used: tuple[str, ...], rti_fallback: str = "",
    ) -> NmpcResult:
        p, n = self.params, self._n
        v_prev, om_prev = float(x_init[3]), float(x_init[4])
        dv = p.a_x_max_mps2 * p.dtau_s
        dom = p.omega_dot_max_radps2 * p.dtau_s
        phi = float(self._path.phi[self._seg]) if self._path is not None else 0.0
        q = np.array([x_init[0], x_init[1], x_init[2], s0 if math.isfinite(s0) else 0.0,
                      d0 if math.isfinite(d0) else 0.0])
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
        self._forget()
        return NmpcResult(
            status=NmpcStatus.FAILED_BRAKING, v_mps=v_cmd, omega_radps=om_cmd,
            predicted_states=np.array(states), predicted_inputs=np.array(inputs),
            solve_time_s=dt, iterations=int(stats.get("iter_count", -1)), solver=name,
            solver_status=_status_of(stats),
            slack_max_m2=float("nan"), segment_index=self._seg, s_m=s0, d_m=d0, remaining_m=rem,
            neighbours_used=used, message=msg or "solver failed", rti_fallback=rti_fallback,
        )
