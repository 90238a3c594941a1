"""The edge loop: observation → decision → supervisor → command, with side effects as subscribers.

Three sources of events reach the supervisor, each on its own thread:

* the step loop at ``step_hz``: newest frame → JPEG → request with the decision deadline → the
  decision or the failure → supervisor → drives;
* the camera thread at the camera rate: the local wall-contact detector, so contact reaches the
  drives within one frame, whatever the model server is doing;
* Zenoh subscribers for the operator's StageCommand and Control;
* the motor bus's faults (EMCY, a drive that left OPERATION ENABLED, a silent drive, the edge's own
  heartbeat gap), queued by its threads and handed to the supervisor by the agent's ``drive-events``
  thread, so that the CAN threads never wait for the supervisor's lock.

Before anything else in a step that may move, the loop asks the drives (``MotorBus.check_ready``):
after the edge was frozen, the drives have quick-stopped on its heartbeat, and what the loop must latch
is that, named by the drives, not the stale camera frame it finds next. A command the drives refuse is
reported the same way: the motor bus is asked for the root cause before the fault is latched.

``_act`` is the only place that turns an event into motion: it holds one lock around "supervisor
decides" and "drives receive", so commands reach the bus in the order the supervisor produced them.
Metrics, telemetry (``edge_agent.telemetry.ZenohTelemetry``: EdgeState, ExecutedDecision, the camera
preview) and the recorder subscribe to ``StepRecord``s and to the wire messages the agent states; the
loop publishes nothing itself.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import zenoh
from google.protobuf.message import DecodeError, Message

from edge_agent.camera import CameraSource, CameraStaleError, Frame
from edge_agent.config import EdgeConfig
from edge_agent.inference import DecisionTrust, InferenceClient, InferenceResult
from edge_agent.motors import DriveFaultError, MotorBus, MotorError
from edge_agent.records import EdgeSubscriber, StepRecord, StepSource
from edge_agent.supervisor import (
    CameraStale,
    Command,
    CommandKind,
    Control,
    DecisionArrived,
    DriveFault,
    Event,
    PositionSynced,
    RequestFailed,
    StageChanged,
    Supervisor,
    WallContactChanged,
)
from edge_agent.telemetry import edge_state_message
from edge_agent.transition_log import RateLimiter, suppressed_note
from edge_agent.wall_contact import WallContactDetector
from protos import pb
from services import keys
from services.codec import encode_jpeg
from services.domain import FallbackReason, Joints, Mode
from services.wire import PB_TO_CONTROL, PB_TO_STAGE, STAGE_TO_PB, joints_to_pb

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


class EdgeAgent:
    """The cart's control process. ``start()`` connects everything; ``close()`` stops it cleanly."""

    def __init__(
        self,
        config: EdgeConfig,
        session: zenoh.Session,
        camera: CameraSource,
        motors: MotorBus,
        supervisor: Supervisor,
        subscribers: list[EdgeSubscriber] | None = None,
        wall_detector: Callable[[object], bool] | None = None,
        trust: DecisionTrust | None = None,
    ) -> None:
        self.config = config
        # Whose decisions this cart executes (pinned server keys, accepted models); from the config
        # at start when not given.
        self.trust = trust
        self.session = session
        self.camera = camera
        self.motors = motors
        self.supervisor = supervisor
        self.subscribers: list[EdgeSubscriber] = list(subscribers or [])
        # Every wire message the edge builds or receives (Observation as sent, EdgeState, StageCommand,
        # Control) is handed to these (telemetry, the flight recorder), never mutated afterwards. They
        # must return at once (publish or enqueue); an exception is logged, never raised.
        self.message_listeners: list[Callable[[Message], None]] = []
        self.wall_detector = (
            wall_detector
            if wall_detector is not None
            else (WallContactDetector(config.wall_detector) if config.wall_detector.enabled else None)
        )
        self._act_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # Drive faults and refused commands, from the CAN threads and from _act, for _drive_events.
        self._drive_problems: queue.SimpleQueue[MotorError | None] = queue.SimpleQueue()
        self._drive_thread: threading.Thread | None = None
        self._wall_contact = False
        self._instruction = ""
        self._client: InferenceClient | None = None
        self._decl: list[object] = []
        self.steps = 0
        self.model: pb.ModelRef = pb.ModelRef()
        self._request_log = RateLimiter()
        # When the last motion command went to the drives (monotonic seconds), and how many model steps
        # were decided on a view captured before it (see _wait_for_view_of_last_move).
        self._last_move_mono: float | None = None
        self.views_before_move = 0

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        cfg = self.config
        self._drive_thread = threading.Thread(target=self._drive_events, name="drive-events", daemon=True)
        self._drive_thread.start()
        self.motors.add_fault_listener(self._drive_problems.put)
        self.motors.connect()
        self.motors.enable()
        # The supervisor's set-point starts where the drives really are, so the first command is
        # rate-limited from the true position (autonomy is refused until this is known).
        self._act(PositionSynced(self.motors.actual_joints()), StepSource.DRIVE)
        self.camera.add_listener(self._on_frame)
        self.camera.start()
        # Nothing is offered to operators before the camera delivers: autonomy must never start blind.
        self.camera.wait_first_frame(self.config.camera.first_frame_timeout_s)
        trust = self.trust if self.trust is not None else DecisionTrust.from_config(cfg)
        if not trust.verifier.verify:
            log.warning(
                "DECISIONS ARE NOT VERIFIED: trust.verify_decisions = false, so any participant of this Zenoh "
                "network can answer for a model server; only for a plain-TCP development setup"
            )
        else:
            log.info("decisions must be signed by one of: %s", ", ".join(sorted(trust.verifier.server_keys)))
        self._client = InferenceClient(self.session, cfg.pool, cfg.cart_id, cfg.decision_deadline_s, trust)
        self._decl += [
            self.session.declare_subscriber(keys.stage(cfg.cart_id), self._on_stage),
            self.session.declare_subscriber(keys.control(cfg.cart_id), self._on_control),
            self.session.liveliness().declare_token(keys.alive_cart(cfg.cart_id)),
        ]
        self._thread = threading.Thread(target=self._run, name="edge-loop", daemon=True)
        self._thread.start()
        log.info(
            "edge %s up: pool %r, %.1f Hz, deadline %.0f ms",
            cfg.cart_id,
            cfg.pool,
            cfg.step_hz,
            cfg.decision_deadline_s * 1000,
        )

    def close(self) -> None:
        """Stop the loop, hold the drives, release everything (the drives are left disabled)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for decl in self._decl:
            decl.undeclare()  # type: ignore[attr-defined]
        self._decl.clear()
        if self._client is not None:
            self._client.close()
            self._client = None
        self.camera.stop()
        self.motors.close()
        self._drive_problems.put(None)
        if self._drive_thread is not None:
            self._drive_thread.join(timeout=5.0)
            self._drive_thread = None

    # ---------------------------------------------------------------- events
    def _act(
        self,
        event: Event,
        source: StepSource,
        result: InferenceResult | None = None,
        frame: Frame | None = None,
        jpeg: bytes | None = None,
        view_before_move: bool = False,
    ) -> Command | None:
        """Supervisor decides and the drives receive, under one lock."""
        with self._act_lock:
            before_state = self.supervisor.state
            before = before_state.mode
            command = self.supervisor.handle(event)
            sent = time.monotonic()
            if self.supervisor.state.mode is Mode.AUTONOMOUS and before is not Mode.AUTONOMOUS:
                refused = self._enable_drives()  # after an estop the drives are still quick-stopped
                if refused is not None:  # latched at once: nothing may run on drives that are not enabled
                    event, source = DriveFault(str(refused)), StepSource.DRIVE
                    command = self.supervisor.handle(event)
            if command is not None:
                self._execute(command, report_failure=not isinstance(event, DriveFault))
                if command.kind is CommandKind.MOVE:
                    self._last_move_mono = sent
            state = self.supervisor.state
            if state.mode is Mode.IDLE and not state.position_synced and not isinstance(event, PositionSynced):
                # After a reset the drives may have been moved by hand: learn where they are (an
                # unknown position stays unsynced, and enable is refused until it is known).
                actual = self._actual_joints()
                if actual is not None:
                    self.supervisor.handle(PositionSynced(actual))
                    state = self.supervisor.state
        if state.mode is Mode.FAULT and (before is not Mode.FAULT or state.fault != before_state.fault):
            log.error("fault latched (%s): %s", state.last_reason, state.fault)
        if command is not None:
            step = StepRecord(
                source=source,
                epoch=state.epoch,
                seq=max(0, state.last_seq),
                stage=state.stage,
                command=command,
                sent_mono=sent,
                event=event,
                result=result,
                frame=frame,
                jpeg=jpeg,
                view_before_move=view_before_move,
            )
            self._notify(step)
        self._publish_state()
        return command

    def _enable_drives(self) -> MotorError | None:
        """Bring quick-stopped drives back to OPERATION ENABLED (holding where they are) when the
        operator enables autonomy again after an estop and a reset (the only place after start that
        enables a drive); returns the refusal, which the caller latches."""
        if self.motors.enabled:
            return None
        try:
            self.motors.enable()
        except MotorError as exc:
            log.error("drives could not be enabled: %s", exc)
            return exc
        return None

    def _execute(self, command: Command, report_failure: bool = True) -> None:
        """Send ``command``; a refusal is reported to the supervisor as a drive fault, unless the command
        answers a drive fault already (a quick stop the dead bus refuses would otherwise report itself
        again, without end)."""
        try:
            if command.kind is CommandKind.MOVE:
                self.motors.send_setpoint(command.target)
            elif command.kind is CommandKind.QUICK_STOP:
                self.motors.quick_stop()
            else:
                self.motors.hold()
        except MotorError as exc:
            log.error("drives refused a command: %s", exc)
            if not report_failure:
                return
            # Reported to the supervisor outside the lock holder's call chain: it latches a fault.
            self._drive_problems.put(exc)

    def _drive_events(self) -> None:
        """Hands what the drives said (faults, refusals) to the supervisor, one at a time."""
        while (problem := self._drive_problems.get()) is not None:
            if not isinstance(problem, DriveFaultError):
                # A refusal is a symptom (reports not fresh, not enabled): the drives' own word on why
                # may still be on its way, e.g. the backlog read after the edge was frozen.
                problem = self._root_cause(problem)
            self._act(DriveFault(str(problem)), StepSource.DRIVE)

    def _root_cause(self, symptom: MotorError) -> MotorError:
        """The drives' own word on why a command was refused (a fault they report, waited for while
        their reports are not fresh), else the refusal itself."""
        try:
            self.motors.check_ready()
        except DriveFaultError as cause:
            return cause
        except MotorError:
            pass
        return symptom

    def _on_frame(self, frame: Frame) -> None:
        if self.wall_detector is None:
            return
        contact = bool(self.wall_detector(frame.image))
        if contact != self._wall_contact:
            self._wall_contact = contact
            self._act(WallContactChanged(contact), StepSource.WALL_CONTACT, frame=frame)

    def _on_stage(self, sample: zenoh.Sample) -> None:
        message = _parse(pb.StageCommand, sample)
        if message is not None:
            self._tell(message)  # recorded even if ignored below
        stage = PB_TO_STAGE.get(message.stage) if message is not None else None
        if message is None or stage is None:
            log.warning("ignored a StageCommand that does not parse or names no known stage")
            return
        self._instruction = message.instruction or stage.instruction
        log.info("stage %s from %s", stage.label, message.operator_id or "an operator")
        self._act(StageChanged(stage), StepSource.OPERATOR)

    def _on_control(self, sample: zenoh.Sample) -> None:
        message = _parse(pb.Control, sample)
        if message is not None:
            self._tell(message)  # recorded even if ignored below
        command = PB_TO_CONTROL.get(message.command) if message is not None else None
        if message is None or command is None:
            log.warning("ignored a Control message that does not parse or names no known command")
            return
        log.info("control %s from %s", command.value, message.operator_id or "an operator")
        self._act(Control(command), StepSource.OPERATOR)

    # ---------------------------------------------------------------- the loop
    def _run(self) -> None:
        period = 1.0 / self.config.step_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._step()
            except Exception:  # never let the loop die silently: hold and latch a fault
                log.exception("edge step failed")
                self._act(DriveFault("edge loop error: see the edge log"), StepSource.STEP)
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    def _wait_for_view_of_last_move(self) -> None:
        """Before a step that may move, wait (at most ``camera.view_after_move_wait_s``) for a frame
        captured after the last motion command went to the drives. The camera delivers a frame every
        1/fps, a frame shows the scene of its capture time, and at a step rate near the camera rate the
        newest frame often predates the previous step's move: deciding on it asks for that move again.
        Measured at 30 Hz on the phantom (bench/edge_soak.py's demo, seed 41): 32 of 49 steps were decided on
        a frame captured before the previous command was sent, 11 on the very frame of the step before, and
        the entry stage swung between opposite bends (23 left-down, 20 right-up, 7 forward in 50 steps)
        where at 4 Hz it succeeded in 21. Waiting locks the steps to the frames: the step runs as soon as
        the frame that shows the last move arrives."""
        wait_s = self.config.camera.view_after_move_wait_s
        last_move = self._last_move_mono
        if wait_s > 0 and last_move is not None and self.supervisor.state.mode.moves:
            self.camera.wait_for_frame(last_move, wait_s)

    def _step(self) -> None:
        self._wait_for_view_of_last_move()
        with self._act_lock:
            outstanding = self.supervisor.begin_step()
            state = self.supervisor.state
        if outstanding is None:
            self._publish_state()
            return
        epoch, seq = outstanding
        if not self._drives_ready():
            return
        try:
            frame = self.camera.read_latest(self.config.camera.max_frame_age_s)
        except CameraStaleError as exc:
            # A frame goes stale when the camera fails, and when this whole process was frozen: then
            # the drives have quick-stopped on the lost heartbeat, and that is what must be latched.
            if self._drives_ready():
                log.error("camera stale: %s", exc)
                self._act(CameraStale(), StepSource.STEP)
            return
        last_move = self._last_move_mono
        view_before_move = last_move is not None and frame.captured_mono <= last_move
        if last_move is not None and view_before_move:
            self.views_before_move += 1
            allowed, suppressed = self._request_log.allow(("view", "before_move"))
            if allowed:
                log.warning(
                    "step seq %d decided on a frame captured %.0f ms before the last move went to the drives (no "
                    "newer frame within %.0f ms: is the camera slower than the step rate?)%s",
                    seq,
                    (last_move - frame.captured_mono) * 1000,
                    self.config.camera.view_after_move_wait_s * 1000,
                    suppressed_note(suppressed),
                )
        jpeg = encode_jpeg(frame.image, self.config.jpeg_quality)
        stage = state.stage
        assert stage is not None  # autonomy needs a stage
        observation = pb.Observation(
            cart_id=self.config.cart_id,
            epoch=epoch,
            seq=seq,
            capture_mono_ns=int(frame.captured_mono * 1e9),
            frame_id=frame.index,
            stage=STAGE_TO_PB[stage],
            instruction=self._instruction or stage.instruction,
            jpeg=jpeg,
            width=frame.image.shape[1],
            height=frame.image.shape[0],
        )
        actual = self._actual_joints()
        if actual is not None:  # unknown: left out, never 0
            observation.joints.CopyFrom(joints_to_pb(actual))
        assert self._client is not None
        result = self._client.request(observation)
        self._tell(observation)  # as sent (request() sets deadline_s); not touched after this
        self.steps += 1
        if result.decision is not None:
            d = result.decision
            self.model = d.message.model
            event: Event = DecisionArrived(d.epoch, d.seq, d.target, d.box, d.action)
        else:
            assert result.failure is not None
            event = RequestFailed(epoch, seq, result.failure)
        self._log_request(seq, result)
        self._act(event, StepSource.STEP, result=result, frame=frame, jpeg=jpeg, view_before_move=view_before_move)

    def _drives_ready(self) -> bool:
        """Whether the drives may take a set-point now; if not, the fault is latched with the drives'
        own reason (waiting briefly for reports that are not fresh)."""
        try:
            self.motors.check_ready()
        except MotorError as exc:
            log.error("drives not ready: %s", exc)
            self._act(DriveFault(str(exc)), StepSource.DRIVE)
            return False
        return True

    def _log_request(self, seq: int, result: InferenceResult) -> None:
        """A failed request and every reply refused as unauthenticated or conflicting, rate-limited per
        reason (the supervisor's own line says what it did about it)."""
        if result.failure is not None:
            allowed, suppressed = self._request_log.allow(("failed", result.failure))
            if allowed:
                log.warning(
                    "request seq %d: no valid decision (%s) after %.0f ms: %s%s",
                    seq,
                    result.failure.value,
                    result.latency_s * 1000,
                    result.detail,
                    suppressed_note(suppressed),
                )
        for reason in (FallbackReason.UNAUTHENTICATED, FallbackReason.CONFLICTING_REPLIES):
            if result.discarded[reason] and result.failure is not reason:
                allowed, suppressed = self._request_log.allow(("discarded", reason))
                if allowed:
                    log.warning(
                        "request seq %d: %d %s repl%s refused%s",
                        seq,
                        result.discarded[reason],
                        reason.value,
                        "y" if result.discarded[reason] == 1 else "ies",
                        suppressed_note(suppressed),
                    )

    # ---------------------------------------------------------------- telemetry
    def _notify(self, record: StepRecord) -> None:
        for subscriber in self.subscribers:
            try:
                subscriber.on_step(record)
            except Exception:
                log.exception("subscriber %s failed", type(subscriber).__name__)

    def _actual_joints(self) -> Joints | None:
        """Where the drives are, or None when a report is not fresh (unknown: never 0)."""
        try:
            return self.motors.actual_joints()
        except MotorError:
            return None

    def edge_state(self) -> pb.EdgeState:
        state = self.supervisor.state
        return edge_state_message(
            self.config.cart_id,
            state,
            self._actual_joints(),
            self.steps,
            self.model,
            bool(self._client is not None and self._client.liveness.alive),
            self.motors.drive_status(),
        )

    def _publish_state(self) -> None:
        if self.message_listeners:
            self._tell(self.edge_state())

    def _tell(self, message: Message) -> None:
        """Hand a wire message to the message listeners (the flight recorder)."""
        for listener in self.message_listeners:
            try:
                listener(message)
            except Exception:
                log.exception("message listener %r failed", listener)


def _parse(message_type: type[M], sample: zenoh.Sample) -> M | None:
    """The sample's payload as ``message_type``, or None when it does not parse."""
    try:
        return message_type.FromString(sample.payload.to_bytes())
    except DecodeError:
        return None
