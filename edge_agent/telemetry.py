"""Edge → all telemetry: EdgeState and ExecutedDecision messages, and the subscribers that carry them
out of the loop (Zenoh for operators and servers, Prometheus for dashboards). The loop itself
publishes nothing: it hands its steps and wire messages to these, as openpi's runtime does."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import cast

import zenoh
from google.protobuf.message import Message

from edge_agent.metrics import EdgeMetrics
from edge_agent.motors import DriveStatus
from edge_agent.records import EdgeSubscriberHost, StepRecord
from edge_agent.supervisor import CommandKind, SupervisorState
from protos import pb
from services import keys
from services.domain import Joints
from services.wire import MODE_TO_PB, STAGE_TO_PB, action_to_pb, joints_to_pb, reason_to_pb


def drive_report(status: DriveStatus) -> pb.DriveReport:
    """One drive for EdgeState: an unknown state or position stays unknown on the wire."""
    state = pb.DRIVE_STATE_UNKNOWN
    if status.state is not None:
        state = cast(pb.DrivePowerState, pb.DrivePowerState.Value(f"DRIVE_STATE_{status.state.name}"))
    return pb.DriveReport(
        node_id=status.node_id,
        label=status.label,
        state=state,
        position_known=status.position_counts is not None,
        position_counts=status.position_counts or 0,
        heartbeat_age_s=-1.0 if status.heartbeat_age_s is None else status.heartbeat_age_s,
        nmt_state=status.nmt_state or "",
        quick_stop_option=status.quick_stop_option or 0,
    )


def edge_state_message(
    cart_id: str,
    state: SupervisorState,
    actual: Joints | None,
    steps: int,
    model: pb.ModelRef,
    server_alive: bool,
    drives: Sequence[DriveStatus] = (),
) -> pb.EdgeState:
    """``actual`` None: a drive's position is not fresh; ``joints_actual`` is then left out and
    ``joints_actual_known`` is false, so that no reader shows 0."""
    message = pb.EdgeState(
        cart_id=cart_id,
        mode=MODE_TO_PB[state.mode],
        stage=STAGE_TO_PB[state.stage] if state.stage is not None else pb.STAGE_UNSPECIFIED,
        joints=joints_to_pb(state.setpoint),
        joints_actual_known=actual is not None,
        drives=[drive_report(d) for d in drives],
        last_fallback=reason_to_pb(state.last_reason),
        fallback_steps=state.fallback_steps,
        fault=state.fault,
        server_alive=server_alive,
        model=model,
        epoch=state.epoch,
        seq=max(0, state.last_seq),  # 0 before the first request
        state_mono_ns=time.monotonic_ns(),
        steps=steps,
    )
    if actual is not None:
        message.joints_actual.CopyFrom(joints_to_pb(actual))
    return message


def executed_message(cart_id: str, record: StepRecord) -> pb.ExecutedDecision:
    command = record.command
    message = pb.ExecutedDecision(
        cart_id=cart_id,
        epoch=record.epoch,
        seq=record.seq,
        # MOVE carries the action sent; HOLD carries STOP when the model said stop, else nothing.
        executed_action=action_to_pb(command.action),
        reason=reason_to_pb(command.reason),
        requested=joints_to_pb(command.requested),
        sent=joints_to_pb(command.target),
        clamped=command.clamped,
        mode=MODE_TO_PB[command.mode],
        stage=STAGE_TO_PB[record.stage] if record.stage is not None else pb.STAGE_UNSPECIFIED,
        sent_mono_ns=int(record.sent_mono * 1e9),
    )
    result = record.result
    if result is not None:
        message.decision_latency_s = result.latency_s
        if result.decision is not None:
            message.decision.CopyFrom(result.decision.message)
            message.requested_action = action_to_pb(result.decision.action)
    return message


class MetricsSubscriber:
    """Updates the edge's Prometheus metrics from every executed command."""

    def __init__(self, metrics: EdgeMetrics) -> None:
        self.metrics = metrics

    def on_step(self, record: StepRecord) -> None:
        m = self.metrics
        command = record.command
        if command.reason is not None:
            m.fallbacks.labels(reason=command.reason.value).inc()
        if command.kind is CommandKind.MOVE and command.action is not None:
            m.actions.labels(action=command.action.value).inc()
        if command.clamped:
            m.clamped.inc()
        result = record.result
        if result is not None:
            m.steps.inc()
            m.decision_latency.observe(result.latency_s)
            for reason, count in result.discarded.items():
                m.discarded_replies.labels(reason=reason.value).inc(count)
        if record.frame is not None:
            m.frame_age.set(max(0.0, record.sent_mono - record.frame.captured_mono))


class ZenohTelemetry:
    """Publishes what the edge does for everyone watching the cart: an ExecutedDecision after every
    command (``bilivla/cart/<c>/executed``), every EdgeState the agent states (``…/state``), and the JPEG
    each request was built from as the camera preview (``…/camera``, dropped when congested, the seq as
    attachment). Subscribe it with ``attach(agent)`` before ``agent.start()``."""

    def __init__(self, session: zenoh.Session, cart_id: str) -> None:
        self.cart_id = cart_id
        self._state = session.declare_publisher(keys.state(cart_id))
        self._executed = session.declare_publisher(keys.executed(cart_id))
        self._camera = session.declare_publisher(
            keys.camera(cart_id), congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_LOW
        )

    def attach(self, agent: EdgeSubscriberHost) -> None:
        agent.subscribers.append(self)
        agent.message_listeners.append(self.on_message)

    def on_step(self, record: StepRecord) -> None:
        self._executed.put(executed_message(self.cart_id, record).SerializeToString())

    def on_message(self, message: Message) -> None:
        if isinstance(message, pb.EdgeState):
            self._state.put(message.SerializeToString())
        elif isinstance(message, pb.Observation):
            self._camera.put(message.jpeg, attachment=str(message.seq).encode())

    def close(self) -> None:
        for publisher in (self._state, self._executed, self._camera):
            publisher.undeclare()
