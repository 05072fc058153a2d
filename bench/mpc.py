"""NMPC benchmark: closed-loop solve times of our NMPC against CasADi Opti + ipopt on the same problem.

Requires: the installed project (casadi with fatrop and ipopt); ``scenarios/paper.toml`` for the limits.
Provides: a table (or ``--json``) of closed-loop solve time p50 / p95 / max for K = 20, 30, 40 with one and
three higher-priority neighbours: our NMPC (``agents.robot.navigation.nmpc.Nmpc``, fatrop, warm-started)
and a baseline — the same NLP written with ``casadi.Opti`` and solved by ipopt with its default options
(printing off; primal warm start from the shifted last solution, as an Opti user would) — in the same run,
with the ratio at p50 and both closed-loop minimum distances; then the long-term trajectory optimisation
time for 100 steps against 3 higher-priority robots. ``--plots DIR`` runs the Figure-5 scene (steps A-F)
and writes its PNGs.

Run: ``/work/venv/bin/python bench/mpc.py [--json] [--ticks 150] [--plots DIR] [--plant kinematic|mujoco]``

The robot under test drives R1's Figure-5 route, (1.0, 3.3) -> (5.0, 1.0), on the kinematic plant; the
neighbours are higher-priority robots on straight lines at 0.4 m/s whose predictions are exact (the first is
R2's Figure-5 route). Solve time = the solver call; "step" adds our Python preparation (step B). Timings on
a shared machine are noisy: run it a few times and compare medians.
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
from dataclasses import asdict, dataclass  # noqa: E402
from typing import Any  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from agents.robot.drivetrain import Bodies, KinematicBodies, SimBodies, SimFloor  # noqa: E402
from agents.robot.leg import Leg  # noqa: E402
from agents.robot.navigation.nmpc import NSTAGE_P, NX, NeighbourPrediction, Nmpc, NmpcParams  # noqa: E402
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


@dataclass(frozen=True, kw_only=True)
class BenchSettings:
    horizons: tuple[int, ...] = (20, 30, 40)
    neighbours: tuple[int, ...] = (1, 3)
    ticks: int = 150
    trajopt_repeats: int = 5
    json: bool = False
    plots: str | None = None
    plant: str = "kinematic"


@dataclass(frozen=True, kw_only=True)
class LoopStats:
    p50_ms: float
    p95_ms: float
    max_ms: float
    step_p50_ms: float
    min_distance_m: float
    failures: int
    reached: bool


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


class OptiBaseline:
    """The same NLP as ``Nmpc`` (same model functions, parameters and constraints) via ``casadi.Opti`` + ipopt
    defaults. Step B (segments, v_D, neighbour slots) is delegated to a twin ``Nmpc`` so that both solve
    exactly the same problem."""

    def __init__(self, twin: Nmpc) -> None:
        self.twin = twin
        p, n, m = twin.params, twin.horizon_steps, twin.params.max_neighbours
        model = twin.model
        opti = ca.Opti()
        X = opti.variable(NX, n + 1)
        U = opti.variable(3, n)
        P = opti.parameter(twin.parameter_size)
        stage = [P[k * NSTAGE_P : (k + 1) * NSTAGE_P] for k in range(n + 1)]
        nb0 = (n + 1) * NSTAGE_P
        x_init = P[nb0 + 2 * m * n :]
        r2 = (p.delta_m + p.safety_margin_m) ** 2
        cost: ca.MX = ca.MX(0)
        opti.subject_to(X[:, 0] == x_init)
        for k in range(n):
            x, u, sp, spn = X[:, k], U[:, k], stage[k], stage[k + 1]
            v, om, sig = u[0], u[1], u[2]
            cost += p.w_lateral * X[4, k + 1] ** 2
            cost += p.w_progress * (v * ca.cos(x[2] - sp[2]) - sp[3]) ** 2
            cost += p.w_input_rate * ((v - x[5]) ** 2 + (om - x[6]) ** 2) + p.w_omega * om**2
            cost += p.w_slack_l1 * sig + p.w_slack_l2 * sig**2
            q_next = model.step(x[:5], u[:2], sp[2], p.dtau_s)
            sd_next = model.reframe(q_next[3:5], sp[0:2], sp[2], spn[0:2], spn[2])
            opti.subject_to(X[:, k + 1] == ca.vertcat(q_next[:3], sd_next, v, om))
            opti.subject_to(opti.bounded(-p.a_x_max_mps2, (v - x[5]) / p.dtau_s, p.a_x_max_mps2))
            w_dot = p.omega_dot_max_radps2
            opti.subject_to(opti.bounded(-w_dot, (om - x[6]) / p.dtau_s, w_dot))
            opti.subject_to(opti.bounded(-p.a_y_max_mps2, v * om, p.a_y_max_mps2))
            opti.subject_to(opti.bounded(-p.v_max_mps, v, p.v_max_mps))
            opti.subject_to(opti.bounded(-p.omega_max_radps, om, p.omega_max_radps))
            opti.subject_to(sig >= 0)
            for j in range(m):
                o = nb0 + 2 * (j * n + k)
                opti.subject_to(ca.sumsqr(q_next[0:2] - P[o : o + 2]) + sig >= r2)
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self.opti, self.X, self.U, self.P = opti, X, U, P
        self._pred: np.ndarray | None = None
        self._xs: np.ndarray | None = None
        self._us: np.ndarray | None = None

    def step(self, x_m: float, y_m: float, yaw_rad: float, neighbours: list[NeighbourPrediction]) -> tuple:
        pr = self.twin.prepare(x_m, y_m, yaw_rad, neighbours=neighbours, estimate_xy_m=self._pred)
        self.opti.set_value(self.P, pr.par)
        n = self.twin.horizon_steps
        if self._xs is None:
            self.opti.set_initial(self.X, np.repeat(pr.x_init[:, None], n + 1, axis=1))
            self.opti.set_initial(self.U, np.zeros((3, n)))
        else:
            xs = np.hstack([self._xs[:, 1:], self._xs[:, -1:]])
            xs[:, 0] = pr.x_init
            self.opti.set_initial(self.X, xs)
            assert self._us is not None
            self.opti.set_initial(self.U, np.hstack([self._us[:, 1:], self._us[:, -1:]]))
        t0 = time.perf_counter()
        try:
            sol = self.opti.solve()
            ok = True
        except RuntimeError:
            sol = self.opti.debug  # type: ignore[assignment]
            ok = False
        dt = time.perf_counter() - t0
        xs = np.asarray(sol.value(self.X)).reshape(NX, n + 1)
        us = np.asarray(sol.value(self.U)).reshape(3, n)
        self._xs, self._us, self._pred = xs, us, xs[:2].T.copy()
        v, om = float(us[0, 0]), float(us[1, 0])
        self.twin.note_applied(v, om)
        return v, om, dt, ok


def closed_loop(ctrl: Nmpc | OptiBaseline, m: int, ticks: int, model: UnicycleModel) -> LoopStats:
    p = ctrl.params if isinstance(ctrl, Nmpc) else ctrl.twin.params
    n = p.horizon_steps
    q = np.array([PATH_R1[0, 0], PATH_R1[0, 1], 0.0, 0.0, 0.0])
    times, steps = [], []
    dmin = math.inf
    failures = 0
    for k in range(ticks):
        t = k * p.dtau_s
        nbs = predictions(m, t, n, p.dtau_s)
        t0 = time.perf_counter()
        if isinstance(ctrl, Nmpc):
            r = ctrl.step(q[0], q[1], q[2], neighbours=nbs)
            v, om, dt, ok = r.v_mps, r.omega_radps, r.solve_time_s, r.ok
        else:
            v, om, dt, ok = ctrl.step(q[0], q[1], q[2], nbs)
        steps.append(time.perf_counter() - t0)
        times.append(dt)
        failures += 0 if ok else 1
        q = model.step_np(q, np.array([v, om]), 0.0, p.dtau_s)
        for i in range(m):
            dmin = min(dmin, float(np.linalg.norm(q[:2] - mover(i, t + p.dtau_s))))
    ms = np.array(times) * 1e3
    return LoopStats(
        p50_ms=float(np.percentile(ms, 50)), p95_ms=float(np.percentile(ms, 95)), max_ms=float(np.max(ms)),
        step_p50_ms=float(np.percentile(np.array(steps) * 1e3, 50)), min_distance_m=dmin, failures=failures,
        reached=bool(np.linalg.norm(q[:2] - PATH_R1[-1]) < 0.1),
    )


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


def run_plots(scenario: Scenario, out_dir: str, plant_kind: str) -> list[Path]:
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
        c = Nmpc(model, params=NmpcParams.from_scenario(scenario, rid, max_neighbours=params.max_neighbours))
        goal = (float(routes[rid][-1][0]), float(routes[rid][-1][1]))
        legs.append(Leg(c, robot_id=rid, goal_xy_m=goal, waypoints_xy_m=routes[rid], params=params,
                        priority=Priority(started_s=float(i), tiebreak=0.5, robot_id=rid), start=floor.posture(rid)))
    log = asyncio.run(run_legs(floor, legs, scenario=scenario, params=params, max_ticks=400))
    title = f"Figure 5 scene on the {plant_kind} plant, min R12 {log.distance_m().min():.3f} m"
    return write_motion_plots(motion_trace(log, scenario), Path(out_dir), prefix="fig5", title=title)


def main(settings: BenchSettings) -> int:
    scenario = load_scenario(ROOT / "scenarios" / "paper.toml")
    model = UnicycleModel()
    rows = []
    for n in settings.horizons:
        for m in settings.neighbours:
            params = NmpcParams.from_scenario(scenario, "R1", max_neighbours=m, horizon_steps=n)
            ctrl, twin = Nmpc(model, params=params), Nmpc(model, params=params)
            ctrl.set_path(PATH_R1)
            twin.set_path(PATH_R1)
            ours = closed_loop(ctrl, m, settings.ticks, model)
            base = closed_loop(OptiBaseline(twin), m, settings.ticks, model)
            rows.append({"K": n, "neighbours": m, "ours": asdict(ours), "baseline": asdict(base),
                         "ratio_p50": base.p50_ms / ours.p50_ms})
    traj = bench_trajopt(scenario, settings.trajopt_repeats)
    plots = [str(p) for p in run_plots(scenario, settings.plots, settings.plant)] if settings.plots else []
    if settings.json:
        print(json.dumps({"nmpc": rows, "trajopt": traj, "plots": plots}, indent=2))
        return 0
    print("closed-loop NMPC solve time [ms]: ours (fatrop) vs baseline (Opti + ipopt defaults), same problem")
    print(f"{'K':>3} {'nb':>3} | {'p50':>6} {'p95':>6} {'max':>6} {'step50':>6} {'dmin':>6} {'fail':>4} |"
          f" {'p50':>7} {'p95':>7} {'max':>7} {'dmin':>6} {'fail':>4} | {'ratio':>6}")
    for r in rows:
        o: dict[str, Any] = r["ours"]  # type: ignore[assignment]
        b: dict[str, Any] = r["baseline"]  # type: ignore[assignment]
        print(f"{r['K']:>3} {r['neighbours']:>3} | {o['p50_ms']:6.2f} {o['p95_ms']:6.2f} {o['max_ms']:6.2f}"
              f" {o['step_p50_ms']:6.2f} {o['min_distance_m']:6.3f} {o['failures']:>4} |"
              f" {b['p50_ms']:7.2f} {b['p95_ms']:7.2f} {b['max_ms']:7.2f} {b['min_distance_m']:6.3f}"
              f" {b['failures']:>4} | {r['ratio_p50']:5.1f}x")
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
    ap.add_argument("--plots", metavar="DIR", help="run the Figure-5 scene and write its PNGs into DIR")
    ap.add_argument("--plant", choices=["kinematic", "mujoco"], default="kinematic", help="plant for --plots")
    a = ap.parse_args()
    sys.exit(main(BenchSettings(horizons=tuple(a.horizons), neighbours=tuple(a.neighbours), ticks=a.ticks,
                                json=a.json, plots=a.plots, plant=a.plant)))
