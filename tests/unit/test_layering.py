"""DESIGN.md's "who may import whom", checked by importing each layer in a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import REPO

FORBIDDEN = {
    # layer modules -> packages that must not be imported as a consequence
    "agents.robot.navigation.grid agents.robot.navigation.astar agents.robot.navigation.mapf "
    "agents.robot.navigation.validate agents.robot.navigation.trajopt agents.robot.navigation.nmpc "
    "agents.robot.navigation.unicycle agents.robot.navigation.sipp agents.robot.navigation.distfield "
    "agents.robot.navigation.nmpc_ocp":
        ["zenoh", "pydantic", "mujoco", "bus", "blackboard", "plant", "deploy", "fabcore.scenario"],
    "bus.bridge bus.keys bus.messages bus.session bus.runtime bus.memory bus.protocol bus.streams bus.samples "
    "bus.keyexpr bus.waker": ["blackboard", "agents", "plant", "deploy"],
    "blackboard.server blackboard.client blackboard.store blackboard.memory": ["agents", "plant", "deploy"],
    "plant.sim plant.scene plant.render plant.node plant.kinematic": ["agents", "deploy"],
    "agents.order agents.machine agents.robot.agent agents.protocol agents.robot.drivetrain agents.robot.leg "
    "agents.robot.world agents.robot.bidding agents.robot.simrun": ["plant", "deploy"],
    # Orders and machines need neither the solvers nor the physics (lean processes).
    "agents.order agents.machine": ["casadi", "mujoco"],
}


@pytest.mark.parametrize("modules", list(FORBIDDEN))
def test_layer_imports_only_what_it_may(modules: str) -> None:
    code = (
        "import importlib, sys\n"
        f"for m in {modules.split()!r}: importlib.import_module(m)\n"
        f"bad = [p for p in {FORBIDDEN[modules]!r} if p in sys.modules]\n"
        "print(' '.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"{modules} pulled in {out.stdout.strip()}"
