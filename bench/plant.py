"""Plant benchmark: simulation speed (steps/s, real-time factor) for 2, 10 and 50 robots at the plant's
timestep.

Requires: nothing but the installed project (it builds its own scenarios: N robots on a grid, floor sized to
fit).
Provides: a table on stdout, one column group per measurement function, with the ratio against the 2-robot
baseline measured in the same run and against the target (10 robots >= 50x real time, physics alone).

Run: ``/work/venv/bin/python bench/plant.py [--robots 2 10 50] [--sim-seconds 4] [--repeats 3]``

Every robot drives a circle (v = 0.3 m/s, ω = 0.6 rad/s, a new command every control period as a controller
would send), so wheels, castors and contacts are all active. Timings are medians over repeats (the machine is
shared). To add the with-I/O column, write another ``measure_*`` function with the same signature and append
it to ``measurements`` in ``main``.
"""

from __future__ import annotations

import sys
from pathlib import Path

# NOTE: `python bench/plant.py` puts bench/ first on sys.path, where the name "plant" is this very file;
# drop it so that `plant` is the project's package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402

from fabcore.scenario import Scenario, parse_scenario  # noqa: E402
from plant.sim import PlantSim  # noqa: E402


@dataclass(frozen=True, kw_only=True)
class BenchParams:
    """What one measurement runs: simulated seconds per repeat, repeats, robot spacing on the grid."""

    sim_seconds: float = 4.0
    timestep_s: float | None = None  # None: the plant's timestep (scenario.plant.timestep_s)
    repeats: int = 3
    spacing_m: float = 1.5
    v_mps: float = 0.3
    omega_radps: float = 0.6


@dataclass(frozen=True, kw_only=True)
class Measurement:
    """Median speed of one configuration."""

    name: str
    n_robots: int
    steps_per_s: float
    realtime_factor: float


def grid_scenario(n_robots: int, *, spacing_m: float) -> Scenario:
    """A scenario with ``n_robots`` robots on a square grid ``spacing_m`` apart, the floor sized to fit."""
    cols = math.ceil(math.sqrt(n_robots))
    rows = math.ceil(n_robots / cols)
    robots = [
        {
            "id": f"R{i + 1}",
            "start": {"x_m": spacing_m * (0.5 + i % cols), "y_m": spacing_m * (0.5 + i // cols)},
        }
        for i in range(n_robots)
    ]
    return parse_scenario(
        {
            "name": f"bench{n_robots}",
            "floor": {"width_m": spacing_m * cols, "height_m": spacing_m * rows},
            "robots": robots,
        },
        source=f"<bench {n_robots} robots>",
    )


def measure_physics(n_robots: int, params: BenchParams) -> Measurement:
    """Physics alone: PlantSim.step at the plant's timestep, commands every control period, no I/O."""
    scenario = grid_scenario(n_robots, spacing_m=params.spacing_m)
    tick_s = scenario.plant.control_period_s
    samples: list[float] = []
    steps_total = 0
    for _ in range(params.repeats):
        sim = PlantSim(scenario, timestep_s=params.timestep_s)
        tick_steps = round(tick_s / sim.timestep_s)
        ticks = round(params.sim_seconds / tick_s)
        t0 = time.perf_counter()
        for _ in range(ticks):
            for rid in sim.robot_ids:
                sim.set_command(rid, params.v_mps, params.omega_radps)
            sim.step(tick_steps)
            sim.postures()
        samples.append(time.perf_counter() - t0)
        steps_total = ticks * tick_steps
        timestep_s = sim.timestep_s
    wall_s = statistics.median(samples)
    return Measurement(
        name="physics",
        n_robots=n_robots,
        steps_per_s=steps_total / wall_s,
        realtime_factor=steps_total * timestep_s / wall_s,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[2, 10, 50])
    ap.add_argument("--sim-seconds", type=float, default=BenchParams.sim_seconds)
    ap.add_argument("--repeats", type=int, default=BenchParams.repeats)
    ap.add_argument(
        "--timestep-s",
        type=float,
        default=None,
        help="override the plant's timestep (default: the scenario's plant.timestep_s)",
    )
    args = ap.parse_args(argv)
    params = BenchParams(sim_seconds=args.sim_seconds, repeats=args.repeats, timestep_s=args.timestep_s)
    measurements: list[Callable[[int, BenchParams], Measurement]] = [measure_physics]
    target_rtf = {10: 50.0}

    rows: dict[int, list[Measurement]] = {n: [f(n, params) for f in measurements] for n in args.robots}
    base_n = min(args.robots)
    timestep_s = PlantSim(
        grid_scenario(base_n, spacing_m=params.spacing_m), timestep_s=params.timestep_s
    ).timestep_s
    print(
        f"plant benchmark: timestep {timestep_s * 1e3:.1f} ms, {params.sim_seconds:g} s simulated, "
        f"median of {params.repeats}; baseline = {base_n} robots (same run)"
    )
    header = f"{'robots':>6}"
    for m in rows[base_n]:
        header += (
            f" | {m.name + ' steps/s':>16} {'x real time':>11} {'robot-steps/s':>13}"
            f" {'RTF vs base':>11} {'target':>14}"
        )
    print(header)
    print("-" * len(header))
    for n, ms in rows.items():
        line = f"{n:>6}"
        for m, base in zip(ms, rows[base_n], strict=True):
            target = target_rtf.get(n)
            verdict = (
                "" if target is None else (f">={target:g}x {'ok' if m.realtime_factor >= target else 'MISS'}")
            )
            line += (
                f" | {m.steps_per_s:>16,.0f} {m.realtime_factor:>10.1f}x {m.steps_per_s * n:>13,.0f}"
                f" {m.realtime_factor / base.realtime_factor:>10.3f}x {verdict:>14}"
            )
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
