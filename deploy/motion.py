"""From a closed-loop run of legs (``agents.robot.simrun.LegRunLog``) to the motion plots' input.

Requires: the log and the scenario (each robot's limits, δ). Provides ``motion_trace``, the
``deploy.plots.MotionTrace`` of the run (robots by priority, highest first), for ``write_motion_plots``.
"""

from __future__ import annotations

import numpy as np

from agents.robot.simrun import LegRunLog
from deploy.plots import MotionLimits, MotionTrace, RobotMotion
from fabcore.scenario import Scenario


def motion_trace(log: LegRunLog, scenario: Scenario) -> MotionTrace:
    robots = []
    for rid in log.ids:
        cmd = log.commands(rid)
        robots.append(RobotMotion(
            robot_id=rid, t_s=np.asarray(log.t_s, dtype=float), xy_m=log.positions(rid),
            yaw_rad=np.asarray(log.yaw_rad[rid], dtype=float),
            v_measured_mps=np.asarray(log.measured_v[rid], dtype=float),
            omega_measured_radps=np.asarray(log.measured_omega[rid], dtype=float),
            v_cmd_mps=cmd[:, 0].astype(float), omega_cmd_radps=cmd[:, 1].astype(float),
            lateral_offset_t_s=np.asarray(log.result_t_s[rid], dtype=float),
            lateral_offset_m=log.lateral_offsets(rid).astype(float),
            path_xy_m=np.asarray(log.paths[rid], dtype=float),
            limits=MotionLimits.of(scenario.robot(rid).limits)))
    return MotionTrace(robots=tuple(robots), dtau_s=log.dtau_s, delta_m=scenario.delta_m)
