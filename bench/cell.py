"""Whole-cell benchmark: ``microfab run`` in lock-step on the shipped and generated floors, one row per run.

Requires: the installed project (real processes: zenoh router, blackboard, MuJoCo plant, one process per agent).
For each floor (``scenarios/paper.toml``, ``scenarios/cell.toml``, a generated 12-robot floor and
``scenarios/gen-r20-m12.toml``; ``--only`` picks) it runs ``microfab run FLOOR --max-rtf 0`` (no pace cap) and
prints:

- makespan (simulated s), wall time of the run (launch to exit), and the real-time factor ``rtf``: the clock's
  pace, simulated time over wall time from the first clock tick the launcher saw (the clock starts once every
  agent is ready) to the last (the run directory's ``clock.json``); ``rtf to exit`` is the simulated time over the
  wall time from the first auction to the launcher's exit, i.e. with the stop of the processes and the report
  (pictures, metrics) counted too, and ``tail`` that stop and report in seconds;
- start-up: wall time from launch to the first auction;
- min separation, robot-robot contacts, limit violations, NMPC p50/p95, the verdict;
- CPU share per process kind (CPU seconds over the run's wall time, summed over the kind's processes, from
  ``/proc/<pid>/stat`` sampled every 0.5 s) and the robots' waiting share (1 - a robot process's CPU share,
  averaged over robots: the time a robot spends waiting for ticks, neighbours or work);
- peak resident memory per process kind (the largest ``VmHWM`` of ``/proc/<pid>/status`` among the kind's
  processes, MB; target for a robot <= 150 MB);
- the agents' log of each run in ``<run directory>.log`` beside it (the run directories are printed at the end);
- with ``--predictions same_tick,previous_tick``: each floor once per way the robots read the higher-priority
  robots' predictions (``motion.predictions``: the previous tick's shifted, all robots solving at once — the
  default — or the paper's same-tick sequence), side by side (rows ``floor/prev`` and ``floor/same``);
- with ``--nmpc full,rti``: each floor once per NMPC mode (``motion.nmpc_mode``: one real-time iteration per
  tick with a full-solve fallback — the default — or solved in full every tick), side by side (``floor/full``,
  ``floor/rti``);
- with ``--determinism``: the paper floor (or ``--determinism-floors``) twice more, once idle and once under a CPU
  hog (one busy process per core), the same seed: whether the task assignment is the same, and the makespan ratio
  (target within 1 %).

Targets on 2 cores (issue 14): paper >= 10x real time, 6 robots >= 3x, 12 robots >= 1.5x, 20 robots / 12
machines >= 1x, every run ok.

Run: ``python bench/cell.py [--only paper,cell,r12,r20] [--predictions previous_tick[,same_tick]] [--nmpc full,rti]
[--determinism
[--determinism-floors paper,cell]] [--max-wall-s 3600] [--json]``.
"""

from __future__ import annotations

import sys
from pathlib import Path

# NOTE: `python bench/cell.py` puts bench/ first on sys.path; drop it so project packages resolve normally.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from typing import Any  # noqa: E402

from deploy.launcher import argv_of_pid, descendants  # noqa: E402
from fabcore.scenario import load_scenario  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")
TARGET_RTF = {"paper": 10.0, "cell": 3.0, "r12": 1.5, "r20": 1.0}


@dataclass
class Row:
    floor: str
    robots: int
    ok: bool
    verdict: list[str]
    makespan_s: float | None
    wall_s: float
    startup_s: float | None
    rtf: float | None
    min_separation_m: float | None
    robot_contacts: int | None
    violations: int | None
    nmpc_p50_ms: float | None
    nmpc_p95_ms: float | None
    rtf_to_exit: float | None = None
    tail_s: float | None = None
    cpu_share: dict[str, float] = field(default_factory=dict)
    peak_rss_mb: dict[str, float] = field(default_factory=dict)
    robot_waiting_share: float | None = None
    assignment: dict[str, str] = field(default_factory=dict)


def floors(work: Path) -> dict[str, Path]:
    r12 = work / "gen-r12-m6.toml"
    if not r12.exists():
        subprocess.run([sys.executable, "-m", "deploy.cli", "scenario", "generate", "--robots", "12",
                        "--machines", "6", "--orders", "8", "--seed", "12", "--out", str(r12)],
                       cwd=REPO, check=True, capture_output=True)
    return {"paper": REPO / "scenarios" / "paper.toml", "cell": REPO / "scenarios" / "cell.toml", "r12": r12,
            "r20": REPO / "scenarios" / "gen-r20-m12.toml"}


def with_motion(scenario: Path, mode: str, nmpc: str, work: Path) -> Path:
    """A copy of ``scenario`` (JSON) whose robots read predictions the ``mode`` way and run the NMPC ``nmpc``."""
    sc = load_scenario(scenario)
    out = work / f"{scenario.stem}-{mode}-{nmpc}.json"
    motion = sc.motion.model_copy(update={"predictions": mode, "nmpc_mode": nmpc})
    out.write_text(sc.model_copy(update={"motion": motion}).model_dump_json(indent=1))
    return out


def _kind(pid: int) -> str | None:
    """The process kind of one of ``microfab run``'s children ('robot', 'plant', ...) from its command line."""
    args = argv_of_pid(pid)
    return args[args.index("deploy.cli") + 1] if args and "deploy.cli" in args[:-1] else None


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def _peak_rss_mb(pid: int) -> float | None:
    """The process's peak resident set so far (``VmHWM``), MB."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


class CpuSampler:
    """Samples the CPU time and peak resident memory of every child of ``root`` every ``period_s`` (the last
    sample of a process that exits is what counts)."""

    def __init__(self, root: int, period_s: float = 0.5) -> None:
        self.root, self.period_s = root, period_s
        self.last: dict[int, tuple[str, float]] = {}
        self.rss_mb: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            for c in descendants(self.root):  # the fork server's children too
                kind, cpu = _kind(c), _cpu_s(c)
                if kind is not None and cpu is not None:
                    self.last[c] = (kind, cpu)
                    rss = _peak_rss_mb(c)
                    if rss is not None:
                        self.rss_mb[c] = max(rss, self.rss_mb.get(c, 0.0))

    def by_kind(self) -> tuple[dict[str, float], dict[str, list[float]]]:
        total: dict[str, float] = collections.defaultdict(float)
        each: dict[str, list[float]] = collections.defaultdict(list)
        for kind, cpu in self.last.values():
            total[kind] += cpu
            each[kind].append(cpu)
        return dict(total), dict(each)

    def peak_rss_by_kind(self) -> dict[str, float]:
        peak: dict[str, float] = {}
        for pid, rss in self.rss_mb.items():
            kind = self.last[pid][0]
            peak[kind] = round(max(rss, peak.get(kind, 0.0)), 1)
        return dict(sorted(peak.items()))


def run_floor(name: str, scenario: Path, out: Path, *, max_wall_s: float, seed: int = 0) -> Row:
    started = time.time()
    t0 = time.monotonic()
    log_path = out.parent / f"{out.name}.log"  # the agents' log lines (beside the run directory)
    with log_path.open("w") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(scenario), "--out", str(out),
                                 "--max-rtf", "0", "--max-wall-s", str(max_wall_s), "--seed", str(seed)],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=log_file, text=True)
        with CpuSampler(proc.pid) as cpu:
            proc.wait(timeout=max_wall_s + 300)
    err = log_path.read_text(errors="replace")[-300:]
    wall_s = time.monotonic() - t0
    try:
        m: dict[str, Any] = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return Row(floor=name, robots=0, ok=False, verdict=[f"no metrics.json (exit {proc.returncode}): "
                                                           f"{err[-300:]}"], makespan_s=None, wall_s=wall_s,
                   startup_s=None, rtf=None, min_separation_m=None, robot_contacts=None, violations=None,
                   nmpc_p50_ms=None, nmpc_p95_ms=None)
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines() if line.strip()]
    first_auction = min((e["wall_s"] for e in events if e["event"].get("what") == "auction"), default=None)
    startup_s = first_auction - started if first_auction is not None else None
    end_s = m.get("end_s")
    exited = started + wall_s
    rtf_to_exit = end_s / (exited - first_auction) if end_s and first_auction else None
    try:
        clock = json.loads((out / "clock.json").read_text())
        span_s = float(clock["last_wall_s"]) - float(clock["first_wall_s"])
        rtf = (float(clock["last_t_s"]) - float(clock["first_t_s"])) / span_s if span_s > 0 else None
        tail_s: float | None = exited - float(clock["last_wall_s"])
    except (OSError, ValueError, KeyError):
        rtf, tail_s = None, None
    totals, each = cpu.by_kind()
    cpu_share = {k: round(v / wall_s, 3) for k, v in sorted(totals.items())}
    robots = each.get("robot", [])
    waiting = round(1.0 - statistics.fmean(c / wall_s for c in robots), 3) if robots else None
    tasks = json.loads((out / "tasks.json").read_text())
    nmpc = m.get("nmpc_solve_time", {}).get("overall", {})
    viol = m.get("constraint_violations", {})
    n_viol = sum(int(v) for v in viol["total"].values()) if isinstance(viol.get("total"), dict) else None
    return Row(floor=name, robots=len(m.get("distance_m", {})), ok=bool(m["ok"]), verdict=list(m["verdict"]),
               makespan_s=m.get("makespan_s"), wall_s=round(wall_s, 1),
               startup_s=round(startup_s, 1) if startup_s is not None else None,
               rtf=round(rtf, 2) if rtf else None, rtf_to_exit=round(rtf_to_exit, 2) if rtf_to_exit else None,
               tail_s=round(tail_s, 1) if tail_s is not None else None, min_separation_m=m.get("min_separation_m"),
               robot_contacts=m.get("contacts", {}).get("robot_robot"), violations=n_viol,
               nmpc_p50_ms=nmpc.get("p50_ms"), nmpc_p95_ms=nmpc.get("p95_ms"), cpu_share=cpu_share,
               peak_rss_mb=cpu.peak_rss_by_kind(), robot_waiting_share=waiting,
               assignment={t["task_id"]: t.get("assignee") or "" for t in tasks})


def print_row(r: Row, target: float | None) -> None:
    print(f"{r.floor:10} robots {r.robots:3}  ok {r.ok!s:5}  makespan {r.makespan_s} s  wall {r.wall_s} s  "
          f"start-up {r.startup_s} s  rtf {r.rtf}x (target {target}x; to exit {r.rtf_to_exit}x, tail {r.tail_s} s)  "
          f"min sep {r.min_separation_m} m  "
          f"contacts {r.robot_contacts}  violations {r.violations}  NMPC p50/p95 {r.nmpc_p50_ms}/"
          f"{r.nmpc_p95_ms} ms  robots waiting {r.robot_waiting_share}  cpu {r.cpu_share}  "
          f"peak RSS MB {r.peak_rss_mb}"
          + (f"  verdict {r.verdict}" if r.verdict else ""), flush=True)


def _spin(stop_at: float) -> None:
    x = 0
    while time.monotonic() < stop_at:
        x += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    ap.add_argument("--only", default="paper,cell,r12,r20", help="floors: paper, cell, r12, r20 (comma-separated)")
    ap.add_argument("--predictions", default="previous_tick",
                    help="previous_tick (the default), same_tick or both (comma-separated)")
    ap.add_argument("--nmpc", default="rti", help="rti (the default), full or both (comma-separated): "
                    "motion.nmpc_mode")
    ap.add_argument("--determinism", action="store_true", help="floors idle vs under a CPU hog, same seed")
    ap.add_argument("--determinism-floors", default="paper", help="the floors --determinism runs (comma-separated)")
    ap.add_argument("--max-wall-s", type=float, default=3600.0, help="wall-time bound of one run")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="microfab-bench-cell-"))
    table = floors(work)
    rows: list[Row] = []
    modes = a.predictions.split(",")
    if not set(modes) <= {"same_tick", "previous_tick"}:
        raise SystemExit(f"--predictions: same_tick and/or previous_tick, got {a.predictions!r}")
    nmpcs = a.nmpc.split(",")
    if not set(nmpcs) <= {"full", "rti"}:
        raise SystemExit(f"--nmpc: full and/or rti, got {a.nmpc!r}")
    for name in (a.only.split(",") if a.only else []):  # --only "": no floor rows (the determinism check alone)
        if name not in table:
            raise SystemExit(f"unknown floor {name!r}: choose from {', '.join(table)}")
        for mode in modes:
            for nmpc in nmpcs:
                floor = with_motion(table[name], mode, nmpc, work)
                label = name + ("" if len(modes) == 1 else f"/{'prev' if mode == 'previous_tick' else 'same'}") + (
                    "" if len(nmpcs) == 1 else f"/{nmpc}")
                rows.append(run_floor(label, floor, work / label.replace("/", "-"), max_wall_s=a.max_wall_s))
                print_row(rows[-1], TARGET_RTF.get(name))
    det: dict[str, Any] = {}
    for name in (a.determinism_floors.split(",") if a.determinism else []):
        if name not in table:
            raise SystemExit(f"unknown floor {name!r} for --determinism-floors: choose from {', '.join(table)}")
        idle = run_floor(f"{name}-idle", table[name], work / f"det-{name}-idle", max_wall_s=a.max_wall_s, seed=7)
        hogs = [multiprocessing.Process(target=_spin, args=(time.monotonic() + a.max_wall_s,), daemon=True)
                for _ in range(os.cpu_count() or 2)]
        for h in hogs:
            h.start()
        try:
            loaded = run_floor(f"{name}-loaded", table[name], work / f"det-{name}-loaded", max_wall_s=a.max_wall_s,
                               seed=7)
        finally:
            for h in hogs:
                h.terminate()
        same = idle.assignment == loaded.assignment
        ratio = (loaded.makespan_s / idle.makespan_s) if idle.makespan_s and loaded.makespan_s else None
        det[name] = {"idle_makespan_s": idle.makespan_s, "loaded_makespan_s": loaded.makespan_s,
                     "makespan_ratio": round(ratio, 4) if ratio else None, "same_assignment": same,
                     "idle_wall_s": idle.wall_s, "loaded_wall_s": loaded.wall_s}
        print(f"determinism ({name}, seed 7): makespan idle {idle.makespan_s} s, under a CPU hog "
              f"{loaded.makespan_s} s, ratio {det[name]['makespan_ratio']} (target within 1 %); same assignment: "
              f"{same}; wall {idle.wall_s} / {loaded.wall_s} s", flush=True)
    if a.json:
        print(json.dumps({"rows": [asdict(r) for r in rows], "determinism": det}, indent=2))
    print(f"run directories: {work}")


if __name__ == "__main__":
    main()
