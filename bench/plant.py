"""Plant benchmark: simulation speed (steps/s, real-time factor) for 2, 10 and 50 robots at the plant's
timestep.

Requires: nothing but the installed project (it builds its own scenarios: N robots on a grid, floor sized to
fit).
Provides: a table on stdout, one column group per measurement function, with the ratio against the 2-robot
baseline measured in the same run and against the target (10 robots >= 50x real time, physics alone).

Run: ``/work/venv/bin/python bench/plant.py [--robots 2 10 50] [--sim-seconds 4] [--repeats 3]``

The with-I/O column runs a real router and plant process in lock-step at 20 Hz control (0.05 s ticks)
while this process answers every tick for every robot over zenoh (target: 10 robots >= 10x real time).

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


def measure_with_io(n_robots: int, params: BenchParams) -> Measurement:
    """The plant process in lock-step with zenoh I/O at 20 Hz control: a real router and plant process;
    this process answers every tick for all robots (one command per robot per tick) over the bus.
    The real-time factor is simulated seconds per wall second of the whole loop."""
    import json
    import os
    import signal
    import subprocess
    import tempfile

    from bus.bridge import Bus
    from bus.messages import Posture, RobotCmd
    from bus.runtime import run_loop
    from bus.session import BusSettings
    from deploy.run import free_port

    scenario = grid_scenario(n_robots, spacing_m=params.spacing_m)
    data = json.loads(scenario.model_dump_json())
    data["plant"] = {**data["plant"], "control_period_s": 0.05, "lockstep_timeout_s": 30.0}
    if params.timestep_s is not None:
        data["plant"]["timestep_s"] = params.timestep_s
    tmp = tempfile.mkdtemp(prefix="microfab-plant-bench-")
    scen_path = os.path.join(tmp, "scenario.json")
    with open(scen_path, "w") as f:
        json.dump(data, f)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cli = [sys.executable, "-m", "deploy.cli"]
    repo = str(Path(__file__).resolve().parents[1])
    procs = [subprocess.Popen([*cli, "router", "--listen", endpoint, "--site", "bench"], cwd=repo,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)]
    ids = [r.id for r in scenario.robots]
    ticks = round(params.sim_seconds / 0.05)

    async def drive() -> float:
        async with Bus.open(BusSettings(site="bench", mode="client", connect=(endpoint,))) as bus:
            k = bus.keys
            for rid in ids:
                bus.declare_token(k.alive("robot", rid))
            sub = bus.subscribe(k.all_robots("posture"), Posture, mode="fifo")
            with open(os.path.join(tmp, "plant.log"), "w") as plant_log:
                procs.append(subprocess.Popen(
                    [*cli, "plant", "--connect", endpoint, "--site", "bench", "--scenario", scen_path,
                     "--max-rtf", "0", "--wait-for-robots"], cwd=repo, stdout=subprocess.DEVNULL, stderr=plant_log,
                    start_new_session=True))
            await bus.wait_alive([k.alive("plant", "plant")], timeout_s=60)
            seen: dict[int, int] = {}
            t0 = None
            k_first = None
            while True:
                p = (await sub.next(60)).v
                seen[p.k] = seen.get(p.k, 0) + 1
                if seen[p.k] == n_robots:  # every robot's posture of tick k: answer them all
                    if t0 is None:
                        t0, k_first = time.perf_counter(), p.k
                    for rid in ids:
                        bus.put(k.cmd(rid), RobotCmd(robot_id=rid, k=p.k, v_mps=params.v_mps,
                                                     omega_radps=params.omega_radps))
                    del seen[p.k]
                    if p.k - (k_first or 0) >= ticks:
                        return time.perf_counter() - t0

    try:
        wall_s = run_loop(drive())
    finally:
        for pr in reversed(procs):
            os.killpg(pr.pid, signal.SIGTERM)
            try:
                pr.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(pr.pid, signal.SIGKILL)
                pr.wait(10)
    timestep_s = params.timestep_s or scenario.plant.timestep_s
    sim_s = ticks * 0.05
    return Measurement(name="with zenoh I/O", n_robots=n_robots, steps_per_s=sim_s / timestep_s / wall_s,
                       realtime_factor=sim_s / wall_s)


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
    ap.add_argument("--no-io", action="store_true", help="physics alone (skip the zenoh I/O measurement)")
    args = ap.parse_args(argv)
    params = BenchParams(sim_seconds=args.sim_seconds, repeats=args.repeats, timestep_s=args.timestep_s)
    measurements: list[Callable[[int, BenchParams], Measurement]] = [measure_physics]
    if not args.no_io:
        measurements.append(measure_with_io)
    target_rtf = {10: 50.0}
    target_io_rtf = {10: 10.0}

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
            target = (target_rtf if m.name == "physics" else target_io_rtf).get(n)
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
