"""PNG plots of a two-robot run (the paper's Figure 5): trajectories, R12(t) against δ, inputs against limits.

Requires: matplotlib (drawn with the Agg canvas directly: no global backend switch), a ``TwoRobotLog``
and each robot's limits (any object with ``v_max_mps``, ``omega_max_radps``, ``a_x_max_mps2``,
``a_y_max_mps2`` — ``NmpcParams`` or the scenario's ``RobotLimits``).
Provides: ``write_motion_plots(log, out_dir, ...) -> list[Path]`` writing
``<prefix>_trajectories.png``, ``<prefix>_distance.png`` and ``<prefix>_inputs.png``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from agents.robot.navigation.twobot import TwoRobotLog

PLOT_NAMES = ("trajectories", "distance", "inputs")


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def write_motion_plots(
    log: TwoRobotLog,
    out_dir: str | Path,
    *,
    delta_m: float,
    limits: Mapping[str, Any],
    prefix: str = "fig5",
    title: str = "",
) -> list[Path]:
    """Write the three PNGs of a run into ``out_dir`` (created if missing); return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.array(log.t_s)
    colours = dict(zip(log.ids, ("tab:red", "tab:blue"), strict=True))
    written = []

    fig = Figure(figsize=(7.5, 5.2))
    ax = fig.add_subplot()
    for rid in log.ids:
        xy = log.positions(rid)
        path = log.paths[rid]
        ax.plot(path[:, 0], path[:, 1], "--", color=colours[rid], alpha=0.5, label=f"{rid} planned path")
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colours[rid], label=f"{rid} driven")
        ax.plot(*xy[0], "o", color=colours[rid])
        ax.plot(*path[-1], "x", color=colours[rid], markersize=9)
    k = int(np.argmin(log.distance_m()))
    for rid in log.ids:
        ax.add_patch(_circle(log.positions(rid)[k], delta_m / 2, colours[rid]))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"trajectories ({log.ids[0]} higher priority); δ/2 discs at the closest approach")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    written.append(_save(fig, out / f"{prefix}_trajectories.png"))

    fig = Figure(figsize=(7.5, 3.8))
    ax = fig.add_subplot()
    r12 = log.distance_m()
    ax.plot(t, r12, label="R12(t)")
    ax.axhline(delta_m, color="k", linestyle="--", label=f"δ = {delta_m:.2f} m")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title(f"centre distance, min {np.min(r12):.3f} m")
    ax.set_ylim(0.0, max(float(np.max(r12)), delta_m) * 1.05)
    ax.legend()
    ax.grid(alpha=0.3)
    written.append(_save(fig, out / f"{prefix}_distance.png"))

    fig = Figure(figsize=(9.0, 7.0))
    axes = fig.subplots(4, 1, sharex=True)
    tc = t[1:]
    for rid in log.ids:
        cmd = log.commands(rid)
        a_x, a_y = log.accelerations(rid)
        c = colours[rid]
        axes[0].plot(tc, cmd[:, 0], color=c, label=f"{rid} v")
        axes[0].plot(t, log.measured_v[rid], color=c, alpha=0.4, linestyle=":", label=f"{rid} v measured")
        axes[1].plot(tc, cmd[:, 1], color=c, label=f"{rid} ω")
        axes[2].plot(tc, a_x, color=c, label=f"{rid} a_x")
        axes[3].plot(tc, a_y, color=c, label=f"{rid} a_y")
    lim = limits[log.ids[0]]
    for ax, value, name in (
        (axes[0], lim.v_max_mps, "v [m/s]"),
        (axes[1], lim.omega_max_radps, "ω [rad/s]"),
        (axes[2], lim.a_x_max_mps2, "a_x [m/s²]"),
        (axes[3], lim.a_y_max_mps2, "a_y [m/s²]"),
    ):
        ax.axhline(value, color="k", linestyle="--", linewidth=0.8)
        ax.axhline(-value, color="k", linestyle="--", linewidth=0.8)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("commanded inputs and accelerations against their limits (dashed)")
    written.append(_save(fig, out / f"{prefix}_inputs.png"))
    return written


def _circle(xy: np.ndarray, r: float, colour: str) -> Circle:
    return Circle((float(xy[0]), float(xy[1])), r, fill=False, color=colour, linewidth=1.0)
