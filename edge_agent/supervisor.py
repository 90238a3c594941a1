"""The safety supervisor: a pure core ``transition(state, event, settings) -> (state, command)`` and a
thin thread-safe shell, ``Supervisor``. Nothing reaches the drives except through it (DESIGN §4).

Modes (``services.domain.Mode``) and what moves in them::

    mode        moves?  entered by                              left by
    idle        never   start, RESET                             ENABLE (stage set, position synced)
    autonomous  yes     ENABLE, RESUME, a valid decision         PAUSE, ESTOP, a fallback, a fault
    fallback    yes     a retreat (failure or wall contact)      a valid decision, PAUSE, ESTOP, a fault
    paused      never   PAUSE                                    RESUME, ESTOP
    fault       never   exhausted fallback, stale camera,        RESET (then ENABLE again); latched
                        drive fault, position out of limits
    estop       never   ESTOP, from any mode                     RESET (then ENABLE again)

Rules:

* Only events that arrive in autonomous or fallback can produce ``MOVE``; every other mode holds.
  ESTOP (any mode) → estop + ``QUICK_STOP``; PAUSE (autonomous/fallback) → paused + ``HOLD``.
* ENABLE only from idle, with a stage set and the drives' actual position synced since start or the
  last reset (``PositionSynced``); from fault or estop it is refused: reset first. RESET: fault/estop
  → idle, clears the fault and the fallback counters. A refused control changes nothing but
  ``state.refused``, the operator-readable why.
* Requests: ``BeginStep`` (autonomous/fallback) allocates ``outstanding = (epoch, seq)``. A
  ``DecisionArrived`` or ``RequestFailed`` whose (epoch, seq) is not the outstanding one never moves
  anything: it is discarded and counted. The epoch is bumped by every event that must invalidate a
  request in flight: enable, pause, resume, estop, reset, stage change, every fallback and fault,
  local wall contact.
* A current decision: model wall contact (the wall-contact label, or target ``wall``) → backward
  (``WALL_CONTACT_MODEL``); else local wall contact reported → backward (``WALL_CONTACT_LOCAL``),
  never the model's action; else the action is executed and the mode is autonomous with the
  fallback counters reset (``stop`` → ``HOLD``: nothing new is sent). An invalid box → backward
  (``MALFORMED``). A current ``RequestFailed`` → backward with its reason.
* ``WallContactChanged(True)`` in autonomous/fallback → backward (``WALL_CONTACT_LOCAL``) at once.
* ``CameraStale`` → ``HOLD`` + fault; ``DriveFault`` → ``QUICK_STOP`` + fault. In estop they only
  note the fault (the drives are already quick-stopped); in fault the first fault's message stays.
* Fallback is bounded: a retreat that would make more than ``max_fallback_steps`` consecutive
  retreats, or more than ``max_fallback_retreat_rad`` of insertion retreat, is not sent: ``HOLD``,
  fault, reason ``EXHAUSTED``, and a message that says what to check. Executed decisions, RESET and
  ENABLE end an episode; PAUSE / RESUME do not.
* Wall contacts are bounded per stage too, not only in a row: a wall-contact retreat (model or local)
  that would be the stage's ``max_wall_contacts_per_stage`` + 1st is not sent: ``HOLD``, fault, reason
  ``WALL_CONTACT_LIMIT``. A new stage and RESET start the count again; decisions in between do not.
* Every ``MOVE`` target is ``clamp(setpoint, setpoint + delta(action))`` and becomes the setpoint.
  ``PositionSynced`` (idle only) makes the drives' actual position the setpoint, so that the first
  move after start or a reset is rate-limited from where the endoscope really is; a position
  outside the joint limits latches a fault.

Commands: ``MOVE`` sends ``target`` to the drives; ``HOLD`` sends nothing new (the drives keep the
setpoint); ``QUICK_STOP`` is the drives' quick stop. ``None``: nothing for the drives to do.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

from edge_agent.config import EdgeConfig, KinematicsConfig, SupervisorConfig
from edge_agent.kinematics import clamp, delta, within_limits
from services.config import ConfigError
from services.decision_rule import is_wall_contact_label
from services.domain import Action, Box, ControlCommand, FallbackReason, Joints, Mode, Stage, Target

log = logging.getLogger(__name__)

# Float sums of equal steps (0.4 × 5 = 2.0000000000000004) must not exhaust a bound they meet exactly.
_RETREAT_TOLERANCE_RAD = 1e-9


# --- settings ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SupervisorSettings:
    """Kinematics and fallback bounds the supervisor enforces; copied and validated on creation.

    Raises ``ConfigError`` for a setting that would make a rule meaningless (a non-positive rate
    limit, limits that exclude the zero pose, a retreat that does not retreat …).
    """

    kinematics: KinematicsConfig = field(default_factory=KinematicsConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)

    @classmethod
    def from_config(cls, config: EdgeConfig) -> SupervisorSettings:
        """The edge config's ``kinematics`` and ``supervisor`` sections. Raises ``ConfigError``."""
        return cls(config.kinematics, config.supervisor)

    def __post_init__(self) -> None:
        # Private copies: the configs are mutable dataclasses, and the bounds must not change
        # under a running supervisor.
        object.__setattr__(self, "kinematics", dataclasses.replace(self.kinematics))
        object.__setattr__(self, "supervisor", dataclasses.replace(self.supervisor))
        k, s = self.kinematics, self.supervisor
        for name in (
            "bend_step_rad",
            "insertion_step_rad",
            "theta_x_limit_rad",
            "theta_y_limit_rad",
            "theta_z_min_rad",
            "theta_z_max_rad",
            "max_step_rad",
        ):
            if not math.isfinite(getattr(k, name)):
                raise ConfigError(f"kinematics.{name} must be a finite number, not {getattr(k, name)}")
        if k.max_step_rad <= 0:
            raise ConfigError(f"kinematics.max_step_rad must be positive, not {k.max_step_rad}")
        if k.insertion_step_rad <= 0:
            raise ConfigError(
                f"kinematics.insertion_step_rad must be positive (backward must retreat), not {k.insertion_step_rad}"
            )
        if k.bend_step_rad < 0:
            raise ConfigError(f"kinematics.bend_step_rad must not be negative, not {k.bend_step_rad}")
        if k.theta_x_limit_rad < 0 or k.theta_y_limit_rad < 0:
            raise ConfigError("kinematics.theta_x_limit_rad and theta_y_limit_rad must not be negative")
        if not k.theta_z_min_rad <= 0.0 <= k.theta_z_max_rad:
            raise ConfigError(
                f"kinematics.theta_z_min_rad ({k.theta_z_min_rad}) .. theta_z_max_rad "
                f"({k.theta_z_max_rad}) must contain 0, the supervisor's starting set-point"
            )
        if s.max_fallback_steps < 0:
            raise ConfigError(f"supervisor.max_fallback_steps must not be negative, not {s.max_fallback_steps}")
        if s.max_wall_contacts_per_stage < 0:
            raise ConfigError(
                f"supervisor.max_wall_contacts_per_stage must not be negative, not {s.max_wall_contacts_per_stage}"
            )
        if not (math.isfinite(s.max_fallback_retreat_rad) and s.max_fallback_retreat_rad >= 0):
            raise ConfigError(
                f"supervisor.max_fallback_retreat_rad must be a finite number ≥ 0, not {s.max_fallback_retreat_rad}"
            )


# --- state ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SupervisorCounters:
    """Totals since start; reset never clears them (they are the session's record)."""

    # Decisions executed as the model asked (possibly clamped; stop included).
    executed: int = 0
    # Decisions and failures discarded because they were not for the outstanding request.
    discarded: int = 0
    # Fallback retreats sent (every reason).
    retreats: int = 0
    # Decisions replaced by a retreat because the local detector reported wall contact.
    overrides: int = 0
    # Wall-contact retreats sent (model or local), every stage.
    wall_contacts: int = 0
    # MOVE commands whose target was clamped.
    clamped: int = 0
    # Faults latched (exhausted fallback, wall contacts, stale camera, drive fault, position out of limits).
    faults: int = 0
    # Operator controls refused or ignored.
    refused: int = 0


@dataclass(frozen=True, slots=True)
class SupervisorState:
    """Everything the supervisor knows; a new instance after every event."""

    mode: Mode = Mode.IDLE
    # The operator's current stage; ENABLE needs one.
    stage: Stage | None = None
    # Bumped by every event that must invalidate the request in flight.
    epoch: int = 0
    # Sequence number the next BeginStep allocates (never reused, across epochs too).
    next_seq: int = 0
    # (epoch, seq) of the one request whose reply may still act, or None.
    outstanding: tuple[int, int] | None = None
    # Last commanded (clamped) target: what the drives are holding or moving to.
    setpoint: Joints = field(default_factory=Joints)
    # True once the drives' actual position was synced in idle since start or the last reset.
    position_synced: bool = False
    # Consecutive retreats of the current fallback episode and their insertion distance, roller rad.
    fallback_steps: int = 0
    fallback_retreat_rad: float = 0.0
    # Wall-contact retreats sent since the current stage was set (or the last reset).
    stage_wall_contacts: int = 0
    # Reason of the last fallback, override or fault (EdgeState.last_fallback_reason).
    last_reason: FallbackReason | None = None
    # Operator-readable message of the latched fault ("" when none).
    fault: str = ""
    # Why the last operator control was refused ("" when it was accepted).
    refused: str = ""
    # The local camera-rate detector currently reports wall contact.
    wall_contact: bool = False
    counters: SupervisorCounters = SupervisorCounters()

    @property
    def last_seq(self) -> int:
        """Sequence number of the last request allocated (−1 before the first)."""
        return self.next_seq - 1


# --- events -----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Control:
    """An operator control: enable, pause, resume, estop, reset."""

    command: ControlCommand


@dataclass(frozen=True, slots=True)
class StageChanged:
    stage: Stage


@dataclass(frozen=True, slots=True)
class BeginStep:
    """Start a model step: in autonomous/fallback allocates ``state.outstanding``."""


@dataclass(frozen=True, slots=True)
class DecisionArrived:
    """A parsed, schema-valid decision for request (epoch, seq)."""

    epoch: int
    seq: int
    target: Target
    box: Box
    action: Action


@dataclass(frozen=True, slots=True)
class RequestFailed:
    """Request (epoch, seq) (the request, not whatever reply came back) got no valid decision."""

    epoch: int
    seq: int
    reason: FallbackReason


@dataclass(frozen=True, slots=True)
class WallContactChanged:
    """The local, model-independent detector's verdict changed (camera rate)."""

    in_contact: bool


@dataclass(frozen=True, slots=True)
class CameraStale:
    """No fresh frame: the edge would be moving blind. ``detail`` goes into the fault message."""

    detail: str = ""


@dataclass(frozen=True, slots=True)
class DriveFault:
    """A drive faulted, stopped answering or reported an emergency; ``message`` names it."""

    message: str


@dataclass(frozen=True, slots=True)
class PositionSynced:
    """The drives' actual position, reported in idle (after connecting and after every reset).

    Becomes the set-point the next moves start from, so that an endoscope moved by hand while the
    drives were stopped is not jerked back to the old set-point. Ignored outside idle; a position
    outside the joint limits latches a fault.
    """

    actual: Joints


Event = (
    Control
    | StageChanged
    | BeginStep
    | DecisionArrived
    | RequestFailed
    | WallContactChanged
    | CameraStale
    | DriveFault
    | PositionSynced
)


# --- commands ---------------------------------------------------------------------------------------


class CommandKind(enum.StrEnum):
    MOVE = "move"  # send ``target`` to the drives
    HOLD = "hold"  # send nothing new: the drives keep the last set-point
    QUICK_STOP = "quick_stop"  # the drives' quick stop


@dataclass(frozen=True, slots=True, kw_only=True)
class Command:
    """What the drives must do, and why: the record of what was actually sent.

    ``target`` is the clamped set-point (for HOLD / QUICK_STOP: the set-point being held);
    ``requested`` is ``setpoint + delta(action)`` before clamping; ``mode`` is the mode after the event.
    """

    kind: CommandKind
    action: Action | None
    target: Joints
    requested: Joints
    clamped: bool
    reason: FallbackReason | None
    mode: Mode


# --- the pure core ----------------------------------------------------------------------------------


def transition(
    state: SupervisorState, event: Event, settings: SupervisorSettings
) -> tuple[SupervisorState, Command | None]:
    """The next state and the command for the drives (``None``: nothing to do). Pure; never raises
    for any event of the ``Event`` union (``TypeError`` for anything else)."""
    match event:
        case Control(command=command):
            return _on_control(state, command)
        case StageChanged(stage=stage):
            if stage is state.stage:
                return state, None
            return _invalidate(state, stage=stage, stage_wall_contacts=0), None
        case BeginStep():
            if not state.mode.moves:
                return state, None
            return replace(state, outstanding=(state.epoch, state.next_seq), next_seq=state.next_seq + 1), None
        case DecisionArrived():
            return _on_decision(state, event, settings)
        case RequestFailed(epoch=epoch, seq=seq, reason=reason):
            if not state.mode.moves or state.outstanding != (epoch, seq):
                return _count(state, discarded=1), None
            return _retreat(replace(state, outstanding=None), reason, settings)
        case WallContactChanged(in_contact=in_contact):
            return _on_wall_contact(state, in_contact, settings)
        case CameraStale(detail=detail):
            what = f"camera stale ({detail})" if detail else "camera stale"
            check = "check the camera and its cable, then reset"
            message = f"{what}: no fresh endoscope frame, nothing may move; {check}"
            return _latch(state, FallbackReason.CAMERA_STALE, message, CommandKind.HOLD)
        case DriveFault(message=detail):
            # The motor bus's messages say what to check; others get the general advice.
            advice = "check the drives, their power and the CAN bus, then reset"
            message = f"drive fault: {detail}" + ("" if detail.endswith("then reset") else f"; {advice}")
            return _latch(state, FallbackReason.DRIVE_FAULT, message, CommandKind.QUICK_STOP)
        case PositionSynced(actual=actual):
            if state.mode is not Mode.IDLE:
                return state, None
            if not within_limits(actual, settings.kinematics):
                message = (
                    f"drive position {_fmt(actual)} is outside the joint limits: move the endoscope "
                    "back into range by hand or check the kinematics limits, then reset"
                )
                return _latch(state, FallbackReason.DRIVE_FAULT, message, CommandKind.HOLD)
            return replace(state, setpoint=actual, position_synced=True), None
    raise TypeError(f"not a supervisor event: {event!r}")


def _on_control(state: SupervisorState, command: ControlCommand) -> tuple[SupervisorState, Command | None]:
    mode = state.mode
    if command is ControlCommand.ESTOP:
        # Wins over everything, in every mode, every time (a repeated estop repeats the quick stop).
        after = _invalidate(state, mode=Mode.ESTOP, refused="")
        return after, _hold(after, CommandKind.QUICK_STOP, None)
    if command is ControlCommand.PAUSE:
        if mode.moves:
            after = _invalidate(state, mode=Mode.PAUSED, refused="")
            return after, _hold(after, CommandKind.HOLD, None)
        return _refuse(state, f"pause ignored: {_why_still(state)}")
    if command is ControlCommand.RESUME:
        if mode is Mode.PAUSED:
            return _invalidate(state, mode=Mode.AUTONOMOUS, refused=""), None
        return _refuse(state, f"resume ignored: not paused, {_why_still(state)}")
    if command is ControlCommand.RESET:
        if mode in (Mode.FAULT, Mode.ESTOP):
            after = _invalidate(
                state,
                mode=Mode.IDLE,
                fault="",
                refused="",
                fallback_steps=0,
                fallback_retreat_rad=0.0,
                stage_wall_contacts=0,
                last_reason=None,
                position_synced=False,  # the drives were stopped: re-sync before enable
            )
            return after, None
        return _refuse(state, f"reset ignored: no fault or estop to clear, {_why_still(state)}")
    # ENABLE
    if mode is Mode.IDLE and state.stage is None:
        return _refuse(state, "enable refused: no stage set; choose entry, lumen or calculus first")
    if mode is Mode.IDLE and not state.position_synced:
        return _refuse(
            state,
            "enable refused: no drive position reported since start or reset; "
            "check that the drives are connected and enabled",
        )
    if mode is Mode.IDLE:
        return _invalidate(state, mode=Mode.AUTONOMOUS, refused="", fallback_steps=0, fallback_retreat_rad=0.0), None
    if mode is Mode.PAUSED:
        return _refuse(state, "enable refused: paused; resume instead")
    if mode in (Mode.FAULT, Mode.ESTOP):
        return _refuse(state, f"enable refused: {_why_still(state)}; reset first")
    return _refuse(state, f"enable ignored: already {mode}")


def _on_decision(
    state: SupervisorState, decision: DecisionArrived, settings: SupervisorSettings
) -> tuple[SupervisorState, Command | None]:
    if not state.mode.moves or state.outstanding != (decision.epoch, decision.seq):
        return _count(state, discarded=1), None
    state = replace(state, outstanding=None)  # consumed: a duplicate reply is discarded
    if not decision.box.is_valid():
        return _retreat(state, FallbackReason.MALFORMED, settings)
    # Target "wall" with any action is the model reporting contact too: never follow its action then.
    if decision.target is Target.WALL or is_wall_contact_label(decision.box, decision.action):
        return _retreat(state, FallbackReason.WALL_CONTACT_MODEL, settings)
    if state.wall_contact:
        return _retreat(_count(state, overrides=1), FallbackReason.WALL_CONTACT_LOCAL, settings)
    after = replace(state, mode=Mode.AUTONOMOUS, fallback_steps=0, fallback_retreat_rad=0.0)
    if decision.action is Action.STOP:
        after = _count(after, executed=1)
        return after, Command(
            kind=CommandKind.HOLD,
            action=Action.STOP,
            target=after.setpoint,
            requested=after.setpoint,
            clamped=False,
            reason=None,
            mode=after.mode,
        )
    requested = state.setpoint + delta(decision.action, settings.kinematics)
    target, clamped = clamp(state.setpoint, requested, settings.kinematics)
    after = _count(replace(after, setpoint=target), executed=1, clamped=int(clamped))
    return after, Command(
        kind=CommandKind.MOVE,
        action=decision.action,
        target=target,
        requested=requested,
        clamped=clamped,
        reason=None,
        mode=after.mode,
    )


def _on_wall_contact(
    state: SupervisorState, in_contact: bool, settings: SupervisorSettings
) -> tuple[SupervisorState, Command | None]:
    if not in_contact:
        return replace(state, wall_contact=False), None
    if state.wall_contact:
        # Not a change: the retreat for this contact was already taken, and every decision while it
        # lasts is replaced by another (bounded) retreat.
        return state, None
    if not state.mode.moves:
        return _invalidate(state, wall_contact=True), None
    # The retreat (or the exhaustion fault) bumps the epoch: the reply in flight can never execute.
    return _retreat(replace(state, wall_contact=True), FallbackReason.WALL_CONTACT_LOCAL, settings)


def _retreat(
    state: SupervisorState, reason: FallbackReason, settings: SupervisorSettings
) -> tuple[SupervisorState, Command]:
    """One bounded fallback retreat, or HOLD and a latched fault when it would exceed a bound."""
    bounds = settings.supervisor
    wall = reason.is_wall_contact
    if wall and state.stage_wall_contacts + 1 > bounds.max_wall_contacts_per_stage:
        after = _count(
            _invalidate(
                state,
                mode=Mode.FAULT,
                fault=_wall_contact_limit_message(state, settings),
                last_reason=FallbackReason.WALL_CONTACT_LIMIT,
            ),
            faults=1,
        )
        return after, _hold(after, CommandKind.HOLD, FallbackReason.WALL_CONTACT_LIMIT)
    requested = state.setpoint + delta(Action.BACKWARD, settings.kinematics)
    target, clamped = clamp(state.setpoint, requested, settings.kinematics)
    steps = state.fallback_steps + 1
    retreated = state.fallback_retreat_rad + abs(target.theta_z - state.setpoint.theta_z)
    if steps > bounds.max_fallback_steps or retreated > bounds.max_fallback_retreat_rad + _RETREAT_TOLERANCE_RAD:
        after = _count(
            _invalidate(
                state,
                mode=Mode.FAULT,
                fault=_exhausted_message(state, reason, settings),
                last_reason=FallbackReason.EXHAUSTED,
            ),
            faults=1,
        )
        return after, _hold(after, CommandKind.HOLD, FallbackReason.EXHAUSTED)
    after = _count(
        _invalidate(
            state,
            mode=Mode.FALLBACK,
            setpoint=target,
            fallback_steps=steps,
            fallback_retreat_rad=retreated,
            stage_wall_contacts=state.stage_wall_contacts + int(wall),
            last_reason=reason,
        ),
        retreats=1,
        wall_contacts=int(wall),
        clamped=int(clamped),
    )
    return after, Command(
        kind=CommandKind.MOVE,
        action=Action.BACKWARD,
        target=target,
        requested=requested,
        clamped=clamped,
        reason=reason,
        mode=after.mode,
    )


def _exhausted_message(state: SupervisorState, reason: FallbackReason, settings: SupervisorSettings) -> str:
    bounds = settings.supervisor
    if reason.is_request_failure:
        check = "check the model server"
    elif reason.is_wall_contact:
        check = "check the endoscope's position against the wall"
    else:
        check = "check the edge agent's log"
    n = state.fallback_steps
    spent = f"{n} retreat" if n == 1 else f"{n} retreats"
    if n + 1 <= bounds.max_fallback_steps:  # the distance bound is the one hit: say how far
        limit = bounds.max_fallback_retreat_rad
        spent += f" and {state.fallback_retreat_rad:.2f} of {limit:.2f} rad of insertion retreat"
    return f"fallback exhausted after {spent} (last: {reason}): {check}, then reset"


def _wall_contact_limit_message(state: SupervisorState, settings: SupervisorSettings) -> str:
    limit = settings.supervisor.max_wall_contacts_per_stage
    where = state.stage.label if state.stage is not None else "this stage"
    return (
        f"wall contact limit: {state.stage_wall_contacts} wall contacts in {where} already (at most {limit} "
        "per stage), and one more: the endoscope keeps hitting the wall; check its position and the model, "
        "then reset"
    )


def _latch(
    state: SupervisorState, reason: FallbackReason, message: str, kind: CommandKind
) -> tuple[SupervisorState, Command | None]:
    if state.mode is Mode.ESTOP:
        # The drives are already quick-stopped; keep the note for the operator, stay in estop.
        return replace(state, fault=state.fault or message), None
    if state.mode is Mode.FAULT:
        # Keep the first fault's message (the root cause); still stop the drives as asked.
        return state, _hold(state, kind, reason)
    after = _count(_invalidate(state, mode=Mode.FAULT, fault=message, last_reason=reason), faults=1)
    return after, _hold(after, kind, reason)


def _invalidate(state: SupervisorState, **changes: object) -> SupervisorState:
    """Apply ``changes`` and bump the epoch, so that no request in flight can act any more."""
    return replace(state, epoch=state.epoch + 1, outstanding=None, **changes)  # type: ignore[arg-type]


def _hold(state: SupervisorState, kind: CommandKind, reason: FallbackReason | None) -> Command:
    return Command(
        kind=kind,
        action=None,
        target=state.setpoint,
        requested=state.setpoint,
        clamped=False,
        reason=reason,
        mode=state.mode,
    )


def _refuse(state: SupervisorState, why: str) -> tuple[SupervisorState, None]:
    return _count(replace(state, refused=why), refused=1), None


def _count(state: SupervisorState, **increments: int) -> SupervisorState:
    c = state.counters
    return replace(state, counters=replace(c, **{k: getattr(c, k) + v for k, v in increments.items()}))


def _why_still(state: SupervisorState) -> str:
    if state.mode is Mode.FAULT:
        return f"fault latched ({state.fault})"
    if state.mode is Mode.ESTOP:
        return "emergency stop"
    return f"the supervisor is {state.mode}"


def _fmt(joints: Joints) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in joints.as_tuple()) + ") rad"


# --- the thread-safe shell --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Transition:
    """One handled event, as listeners see it."""

    before: SupervisorState
    event: Event
    after: SupervisorState
    command: Command | None


Listener = Callable[[Transition], None]


class Supervisor:
    """Serialises events from every thread (edge loop, camera, control subscriber, drives) through
    ``transition`` under one lock.

    Listeners run under that lock, in transition order: a drive sink registered as a listener
    therefore sends commands in exactly the order they were decided, so a MOVE decided before an
    estop can never reach the drives after its QUICK_STOP. (A caller that sends the command returned
    by ``handle`` itself has no such guarantee against other threads.) Listeners must be quick and
    must not call back into the supervisor (that raises ``RuntimeError``); an exception in a
    listener is logged and counted in ``listener_errors``, and the other listeners still run.
    """

    def __init__(
        self,
        settings: SupervisorSettings,
        state: SupervisorState | None = None,
        listeners: Iterable[Listener] = (),
    ) -> None:
        self.settings = settings
        self._state = state if state is not None else SupervisorState()
        self._listeners = list(listeners)
        self._lock = threading.Lock()
        self._dispatching: int | None = None  # thread id while listeners run, to catch re-entry
        self.listener_errors = 0

    @classmethod
    def from_config(cls, config: EdgeConfig, listeners: Iterable[Listener] = ()) -> Supervisor:
        """A supervisor in idle with the edge config's bounds. Raises ``ConfigError``."""
        return cls(SupervisorSettings.from_config(config), listeners=listeners)

    @property
    def state(self) -> SupervisorState:
        with self._lock:
            return self._state

    def add_listener(self, listener: Listener) -> None:
        with self._lock:
            self._listeners.append(listener)

    def handle(self, event: Event) -> Command | None:
        """Apply one event; returns the command for the drives (``None``: nothing to do).

        Raises ``RuntimeError`` when called from inside a listener.
        """
        return self._handle(event)[1]

    def begin_step(self) -> tuple[int, int] | None:
        """Handle ``BeginStep`` and return the (epoch, seq) the request must carry, atomically;
        ``None`` when no step may run (not autonomous or fallback)."""
        return self._handle(BeginStep())[0].outstanding

    def _handle(self, event: Event) -> tuple[SupervisorState, Command | None]:
        if self._dispatching == threading.get_ident():
            raise RuntimeError(
                f"a supervisor listener called back into the supervisor with {event!r}; listeners must only observe"
            )
        with self._lock:
            before = self._state
            after, command = transition(before, event, self.settings)
            self._state = after
            record = Transition(before, event, after, command)
            self._dispatching = threading.get_ident()
            try:
                for listener in self._listeners:
                    try:
                        listener(record)
                    except Exception:
                        self.listener_errors += 1
                        log.exception("supervisor listener %r failed on %r", listener, event)
            finally:
                self._dispatching = None
            return after, command
