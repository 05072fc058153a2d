"""The microfab error tree. Every error a component raises on purpose is one of these.

    MicrofabError
    ├── ScenarioError            invalid scenario file (names the file and the field)
    ├── BusError                 zenoh session, key or transport problem
    │   ├── KeyExprError         a malformed key expression, a key outside the site, or a wildcard where
    │   │                        a concrete key is needed
    │   ├── PayloadError         a payload that fails validation (names the key and the reason)
    │   ├── BusTimeout           a query or acknowledged write that got no answer in time
    │   └── BusClosed            a put, query or declaration on a bus that was closed
    ├── BlackboardError          the storage refused or could not commit a write
    │   ├── StaleWrite           a compare-and-set write whose expected version is no longer the stored
    │   │                        one (fencing: someone wrote the record since it was read)
    │   └── BlackboardUnavailable  no blackboard answered a read in time (not the same as "absent")
    ├── IllegalTransition        a task record asked to move to a status its lifecycle does not allow
    ├── PlantError               the MuJoCo plant could not be built or stepped
    ├── PlanningError            grid planning failed
    │   ├── StartBlocked         the start cell is an obstacle
    │   ├── GoalBlocked          the goal cell is an obstacle
    │   └── NoPathFound          no path (within the horizon, for space-time planning)
    ├── ControlError             trajectory optimisation / NMPC
    │   └── SolverFailed         the NLP solver returned a failure status
    ├── AuctionError             negotiation failed (no bidder, over budget, declined)
    │   └── AuctionBusy          every able bidder was busy or silent: worth retrying later
    └── LaunchError              a process of the launcher failed (names it)
"""

from __future__ import annotations


class MicrofabError(Exception):
    """Base of every error microfab raises on purpose."""


class ScenarioError(MicrofabError):
    """A scenario file is missing, not TOML, or fails validation."""


class BusError(MicrofabError):
    """A zenoh session, key or transport problem."""


class KeyExprError(BusError):
    """A malformed key expression, a key outside ``fab/<site>/``, or a wildcard where a concrete key is
    needed."""


class PayloadError(BusError):
    """A payload that is not valid JSON or fails its model's validation."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"invalid payload on {key!r}: {reason}")
        self.key = key
        self.reason = reason


class BusTimeout(BusError):
    """A query or acknowledged write that got no answer within its timeout."""


class BusClosed(BusError):
    """A put, delete, query or declaration on a bus (zenoh session) that was already closed."""


class BlackboardError(MicrofabError):
    """The blackboard refused or could not commit a write."""


class StaleWrite(BlackboardError):
    """A compare-and-set write refused: the stored version is not the one the writer read (names the key,
    the version expected and the one stored; ``current_ts`` is None when the key is absent)."""

    def __init__(self, key: str, expected_ts: str | None, current_ts: str | None) -> None:
        want = "absent" if expected_ts is None else expected_ts
        have = "absent" if current_ts is None else current_ts
        super().__init__(f"stale write to {key!r}: expected version {want}, stored {have}")
        self.key = key
        self.expected_ts = expected_ts
        self.current_ts = current_ts


class BlackboardUnavailable(BlackboardError, BusTimeout):
    """No blackboard answered a read within its timeout: the value's presence is unknown (retry)."""


class IllegalTransition(MicrofabError):
    """A task record asked to move to a status its lifecycle does not allow (names the task, the
    statuses and the reason)."""

    def __init__(self, task_id: str, from_status: str, to_status: str, reason: str) -> None:
        super().__init__(f"task {task_id!r}: {from_status} -> {to_status} refused: {reason}")
        self.task_id = task_id
        self.from_status = from_status
        self.to_status = to_status
        self.reason = reason


class PlantError(MicrofabError):
    """The MuJoCo plant could not be built or stepped."""


class PlanningError(MicrofabError):
    """Grid path planning failed."""


class StartBlocked(PlanningError):
    """The start cell is an obstacle or outside the grid."""


class GoalBlocked(PlanningError):
    """The goal cell is an obstacle or outside the grid, or taken: ``blocker`` names the robot standing there or
    holding it (its path ends there), when one does."""

    def __init__(self, message: str, *, blocker: str | None = None) -> None:
        super().__init__(message)
        self.blocker = blocker


class NoPathFound(PlanningError):
    """No path exists (within the horizon, for space-time planning)."""


class ControlError(MicrofabError):
    """Trajectory optimisation or NMPC failed."""


class SolverFailed(ControlError):
    """The NLP solver returned a failure status."""

    def __init__(self, status: str, message: str = "") -> None:
        super().__init__(f"solver failed: {status}" + (f" ({message})" if message else ""))
        self.status = status


class AuctionError(MicrofabError):
    """Negotiation failed: no bidder, over budget, every bidder declined."""


class AuctionBusy(AuctionError):
    """Every bidder that could do the task is busy (queue full) or did not answer: try again later."""


class LaunchError(MicrofabError):
    """A launched process failed; the message names it."""
