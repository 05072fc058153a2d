"""Dock reservations (agents/robot/docks.py) on the memory bus with the real blackboard server: one holder at a
time under compare-and-set, released on leaving, a vanished holder's claim taken over only after the grace (wall
time), a restarted robot adopts its claims, and the blackboard refuses a claim for someone else or a release of another
robot's claim."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path

import pytest

from agents.base import AgentContext, AgentSettings, SimClock
from agents.robot.docks import DockClaims
from blackboard.client import Blackboard
from blackboard.memory import memory_blackboard
from bus.memory import MemoryBus, MemoryNetwork
from bus.messages import Clock, DockClaim
from bus.session import BusSettings
from fabcore.errors import BlackboardError
from fabcore.scenario import Scenario, load_scenario
from tests.conftest import run

SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario(SCENARIO)


def _ctx(bus: MemoryBus, rid: str, scenario: Scenario) -> AgentContext:
    return AgentContext(settings=AgentSettings(kind="robot", agent_id=rid, bus=BusSettings(site="t")), bus=bus,
                        bb=Blackboard(bus, writer=f"robot-{rid}"), scenario=scenario, clock=SimClock(bus))


async def _tick(bus: MemoryBus, ctxs: list[AgentContext], t_s: float) -> None:
    bus.put(bus.keys.clock(), Clock(k=int(t_s * 10), t_s=t_s, mode="lockstep"))
    for _ in range(50):
        if all(c.clock.now_s >= t_s for c in ctxs):
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"the clock did not reach {t_s}")


def test_one_holder_at_a_time_released_on_leaving_and_taken_over_only_after_the_grace(paper: Scenario) -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t"), net.bus("t") as b1, net.bus("t") as b2, net.bus("t") as plant:
            c1, c2 = _ctx(b1, "R1", paper), _ctx(b2, "R2", paper)
            alive = {"R1", "R2"}
            is_alive: Callable[[str], bool] = alive.__contains__
            d1 = DockClaims(c1, "R1", alive=is_alive, grace_s=0.5)
            d2 = DockClaims(c2, "R2", alive=is_alive, grace_s=0.5)
            clocks = [asyncio.create_task(c.clock.run()) for c in (c1, c2)]
            try:
                await _tick(plant, [c1, c2], 1.0)
                # Both claim M2's dock at once: exactly one wins, the other is told who holds it.
                got = await asyncio.gather(d1.claim("M2", "T1"), d2.claim("M2", "T2"))
                assert sorted(got, key=str) == sorted([None, "R1" if got[1] == "R1" else "R2"], key=str)
                winner, loser = (d1, d2) if got[0] is None else (d2, d1)
                assert set(winner.held) == {"M2"} and loser.held == {}
                assert await winner.claim("M2", "T1") is None  # mine already: still mine
                # Released on leaving: the other may claim it now.
                await winner.release_all()
                assert winner.held == {}
                assert await loser.claim("M2", "T2") is None
                stored = await c1.bb.get(b1.keys.dock("M2"))
                assert stored is not None and stored.v.robot_id == loser.rid
                # The holder vanishes: its claim is not taken over before the grace (0.5 s here, wall time) ...
                alive.discard(loser.rid)
                assert await winner.claim("M2", "T3") == loser.rid
                await _tick(plant, [c1, c2], 10.0)  # simulated time does not count
                assert await winner.claim("M2", "T3") == loser.rid
                # ... and is after it.
                await asyncio.sleep(0.6)
                assert await winner.claim("M2", "T3") is None
                # The old holder comes back: its release is fenced off (it learns the claim is gone).
                alive.add(loser.rid)
                await loser.release("M2")
                stored = await c1.bb.get(b1.keys.dock("M2"))
                assert stored is not None and stored.v.robot_id == winner.rid
                # A restarted robot adopts the claims the blackboard says it holds.
                again = DockClaims(winner.ctx, winner.rid, alive=is_alive, grace_s=0.5)
                await again.adopt()
                assert set(again.held) == {"M2"}
            finally:
                for t in clocks:
                    t.cancel()

    run(main(), 30)


def test_the_blackboard_refuses_a_claim_for_another_robot_and_releasing_anothers_claim(paper: Scenario) -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t"), net.bus("t") as bus:
            k = bus.keys
            r1, r2 = Blackboard(bus, writer="robot-R1"), Blackboard(bus, writer="robot-R2")
            order = Blackboard(bus, writer="order-O1")
            with pytest.raises(BlackboardError, match="only claim a dock or a spot for itself"):
                await r2.put_acked(k.dock("M1"), DockClaim(place_id="M1", robot_id="R1", t_s=0.0), expect=None)
            v = await r1.put_acked(k.dock("M1"), DockClaim(place_id="M1", robot_id="R1", t_s=0.0), expect=None)
            with pytest.raises(BlackboardError, match="only release a dock or a spot it holds"):
                await r2.put_acked(k.dock("M1"), DockClaim(place_id="M1", robot_id=None, t_s=1.0), expect=v)
            with pytest.raises(BlackboardError, match="may not write"):  # only robots claim docks
                await order.put_acked(k.dock("M1"), DockClaim(place_id="M1", robot_id=None, t_s=1.0), expect=v)
            with pytest.raises(BlackboardError, match="id_mismatch"):  # a claim names the dock of its key
                await r1.put_acked(k.dock("M2"), DockClaim(place_id="M1", robot_id="R1", t_s=1.0), expect=None)
            await r1.put_acked(k.dock("M1"), DockClaim(place_id="M1", robot_id=None, t_s=1.0), expect=v)
            got = await r2.get(k.dock("M1"))
            assert got is not None and got.v.robot_id is None
            # A parking spot's reservation is held by the same rules.
            with pytest.raises(BlackboardError, match="only claim a dock or a spot for itself"):
                await r2.put_acked(k.spot("park-R1"), DockClaim(place_id="park-R1", robot_id="R1", t_s=0.0),
                                   expect=None)
            with pytest.raises(BlackboardError, match="id_mismatch"):
                await r1.put_acked(k.spot("hold-1-2"), DockClaim(place_id="park-R1", robot_id="R1", t_s=0.0),
                                   expect=None)

    run(main(), 30)


def test_two_robots_giving_way_at_once_never_reserve_the_same_spot(paper: Scenario) -> None:
    """Spots (``spot/<id>``) are claimed like docks: of two robots that claim one spot at the same moment one
    wins; the loser is told who holds it and goes for its next choice; the claims are apart from the docks'
    (a dock and a spot of the same id are two resources); a restarted robot adopts its spot claims."""
    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t"), net.bus("t") as b1, net.bus("t") as b2, net.bus("t") as plant:
            c1, c2 = _ctx(b1, "R1", paper), _ctx(b2, "R2", paper)
            alive = {"R1", "R2"}.__contains__
            s1 = DockClaims(c1, "R1", alive=alive, grace_s=0.5, kind="spot")
            s2 = DockClaims(c2, "R2", alive=alive, grace_s=0.5, kind="spot")
            d2 = DockClaims(c2, "R2", alive=alive, grace_s=0.5)
            clocks = [asyncio.create_task(c.clock.run()) for c in (c1, c2)]
            try:
                await _tick(plant, [c1, c2], 1.0)
                got = await asyncio.gather(s1.claim("hold-3-4", None), s2.claim("hold-3-4", None))
                assert got.count(None) == 1 and set(got) - {None} <= {"R1", "R2"}, got
                loser = s2 if got[0] is None else s1
                assert await loser.claim("hold-3-5", None) is None  # its next choice
                stored = await c1.bb.get(b1.keys.spot("hold-3-4"))
                assert stored is not None and stored.v.robot_id == ("R1" if got[0] is None else "R2")
                assert await c1.bb.get(b1.keys.dock("hold-3-4")) is None  # not a dock's reservation
                assert await d2.claim("M2", None) is None and set(d2.held) == {"M2"}
                again = DockClaims(loser.ctx, loser.rid, alive=alive, grace_s=0.5, kind="spot")
                await again.adopt()
                assert set(again.held) == set(loser.held)
            finally:
                for t in clocks:
                    t.cancel()

    run(main(), 30)
