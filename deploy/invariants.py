"""Invariants of a finished run, checked over the final blackboard (cf. Jepsen's checkers).

Requires: the scenario, the final task records and order states (from the blackboard, a run directory or
an in-process run). Provides ``check_run``: the list of violated invariants, each a sentence naming the
record (empty: all hold):

- every order of the scenario is done;
- every task ended done (process) or delivered (transport);
- one holder per award: between one award of a transport and the next, only the robot it was awarded to
  picks the part up or delivers it, and the delivery is by the robot that picked it up under the same
  award (a part on a robot that was replaced is written off; its late writes must have been fenced);
- every process step went to a machine that offers it;
- each task record's history runs forward in simulated time;
- each part's transports chain: a transport starts where the part was (its input station or the machine
  of the previous step) and the last one ends at the order's output station.

``check_dock_claims`` checks the robots' dock and spot reservations over a run's events (agents/robot/docks.py):
a dock (a parking or holding spot) is claimed only while free or by its holder — a claim is taken from another
robot only as a takeover (its holder out of sight) — and released only by its holder.
"""

from __future__ import annotations

import itertools
from collections import defaultdict
from collections.abc import Iterable, Mapping

from bus.messages import AgentEvent, OrderState, TaskRecord
from fabcore.scenario import Scenario


def check_run(scenario: Scenario, tasks: Mapping[str, TaskRecord], orders: Mapping[str, OrderState]) -> list[str]:
    bad: list[str] = []
    for o in scenario.orders:
        st = orders.get(o.id)
        if st is None:
            bad.append(f"order {o.id}: no state on the blackboard")
        elif st.status != "done":
            bad.append(f"order {o.id}: {st.status} ({st.reason})")
    by_part: dict[tuple[str, int], list[TaskRecord]] = defaultdict(list)
    for tid, t in sorted(tasks.items()):
        final = "done" if t.kind == "process" else "delivered"
        if t.status != final:
            bad.append(f"task {tid}: ended {t.status}, not {final} ({t.reason})")
        times = [h[0] for h in t.history]
        if any(b < a for a, b in itertools.pairwise(times)):
            bad.append(f"task {tid}: history goes back in time: {times}")
        if t.kind == "transport":
            bad.extend(_one_holder_per_award(t))
            by_part[(t.order_id, t.part)].append(t)
        elif t.assignee is not None and t.step is not None:
            caps = scenario.machine(t.assignee).capabilities if t.assignee in {m.id for m in scenario.machines} else {}
            if t.step not in caps:
                bad.append(f"task {tid}: step {t.step} given to {t.assignee}, which does not offer it")
    for o in scenario.orders:
        for part in range(o.quantity):
            moves = sorted(by_part.get((o.id, part), []), key=lambda t: t.history[0][0] if t.history else 0.0)
            if not moves:
                continue
            where = o.input_of(part)
            for t in moves:
                if t.source != where:
                    bad.append(f"task {t.task_id}: picks part {o.id}/{part} up at {t.source}, but it was at {where}")
                where = t.target or where
            if orders.get(o.id) is not None and orders[o.id].status == "done" and where != o.output:
                bad.append(f"order {o.id} part {part}: last transport ends at {where}, not the output {o.output}")
    return bad


def _one_holder_per_award(t: TaskRecord) -> list[str]:
    bad = []
    holder: str | None = None
    picked_by: str | None = None
    for t_s, st, who in t.history:
        if st == "awarded":
            holder, picked_by = who, None
        elif st == "open":
            holder, picked_by = None, None
        elif st in ("picked_up", "delivered"):
            if who != holder:
                bad.append(f"task {t.task_id}: {st} by {who} at t={t_s:.1f} s while awarded to {holder}")
            if st == "picked_up":
                picked_by = who
            elif picked_by != who:
                bad.append(f"task {t.task_id}: delivered by {who} at t={t_s:.1f} s, picked up by {picked_by}")
    return bad


_CLAIM_EVENT_ORDER = {f"{kind}_{what}": rank for kind in ("dock", "spot")
                      for what, rank in (("released", 0), ("taken_over", 1), ("claimed", 1))}


def _version_time(e: AgentEvent) -> int:
    """The time part of the blackboard version an event's write got (``<ntp64>/<id>``), 0 if it names none."""
    v = e.detail.get("version")
    head = v.split("/", 1)[0] if isinstance(v, str) else ""
    return int(head) if head.isdigit() else 0


def check_dock_claims(events: Iterable[AgentEvent]) -> list[str]:
    """Violations of one holder per dock (and per parking or holding spot) over the robots' ``dock_*`` and
    ``spot_*`` events, in simulated time; at one instant in the order the blackboard committed the writes (the
    versions the events name), else a release before a claim — whatever order the events arrived in. (A robot
    claims and gives back a dock within one instant when its plan then fails: the clock is held while it plans.)"""
    claim_events = [e for e in events if e.what in _CLAIM_EVENT_ORDER]
    ordered = sorted(enumerate(claim_events),
                     key=lambda ie: (ie[1].t_s, _version_time(ie[1]), _CLAIM_EVENT_ORDER[ie[1].what], ie[0]))
    holder: dict[tuple[str, str], str | None] = {}
    bad: list[str] = []
    for _, e in ordered:
        kind, what = e.what.split("_", 1)
        place, robot = str(e.detail.get("place_id")), str(e.detail.get("robot_id"))
        name = f"{place}'s dock" if kind == "dock" else f"spot {place}"
        held = holder.get((kind, place))
        if what == "claimed" and held not in (None, robot):
            bad.append(f"{name} claimed by {robot} at t={e.t_s:.1f} s while {held} held it")
        if what == "released":
            if held != robot:
                bad.append(f"{name} released by {robot} at t={e.t_s:.1f} s, but {held} held it")
            holder[(kind, place)] = None
        else:
            holder[(kind, place)] = robot
    return bad
