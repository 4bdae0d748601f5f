"""What goes into the AP's lead (`edge.lead.Lead.step`) and what comes out of it (docs/architecture.md, "The AP").

Events: `Tick` (periodic work is due), a decoded message (`common.transport.Inbound`), a liveliness change
(`common.transport.Presence`), a finished robot model (`ModelIn`). Actions: `Publish` (a put on a key to a
receiver role), `QueryPoi` (ask the scanner's queryable for the PoIs), `ForgetModelVersions` (a restarted robot
numbers its models afresh).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from common.transport import Inbound, Presence
from edge.model_receiver import ReceivedModel


@dataclass(frozen=True)
class Tick:
    """Periodic work is due (the role loop's tick)."""


@dataclass(frozen=True)
class ModelIn:
    """A robot's model, complete (reassembled, checked, repaired where it had to be)."""

    model: ReceivedModel


Event = Tick | Inbound | Presence | ModelIn


@dataclass(frozen=True)
class Publish:
    """A put of `message` on `key`, for the link to `receiver` ("robot", "ap", "launcher")."""

    key: str
    message: Any
    receiver: str


@dataclass(frozen=True)
class QueryPoi:
    """Ask for the PoI message (the scanner's queryable); the replies come back as `Inbound` events."""

    timeout_s: float = 1.0


@dataclass(frozen=True)
class ForgetModelVersions:
    """A robot came back: its next model uploads are numbered afresh."""

    robot: int


Action = Publish | QueryPoi | ForgetModelVersions


@dataclass
class Outbox:
    """Where the lead's parts put their actions during one step; the step hands them out in order."""

    actions: list[Action] = field(default_factory=list)

    def publish(self, key: str, message: Any, receiver: str) -> None:
        self.actions.append(Publish(key, message, receiver))

    def add(self, action: Action) -> None:
        self.actions.append(action)

    def take(self) -> list[Action]:
        out, self.actions = self.actions, []
        return out
