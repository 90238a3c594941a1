"""Edge → all telemetry: EdgeState and ExecutedDecision messages, the camera preview, and the
subscribers that carry them out of the loop (Zenoh for operators and servers, Prometheus for
dashboards). The loop itself publishes nothing: it hands its steps and wire messages to these, as
openpi's runtime does."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import cast

import zenoh
from google.protobuf.message import Message

from edge_agent.camera import Frame
from edge_agent.metrics import EdgeMetrics
from edge_agent.motors import DriveStatus
from edge_agent.records import EdgeSubscriberHost, StepRecord
from edge_agent.supervisor import CommandKind, SupervisorState
from protos import pb
from services import keys
from services.codec import encode_jpeg
from services.domain import Joints
from services.wire import MODE_TO_PB, STAGE_TO_PB, PreviewTag, action_to_pb, joints_to_pb, reason_to_pb

log = logging.getLogger(__name__)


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
        frame_id=record.frame.index if record.frame is not None else 0,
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
        self._last_frame: int | None = None  # the frame index of the last model step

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
        if result is None:  # an operator's command, a pause: the next model step starts a new run of frames
            self._last_frame = None
        else:
            m.steps.inc()
            m.decision_latency.observe(result.latency_s)
            for reason, count in result.discarded.items():
                m.discarded_replies.labels(reason=reason.value).inc(count)
            if result.duplicates:
                m.duplicate_replies.inc(result.duplicates)
            if result.retried:
                m.request_retries.inc()
            if record.view_before_move:
                m.views_before_move.inc()
        frame = record.frame
        if frame is None:
            return
        since_capture = max(0.0, record.sent_mono - frame.captured_mono)
        m.frame_age.set(since_capture)
        if result is not None:  # where a model step's frame period went
            if frame.arrived_mono:
                m.camera_latency.observe(max(0.0, frame.arrived_mono - frame.captured_mono))
            m.capture_to_command.observe(since_capture)
            last, self._last_frame = self._last_frame, frame.index
            if last is not None and frame.index >= last:  # a restarted camera numbers afresh: skipped
                m.frames_between_steps.observe(frame.index - last)


class ZenohTelemetry:
    """Publishes what the edge does for everyone watching the cart: an ExecutedDecision after every
    command (``bilivla/cart/<c>/executed``), every EdgeState the agent states (``…/state``), and the
    camera preview (``…/camera``, dropped when congested, a ``PreviewTag`` as attachment): the JPEG each
    request was built from (tagged with its frame and the step's seq), and, in every mode, the camera's
    newest frame at most ``preview_fps`` times a second (tagged with its frame only; a tick is skipped
    when a step's frame went out since the last one, so stepping adds no encoding). The preview frames
    are encoded in a thread of their own, never in the camera's or the loop's. Subscribe it with
    ``attach(agent)`` before ``agent.start()``; ``preview_fps = 0`` turns the live preview off."""

    def __init__(
        self, session: zenoh.Session, cart_id: str, preview_fps: float = 15.0, preview_quality: int = 70
    ) -> None:
        self.cart_id = cart_id
        self.preview_fps = preview_fps
        self.preview_quality = preview_quality
        self.previews_sent = 0  # live preview frames published (besides the steps' frames)
        self._state = session.declare_publisher(keys.state(cart_id))
        self._executed = session.declare_publisher(keys.executed(cart_id))
        self._camera = session.declare_publisher(
            keys.camera(cart_id), congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_LOW
        )
        self._newest: Frame | None = None
        self._step_frame_sent = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def attach(self, agent: EdgeSubscriberHost) -> None:
        agent.subscribers.append(self)
        agent.message_listeners.append(self.on_message)
        if self.preview_fps > 0:
            agent.camera.add_listener(self._on_frame)
            self._thread = threading.Thread(target=self._run_preview, name="edge-preview", daemon=True)
            self._thread.start()

    def on_step(self, record: StepRecord) -> None:
        self._executed.put(executed_message(self.cart_id, record).SerializeToString())

    def on_message(self, message: Message) -> None:
        if isinstance(message, pb.EdgeState):
            self._state.put(message.SerializeToString())
        elif isinstance(message, pb.Observation):
            self._camera.put(message.jpeg, attachment=PreviewTag(message.frame_id, message.seq).attachment())
            with self._lock:
                self._step_frame_sent = True

    def _on_frame(self, frame: Frame) -> None:
        # The camera thread: keep a reference, nothing more.
        with self._lock:
            self._newest = frame

    def _run_preview(self) -> None:
        period = 1.0 / self.preview_fps
        sent_index: int | None = None
        while not self._stop.wait(period):
            with self._lock:
                frame, stepped = self._newest, self._step_frame_sent
                self._step_frame_sent = False
            if frame is None or stepped or frame.index == sent_index:
                continue
            try:
                jpeg = encode_jpeg(frame.image, self.preview_quality)
                self._camera.put(jpeg, attachment=PreviewTag(frame.index).attachment())
            except Exception:  # the preview must never take the edge down: say so and go on
                log.exception("camera preview frame not sent")
                continue
            sent_index = frame.index
            self.previews_sent += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for publisher in (self._state, self._executed, self._camera):
            publisher.undeclare()
