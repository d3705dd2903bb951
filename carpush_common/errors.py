"""The project's exception hierarchy: one base error, one subclass per kind of failure."""

from __future__ import annotations

from typing import Literal, get_args


class CarpushError(Exception):
    """Base class of every error raised on purpose by carpush."""


class ScenarioError(CarpushError):
    """A scenario or configuration file is malformed; ``field`` names the offending entry."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")


class PlanningError(CarpushError):
    """The object motion planner found no path.

    ``reason`` is one of "start_in_collision", "goal_in_collision", "unreachable",
    "budget_exhausted", "out_of_bounds", "at_goal".
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


class AllocationError(CarpushError):
    """No contacts and forces realise a twist; ``binding`` names the constraint that fails."""

    def __init__(self, binding: str, message: str) -> None:
        self.binding = binding
        super().__init__(f"{binding}: {message}")


ClcbsReason = Literal["no_solution", "time_limit", "budget", "exhausted"]
CLCBS_REASONS: tuple[ClcbsReason, ...] = get_args(ClcbsReason)


class ClcbsError(CarpushError):
    """Multi-car path finding failed. ``reason`` is one of :data:`CLCBS_REASONS`:
    "no_solution" (proved: no schedule exists), "time_limit" (the time limit was reached),
    "budget" (another bound ran out first: high-level nodes, low-level expansions or the time
    of one low-level search), "exhausted" (every branch failed at the search's resolution, which
    is not a proof that no schedule exists)."""

    def __init__(self, reason: ClcbsReason, message: str) -> None:
        self.reason: ClcbsReason = reason
        super().__init__(f"{reason}: {message}")


class DecodeError(CarpushError):
    """A message payload failed validation (type, shape, range, finiteness or version)."""


class SimulationError(CarpushError):
    """The simulator was asked something impossible (bad command, NaN state, unknown car)."""


class ControlError(CarpushError):
    """A controller was given something unusable (malformed reference, non-finite state, no reference)."""


class MembershipError(CarpushError):
    """A sample or query does not prove it comes from a declared member of the fleet allowed to
    send it (no seal, a bad one, a replay, an undeclared role, or a role that may not send there)."""


class SecurityError(CarpushError):
    """A zenoh configuration is not secure enough for what was asked (``problems`` says why,
    each with what to do), or a credential or certificate file is unusable."""

    def __init__(self, message: str, problems: tuple[str, ...] = ()) -> None:
        self.problems = problems
        lines = [message, *(f"  - {p}" for p in problems)]
        super().__init__("\n".join(lines))
