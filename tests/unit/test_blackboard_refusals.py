"""Payloads cannot lie (blackboard/server.py): a value naming another id than its key is refused, counted, and
logged once per key per interval however often it is sent."""

from __future__ import annotations

import asyncio
import logging

import pytest

from blackboard.client import Blackboard
from blackboard.memory import memory_blackboard
from bus.memory import MemoryNetwork
from bus.messages import Posture
from fabcore.errors import BlackboardError
from tests.conftest import run


def posture(rid: str) -> Posture:
    return Posture(robot_id=rid, k=1, t_s=0.1, x_m=1.0, y_m=1.0, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0)


def test_a_posture_naming_another_robot_is_refused_and_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t") as server, net.bus("t") as bus:
            bb = Blackboard(bus)
            for _ in range(50):  # a forged posture of R1 under R2's key, again and again
                bus.put(bus.keys.posture("R2"), posture("R1"))
            with pytest.raises(BlackboardError, match="id_mismatch"):
                await bb.put_acked(bus.keys.posture("R2"), posture("R1"))
            await bb.put_acked(bus.keys.posture("R1"), posture("R1"))  # the honest one is stored
            for _ in range(100):
                if server.counts["invalid"] >= 51:
                    break
                await asyncio.sleep(0.02)
            assert server.invalid_by_reason["id_mismatch"] == 51
            assert await bb.get(bus.keys.posture("R2")) is None
            got = await bb.get(bus.keys.posture("R1"))
            assert got is not None and got.v.robot_id == "R1"

    with caplog.at_level(logging.WARNING, logger="microfab.blackboard"):
        run(main(), 30)
    lines = [r for r in caplog.records if "dropped write" in r.getMessage()]
    assert len(lines) == 1, [r.getMessage() for r in lines]
