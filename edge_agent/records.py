"""What the edge loop hands its subscribers (metrics, telemetry, the recorder)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from edge_agent.camera import Frame
from edge_agent.inference import InferenceResult
from edge_agent.supervisor import Command, Event
from services.domain import Stage


@dataclass(slots=True)
class StepRecord:
    """One command the edge executed (or held), with what led to it."""

    source: str  # "step" (a model step), "wall_contact", "operator", "drive"
    epoch: int
    seq: int
    stage: Stage | None
    command: Command
    sent_mono: float  # monotonic time the command went to the drives
    event: Event | None = None
    result: InferenceResult | None = None  # the model's answer, for model steps
    frame: Frame | None = None
    jpeg: bytes | None = None


class EdgeSubscriber(Protocol):
    def on_step(self, record: StepRecord) -> None:
        """Called after every command, outside the supervisor's lock; must not block for long."""
