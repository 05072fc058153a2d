"""The plant process: the MuJoCo plant on the bus — the only writer of postures and the clock.

Requires: a bus (any ``bus.protocol.MessageBus``) and a scenario (the one ``--scenario FILE`` loaded, or
the blackboard's ``scenario`` key: ``blackboard.scenario.load_scenario_for_process``, the loader the
agents share).
Provides, every control period (tick ``k``): ``robot/<id>/posture`` for each robot (the
paper's "global localisation system"), then ``clock`` (k, t); consumes ``robot/<id>/cmd``
(v, ω clipped by the plant to the robot's limits; pallet attach/detach); publishes contacts
on ``events/plant`` (safety violations) and robots dropped from the lock-step wait.

Time (DESIGN.md, "Time"):

- **lock-step**: tick k → k+1 only after every *participating* robot sent its command for
  k. A robot participates from its first active command until it sends ``active=False`` (then it is
  braked to a stop within its a_x and ω̇ limits), its liveliness token vanishes, or it stays silent for
  ``lockstep_timeout_s`` (then it is dropped, reported, braked the same way, and rejoins with its next
  command). A plant that sees no other agent's liveliness token on the bus (its router paused or gone, its
  link down: it is the one cut off, not the robots) drops no one and holds the clock until it sees the cell
  again — simulated time does not run while nobody can act on it. ``max_rtf`` caps the pace
  (simulated seconds per wall second) so that wall-clock work — auctions, a machine's
  bookkeeping — keeps a sensible share of simulated time when no robot holds the clock.
- **real-time**: paced to the wall clock; a late command keeps the previous one.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

from blackboard.client import Blackboard
from blackboard.scenario import ScenarioSource, load_scenario_for_process
from bus.bridge import Bus
from bus.keys import alarm_due_s, is_turn, joining, pallet_hold
from bus.messages import AgentEvent, Clock, ContactEvent, Posture, RobotCmd, RobotDropped, Turn
from bus.periodic import Changed, poll_until
from bus.protocol import MessageBus
from bus.samples import Received
from bus.session import BusSettings
from fabcore.errors import BlackboardUnavailable, BusError, PlantError
from fabcore.scenario import Scenario
from plant.sim import Contact, PlantSim

if TYPE_CHECKING:
    from plant.render import Recorder

log = logging.getLogger("microfab.plant")

Mode = Literal["lockstep", "realtime"]

SCENARIO_TIMEOUT_S = 30.0
SEEN_HOLDS_KEPT = 4096  # hold keys remembered as seen (each acquisition has a key of its own)
GATE_POLL_S = 0.05  # lock-step: how often a tick still waiting looks for overdue robots
TURN_REGRANT_S = 0.5  # wall time after which a grant still not taken is sent again (a sample may be lost)
HOLD_MAX_S = 15.0  # wall time a hold (an agent's negotiation) may stop the lock-step clock at most
PAUSE_S = 0.5  # the lock-step wait not polled for this long: the plant itself was paused, not the robots
RESUME_WAIT_S = 5.0  # how long a starting plant waits for a blackboard to resume from
CUT_OFF_PROBE_S = 0.25  # lock-step: how often the plant checks that it still sees another agent on the bus
PROBE_TIMEOUT_S = 0.5  # how long one such check waits for the liveliness answer (a paused router never answers)
CUT_OFF_REPORT_S = 1.0  # a cut-off this long is logged as a warning (shorter ones are slow answers under load)
PROBE_ASKS = 3  # a prompt answer that shows no other agent is asked again, up to this many times in all


class _RecentKeys:
    """The last ``size`` keys added, for membership tests (a bounded memory: hold keys are unique per acquisition,
    and a command names one it declared just before)."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._keys: dict[str, None] = {}

    def add(self, key: str) -> None:
        self._keys.pop(key, None)
        self._keys[key] = None
        if len(self._keys) > self._size:
            del self._keys[next(iter(self._keys))]

    def __contains__(self, key: object) -> bool:
        return key in self._keys


class PlantBody(Protocol):
    """What the node uses of a plant body: ``plant.sim.PlantSim`` (MuJoCo) and
    ``plant.kinematic.KinematicSim`` (in-process tier) both provide it."""

    @property
    def robot_ids(self) -> tuple[str, ...]: ...

    @property
    def time_s(self) -> float: ...

    def set_command(self, robot_id: str, v_mps: float, omega_radps: float) -> None: ...

    def step_for(self, duration_s: float) -> list[Contact]: ...

    def postures(self, *, k: int = 0) -> dict[str, Posture]: ...

    def attach_pallet(self, robot_id: str) -> None: ...

    def detach_pallet(self, robot_id: str) -> None: ...

    def carrying(self, robot_id: str) -> bool: ...

    def restore(self, postures: Mapping[str, Posture], t_s: float) -> None: ...


@dataclass(frozen=True, kw_only=True)
class PlantNodeSettings:
    """``scenario``: the scenario the CLI loaded (or a file, or None: the blackboard's, waited for up to
    ``scenario_timeout_s``)."""

    bus: BusSettings
    scenario: ScenarioSource = None
    scenario_timeout_s: float = SCENARIO_TIMEOUT_S
    mode: Mode = "lockstep"
    max_rtf: float | None = 20.0
    max_sim_s: float | None = None
    record: Path | None = None
    record_fps: float = 10.0
    plant_id: str = "plant"
    # Lock-step: start the clock only once every agent of the scenario (machines, robots, orders) is alive, waiting
    # at most ``wait_for_agents_s`` (None: ``default_agent_wait_s``); simulated time and the makespan count from there.
    wait_for_agents: bool = False
    wait_for_agents_s: float | None = None
    resume: bool = True  # go on from the blackboard's stored postures, if it holds this run's (see PlantNode.resume)


@dataclass
class TickGate:
    """Who the lock-step clock waits for, and whether tick ``k`` may advance. Pure: no bus, no loop.

    ``clock`` is injectable so the timeout logic is testable without waiting.
    """

    timeout_s: float
    clock: Callable[[], float] = time.monotonic
    participants: set[str] = field(default_factory=set)
    latest: dict[str, RobotCmd] = field(default_factory=dict)
    answered: set[str] = field(default_factory=set)
    _last_heard: dict[str, float] = field(default_factory=dict)
    _dropped: set[str] = field(default_factory=set)  # dropped (silent), not heard since

    def offer(self, cmd: RobotCmd, k_now: int) -> None:
        rid = cmd.robot_id
        self._last_heard[rid] = self.clock()
        if not cmd.active:
            self.participants.discard(rid)
            self.answered.discard(rid)
            self.latest[rid] = cmd
            return
        prev = self.latest.get(rid)
        if prev is not None and prev.active and prev.k == cmd.k and cmd.k == k_now and rid in self.answered:
            return  # a duplicate for this tick: the first command of a tick is the one applied
        if cmd.k >= k_now:
            # Only a command for this tick (or a later one) drives the robot. A command for a tick already past
            # answers an old posture (it came late: a robot joining or rejoining after a drop, a burst after a
            # router pause): the robot is counted in from the next tick but not driven by it (a dropped robot
            # keeps braking until it answers a current posture).
            self.latest[rid] = cmd
        if rid not in self.participants:
            self.participants.add(rid)
            if cmd.k >= k_now or rid in self._dropped:
                # Its command answers this tick; or it is a dropped robot coming back (answering postures from
                # before the drop): it does not hold up the tick it rejoined in.
                self.answered.add(rid)
            # else: a robot starting a leg whose join (standing still, for a tick just past) came in after that
            # tick was stepped without it — the same standing still either way; it is waited for from this
            # tick on, so its first moving command is applied at the same tick however late the join arrived.
            self._dropped.discard(rid)
        elif cmd.k >= k_now:
            self.answered.add(rid)

    def expect(self, rid: str, k0: int) -> None:
        """Robot ``rid`` joins at tick ``k0`` (its join hold, ``Keys.join_hold``): waited for from now on, unless its
        join command (or a later one) is in already. The previous leg's leave can be for ``k0`` itself (the clock
        held from that leg's end to this one's start): only a leave for a later tick means this leg is over."""
        last = self.latest.get(rid)
        if rid in self.participants or (last is not None and (last.k > k0 or (last.active and last.k == k0))):
            return
        self.participants.add(rid)
        self._dropped.discard(rid)
        self._last_heard[rid] = self.clock()

    def ready(self) -> bool:
        return self.participants <= self.answered

    def waiting_for(self) -> list[str]:
        return sorted(self.participants - self.answered)

    def overdue(self, since_tick_start_s: float) -> list[str]:
        """Participants that have not answered and were last heard more than ``timeout_s`` ago."""
        now = self.clock()
        return [r for r in self.waiting_for()
                if now - max(self._last_heard.get(r, 0.0), since_tick_start_s) > self.timeout_s]

    def drop(self, robot_id: str) -> None:
        self.participants.discard(robot_id)
        self.answered.discard(robot_id)
        self._dropped.add(robot_id)

    def next_tick(self) -> None:
        self.answered.clear()


class PlantNode:
    def __init__(self, bus: MessageBus, sim: PlantBody, scenario: Scenario, *, settings: PlantNodeSettings) -> None:
        self.bus = bus
        self.sim = sim
        self.scenario = scenario
        self.settings = settings
        self.keys = bus.keys
        self.gate = TickGate(timeout_s=scenario.plant.lockstep_timeout_s)
        self.k = 0
        self._wake = Changed()
        self._robot_ids = set(sim.robot_ids)
        self._pallet_pending: dict[str, str] = {}
        self._seen_holds = _RecentKeys(SEEN_HOLDS_KEPT)  # hold keys seen appear or vanish lately
        self._awaited: dict[str, float] = {}  # hold key named by a command, not seen yet -> since (wall)
        self._braking: set[str] = set()  # dropped robots the plant brings to a stop within their limits
        self._stale_holds: set[str] = set()
        self.holds: dict[str, float] = {}  # live hold tokens (agents negotiating) -> when first seen (wall)
        self.alarms: dict[str, float] = {}  # live alarm tokens (agents sleeping on simulated time) -> due (sim s)
        self._alarm_due_since: dict[str, float] = {}  # alarm -> when first seen due (wall)
        self._granted: dict[str, float] = {}  # turn request -> when first granted (wall; its staleness counts from)
        self._grant_sent: tuple[str, float] | None = None  # the last grant sent and when (wall)
        self._holds_gone: set[str] | None = None  # holds seen vanishing while the clock loop asks which are alive
        self.contacts = 0
        self.cut_off_since: float | None = None  # wall time since the plant sees no other agent (None: it does)
        self._clock_started = asyncio.Event()
        self._cmd_sub = bus.subscribe(self.keys.all_robots("cmd"), mode="fifo")
        self._holds_watch = bus.watch_alive(self.keys.all_holds())

    # --- inputs ---------------------------------------------------------------------
    async def _consume_cmds(self) -> None:
        async for r in self._cmd_sub:
            self._offer_cmd(r)

    def _offer_cmd(self, r: Received[RobotCmd]) -> None:
        cmd = r.v
        if cmd.robot_id not in self._robot_ids or r.key != self.keys.cmd(cmd.robot_id):
            log.warning("ignored command on %s for robot %r: not a robot of this scenario or wrong key",
                        r.key, cmd.robot_id)
            return
        if cmd.pallet != "keep":
            self._pallet_pending[cmd.robot_id] = cmd.pallet
        if cmd.after_hold is not None and cmd.after_hold not in self._seen_holds and cmd.k >= self.k:
            if cmd.after_hold.startswith(self.keys.hold("robot", cmd.robot_id, "x")[:-1]):
                self._awaited.setdefault(cmd.after_hold, time.monotonic())
            else:
                log.warning("ignored after_hold %r of robot %s's command: not one of its holds", cmd.after_hold,
                            cmd.robot_id)
        self.gate.offer(cmd, self.k)
        self._wake.notify()

    def _take_arrived(self) -> None:
        """Every command and every hold change that has arrived, before the plant decides on a tick. A robot's
        commands and its holds (liveliness tokens) come through different queues of this loop: a leg's join
        must not be seen after the hold it releases (the tick would be stepped without the robot), nor a leg's
        end before the hold that bridges it to what the robot does next (a tick would slip in between)."""
        while (h := self._holds_watch.pop_nowait()) is not None:
            self._note_hold(*h)
        while (r := self._cmd_sub.pop_nowait()) is not None:
            self._offer_cmd(r)

    async def _watch_holds(self) -> None:
        async for key, alive in self._holds_watch:
            self._note_hold(key, alive)

    def _note_hold(self, key: str, alive: bool) -> None:
        due = alarm_due_s(key)
        self._seen_holds.add(key)
        self._awaited.pop(key, None)
        if alive and (pallet := pallet_hold(key)) is not None and pallet[0] in self._robot_ids:
            self._pallet_pending[pallet[0]] = pallet[1]  # done in the next step (the hold keeps it from before)
        if alive and (join := joining(key)) is not None and join[0] in self._robot_ids:
            self.gate.expect(*join)
        if alive:
            if due is None:
                self.holds.setdefault(key, time.monotonic())
            else:
                self.alarms[key] = due
        else:
            if self._holds_gone is not None:
                self._holds_gone.add(key)
            self.holds.pop(key, None)
            self.alarms.pop(key, None)
            self._alarm_due_since.pop(key, None)
            self._granted.pop(key, None)
            if self._grant_sent is not None and self._grant_sent[0] == key:
                self._grant_sent = None  # the same request again (the next attempt) is granted at once
        self._wake.notify()

    def _active_holds(self) -> list[str]:
        """The holds the clock waits for, and the alarms that are due (simulated time reached theirs; the sleeper
        has yet to wake): one older than ``HOLD_MAX_S`` (wall; an alarm counted from when it fell due) is stale —
        logged once, then no longer waited for (a stuck holder must not freeze the cell; a dead one's token
        vanishes by itself). A turn request counts from when it was granted (waiting for its turn is not
        holding on)."""
        now = time.monotonic()
        t_s = self.sim.time_s
        held = [(key, self._granted.get(key, now) if is_turn(key) else since) for key, since in self.holds.items()]
        held += list(self._awaited.items())  # named by a command, not seen yet (``RobotCmd.after_hold``)
        held += [(key, self._alarm_due_since.setdefault(key, now)) for key, due in self.alarms.items() if t_s >= due]
        active = []
        for key, since in held:
            if now - since < HOLD_MAX_S:
                active.append(key)
            elif key not in self._stale_holds:
                self._stale_holds.add(key)
                log.warning("tick %d: %s has held the clock for %.0f s; no longer waiting for it", self.k, key,
                            HOLD_MAX_S)
                self._awaited.pop(key, None)
        return active

    async def _wait_for_holds(self) -> None:
        """Lock-step: while an agent holds the clock (a negotiation, a write the cell waits for, a robot
        planning its leg), no tick."""
        if not self._active_holds():
            return

        async def released() -> bool | None:
            active = self._active_holds()
            if not active:
                return True
            self._grant_turn(active)
            return None

        await poll_until(released, interval_s=GATE_POLL_S, timeout_s=None, what="the agents' holds", wake=self._wake)

    def _grant_turn(self, active: list[str]) -> None:
        """Every hold the clock waits for is a turn request (``Keys.turn_request``): the cell is quiet, and the
        first request in key order may go on (``Turn``); sent again every ``TURN_REGRANT_S`` while pending."""
        if not all(is_turn(key) for key in active):
            return
        first = min(active)
        now = time.monotonic()
        self._granted.setdefault(first, now)
        if self._grant_sent is not None and self._grant_sent[0] == first and now - self._grant_sent[1] < TURN_REGRANT_S:
            return
        self._grant_sent = (first, now)
        self.bus.put(self.keys.turn(), Turn(k=self.k, request=first))

    async def _watch_robots(self) -> None:
        async for key, alive in self.bus.watch_alive(self.keys.all_alive("robot")):
            rid = key.rsplit("/", 1)[-1]
            if not alive and rid in self.gate.participants:
                if await self._cut_off():
                    # Every token vanishes for a plant that lost its router: the robots are not gone, the plant is
                    # cut off. A robot that really died stays silent once the plant sees the cell again, and the
                    # lock-step timeout drops it then.
                    continue
                self._drop(rid, "liveliness token lost")

    # --- cut off --------------------------------------------------------------------
    async def _sees_cell(self) -> bool:
        """Whether this plant sees any other agent's liveliness token. A bus always shows a session its own token
        (zenoh answers it locally), so a plant that sees only its own is cut off: its router paused or gone, its
        link down."""
        own = self.keys.alive("plant", self.settings.plant_id)
        for ask in range(1, PROBE_ASKS + 1):
            asked = time.monotonic()
            try:
                seen = await self.bus.alive(self.keys.all_alive(), timeout_s=PROBE_TIMEOUT_S)
            except BusError as err:
                log.debug("liveliness check failed: %s", err)
                return False
            if seen - {own}:
                return True
            # A liveliness query through a router can finish promptly with part of the tokens alive, at times
            # only the session's own (measured on cell.toml: 187 of 1,000 answers short of the 24 tokens). An
            # answer that came back before its timeout is asked again; a paused router lets every ask time out.
            if time.monotonic() - asked >= 0.9 * PROBE_TIMEOUT_S:
                break
            log.debug("liveliness answer %d of %d showed no other agent: asking again", ask, PROBE_ASKS)
        return False

    async def _cut_off(self) -> bool:
        """Check (lock-step only) whether the plant is cut off; log and record the change either way. Real time
        does not stop: there a silent robot is dropped and braked whoever is cut off."""
        if self.settings.mode != "lockstep":
            return False
        sees = await self._sees_cell()
        now = time.monotonic()
        if not sees and self.cut_off_since is None:
            self.cut_off_since = now
            # INFO: on a loaded machine a liveliness answer can take longer than PROBE_TIMEOUT_S, and the hold then
            # lasts one probe (harmless in lock-step); a real outage is reported at WARNING when it ends.
            log.info("tick %d: the plant sees no other agent on the bus (router unreachable or link down): the "
                     "clock holds and no robot is dropped until it sees the cell again", self.k)
        elif sees and self.cut_off_since is not None:
            held_s = now - self.cut_off_since
            self.cut_off_since = None
            log.log(logging.WARNING if held_s >= CUT_OFF_REPORT_S else logging.INFO,
                    "tick %d: the plant saw no other agent for %.1f s (the clock held); it sees the cell again",
                    self.k, held_s)
            self.bus.put(self.keys.events("plant"), AgentEvent(
                source="plant", t_s=self.sim.time_s, what="plant_cut_off",
                detail={"k": self.k, "held_wall_s": round(held_s, 3)}), block=True)
            # This tick's postures once more: a robot may have missed its posture, or its answer may have been
            # lost on the way (a robot repeats the answer it gave; TickGate keeps the first). Not the clock: its
            # readers see each tick once.
            self.publish(clock=False)
            self._wake.notify()
        return not sees

    async def _watch_cut_off(self) -> None:
        """Lock-step: look every ``CUT_OFF_PROBE_S`` whether the plant still sees the cell (the clock loop holds
        while it does not)."""
        if self.settings.mode != "lockstep":
            return
        await self._clock_started.wait()  # before, the other agents may simply not be up yet
        while True:
            if await self._cut_off():
                self._wake.notify()
            await asyncio.sleep(CUT_OFF_PROBE_S)

    async def _wait_while_cut_off(self) -> bool:
        """Lock-step: no tick while the plant is cut off. Returns whether it waited."""
        if self.cut_off_since is None:
            return False

        async def seen() -> bool | None:
            return True if self.cut_off_since is None else None

        await poll_until(seen, interval_s=CUT_OFF_PROBE_S, timeout_s=None, what="the cell (the plant is cut off)",
                         wake=self._wake)
        return True

    def _drop(self, rid: str, reason: str) -> None:
        self.gate.drop(rid)
        mine = self.keys.hold("robot", rid, "x")[:-1]
        for key in [k for k in self._awaited if k.startswith(mine)]:
            del self._awaited[key]
        self._braking.add(rid)  # a controlled stop at the robot's a_x / ω̇ limits (``_brake``), not a jolt
        self.gate.latest.pop(rid, None)
        log.warning("robot %s dropped from the lock-step wait at k=%d: %s", rid, self.k, reason)
        self.bus.put(self.keys.events("plant"),
                     RobotDropped(robot_id=rid, t_s=self.sim.time_s, reason=reason), block=True)
        self._wake.notify()

    # --- outputs --------------------------------------------------------------------
    def publish(self, *, clock: bool = True) -> None:
        """This tick's postures, then (``clock``) the clock. Lock-step: every posture is a tick a robot must
        answer, so none may be dropped under congestion. Real-time: the latest value wins."""
        block = self.settings.mode == "lockstep"
        t = self.sim.time_s
        for rid, p in self.sim.postures().items():
            self.bus.put(self.keys.posture(rid), Posture(
                robot_id=rid, k=self.k, t_s=t, x_m=p.x_m, y_m=p.y_m, yaw_rad=p.yaw_rad, v_mps=p.v_mps,
                omega_radps=p.omega_radps, carrying=self.sim.carrying(rid)), block=block)
        if clock:
            self.bus.put(self.keys.clock(), Clock(k=self.k, t_s=t, mode=self.settings.mode,
                                                  waiting_for=sorted(self.gate.participants)), block=block)

    def _brake(self, rid: str, dt_s: float) -> None:
        """One tick of a controlled stop: the command moves towards standstill by a_x·dt and ω̇·dt."""
        lim = self.scenario.robot(rid).limits
        p = self.sim.postures()[rid]

        def toward_zero(x: float, step: float) -> float:
            return 0.0 if abs(x) <= step else x - step * (1.0 if x > 0 else -1.0)

        v = toward_zero(p.v_mps, lim.a_x_max_mps2 * dt_s)
        w = toward_zero(p.omega_radps, lim.omega_dot_max_radps2 * dt_s)
        self.sim.set_command(rid, v, w)
        if v == 0.0 and w == 0.0:
            self._braking.discard(rid)

    def _apply_commands(self) -> None:
        for rid, cmd in self.gate.latest.items():
            self._braking.discard(rid)  # commanded again: the robot is in charge
            if cmd.active:
                self.sim.set_command(rid, cmd.v_mps, cmd.omega_radps)
            else:
                # Leaving the wait set means "stand still": reached within the robot's limits, as for a dropped
                # robot — a robot that leaves while moving (its leg cancelled, its process shutting down) must not
                # stop dead in front of one following it at δ (CI seed 749999: a contact 0.6 s after a kill).
                self._braking.add(rid)
        for rid in sorted(self._braking):
            self._brake(rid, self.scenario.plant.control_period_s)
        for rid, action in self._pallet_pending.items():
            if action == "attach" and not self.sim.carrying(rid):
                self.sim.attach_pallet(rid)
            elif action == "detach" and self.sim.carrying(rid):
                self.sim.detach_pallet(rid)
        self._pallet_pending.clear()

    def _step(self) -> None:
        self._apply_commands()
        for c in self.sim.step_for(self.scenario.plant.control_period_s):
            self.contacts += 1
            log.warning("contact %s-%s at t=%.2f s (%.2f, %.2f)", c.a, c.b, c.t_s, *c.pos_m)
            self.bus.put(self.keys.events("plant"),
                         ContactEvent(a=c.a, b=c.b, t_s=c.t_s, x_m=c.pos_m[0], y_m=c.pos_m[1]), block=True)
        self.k += 1
        self.gate.next_tick()

    # --- crash-only -----------------------------------------------------------------
    async def resume(self, *, wait_s: float = RESUME_WAIT_S) -> bool:
        """A plant (re)started on a blackboard holding this run's postures goes on from them: each robot where
        its last stored posture says (at rest, carrying or not), the tick and simulated time of the newest one.
        A blackboard that does not answer within ``wait_s`` (wall time: a process start) or holds no posture
        past tick 0: a fresh start. Returns whether it resumed."""
        bb = Blackboard(self.bus)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                stored = await bb.get_many(self.keys.all_robots("posture"))
                break
            except BlackboardUnavailable as err:
                if time.monotonic() >= deadline:
                    log.warning("no blackboard to resume from (%s): starting fresh", err)
                    return False
                await asyncio.sleep(0.5)
        postures = {r.v.robot_id: r.v for key, r in stored.items()
                    if r.v.robot_id in self._robot_ids and key == self.keys.posture(r.v.robot_id)}
        if not postures or max(p.k for p in postures.values()) == 0:
            return False
        newest = max(postures.values(), key=lambda p: p.k)
        self.sim.restore(postures, newest.t_s)
        self.k = newest.k
        # The robots that were moving drove in the lock-step: the next tick waits for their commands again (they
        # answered this one to the plant that died).
        for rid, p in postures.items():
            if abs(p.v_mps) > 1e-3 or abs(p.omega_radps) > 1e-3:
                self.gate.participants.add(rid)
                self.gate.answered.add(rid)
        log.warning("resuming the run at k=%d (t=%.2f s) from %d stored postures", self.k, newest.t_s, len(postures))
        self.bus.put(self.keys.events("plant"), AgentEvent(
            source="plant", t_s=newest.t_s, what="plant_resumed",
            detail={"k": self.k, "robots": sorted(postures), "carrying": sorted(r for r, p in postures.items()
                                                                              if p.carrying)}), block=True)
        return True

    # --- the clock ------------------------------------------------------------------
    async def run(self) -> None:
        dt = self.scenario.plant.control_period_s
        recorder: Recorder | None = None
        if self.settings.record is not None:
            from plant.render import Recorder

            if not isinstance(self.sim, PlantSim):
                raise PlantError(f"recording a video needs the MuJoCo plant, not {type(self.sim).__name__}")
            recorder = Recorder(self.sim, self.settings.record, self.settings.record_fps)
        if self.settings.resume:
            await self.resume()
        self.bus.declare_token(self.keys.alive("plant", self.settings.plant_id))
        log.info("plant up: %d robots, %s, tick %.3f s", len(self._robot_ids), self.settings.mode, dt)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._consume_cmds())
                tg.create_task(self._watch_robots())
                tg.create_task(self._watch_holds())
                tg.create_task(self._watch_cut_off())
                await self._clock_loop(dt, recorder)
                raise _Finished
        except* _Finished:
            pass
        finally:
            if recorder is not None:
                recorder.close()

    async def _clock_loop(self, dt: float, recorder: Recorder | None) -> None:
        if self.settings.wait_for_agents:
            # Simulated time starts when every agent of the scenario is up (their liveliness tokens): no dead time
            # while processes start is counted in the makespan, and no order is released before it can bid.
            tokens = agent_tokens(self.bus, self.scenario)
            wait_s = self.settings.wait_for_agents_s
            if wait_s is None:
                wait_s = default_agent_wait_s(self.scenario)
            await self.bus.wait_alive(tokens, timeout_s=wait_s)
            log.info("all %d agents are up: the clock starts", len(tokens))
            # The holds the agents took before their tokens (an order catching up) count from the first tick,
            # whether or not the watch has replayed them yet.
            self._holds_gone = set()
            alive = await self.bus.alive(self.keys.all_holds())
            for key in alive - self._holds_gone:
                self._note_hold(key, True)
            self._holds_gone = None
        wall0 = time.monotonic()
        t0 = self.sim.time_s
        self._clock_started.set()
        self.publish()
        while self.settings.max_sim_s is None or self.sim.time_s < self.settings.max_sim_s:
            if self.settings.mode == "lockstep":
                if await self._wait_while_cut_off():
                    # The hold is not time the pace cap owes: no burst of ticks to catch up on it.
                    wall0, t0 = time.monotonic(), self.sim.time_s
                tick_start = time.monotonic()
                while True:  # until, with everything that has arrived taken in, nobody holds and all answered
                    self._take_arrived()
                    if self._active_holds():
                        await self._wait_for_holds()
                        tick_start = time.monotonic()  # a hold is no robot's delay
                    elif not self.gate.ready():
                        await self._wait_for_commands(tick_start=tick_start)
                    else:
                        break
                if await self._wait_while_cut_off():  # cut off while it waited for commands: hold before the step
                    wall0, t0 = time.monotonic(), self.sim.time_s
            self._step()
            if recorder is not None:
                recorder.maybe_capture()
            self.publish()
            rtf = 1.0 if self.settings.mode == "realtime" else self.settings.max_rtf
            if rtf:
                ahead = (self.sim.time_s - t0) / rtf - (time.monotonic() - wall0)
                if ahead > 0:
                    await asyncio.sleep(ahead)
                elif self.settings.mode == "lockstep":
                    await asyncio.sleep(0)
            else:
                await asyncio.sleep(0)

    async def _wait_for_commands(self, *, tick_start: float) -> None:
        """Lock-step: until every participant commanded this tick, dropping those overdue; woken by each
        command and drop, and every ``GATE_POLL_S`` to look for overdue robots."""

        last_poll = [time.monotonic()]
        start = [tick_start]

        async def ready() -> bool | None:
            now = time.monotonic()
            if now - last_poll[0] > PAUSE_S:
                # This process itself was paused (SIGSTOP) or starved: the robots were not late, the plant was.
                start[0] += now - last_poll[0]
            last_poll[0] = now
            if self.cut_off_since is not None:
                start[0] = now  # time the plant cannot hear anyone is no robot's delay
            overdue = self.gate.overdue(start[0])
            if overdue and await self._cut_off():
                start[0] = time.monotonic()  # not late: the plant cannot hear them (counted again once it can)
                return None
            for rid in overdue:
                last = self.gate.latest.get(rid)
                self._drop(rid, f"no command for tick {self.k} within {self.gate.timeout_s} s "
                                f"(last command was for tick {last.k if last else 'none'})")
            return True if self.gate.ready() else None

        await poll_until(ready, interval_s=GATE_POLL_S, timeout_s=None, what=f"the commands for tick {self.k}",
                         wake=self._wake)


def agent_tokens(bus: MessageBus, scenario: Scenario) -> list[str]:
    """The liveliness keys of every agent of the scenario: machines, robots and orders."""
    k = bus.keys
    return ([k.alive("machine", m.id) for m in scenario.machines] + [k.alive("robot", r.id) for r in scenario.robots]
            + [k.alive("order", o.id) for o in scenario.orders])


def default_agent_wait_s(scenario: Scenario) -> float:
    """How long the plant waits for the agents by default: a minute plus 5 s per agent (they start on few cores)."""
    return 60.0 + 5.0 * (len(scenario.machines) + len(scenario.robots) + len(scenario.orders))


class _Finished(Exception):
    """Raised inside the task group to end its sibling tasks when the clock loop is done."""


async def serve_plant(settings: PlantNodeSettings) -> int:
    async with Bus.open(settings.bus) as bus:
        scenario = await load_scenario_for_process(bus, settings.scenario, timeout_s=settings.scenario_timeout_s)
        sim = PlantSim(scenario)  # PlantError: the scene cannot be built
        await PlantNode(bus, sim, scenario, settings=settings).run()
    return 0
