"""The microfab error tree. Every error a component raises on purpose is one of these.

    MicrofabError
    ├── ScenarioError            invalid scenario file (names the file and the field)
    ├── BusError                 zenoh session, key or transport problem
    │   ├── KeyExprError         a key outside the site, or a wildcard where a concrete key is needed
    │   ├── PayloadError         a payload that fails validation (names the key and the reason)
    │   └── BusTimeout           a query or acknowledged write that got no answer in time
    ├── BlackboardError          the storage refused or could not commit a write
    ├── PlantError               the MuJoCo plant could not be built or stepped
    ├── PlanningError            grid planning failed
    │   ├── StartBlocked         the start cell is an obstacle
    │   ├── GoalBlocked          the goal cell is an obstacle
    │   └── NoPathFound          no path (within the horizon, for space-time planning)
    ├── ControlError             trajectory optimisation / NMPC
    │   └── SolverFailed         the NLP solver returned a failure status
    ├── AuctionError             negotiation failed (no bidder, over budget, declined)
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
    """A key outside ``fab/<site>/``, malformed, or a wildcard where a concrete key is needed."""


class PayloadError(BusError):
    """A payload that is not valid JSON or fails its model's validation."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"invalid payload on {key!r}: {reason}")
        self.key = key
        self.reason = reason


class BusTimeout(BusError):
    """A query or acknowledged write that got no answer within its timeout."""


class BlackboardError(MicrofabError):
    """The blackboard refused or could not commit a write."""


class PlantError(MicrofabError):
    """The MuJoCo plant could not be built or stepped."""


class PlanningError(MicrofabError):
    """Grid path planning failed."""


class StartBlocked(PlanningError):
    """The start cell is an obstacle or outside the grid."""


class GoalBlocked(PlanningError):
    """The goal cell is an obstacle or outside the grid."""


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


class LaunchError(MicrofabError):
    """A launched process failed; the message names it."""
