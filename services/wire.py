"""Conversions between the domain types (``services.domain``) and the protobuf wire contract.

The only place that knows both spellings; everything else speaks domain types in the code and
protobuf on the wire.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

from protos import pb
from services.domain import Action, Box, ControlCommand, FallbackReason, Joints, Mode, Stage, Target

ACTION_TO_PB: dict[Action, pb.Action] = {a: cast(pb.Action, pb.Action.Value(f"ACTION_{a.name}")) for a in Action}
PB_TO_ACTION: dict[int, Action] = {v: k for k, v in ACTION_TO_PB.items()}

STAGE_TO_PB: dict[Stage, pb.Stage] = {
    Stage.ENTRY_NAVIGATION: pb.STAGE_ENTRY_NAVIGATION,
    Stage.LUMEN_TRAVERSAL: pb.STAGE_LUMEN_TRAVERSAL,
    Stage.CALCULUS_LOCALISATION: pb.STAGE_CALCULUS_LOCALISATION,
}
PB_TO_STAGE: dict[int, Stage] = {v: k for k, v in STAGE_TO_PB.items()}

TARGET_TO_PB: dict[Target, pb.Target] = {t: cast(pb.Target, pb.Target.Value(f"TARGET_{t.name}")) for t in Target}
PB_TO_TARGET: dict[int, Target] = {v: k for k, v in TARGET_TO_PB.items()}

MODE_TO_PB: dict[Mode, pb.Mode] = {m: cast(pb.Mode, pb.Mode.Value(f"MODE_{m.name}")) for m in Mode}
PB_TO_MODE: dict[int, Mode] = {v: k for k, v in MODE_TO_PB.items()}

REASON_TO_PB: dict[FallbackReason, pb.FallbackReason] = {
    r: cast(pb.FallbackReason, pb.FallbackReason.Value(f"FALLBACK_{r.name}")) for r in FallbackReason
}
PB_TO_REASON: dict[int, FallbackReason] = {v: k for k, v in REASON_TO_PB.items()}

CONTROL_TO_PB: dict[ControlCommand, pb.ControlCommand] = {
    c: cast(pb.ControlCommand, pb.ControlCommand.Value(f"CONTROL_{c.name}")) for c in ControlCommand
}
PB_TO_CONTROL: dict[int, ControlCommand] = {v: k for k, v in CONTROL_TO_PB.items()}


def joints_to_pb(joints: Joints) -> pb.JointState:
    return pb.JointState(theta_x=joints.theta_x, theta_y=joints.theta_y, theta_z=joints.theta_z)


def joints_from_pb(msg: pb.JointState) -> Joints:
    return Joints(msg.theta_x, msg.theta_y, msg.theta_z)


def box_to_pb(box: Box) -> pb.BoundingBox:
    return pb.BoundingBox(x=box.x, y=box.y, w=box.w, h=box.h)


def box_from_pb(msg: pb.BoundingBox) -> Box:
    return Box(msg.x, msg.y, msg.w, msg.h)


def reason_to_pb(reason: FallbackReason | None) -> pb.FallbackReason:
    return pb.FALLBACK_NONE if reason is None else REASON_TO_PB[reason]


def reason_from_pb(value: int) -> FallbackReason | None:
    return PB_TO_REASON.get(value)


def action_to_pb(action: Action | None) -> pb.Action:
    return pb.ACTION_UNSPECIFIED if action is None else ACTION_TO_PB[action]


def is_model_step(executed: pb.ExecutedDecision) -> bool:
    """Whether an executed command answered a model request: it carries the decision, the request took
    time, or it failed for a reason only a request ends with (no server alive fails at once)."""
    reason = PB_TO_REASON.get(executed.reason)
    return bool(
        executed.decision_latency_s > 0
        or executed.HasField("decision")
        or (reason is not None and reason.is_request_failure)
    )


@dataclass(frozen=True, slots=True)
class PreviewTag:
    """What a camera preview sample (``bilivla/cart/<c>/camera``, JPEG payload) says in its attachment:
    the camera's frame number and, for the frame a model step was built from, that step's ``seq``."""

    frame_id: int
    seq: int | None = None  # None: a live preview frame, no step was decided on it

    def attachment(self) -> bytes:
        return f"frame={self.frame_id}".encode() + (b"" if self.seq is None else f" seq={self.seq}".encode())

    @classmethod
    def parse(cls, raw: bytes | None) -> PreviewTag | None:
        """The tag of an attachment; None when there is none or it does not parse."""
        if not raw:
            return None
        try:
            fields = dict(item.split("=", 1) for item in raw.decode("ascii").split())
            seq = fields.get("seq")
            return cls(int(fields["frame"]), None if seq is None else int(seq))
        except (UnicodeDecodeError, ValueError, KeyError):
            return None
