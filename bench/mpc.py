"""NMPC benchmark: per-step cost of our NMPC (full solve and real-time iteration) against baselines, same run.

Requires: the installed project (casadi with fatrop, ipopt and hpipm); ``scenarios/paper.toml`` for the limits;
optionally do-mpc (PyPI ``do-mpc``; without it its column says why it is missing).
Provides: a table (or ``--json``) of closed-loop per-step cost p50 / p95 for K = 20, 30, 40 with one and three
higher-priority neighbours, every controller stepped in the same loop, tick by tick in turn (so machine load
hits all of them alike):

* ``full`` — our NMPC (``agents.robot.navigation.nmpc.Nmpc``, ``mode="full"``): fatrop, warm-started; the cost
  is the whole ``step`` call (step B's preparation, the solve, the result);
* ``rti`` — the same controller with ``mode="rti"``: one Gauss-Newton QP per tick (hpipm) with the full-solve
  fallback; the cost is the whole ``step`` call, fallback ticks included; ``rti%`` is the share of ticks the
  real-time iteration was accepted;
* ``bare`` — the baseline the targets refer to: the reference OCP written as directly as possible, one
  ``casadi.nlpsol`` with fatrop and its default options: the paper's state q = [x, y, θ, s, d] with its Euler
  steps (Eq. 5, 8-9, s and d too) plus the previous input (needed for Eq. 10 in fatrop's stage form), inputs
  [v, ω, σ_r, σ_b], the same cost, limits and softened R ≥ δ constraints, primal warm start from the shifted last
  solution. Its parameters come from a twin ``Nmpc.prepare`` (not timed); the cost is the solver call alone;
* ``same`` — our own NLP (``Nmpc.ocp``) solved by a bare fatrop call with our warm-start options, parameters and
  warm start built outside the timing: the floor for ``full`` (``full/same`` is our Python overhead);
* ``do-mpc`` — the same scene with do-mpc (discrete model, the same cost, limits and softened constraints; its
  own NLP and ipopt, warm-started by do-mpc); the cost is ``make_step``.

Ratios printed: ``full/bare``, ``rti/bare`` (target: full within 1.2x of bare; RTI p50 <= 0.6 ms at K = 30 with
3 neighbours), ``full/same`` and ``do-mpc/full``, each at p50. Then ``full`` and ``rti`` once more, each alone in a
closed loop of its own (as a robot runs its one controller: no other solver between its ticks). Then the
long-term trajectory optimisation time for 100 steps against 3 higher-priority robots. ``--plots DIR`` runs the
Figure-5 scene (steps A-F) and writes its PNGs (``--mode`` picks the NMPC mode there).

Run: ``.venv/bin/python bench/mpc.py [--json] [--ticks 150] [--horizons 30] [--neighbours 3] [--no-dompc]
[--plots DIR] [--plant kinematic|mujoco] [--mode full|rti]``

The robot under test drives R1's Figure-5 route, (1.0, 3.3) -> (5.0, 1.0), on the kinematic plant; the
neighbours are higher-priority robots on straight lines at 0.4 m/s whose predictions are exact (the first is
R2's Figure-5 route). Timings on a shared machine are noisy: run it a few times and compare the ratios.
"""

from __future__ import annotations

import sys
from pathlib import Path

# NOTE: `python bench/mpc.py` puts bench/ first on sys.path; drop it so project packages resolve normally.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from typing import Any, Literal, Protocol  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from agents.robot.drivetrain import Bodies, KinematicBodies, SimBodies, SimFloor  # noqa: E402
from agents.robot.leg import Leg  # noqa: E402
from agents.robot.navigation.nmpc import NeighbourPrediction, Nmpc, NmpcParams, Prepared  # noqa: E402
from agents.robot.navigation.nmpc_ocp import NSTAGE_P  # noqa: E402
from agents.robot.navigation.trajopt import TrajectoryOptimizer, TrajOptParams  # noqa: E402
from agents.robot.navigation.unicycle import UnicycleModel  # noqa: E402
from agents.robot.params import RobotParams  # noqa: E402
from agents.robot.simrun import run_legs  # noqa: E402
from bus.messages import Priority  # noqa: E402
from deploy.motion import motion_trace  # noqa: E402
from deploy.plots import write_motion_plots  # noqa: E402
from fabcore.scenario import Scenario, load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PATH_R1 = np.array([[1.0, 3.3], [5.0, 1.0]])
# Higher-priority movers: (start, goal, start time) at 0.4 m/s.
MOVERS = (
    ((1.0, 0.7), (5.0, 3.0), 0.0),  # R2 of Figure 5
    ((5.0, 2.6), (1.0, 2.6), 0.0),  # against R1, crossing its route behind it
    ((4.0, 0.3), (4.0, 3.7), 0.0),  # crossing R1's route ahead of it
)
CONTROLLERS = ("full", "rti", "bare", "same", "do-mpc")


@dataclass(frozen=True, kw_only=True)
class BenchSettings:
    horizons: tuple[int, ...] = (20, 30, 40)
    neighbours: tuple[int, ...] = (1, 3)
    ticks: int = 150
    trajopt_repeats: int = 5
    dompc: bool = True
    json: bool = False
    plots: str | None = None
    plant: str = "kinematic"
    mode: Literal["full", "rti"] = "full"


@dataclass(frozen=True, kw_only=True)
class LoopStats:
    p50_ms: float
    p95_ms: float
    max_ms: float
    cpu_p50_ms: float  # the same step's CPU time (this process): less sensitive to other load
    min_distance_m: float
    failures: int
    reached: bool
    rti_share: float = math.nan  # the rti controller: share of ticks the real-time iteration was accepted
    note: str = ""


@dataclass(frozen=True, kw_only=True)
class Tick:
    v_mps: float
    omega_radps: float
    cost_s: float
    cpu_s: float
    ok: bool
    rti: bool = False


class Controller(Protocol):
    def tick(self, x_m: float, y_m: float, yaw_rad: float, neighbours: list[NeighbourPrediction]) -> Tick: ...


def mover(i: int, t_s: float) -> np.ndarray:
    a, b, t0 = MOVERS[i]
    a_, b_ = np.array(a), np.array(b)
    length = float(np.linalg.norm(b_ - a_))
    s = min(max(0.4 * (t_s - t0), 0.0), length)
    return a_ + s / length * (b_ - a_)


def predictions(m: int, t_s: float, n: int, dtau_s: float) -> list[NeighbourPrediction]:
    return [
        NeighbourPrediction(
            robot_id=f"N{i}", xy_m=np.array([mover(i, t_s + k * dtau_s) for k in range(n + 1)])
        )
        for i in range(m)
    ]


class Ours:
    """Our NMPC, timed over the whole ``step`` call."""

    def __init__(self, ctrl: Nmpc, mode: Literal["full", "rti"]) -> None:
        self.ctrl, self.mode = ctrl, mode

    def tick(self, x_m: float, y_m: float, yaw_rad: float, neighbours: list[NeighbourPrediction]) -> Tick:
        t0, c0 = time.perf_counter(), time.process_time()
        r = self.ctrl.step(x_m, y_m, yaw_rad, neighbours=neighbours, mode=self.mode)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        return Tick(v_mps=r.v_mps, omega_radps=r.omega_radps, cost_s=dt, cpu_s=dc, ok=r.ok, rti=r.mode == "rti")


def _shift(prev: np.ndarray | None, nvar: int, stage_w: int, x_init: np.ndarray, nx: int) -> np.ndarray:
    """Shift an interleaved [X_0, U_0, ..., X_N] solution by one stage and put the measured state first."""
    if prev is None:
        w0 = np.zeros(nvar)
        for k in range((nvar + stage_w - 1) // stage_w):
            w0[k * stage_w : k * stage_w + nx] = x_init
        return w0
    w0 = np.concatenate([prev[stage_w:], prev[-stage_w:]])[:nvar]
    w0[:nx] = x_init
    return w0


class BareFatrop:
    """The reference OCP written directly (see the module docstring): state [x, y, θ, s, d, v_prev, ω_prev],
    input [v, ω, σ_r, σ_b] (robot and box slots' slacks, as ours), one ``nlpsol`` with fatrop's defaults; timed
    over the solver call alone."""

    NXB = 7

    def __init__(self, twin: Nmpc) -> None:
        self.twin = twin
        p, n, m = twin.params, twin.horizon_steps, twin.params.max_neighbours
        model = twin.model
        nx, nu = self.NXB, 4
        self.nvar = (n + 1) * nx + n * nu
        self.stage_w = nx + nu
        w = ca.SX.sym("w", self.nvar)
        lay = twin.ocp.layout  # our parameter layout (stages, neighbour xy, box flags), with this X_0
        npar = lay.x_init_offset + nx
        par = ca.SX.sym("p", npar)
        xs = [w[k * self.stage_w : k * self.stage_w + nx] for k in range(n + 1)]
        us = [w[k * self.stage_w + nx : (k + 1) * self.stage_w] for k in range(n)]
        sp = [par[k * NSTAGE_P : (k + 1) * NSTAGE_P] for k in range(n + 1)]
        nb0, box0 = lay.nb_offset, lay.box_offset
        x_init = par[npar - nx :]
        r2 = (p.delta_m + p.safety_margin_m) ** 2
        cost = ca.SX(0)
        g: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        eq: list[bool] = []
        ng: list[int] = []
        for k in range(n):
            x, u = xs[k], us[k]
            v, om, sig, sig_b = u[0], u[1], u[2], u[3]
            cost += p.w_lateral * xs[k + 1][4] ** 2
            cost += p.w_progress * (v * ca.cos(x[2] - sp[k][2]) - sp[k][3]) ** 2
            cost += p.w_input_rate * ((v - x[5]) ** 2 + (om - x[6]) ** 2) + p.w_omega * om**2
            cost += p.w_slack_l1 * sig + p.w_slack_l2 * sig**2 + p.w_box_slack_l1 * sig_b + p.w_box_slack_l2 * sig_b**2
            q_next = model.step(x[:5], u[:2], sp[k][2], p.dtau_s)  # Eq. 8-9 on q = [x, y, θ, s, d]
            sd_next = model.reframe(q_next[3:5], sp[k][0:2], sp[k][2], sp[k + 1][0:2], sp[k + 1][2])
            g.append(xs[k + 1] - ca.vertcat(q_next[:3], sd_next, v, om))
            lbg += [0.0] * nx
            ubg += [0.0] * nx
            eq += [True] * nx
            rows = 3 + m
            if k == 0:
                g.append(x - x_init)
                lbg += [0.0] * nx
                ubg += [0.0] * nx
                eq += [True] * nx
                rows += nx
            g.append(ca.vertcat((v - x[5]) / p.dtau_s, (om - x[6]) / p.dtau_s, v * om))
            lbg += [-p.a_x_max_mps2, -p.omega_dot_max_radps2, -p.a_y_max_mps2]
            ubg += [p.a_x_max_mps2, p.omega_dot_max_radps2, p.a_y_max_mps2]
            eq += [False] * 3
            for j in range(m):
                o = nb0 + 2 * (j * n + k)
                b = par[box0 + j * n + k]
                g.append(ca.sumsqr(q_next[0:2] - par[o : o + 2]) + (1.0 - b) * sig + b * sig_b)
                lbg.append(r2)
                ubg.append(math.inf)
                eq.append(False)
            ng.append(rows)
        ng.append(0)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        v_min = -p.v_max_mps if p.allow_reverse else 0.0
        self.lbx, self.ubx = np.full(self.nvar, -np.inf), np.full(self.nvar, np.inf)
        for k in range(n):
            o = k * self.stage_w + nx
            self.lbx[o : o + nu] = [v_min, -p.omega_max_radps, 0.0, 0.0]
            self.ubx[o : o + nu] = [p.v_max_mps, p.omega_max_radps, np.inf, np.inf]
        opts: dict[str, Any] = {
                "structure_detection": "manual", "nx": [nx] * (n + 1), "nu": [nu] * n + [0], "ng": ng, "N": n,
                "equality": eq, "expand": True, "print_time": False, "error_on_fail": False,
                "fatrop": {"print_level": 0}}
        self.solver = ca.nlpsol("bare_fatrop", "fatrop", {"x": w, "p": par, "f": cost, "g": ca.vertcat(*g)}, opts)
        self.nx = nx
        self._w: np.ndarray | None = None

    def tick(self, x_m: float, y_m: float, yaw_rad: float, neighbours: list[NeighbourPrediction]) -> Tick:
        n = self.twin.horizon_steps
        est = None if self._w is None else self._w[np.arange(n + 1)[:, None] * self.stage_w + np.arange(2)]
        pr: Prepared = self.twin.prepare(x_m, y_m, yaw_rad, neighbours=neighbours, estimate_xy_m=est)
        x_init = np.array([*pr.x_init[:3], pr.s_m, pr.d_m, *pr.x_init[3:5]])
        par = np.concatenate([pr.par[: pr.par.size - pr.x_init.size], x_init])
        w0 = _shift(self._w, self.nvar, self.stage_w, x_init, self.nx)
        t0, c0 = time.perf_counter(), time.process_time()
        sol = self.solver(x0=w0, p=par, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        ok = bool(self.solver.stats().get("success", False))
        w = np.asarray(sol["x"], dtype=float).ravel()
        self._w = w if ok else None
        v, om = float(w[self.nx]), float(w[self.nx + 1])
        v, om = _clip_like_ours(self.twin.params, pr.x_init[3:5], v, om)
        self.twin.note_applied(v, om)
        return Tick(v_mps=v, omega_radps=om, cost_s=dt, cpu_s=dc, ok=ok)


class SameNlp:
    """Our own NLP (``Nmpc.ocp``) and warm-start options, one bare fatrop call timed alone."""

    def __init__(self, twin: Nmpc) -> None:
        self.twin = twin
        ocp, p = twin.ocp, twin.params
        opts: dict[str, Any] = {
                "structure_detection": "manual", **ocp.structure, "equality": ocp.equality, "expand": True,
                "print_time": False, "error_on_fail": False,
                "fatrop": {"print_level": 0, "max_iter": p.max_iter, "tol": p.tol, "mu_init": p.mu_init,
                           "bound_push": p.bound_push}}
        cold = dict(opts, fatrop={"print_level": 0, "tol": p.tol})
        self.warm_solver = ca.nlpsol("same_warm", "fatrop", ocp.nlp, opts)
        self.cold_solver = ca.nlpsol("same_cold", "fatrop", ocp.nlp, cold)
        lay = ocp.layout
        self.stage_w = int(lay.x_idx[1, 0])
        self._w: np.ndarray | None = None

    def tick(self, x_m: float, y_m: float, yaw_rad: float, neighbours: list[NeighbourPrediction]) -> Tick:
        ocp = self.twin.ocp
        lay = ocp.layout
        est = None if self._w is None else self._w[lay.x_idx[:, :2]]
        pr = self.twin.prepare(x_m, y_m, yaw_rad, neighbours=neighbours, estimate_xy_m=est)
        w0 = _shift(self._w, lay.nvar, self.stage_w, pr.x_init, pr.x_init.size)
        solver = self.warm_solver if self._w is not None else self.cold_solver
        t0, c0 = time.perf_counter(), time.process_time()
        sol = solver(x0=w0, p=pr.par, lbx=ocp.lbx, ubx=ocp.ubx, lbg=ocp.lbg, ubg=ocp.ubg)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        ok = bool(solver.stats().get("success", False))
        w = np.asarray(sol["x"], dtype=float).ravel()
        self._w = w if ok else None
        u = w[lay.u_idx[0]]
        v, om = _clip_like_ours(self.twin.params, pr.x_init[3:5], float(u[0]), float(u[1]))
        self.twin.note_applied(v, om)
        return Tick(v_mps=v, omega_radps=om, cost_s=dt, cpu_s=dc, ok=ok)


def _clip_like_ours(p: NmpcParams, u_prev: np.ndarray, v: float, om: float) -> tuple[float, float]:
    dv, dom = p.a_x_max_mps2 * p.dtau_s, p.omega_dot_max_radps2 * p.dtau_s
    v = float(np.clip(np.clip(v, u_prev[0] - dv, u_prev[0] + dv), -p.v_max_mps, p.v_max_mps))
    om = float(np.clip(np.clip(om, u_prev[1] - dom, u_prev[1] + dom), -p.omega_max_radps, p.omega_max_radps))
    if abs(v * om) > p.a_y_max_mps2:
        om = math.copysign(p.a_y_max_mps2 / max(abs(v), 1e-9), om)
    return v, om


class DoMpc:
    """The same scene with do-mpc 5 (discrete model; its own NLP, ipopt, warm start); timed over ``make_step``.
    Stage segments, v_D and neighbour positions are time-varying parameters filled from a twin ``prepare``."""

    def __init__(self, twin: Nmpc) -> None:
        import do_mpc  # imported here: an optional dependency of this benchmark only

        self.twin = twin
        p, n, m = twin.params, twin.horizon_steps, twin.params.max_neighbours
        self.n, self.m = n, m
        model = do_mpc.model.Model("discrete", "SX")
        x = model.set_variable("_x", "x")
        y = model.set_variable("_x", "y")
        th = model.set_variable("_x", "th")
        vp = model.set_variable("_x", "vp")
        wp = model.set_variable("_x", "wp")
        v = model.set_variable("_u", "v")
        om = model.set_variable("_u", "om")
        sig = model.set_variable("_u", "sig")
        sig_b = model.set_variable("_u", "sig_b")
        ax = model.set_variable("_tvp", "ax")
        ay = model.set_variable("_tvp", "ay")
        phi = model.set_variable("_tvp", "phi")
        vd = model.set_variable("_tvp", "vd")
        nb = model.set_variable("_tvp", "nb", shape=(max(2 * m, 1), 1))  # neighbours at k+1
        nbb = model.set_variable("_tvp", "nbb", shape=(max(m, 1), 1))  # 1 where the slot holds a box
        model.set_rhs("x", x + p.dtau_s * v * ca.cos(th))
        model.set_rhs("y", y + p.dtau_s * v * ca.sin(th))
        model.set_rhs("th", th + p.dtau_s * om)
        model.set_rhs("vp", v)
        model.set_rhs("wp", om)
        model.set_expression("lat", -(x - ax) * ca.sin(phi) + (y - ay) * ca.cos(phi))
        model.setup()
        # The objective and constraints are written on the model's own symbols after setup.
        xs, us, tv = model.x, model.u, model.tvp
        x, y, th, vp, wp = xs["x"], xs["y"], xs["th"], xs["vp"], xs["wp"]
        v, om, sig, sig_b = us["v"], us["om"], us["sig"], us["sig_b"]
        phi, vd, nb, nbb = tv["phi"], tv["vd"], tv["nb"], tv["nbb"]
        lat = model.aux["lat"]
        xn, yn = x + p.dtau_s * v * ca.cos(th), y + p.dtau_s * v * ca.sin(th)
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = n
        mpc.settings.t_step = p.dtau_s
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        lterm = (p.w_lateral * lat**2 + p.w_progress * (v * ca.cos(th - phi) - vd) ** 2
                 + p.w_input_rate * ((v - vp) ** 2 + (om - wp) ** 2) + p.w_omega * om**2
                 + p.w_slack_l1 * sig + p.w_slack_l2 * sig**2 + p.w_box_slack_l1 * sig_b
                 + p.w_box_slack_l2 * sig_b**2)
        mpc.set_objective(lterm=lterm, mterm=p.w_lateral * lat**2)
        v_min = -p.v_max_mps if p.allow_reverse else 0.0
        for name, lo, hi in (("v", v_min, p.v_max_mps), ("om", -p.omega_max_radps, p.omega_max_radps),
                             ("sig", 0.0, 1e3), ("sig_b", 0.0, 1e3)):
            mpc.bounds["lower", "_u", name] = lo
            mpc.bounds["upper", "_u", name] = hi
        mpc.set_nl_cons("ax_hi", (v - vp) / p.dtau_s, ub=p.a_x_max_mps2)
        mpc.set_nl_cons("ax_lo", -(v - vp) / p.dtau_s, ub=p.a_x_max_mps2)
        mpc.set_nl_cons("wd_hi", (om - wp) / p.dtau_s, ub=p.omega_dot_max_radps2)
        mpc.set_nl_cons("wd_lo", -(om - wp) / p.dtau_s, ub=p.omega_dot_max_radps2)
        mpc.set_nl_cons("ay_hi", v * om, ub=p.a_y_max_mps2)
        mpc.set_nl_cons("ay_lo", -v * om, ub=p.a_y_max_mps2)
        r2 = (p.delta_m + p.safety_margin_m) ** 2
        for j in range(m):
            mpc.set_nl_cons(f"col{j}", r2 - (xn - nb[2 * j]) ** 2 - (yn - nb[2 * j + 1]) ** 2
                            - (1.0 - nbb[j]) * sig - nbb[j] * sig_b, ub=0.0)
        self._tvp = mpc.get_tvp_template()
        self._pr: Prepared | None = None
        mpc.set_tvp_fun(self._tvp_fun)
        mpc.setup()
        self.mpc = mpc
        self._started = False

    def _tvp_fun(self, t_now: float) -> Any:
        pr = self._pr
        if pr is None:  # do-mpc checks the template's shape at set-up
            return self._tvp
        nb = pr.nb_xy  # (m, n, 2) for k = 1..n
        for k in range(self.n + 1):
            st = pr.stage[k]
            self._tvp["_tvp", k, "ax"], self._tvp["_tvp", k, "ay"] = st[0], st[1]
            self._tvp["_tvp", k, "phi"], self._tvp["_tvp", k, "vd"] = st[2], st[3]
            if self.m:
                self._tvp["_tvp", k, "nb"] = nb[:, min(k, self.n - 1), :].ravel()
                self._tvp["_tvp", k, "nbb"] = pr.nb_box[:, min(k, self.n - 1)]
        return self._tvp

    def tick(self, x_m: float, y_m: float, yaw_rad: float, neighbours: list[NeighbourPrediction]) -> Tick:
        self._pr = pr = self.twin.prepare(x_m, y_m, yaw_rad, neighbours=neighbours)
        x0 = pr.x_init.reshape(-1, 1)
        if not self._started:
            self.mpc.x0 = x0
            self.mpc.set_initial_guess()
            self._started = True
        t0, c0 = time.perf_counter(), time.process_time()
        u0 = np.asarray(self.mpc.make_step(x0), dtype=float).ravel()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        ok = bool(self.mpc.solver_stats.get("success", False))
        v, om = _clip_like_ours(self.twin.params, pr.x_init[3:5], float(u0[0]), float(u0[1]))
        self.twin.note_applied(v, om)
        return Tick(v_mps=v, omega_radps=om, cost_s=dt, cpu_s=dc, ok=ok)


@dataclass
class _Run:
    ctrl: Controller
    q: np.ndarray
    costs: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)
    dmin: float = math.inf
    failures: int = 0
    rti: int = 0


def closed_loops(ctrls: dict[str, Controller], p: NmpcParams, m: int, ticks: int,
                 model: UnicycleModel) -> dict[str, LoopStats]:
    """Every controller on its own kinematic plant, stepped in turn at each tick."""
    n = p.horizon_steps
    start = np.array([PATH_R1[0, 0], PATH_R1[0, 1], 0.0, 0.0, 0.0])
    runs = {name: _Run(ctrl=c, q=start.copy()) for name, c in ctrls.items()}
    for k in range(ticks):
        t = k * p.dtau_s
        nbs = predictions(m, t, n, p.dtau_s)
        for r in runs.values():
            tk = r.ctrl.tick(float(r.q[0]), float(r.q[1]), float(r.q[2]), nbs)
            r.costs.append(tk.cost_s)
            r.cpu.append(tk.cpu_s)
            r.failures += 0 if tk.ok else 1
            r.rti += 1 if tk.rti else 0
            r.q = model.step_np(r.q, np.array([tk.v_mps, tk.omega_radps]), 0.0, p.dtau_s)
            for i in range(m):
                r.dmin = min(r.dmin, float(np.linalg.norm(r.q[:2] - mover(i, t + p.dtau_s))))
    out = {}
    for name, r in runs.items():
        ms = np.array(r.costs) * 1e3
        out[name] = LoopStats(
            p50_ms=float(np.percentile(ms, 50)), p95_ms=float(np.percentile(ms, 95)), max_ms=float(np.max(ms)),
            cpu_p50_ms=float(np.percentile(np.array(r.cpu) * 1e3, 50)), min_distance_m=r.dmin, failures=r.failures,
            reached=bool(np.linalg.norm(r.q[:2] - PATH_R1[-1]) < 0.1),
            rti_share=r.rti / ticks if r.rti else math.nan,
        )
    return out


def _missing(reason: str) -> LoopStats:
    return LoopStats(p50_ms=math.nan, p95_ms=math.nan, max_ms=math.nan, cpu_p50_ms=math.nan,
                     min_distance_m=math.nan, failures=0,
                     reached=False, note=reason)


def bench_trajopt(scenario: Scenario, repeats: int) -> dict[str, float]:
    opt = TrajectoryOptimizer(params=TrajOptParams.from_scenario(scenario, "R1"))
    steps = 100
    times, its = [], []
    t_build = time.perf_counter()
    opt._solver(steps, 3)
    build_s = time.perf_counter() - t_build
    clear = math.inf
    for r in range(repeats):
        dy = 0.05 * r
        higher = []
        for y in (0.5, 1.5, 2.5):
            a, b = (0.0, y + dy), (5.0, 4.0 - y)
            t_hi = opt.optimise(start_xy_m=a, goal_xy_m=b, path_xy_m=np.array([a, b]), steps=steps)
            higher.append(t_hi.waypoints_xy_m)
        t = opt.optimise(start_xy_m=(2.5 + dy, 0.0), goal_xy_m=(2.5, 4.0),
                         path_xy_m=np.array([[2.5 + dy, 0.0], [2.5, 4.0]]), steps=steps, higher=higher)
        times.append(t.solve_time_s * 1e3)
        its.append(t.iterations)
        clear = min(clear, t.min_clearance_m(higher))
    return {"steps": steps, "higher": 3, "build_s": build_s, "p50_ms": float(np.median(times)),
            "max_ms": float(np.max(times)), "iterations_p50": float(np.median(its)), "min_clearance_m": clear}


def run_plots(scenario: Scenario, out_dir: str, plant_kind: str, mode: Literal["full", "rti"]) -> list[Path]:
    """The Figure-5 scene: robot 2 from (1.0, 0.7) to M2's dock, robot 1 from (1.0, 3.3) to M3's dock, driven
    by the cell's own steps-A-F loop (``agents.robot.simrun.run_legs``)."""
    import asyncio

    model = UnicycleModel()
    starts = {"R2": (1.0, 0.7), "R1": (1.0, 3.3)}
    routes = {rid: np.array([starts[rid], (scenario.dock(g).x_m, scenario.dock(g).y_m)])
              for rid, g in (("R2", "M2"), ("R1", "M3"))}
    bodies: Bodies
    if plant_kind == "mujoco":
        from fabcore.scenario import Pose2D
        from plant.sim import PlantSim

        robots = [r.model_copy(update={"start": Pose2D(x_m=starts[r.id][0], y_m=starts[r.id][1])})
                  for r in scenario.robots]
        bodies = SimBodies(PlantSim(scenario.model_copy(update={"robots": robots})))
    else:
        bodies = KinematicBodies(model, {rid: (x, y, 0.0) for rid, (x, y) in starts.items()})
    params = RobotParams.from_scenario(scenario)
    floor = SimFloor(bodies, list(starts), period_s=scenario.motion.dtau_s)
    legs = []
    for i, rid in enumerate(("R2", "R1")):
        c = Nmpc(model, params=NmpcParams.from_scenario(scenario, rid, max_neighbours=params.max_neighbours,
                                                        mode=mode))
        goal = (float(routes[rid][-1][0]), float(routes[rid][-1][1]))
        legs.append(Leg(c, robot_id=rid, goal_xy_m=goal, waypoints_xy_m=routes[rid], params=params,
                        priority=Priority(started_s=float(i), tiebreak=0.5, robot_id=rid), start=floor.posture(rid)))
    log = asyncio.run(run_legs(floor, legs, scenario=scenario, params=params, max_ticks=400))
    title = f"Figure 5 scene on the {plant_kind} plant ({mode}), min R12 {log.distance_m().min():.3f} m"
    return write_motion_plots(motion_trace(log, scenario), Path(out_dir), prefix="fig5", title=title)


def _ratio(a: LoopStats, b: LoopStats, *, cpu: bool = False) -> float:
    x, y = (a.cpu_p50_ms, b.cpu_p50_ms) if cpu else (a.p50_ms, b.p50_ms)
    return x / y if y > 0 and math.isfinite(y) else math.nan


def main(settings: BenchSettings) -> int:
    scenario = load_scenario(ROOT / "scenarios" / "paper.toml")
    model = UnicycleModel()
    rows = []
    for n in settings.horizons:
        for m in settings.neighbours:
            params = NmpcParams.from_scenario(scenario, "R1", max_neighbours=m, horizon_steps=n)

            def twin(_p: NmpcParams = params) -> Nmpc:
                c = Nmpc(model, params=_p)
                c.set_path(PATH_R1)
                return c

            ctrls: dict[str, Controller] = {"full": Ours(twin(), "full"), "rti": Ours(twin(), "rti"),
                                            "bare": BareFatrop(twin()), "same": SameNlp(twin())}
            skipped: dict[str, LoopStats] = {}
            if settings.dompc:
                maker: Callable[[], Controller] = lambda: DoMpc(twin())  # noqa: E731
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")  # do-mpc warns about its optional extras on import
                        ctrls["do-mpc"] = maker()
                except ImportError as err:
                    skipped["do-mpc"] = _missing(f"do-mpc not installed ({err}); pip install do-mpc")
            else:
                skipped["do-mpc"] = _missing("skipped (--no-dompc)")
            stats = {**closed_loops(ctrls, params, m, settings.ticks, model), **skipped}
            # A robot runs one controller: each of our modes again in a loop of its own (no other solver between
            # its ticks to evict its caches), after the interleaved one.
            alone = {mode: closed_loops({mode: Ours(twin(), mode)}, params, m, settings.ticks, model)[mode]
                     for mode in ("full", "rti")}
            rows.append({
                "K": n, "neighbours": m, **{k: asdict(v) for k, v in stats.items()},
                "alone": {k: asdict(v) for k, v in alone.items()},
                "full_over_bare": _ratio(stats["full"], stats["bare"]),
                "rti_over_bare": _ratio(stats["rti"], stats["bare"]),
                "full_over_same": _ratio(stats["full"], stats["same"]),
                "dompc_over_full": _ratio(stats["do-mpc"], stats["full"]),
                "cpu": {"full_over_bare": _ratio(stats["full"], stats["bare"], cpu=True),
                        "rti_over_bare": _ratio(stats["rti"], stats["bare"], cpu=True),
                        "full_over_same": _ratio(stats["full"], stats["same"], cpu=True),
                        "dompc_over_full": _ratio(stats["do-mpc"], stats["full"], cpu=True)},
            })
    traj = bench_trajopt(scenario, settings.trajopt_repeats)
    plots = ([str(p) for p in run_plots(scenario, settings.plots, settings.plant, settings.mode)]
             if settings.plots else [])
    if settings.json:
        print(json.dumps({"nmpc": rows, "trajopt": traj, "plots": plots}, indent=2))
        return 0
    print("closed-loop NMPC per-step cost [ms] p50/p95 (every controller in the same loop; see the docstring)")
    head = " ".join(f"{c:>13}" for c in CONTROLLERS)
    print(f"{'K':>3} {'nb':>3} | {head} | {'rti%':>4} {'full/bare':>9} {'rti/bare':>8} {'full/same':>9}"
          f" {'dompc/full':>10}")
    for r in rows:
        cells = []
        for c in CONTROLLERS:
            s: dict[str, Any] = r[c]  # type: ignore[assignment]
            cells.append(f"{s['p50_ms']:6.2f}/{s['p95_ms']:6.2f}")
        rti: dict[str, Any] = r["rti"]  # type: ignore[assignment]
        print(f"{r['K']:>3} {r['neighbours']:>3} | {' '.join(cells)} | {100 * rti['rti_share']:4.0f}"
              f" {r['full_over_bare']:8.2f}x {r['rti_over_bare']:7.2f}x {r['full_over_same']:8.2f}x"
              f" {r['dompc_over_full']:9.2f}x")
    print("our NMPC alone in its own closed loop, as a robot runs it [ms] p50/p95 (RTI target: p50 <= 0.6 ms at "
          "K = 30, 3 neighbours)")
    for r in rows:
        al: dict[str, dict[str, Any]] = r["alone"]  # type: ignore[assignment]
        print(f"{r['K']:>3} {r['neighbours']:>3} | full {al['full']['p50_ms']:6.2f}/{al['full']['p95_ms']:6.2f}  "
              f"rti {al['rti']['p50_ms']:6.2f}/{al['rti']['p95_ms']:6.2f} (rti share "
              f"{100 * al['rti']['rti_share']:3.0f} %, min distance {al['rti']['min_distance_m']:.3f} m)")
    print("the same steps' CPU time [ms] p50 (this process only: less sensitive to the machine's other load)")
    for r in rows:
        cpu: dict[str, float] = r["cpu"]  # type: ignore[assignment]
        cpu_cells = " ".join(f"{r[c]['cpu_p50_ms']:13.2f}" for c in CONTROLLERS)  # type: ignore[index]
        print(f"{r['K']:>3} {r['neighbours']:>3} | {cpu_cells} |      {cpu['full_over_bare']:8.2f}x"
              f" {cpu['rti_over_bare']:7.2f}x {cpu['full_over_same']:8.2f}x {cpu['dompc_over_full']:9.2f}x")
    print("closed loop: min distance to a neighbour [m] (delta = "
          f"{scenario.delta_m}), failed ticks, goal reached")
    for r in rows:
        parts = []
        for c in CONTROLLERS:
            s = r[c]  # type: ignore[assignment]
            parts.append(f"{c} {s['min_distance_m']:.3f}/{s['failures']}/{'y' if s['reached'] else 'n'}")
        print(f"{r['K']:>3} {r['neighbours']:>3} | " + "  ".join(parts))
    notes = {r[c]["note"] for r in rows for c in CONTROLLERS if r[c]["note"]}  # type: ignore[index]
    for note in sorted(notes):
        print(f"note: {note}")
    print(f"trajectory optimisation, {traj['steps']} steps vs {traj['higher']} higher-priority robots: "
          f"p50 {traj['p50_ms']:.1f} ms, max {traj['max_ms']:.1f} ms, "
          f"{traj['iterations_p50']:.0f} iterations, "
          f"solver build {traj['build_s']:.2f} s, min clearance {traj['min_clearance_m']:.3f} m")
    for p in plots:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    ap.add_argument("--ticks", type=int, default=150, help="closed-loop ticks per configuration")
    ap.add_argument("--horizons", type=int, nargs="+", default=[20, 30, 40])
    ap.add_argument("--neighbours", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--no-dompc", action="store_true", help="leave do-mpc out")
    ap.add_argument("--plots", metavar="DIR", help="run the Figure-5 scene and write its PNGs into DIR")
    ap.add_argument("--plant", choices=["kinematic", "mujoco"], default="kinematic", help="plant for --plots")
    ap.add_argument("--mode", choices=["full", "rti"], default="full", help="NMPC mode for --plots")
    a = ap.parse_args()
    sys.exit(main(BenchSettings(horizons=tuple(a.horizons), neighbours=tuple(a.neighbours), ticks=a.ticks,
                                dompc=not a.no_dompc, json=a.json, plots=a.plots, plant=a.plant, mode=a.mode)))
