"""The NMPC's optimal control problem (paper Eq. 7-13) in CasADi, built once per robot.

Requires: casadi, numpy, a ``UnicycleModel`` (its Euler step is the dynamics) and the tuning
(``nmpc.NmpcParams``, duck-typed here to avoid an import cycle).
Provides: ``build_ocp(model, params) -> Ocp`` with

* the NLP (``Ocp.nlp``: decision vector ``w``, parameter ``p``, cost, constraints) and its bounds and
  fatrop stage structure, for ``casadi.nlpsol`` (fatrop or ipopt);
* ``Ocp.make_rti(qp_solver)``: one real-time iteration as a single CasADi ``Function`` — the
  Gauss-Newton QP of the NLP linearised at a given point, solved by a structure-exploiting QP solver
  (hpipm), the nonlinear rollout of the QP's inputs and the acceptance figures (see ``RTI_OUT``);
* the layout (``Layout``): where each stage's state and input sit in ``w``, where each stage's
  parameters sit in ``p``.

Formulation (horizon N, step Δτ, m neighbour slots):

* stage variables interleaved ``[X_0, U_0, X_1, U_1, ..., X_N]`` (fatrop's and hpipm's stage order);
  ``X_k = [x, y, θ, v_prev, ω_prev]`` — the position and heading of the paper's ``q`` plus the previously
  applied input, so that the input-rate limits (Eq. 10) are path constraints of one stage;
  ``U_k = [v, ω, σ_r, σ_b]`` with ``σ_r, σ_b >= 0`` the collision slacks of the next position: σ_r relaxes
  the constraints of the slots that hold a robot, σ_b those that hold a box (a machine, station or wall point;
  a per-slot, per-stage parameter says which), at a much higher price — with one slack shared by both, a robot
  squeezed between a station and a robot driving at it paid for the robot's constraint and got the station's
  relaxed with it, and was pushed into the station. The paper's path
  coordinates (s, d) are not states: relative to stage k's segment (anchor a_k, angle φ_k) they are an
  affine function of (x, y), and the paper's Euler step of (s, d) (Eq. 5, 8-9) is exactly that function of
  the Euler step of (x, y) — so dropping them changes neither the optimum nor the iterates, and makes each
  stage 8 variables wide instead of 10 (fatrop's per-stage factorisation is cubic in that width).
* dynamics: the model's Euler step (Eq. 8-9), ``X_{k+1} = [q⁺(x, y, θ; v, ω), v, ω]``.
* cost (Eq. 11 as a sum of squares plus a linear slack term, so a Gauss-Newton Hessian is exact for
  everything but the constraint curvature): ``Σ w_v (v cos(θ−φ_k) − v_D,k)² + w_d d_k²`` with
  ``d_k = −(x−a_x) sin φ_k + (y−a_y) cos φ_k``, small input-rate and turn-rate terms, and
  ``w_σ1 σ_r + w_σ2 σ_r² + w_β1 σ_b + w_β2 σ_b²``. ``v_D,k`` (a parameter) tapers to zero at the path's end.
* constraints of stage k: the initial state (k = 0), ``|Δv/Δτ| <= a_x,max``, ``|Δω/Δτ| <= ω̇_max``,
  ``|v ω| <= a_y,max`` (Eq. 7, 10) and, for each neighbour slot j, ``‖p_{k+1} − p_j*(k+1)‖² + (1 − b_jk) σ_r,k
  + b_jk σ_b,k >= (δ + margin)²`` (Eq. 13 softened; ``b_jk`` = 1 where the slot holds a box) with p_{k+1}
  written through (X_k, U_k); bounds ``|v| <= v_max`` (``v >= 0`` without reverse), ``|ω| <= ω_max``,
  ``σ_r, σ_b >= 0``.

The real-time iteration linearises the constraints: the collision constraint ``‖p − c‖² >= r²`` has a
convex left side, so its linearisation under-estimates it and a QP point that meets the linearised
constraint meets the nonlinear one at the same position; the position after the first input is linear in
that input (the heading is measured), so the next position is held exactly. Later positions differ from
the rollout by the linearisation error of the dynamics, which ``RTI_OUT``'s figures let the caller check.

The real-time iteration's QP has no collision slacks (``make_rti(slack_free=True)``, the default): an iteration
is accepted only with σ_r = σ_b = 0 anyway, so both are fixed at 0 and dropped — each stage is 7 variables wide
instead of 9 and hpipm solves the QP in about half the time (NOTES.md); where the linearised collision
constraints cannot all hold, the QP's solution violates them and the caller solves the tick in full, with the
slacks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from agents.robot.navigation.unicycle import UnicycleModel

if TYPE_CHECKING:
    from agents.robot.navigation.nmpc import NmpcParams

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

NX = 5  # x, y, θ, v_prev, ω_prev
NU = 4  # v, ω, σ_r (robot slots), σ_b (box slots)
SLACKS = slice(2, 4)  # the slacks within U_k
NSTAGE_P = 4  # anchor x, anchor y, φ, v_D
QP_BOUND = 1.0e4  # stands for an infinite bound in the real-time iteration's QP
FAR_D2 = 1.0e4  # m²: a slot of the other kind counts as this far away when a slack is guessed
#: What the real-time-iteration function returns, packed in one vector in this order (``RtiOut.unpack``).
RTI_OUT = (
    "w",  # the new iterate (linearisation point + QP step), nvar
    "rollout",  # (N+1) x 3 row by row: x, y, θ of the nonlinear model driven by the new iterate's inputs
    "ay_excess",  # max_k |v_k ω_k| − a_y,max of the new iterate (<= 0: the limit holds)
    "clearance",  # min over k >= 1 and slots of ‖rollout_k − p_j*(k)‖ − δ (m)
    "slack",  # max_k of σ_r,k and σ_b,k of the new iterate
    "qp_violation",  # max violation of the QP's own (linearised) constraints and bounds by its solution
    "lam_a_max",  # max |multiplier| of the QP's constraints
)


@dataclass(frozen=True)
class RtiOut:
    """One real-time iteration's result, unpacked."""

    w: FloatArray
    rollout: FloatArray  # (N+1, 3)
    ay_excess: float
    clearance: float
    slack: float
    qp_violation: float

    @classmethod
    def unpack(cls, layout: Layout, vec: FloatArray) -> RtiOut:
        nv, nr = layout.nvar, 3 * (layout.n + 1)
        tail = vec[nv + nr :].tolist()
        return cls(w=vec[:nv], rollout=vec[nv : nv + nr].reshape(layout.n + 1, 3), ay_excess=tail[0],
                   clearance=tail[1], slack=tail[2], qp_violation=tail[3])


@dataclass(frozen=True)
class Layout:
    """Where things sit in the decision vector ``w`` and the parameter vector ``p``."""

    n: int  # horizon steps N
    m: int  # neighbour slots
    nvar: int
    npar: int
    x_idx: IntArray  # (N+1, NX) indices of X_k in w
    u_idx: IntArray  # (N, NU) indices of U_k in w
    nb_offset: int  # p[nb_offset : nb_offset + 2 m N] = neighbour xy, slot-major, k = 1..N
    box_offset: int  # p[box_offset : box_offset + m N] = 1 where slot j holds a box at stage k, slot-major
    x_init_offset: int  # p[x_init_offset:] = X_0 (measured)

    @classmethod
    def of(cls, n: int, m: int) -> Layout:
        ks = np.arange(n + 1)[:, None] * (NX + NU)
        x_idx = ks + np.arange(NX)[None, :]
        u_idx = ks[:n] + NX + np.arange(NU)[None, :]
        nb_offset = (n + 1) * NSTAGE_P
        box_offset = nb_offset + 2 * m * n
        return cls(n=n, m=m, nvar=(n + 1) * NX + n * NU, npar=box_offset + m * n + NX,
                   x_idx=x_idx.astype(np.int64), u_idx=u_idx.astype(np.int64), nb_offset=nb_offset,
                   box_offset=box_offset, x_init_offset=box_offset + m * n)

    def states(self, w: FloatArray) -> FloatArray:
        out: FloatArray = w[self.x_idx]
        return out

    def inputs(self, w: FloatArray) -> FloatArray:
        out: FloatArray = w[self.u_idx]
        return out

    def pack(self, states: FloatArray, inputs: FloatArray) -> FloatArray:
        w = np.empty(self.nvar)
        w[self.x_idx] = states
        w[self.u_idx] = inputs
        return w


class Buffered:
    """A CasADi Function evaluated on preallocated numpy arrays (``Function.buffer``).

    Calling a Function with numpy arguments converts every array to a CasADi matrix and every result back,
    which costs more than a small function's evaluation (~0.1 ms per few hundred numbers on the 2-core CI
    machine); here inputs are written in place (``arg(name)[:] = ...``), ``eval()`` runs it, and outputs are
    read from ``out(name)`` (overwritten by the next ``eval``: copy what must be kept).
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self.args = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.res = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        self._in = {function.name_in(i): i for i in range(function.n_in())}
        self._out = {function.name_out(i): i for i in range(function.n_out())}
        self._buf, self._eval = function.buffer()
        # NOTE: the binding takes (i, memoryview); its type stub also lists a byte size it does not accept.
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, a.data)  # type: ignore[call-arg]
        for i, r in enumerate(self.res):
            self._buf.set_res(i, r.data)  # type: ignore[call-arg]

    def arg(self, name: str) -> FloatArray:
        return self.args[self._in[name]]

    def out(self, name: str) -> FloatArray:
        return self.res[self._out[name]]

    def eval(self) -> bool:
        """Evaluate; False if CasADi reported an evaluation error."""
        self._eval()
        return int(self._buf.ret()) == 0

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = self._buf.stats()
        return out


@dataclass(frozen=True)
class Ocp:
    """The NLP, its bounds and stage structure, and the builder of the real-time iteration."""

    layout: Layout
    nlp: dict[str, Any]  # {"x": w, "p": p, "f": cost, "g": constraints} (SX)
    lbx: FloatArray
    ubx: FloatArray
    lbg: FloatArray
    ubg: FloatArray
    equality: list[bool]
    structure: dict[str, Any]  # fatrop/hpipm stage dimensions: nx, nu, ng, N
    residuals: ca.SX  # the cost's sum-of-squares residuals r(w, p)
    linear_cost: ca.SX  # the cost's linear part c(w, p); cost = ‖r‖² + c
    rollout: ca.Function  # (w, p) -> (N+1, 3) nonlinear rollout of w's inputs from X_0 = x_init
    diagnostics: ca.Function  # (w, p, rollout) -> (ay_excess, clearance, slack)
    warm_guess: ca.Function  # (w_prev, p) -> w0: shifted by one stage, X_0 = x_init, slacks that fit
    box_slack_scale: float  # σ_b (m²) = box_slack_scale × its variable in w

    def make_rti(self, qp_solver: str, *, qp_options: dict[str, Any] | None = None,
                 regularisation: float = 1e-8, slack_free: bool = True) -> ca.Function:
        """One real-time iteration ``rti(w_prev, p) -> RTI_OUT`` (packed) as one CasADi Function: one call per
        tick. The linearisation point is ``warm_guess(w_prev, p)`` (the previous solution shifted by a stage).
        ``slack_free``: the QP without the collision slacks (σ = 0 in the returned iterate; module docstring).

        The QP is solved in the step Δw: ``min ½ Δwᵀ H Δw + ∇ᵀ Δw`` with the Gauss-Newton Hessian
        ``H = 2 Jᵣᵀ Jᵣ + reg·I``, s.t. the linearised constraints and the bounds shifted by ``w_lin``. A QP
        solver's status is not visible from inside a CasADi graph (and ``error_on_fail`` would print the whole
        QP), so the function returns how far the QP's solution violates the QP's own constraints: a failed
        or infeasible QP shows there (``qp_violation``), or as non-finite numbers.
        """
        lay = self.layout
        w, par = self.nlp["x"], self.nlp["p"]
        residuals, linear_cost, g = self.residuals, self.linear_cost, self.nlp["g"]
        lbx_all, ubx_all = self.lbx, self.ubx
        structure = dict(self.structure)
        # The QP's variables: all of w, or w without the collision slacks (fixed at 0).
        keep = np.arange(lay.nvar)
        if slack_free:
            keep = np.setdiff1d(keep, lay.u_idx[:, SLACKS].ravel())
            w_q = ca.SX.sym("w_q", keep.size)
            w_full = ca.SX.zeros(lay.nvar)
            for i, j in enumerate(keep.tolist()):
                w_full[j] = w_q[i]
            residuals, linear_cost, g = (ca.substitute(e, w, w_full) for e in (residuals, linear_cost, g))
            lbx_all, ubx_all = lbx_all[keep], ubx_all[keep]
            structure["nu"] = [NU - (SLACKS.stop - SLACKS.start)] * lay.n + [0]
            w = w_q
        nq = keep.size
        jr = ca.jacobian(residuals, w)
        hess = 2.0 * ca.mtimes(jr.T, jr) + regularisation * ca.SX.eye(nq)
        grad = 2.0 * ca.mtimes(jr.T, residuals) + ca.gradient(linear_cost, w)
        jg = ca.jacobian(g, w)
        lin = ca.Function("nmpc_rti_lin", [w, par], [hess, ca.densify(grad), jg, ca.densify(g)])
        opts: dict[str, Any] = {"error_on_fail": False, "print_time": False}
        if qp_solver in ("hpipm", "fatrop"):
            opts.update(structure)
        if qp_solver == "fatrop":
            opts["structure_detection"] = "manual"
            opts["fatrop"] = {"print_level": 0}
        if qp_solver == "osqp":
            opts["osqp"] = {"verbose": False}
        if qp_options:
            opts.update(qp_options)
        qp = ca.conic("nmpc_rti_qp", qp_solver, {"h": hess.sparsity(), "a": jg.sparsity()}, opts)
        w_prev = ca.MX.sym("w_prev", lay.nvar)
        pm = ca.MX.sym("p", lay.npar)
        wm_all = self.warm_guess(w_prev, pm)
        wm = wm_all[keep.tolist()] if slack_free else wm_all
        h_m, g_m, a_m, gv_m = lin(wm, pm)
        # NOTE: infinite bounds are replaced by a large finite one (an interior-point QP keeps every bound).
        big = QP_BOUND
        lbg, ubg = ca.DM(np.maximum(self.lbg, -big)), ca.DM(np.minimum(self.ubg, big))
        lbx, ubx = ca.DM(np.maximum(lbx_all, -big)), ca.DM(np.minimum(ubx_all, big))
        # Every input given: a conic called inside an MX graph sees an absent input as a null pointer.
        lba, uba, lbdx, ubdx = lbg - gv_m, ubg - gv_m, lbx - wm, ubx - wm
        sol = qp(h=h_m, g=g_m, a=a_m, lba=lba, uba=uba, lbx=lbdx, ubx=ubdx,
                 x0=ca.DM.zeros(nq), lam_x0=ca.DM.zeros(nq), lam_a0=ca.DM.zeros(self.lbg.size))
        dw = sol["x"]
        adw = ca.mtimes(a_m, dw)
        viol = ca.mmax(ca.vertcat(lba - adw, adw - uba, lbdx - dw, dw - ubdx, 0.0))
        if slack_free:
            w_new = ca.MX.zeros(lay.nvar)
            w_new[keep.tolist()] = wm + dw
        else:
            w_new = wm + dw
        roll = self.rollout(w_new, pm)
        ay, clear, slack = self.diagnostics(w_new, pm, roll)
        # NOTE: lam_a enters the output so that the QP's multiplier buffer exists (casadi's hpipm interface
        # writes it unconditionally; a null buffer crashes).
        # NOTE: not a test of the QP's optimality — in hpipm's speed_abs mode the dynamics' multipliers in lam_a are
        # not computed (a stationarity residual from them was 3e-3 at the median and up to 24 at QPs hpipm solved).
        out = ca.vertcat(w_new, ca.vec(roll.T), ay, clear, slack, viol, ca.mmax(ca.fabs(sol["lam_a"])))
        return ca.Function("nmpc_rti", [w_prev, pm], [out], ["w_prev", "p"], ["out"])


def build_ocp(model: UnicycleModel, p: NmpcParams) -> Ocp:
    """Build the NLP of one tick for ``p.horizon_steps`` stages and ``p.max_neighbours`` slots."""
    n, m = p.horizon_steps, p.max_neighbours
    lay = Layout.of(n, m)
    w = ca.SX.sym("w", lay.nvar)
    par = ca.SX.sym("p", lay.npar)

    def xk(k: int) -> ca.SX:
        o = k * (NX + NU)
        return w[o : o + NX]

    def uk(k: int) -> ca.SX:
        o = k * (NX + NU) + NX
        return w[o : o + NU]

    def stage_p(k: int) -> ca.SX:
        return par[k * NSTAGE_P : (k + 1) * NSTAGE_P]

    def nb_xy(k: int, j: int) -> ca.SX:  # k = 1..n
        o = lay.nb_offset + 2 * (j * n + (k - 1))
        return par[o : o + 2]

    def nb_box(k: int, j: int) -> ca.SX:  # k = 1..n: 1 if slot j holds a box
        return par[lay.box_offset + j * n + (k - 1)]

    def lateral(x: ca.SX, sp: ca.SX) -> ca.SX:
        return -(x[0] - sp[0]) * ca.sin(sp[2]) + (x[1] - sp[1]) * ca.cos(sp[2])

    def euler_xy_theta(x: ca.SX, u: ca.SX, phi: ca.SX | float) -> ca.SX:
        q = ca.vertcat(x[0], x[1], x[2], 0.0, 0.0)  # (s, d) are not states (module docstring)
        return model.step(q, u[:2], phi, p.dtau_s)[:3]

    x_init = par[lay.x_init_offset :]
    r2 = (p.delta_m + p.safety_margin_m) ** 2
    # The box slack's variable is σ_b / box_scale, so that its linear price is the robot slack's: an unused slack
    # sits at its bound with a multiplier of that price, and one ten times dearer took fatrop twice the iterations
    # (p50 2 -> 4 on bench/mpc.py's crossing). The problem is the same.
    box_scale = p.w_slack_l1 / p.w_box_slack_l1
    sw_lat, sw_prog = math.sqrt(p.w_lateral), math.sqrt(p.w_progress)
    sw_rate, sw_om, sw_s2 = math.sqrt(p.w_input_rate), math.sqrt(p.w_omega), math.sqrt(p.w_slack_l2)
    sw_b2 = math.sqrt(p.w_box_slack_l2)
    res: list[ca.SX] = []
    lin_cost: ca.SX = ca.SX(0)
    g: list[ca.SX] = []
    lbg: list[float] = []
    ubg: list[float] = []
    eq: list[bool] = []
    ng: list[int] = []
    for k in range(n + 1):
        x, sp = xk(k), stage_p(k)
        if k > 0:
            res.append(sw_lat * lateral(x, sp))
        if k == n:
            ng.append(0)
            break
        u = uk(k)
        v, om, sig, sig_b = u[0], u[1], u[2], box_scale * u[3]  # σ_b in m² (the variable is scaled)
        res.append(sw_prog * (v * ca.cos(x[2] - sp[2]) - sp[3]))
        res += [sw_rate * (v - x[3]), sw_rate * (om - x[4]), sw_om * om, sw_s2 * sig, sw_b2 * sig_b]
        lin_cost += p.w_slack_l1 * sig + p.w_box_slack_l1 * sig_b
        q_next = euler_xy_theta(x, u, sp[2])
        g.append(xk(k + 1) - ca.vertcat(q_next, v, om))
        lbg += [0.0] * NX
        ubg += [0.0] * NX
        eq += [True] * NX
        n_path = 3 + m
        if k == 0:  # the measured state, after stage 0's dynamics rows (the stage layout)
            g.append(x - x_init)
            lbg += [0.0] * NX
            ubg += [0.0] * NX
            eq += [True] * NX
            n_path += NX
        g.append(ca.vertcat((v - x[3]) / p.dtau_s, (om - x[4]) / p.dtau_s, v * om))
        lbg += [-p.a_x_max_mps2, -p.omega_dot_max_radps2, -p.a_y_max_mps2]
        ubg += [p.a_x_max_mps2, p.omega_dot_max_radps2, p.a_y_max_mps2]
        eq += [False] * 3
        for j in range(m):
            b = nb_box(k + 1, j)
            g.append(ca.sumsqr(q_next[0:2] - nb_xy(k + 1, j)) + (1.0 - b) * sig + b * sig_b)
            lbg.append(r2)
            ubg.append(math.inf)
            eq.append(False)
        ng.append(n_path)
    r = ca.vertcat(*res)
    nlp: dict[str, Any] = {"x": w, "p": par, "f": ca.sumsqr(r) + lin_cost, "g": ca.vertcat(*g)}
    v_min = -p.v_max_mps if p.allow_reverse else 0.0
    lbx = np.full(lay.nvar, -np.inf)
    ubx = np.full(lay.nvar, np.inf)
    lbx[lay.u_idx] = [v_min, -p.omega_max_radps, 0.0, 0.0]
    ubx[lay.u_idx] = [p.v_max_mps, p.omega_max_radps, np.inf, np.inf]
    structure = {"nx": [NX] * (n + 1), "nu": [NU] * n + [0], "ng": ng, "N": n}

    # Rollout of the inputs through the nonlinear model, and the acceptance figures of an iterate.
    xs = [x_init[:3]]
    for k in range(n):
        u = uk(k)
        xs.append(euler_xy_theta(ca.vertcat(xs[-1], 0.0, 0.0), u, 0.0))
    roll = ca.horzcat(*xs).T
    rollout = ca.Function("nmpc_rollout", [w, par], [roll])
    rs = ca.SX.sym("roll", n + 1, 3)
    us = [uk(k) for k in range(n)]
    ay = ca.mmax(ca.vertcat(*[ca.fabs(u[0] * u[1]) for u in us])) - p.a_y_max_mps2
    slack = ca.mmax(ca.vertcat(*[u[2] for u in us], *[box_scale * u[3] for u in us]))
    if m > 0:
        dists = [ca.norm_2(rs[k, 0:2].T - nb_xy(k, j)) for k in range(1, n + 1) for j in range(m)]
        clear = ca.mmin(ca.vertcat(*dists)) - p.delta_m
    else:
        clear = ca.SX(math.inf)
    diagnostics = ca.Function("nmpc_rti_diag", [w, par, rs], [ay, clear, slack])

    # The warm start: [X_0, U_0, ..., X_N] shifted by one stage (the last input and state repeated), the
    # measured X_0, and each slack just large enough for its collision constraints at the guessed positions (a
    # slot of the other kind counts as far away).
    sw = NX + NU
    src = np.concatenate([np.arange(sw, n * sw), np.arange(n * sw, n * sw + NX),
                          np.arange((n - 1) * sw + NX, n * sw), np.arange(n * sw, n * sw + NX)])
    w_prev = ca.SX.sym("w_prev", lay.nvar)
    el = [w_prev[int(i)] for i in src]
    for j in range(NX):
        el[j] = x_init[j]
    for k in range(n):
        if m > 0:
            o = (k + 1) * sw
            d2 = [(el[o] - nb_xy(k + 1, j)[0]) ** 2 + (el[o + 1] - nb_xy(k + 1, j)[1]) ** 2 for j in range(m)]
            bs = [nb_box(k + 1, j) for j in range(m)]
            d2_r = ca.mmin(ca.vertcat(*[d + FAR_D2 * b for d, b in zip(d2, bs, strict=True)]))
            d2_b = ca.mmin(ca.vertcat(*[d + FAR_D2 * (1.0 - b) for d, b in zip(d2, bs, strict=True)]))
            el[k * sw + NX + 2] = 1.01 * ca.fmax(r2 - d2_r, 0.0)
            el[k * sw + NX + 3] = 1.01 / box_scale * ca.fmax(r2 - d2_b, 0.0)
    warm_guess = ca.Function("nmpc_warm_guess", [w_prev, par], [ca.vertcat(*el)])
    return Ocp(layout=lay, nlp=nlp, lbx=lbx, ubx=ubx, lbg=np.array(lbg), ubg=np.array(ubg), equality=eq,
               structure=structure, residuals=r, linear_cost=lin_cost, rollout=rollout,
               diagnostics=diagnostics, warm_guess=warm_guess, box_slack_scale=box_scale)
