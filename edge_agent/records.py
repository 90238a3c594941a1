"""What the edge loop hands its subscribers (metrics, telemetry, the recorder)."""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from google.protobuf.message import Message

from edge_agent.camera import CameraSource, Frame
from edge_agent.inference import InferenceResult
from edge_agent.supervisor import Command, Event
from services.domain import Stage


class StepSource(enum.StrEnum):
    """Where the event behind a command came from."""

    STEP = "step"  # the step loop: a model decision or a failed request, a stale camera
    WALL_CONTACT = "wall_contact"  # the camera thread's local wall-contact detector
    OPERATOR = "operator"  # a StageCommand or Control
    DRIVE = "drive"  # the CANopen master: a drive fault, the drives' position


@dataclass(slots=True, kw_only=True)
class StepRecord:
    """One command the edge executed (or held), with what led to it."""

    source: StepSource
    epoch: int
    seq: int
    stage: Stage | None
    command: Command
    sent_mono: float  # monotonic time the command went to the drives
    event: Event | None = None
    result: InferenceResult | None = None  # the model's answer, for model steps
    frame: Frame | None = None
    jpeg: bytes | None = None
    # A model step decided on a frame captured before the previous motion command went to the drives (no
    # newer frame came within camera.view_after_move_wait_s): its view did not show that move.
    view_before_move: bool = False


class EdgeSubscriber(Protocol):
    def on_step(self, record: StepRecord) -> None:
        """Called after every command, outside the supervisor's lock; must not block for long."""


class EdgeSubscriberHost(Protocol):
    """What subscribers attach to (the edge agent): its step subscribers, its wire-message listeners and
    its camera (whose frame listeners run in the camera's thread)."""

    subscribers: list[EdgeSubscriber]
    message_listeners: list[Callable[[Message], None]]
    camera: CameraSource
