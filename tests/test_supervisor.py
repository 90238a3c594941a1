"""The safety supervisor: its rules as a table, its invariants under random event sequences, its shell."""

from __future__ import annotations

import dataclasses
import itertools
import math
import threading
import time
from dataclasses import replace

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from edge_agent.config import KinematicsConfig, SupervisorConfig
from edge_agent.kinematics import clamp, delta, within_limits
from edge_agent.supervisor import (
    BeginStep,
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
    SupervisorSettings,
    SupervisorState,
    Transition,
    WallContactChanged,
    transition,
)
from services.config import ConfigError
from services.decision_rule import is_wall_contact_label
from services.domain import (
    WHOLE_IMAGE,
    Action,
    Box,
    ControlCommand,
    FallbackReason,
    Joints,
    Mode,
    Stage,
    Target,
)
from tests.test_kinematics import configs as kinematics_configs

SETTINGS = SupervisorSettings()  # max 4 retreats, 2.0 rad; insertion 0.4 rad; step limit 0.5 rad
EPOCH, SEQ = 3, 7
CENTRE = Box(0.4, 0.4, 0.2, 0.2)
NEAR_WHOLE = Box(0.01, 0.01, 0.985, 0.985)  # inside is_wall_contact_label's tolerance
HOME = Joints(0.1, -0.2, 5.0)

ENABLE, PAUSE, RESUME, ESTOP, RESET = (Control(c) for c in ControlCommand)
REQUEST_FAILURES = (
    FallbackReason.DEADLINE_MISS,
    FallbackReason.NO_SERVER,
    FallbackReason.MALFORMED,
    FallbackReason.STALE,
    FallbackReason.WRONG_EPOCH,
    FallbackReason.FORMAT_FAILURE,
    FallbackReason.SERVER_ERROR,
    FallbackReason.UNACCEPTED_MODEL,
    FallbackReason.UNAUTHENTICATED,
    FallbackReason.CONFLICTING_REPLIES,
)


def make(mode: Mode, **changes: object) -> SupervisorState:
    """A consistent state in ``mode``: stage set, position synced, a request outstanding when moving."""
    state = SupervisorState(
        mode=mode,
        stage=Stage.ENTRY_NAVIGATION,
        epoch=EPOCH,
        next_seq=SEQ + 1,
        outstanding=(EPOCH, SEQ) if mode.moves else None,
        setpoint=HOME,
        position_synced=True,
        fault="drive fault: bend X: check …" if mode is Mode.FAULT else "",
    )
    return replace(state, **changes)  # type: ignore[arg-type]


def decision(
    action: Action, box: Box = CENTRE, target: Target = Target.PAPILLA, epoch: int = EPOCH, seq: int = SEQ
) -> DecisionArrived:
    return DecisionArrived(epoch, seq, target, box, action)


def failed(reason: FallbackReason = FallbackReason.DEADLINE_MISS, epoch: int = EPOCH, seq: int = SEQ) -> RequestFailed:
    return RequestFailed(epoch, seq, reason)


MOVE, HOLD, QUICK_STOP = CommandKind.MOVE, CommandKind.HOLD, CommandKind.QUICK_STOP
# Modes, short so that a table row fits a line.
AU, FB, PA, ID, FT, ES = Mode.AUTONOMOUS, Mode.FALLBACK, Mode.PAUSED, Mode.IDLE, Mode.FAULT, Mode.ESTOP
R = FallbackReason
NOT_MOVING = (PA, ID, FT, ES)

Row = tuple[str, SupervisorState, Event, Mode, CommandKind | None, Action | None, FallbackReason | None]
LEFT_UP, RIGHT, UP, FWD, BACK, STOP = (
    Action.LEFT_UP,
    Action.RIGHT,
    Action.UP,
    Action.FORWARD,
    Action.BACKWARD,
    Action.STOP,
)
WALL_M, WALL_L, WALL_LIMIT = R.WALL_CONTACT_MODEL, R.WALL_CONTACT_LOCAL, R.WALL_CONTACT_LIMIT
WC = SETTINGS.supervisor.max_wall_contacts_per_stage
LUMEN = StageChanged(Stage.LUMEN_TRAVERSAL)
EMCY = DriveFault("bend X: EMCY 0x8130")
ALL_BUT_ESTOP = (AU, FB, PA, ID, FT)

# (id, start state, event) → (mode after, command kind or None, command action, command reason)
# fmt: off
TABLE: list[Row] = [
    # --- operator controls
    ("enable-idle", make(ID), ENABLE, AU, None, None, None),
    ("enable-idle-no-stage", make(ID, stage=None), ENABLE, ID, None, None, None),
    ("enable-idle-not-synced", make(ID, position_synced=False), ENABLE, ID, None, None, None),
    ("enable-fault-refused", make(FT), ENABLE, FT, None, None, None),
    ("enable-estop-refused", make(ES), ENABLE, ES, None, None, None),
    ("enable-paused-refused", make(PA), ENABLE, PA, None, None, None),
    ("enable-autonomous-noop", make(AU), ENABLE, AU, None, None, None),
    ("enable-fallback-noop", make(FB), ENABLE, FB, None, None, None),
    ("pause-autonomous", make(AU), PAUSE, PA, HOLD, None, None),
    ("pause-fallback", make(FB), PAUSE, PA, HOLD, None, None),
    *((f"pause-{m}-noop", make(m), PAUSE, m, None, None, None) for m in NOT_MOVING),
    ("resume-paused", make(PA), RESUME, AU, None, None, None),
    *((f"resume-{m}-noop", make(m), RESUME, m, None, None, None) for m in (AU, FB, ID, FT, ES)),
    *((f"estop-{m}", make(m), ESTOP, ES, QUICK_STOP, None, None) for m in Mode),
    ("reset-fault", make(FT), RESET, ID, None, None, None),
    ("reset-estop", make(ES), RESET, ID, None, None, None),
    *((f"reset-{m}-noop", make(m), RESET, m, None, None, None) for m in (AU, FB, PA, ID)),
    # --- stage and step
    *((f"stage-{m}", make(m), LUMEN, m, None, None, None) for m in Mode),
    *((f"begin-step-{m}", make(m), BeginStep(), m, None, None, None) for m in Mode),
    # --- the current decision
    ("decision-bend", make(AU), decision(RIGHT), AU, MOVE, RIGHT, None),
    ("decision-diagonal", make(AU), decision(LEFT_UP), AU, MOVE, LEFT_UP, None),
    ("decision-forward", make(AU), decision(FWD), AU, MOVE, FWD, None),
    ("decision-backward-small-box", make(AU), decision(BACK), AU, MOVE, BACK, None),
    ("decision-stop-holds", make(AU), decision(STOP), AU, HOLD, STOP, None),
    ("decision-in-fallback-recovers", make(FB), decision(UP), AU, MOVE, UP, None),
    ("model-wall-label", make(AU), decision(BACK, WHOLE_IMAGE), FB, MOVE, BACK, WALL_M),
    ("model-wall-label-tolerance", make(AU), decision(BACK, NEAR_WHOLE), FB, MOVE, BACK, WALL_M),
    ("model-wall-target-forward", make(AU), decision(FWD, target=Target.WALL), FB, MOVE, BACK, WALL_M),
    ("model-wall-label-in-fallback", make(FB), decision(BACK, WHOLE_IMAGE), FB, MOVE, BACK, WALL_M),
    ("local-wall-overrides-forward", make(AU, wall_contact=True), decision(FWD), FB, MOVE, BACK, WALL_L),
    ("local-wall-overrides-bend", make(AU, wall_contact=True), decision(RIGHT), FB, MOVE, BACK, WALL_L),
    ("local-wall-overrides-stop", make(FB, wall_contact=True), decision(STOP), FB, MOVE, BACK, WALL_L),
    ("invalid-box-malformed", make(AU), decision(FWD, Box(0.5, 0.5, 0.0, 0.1)), FB, MOVE, BACK, R.MALFORMED),
    ("nan-box-malformed", make(AU), decision(FWD, Box(math.nan, 0.5, 0.1, 0.1)), FB, MOVE, BACK, R.MALFORMED),
    # --- decisions that are not the outstanding request's: never move
    ("decision-old-epoch", make(AU), decision(FWD, epoch=EPOCH - 1), AU, None, None, None),
    ("decision-newer-epoch", make(AU), decision(FWD, epoch=EPOCH + 1), AU, None, None, None),
    ("decision-old-seq", make(AU), decision(FWD, seq=SEQ - 1), AU, None, None, None),
    ("decision-nothing-outstanding", make(AU, outstanding=None), decision(FWD), AU, None, None, None),
    ("decision-old-in-fallback", make(FB), decision(FWD, seq=SEQ + 1), FB, None, None, None),
    ("wall-label-old-seq", make(AU), decision(BACK, WHOLE_IMAGE, seq=SEQ - 1), AU, None, None, None),
    # ... nor in a mode that does not move, even with a (forged) matching outstanding request
    *((f"decision-in-{m}", make(m, outstanding=(EPOCH, SEQ)), decision(FWD), m, None, None, None)
      for m in NOT_MOVING),
    # --- request failures
    *((f"failed-{r}", make(AU), failed(r), FB, MOVE, BACK, r) for r in REQUEST_FAILURES),
    ("failed-in-fallback", make(FB, fallback_steps=2), failed(), FB, MOVE, BACK, R.DEADLINE_MISS),
    ("failed-old-epoch", make(AU), failed(epoch=EPOCH - 1), AU, None, None, None),
    ("failed-old-seq", make(FB), failed(seq=SEQ - 1), FB, None, None, None),
    *((f"failed-in-{m}", make(m, outstanding=(EPOCH, SEQ)), failed(), m, None, None, None)
      for m in NOT_MOVING),
    # --- bounded fallback
    ("exhausted-by-count", make(FB, fallback_steps=4), failed(), FT, HOLD, None, R.EXHAUSTED),
    ("exhausted-by-distance", make(FB, fallback_retreat_rad=1.8), failed(), FT, HOLD, None, R.EXHAUSTED),
    ("exhausted-by-wall-label", make(FB, fallback_steps=4), decision(BACK, WHOLE_IMAGE), FT, HOLD, None,
     R.EXHAUSTED),
    ("exhausted-by-local-wall", make(FB, fallback_steps=4), WallContactChanged(True), FT, HOLD, None,
     R.EXHAUSTED),
    ("last-allowed-retreat", make(FB, fallback_steps=3, fallback_retreat_rad=1.2), failed(), FB, MOVE, BACK,
     R.DEADLINE_MISS),
    # --- wall contacts bounded per stage, whatever came in between
    ("wall-limit-model-label", make(AU, stage_wall_contacts=WC), decision(BACK, WHOLE_IMAGE), FT, HOLD, None,
     WALL_LIMIT),
    ("wall-limit-model-target", make(AU, stage_wall_contacts=WC), decision(FWD, target=Target.WALL), FT, HOLD,
     None, WALL_LIMIT),
    ("wall-limit-local", make(AU, stage_wall_contacts=WC), WallContactChanged(True), FT, HOLD, None, WALL_LIMIT),
    ("wall-limit-local-override", make(FB, wall_contact=True, stage_wall_contacts=WC), decision(FWD), FT, HOLD,
     None, WALL_LIMIT),
    ("wall-last-allowed", make(AU, stage_wall_contacts=WC - 1), WallContactChanged(True), FB, MOVE, BACK, WALL_L),
    ("wall-limit-other-failures-retreat", make(AU, stage_wall_contacts=WC), failed(), FB, MOVE, BACK,
     R.DEADLINE_MISS),
    ("wall-limit-decisions-execute", make(AU, stage_wall_contacts=WC), decision(FWD), AU, MOVE, FWD, None),
    # --- the local wall-contact detector
    ("local-wall-autonomous", make(AU), WallContactChanged(True), FB, MOVE, BACK, WALL_L),
    ("local-wall-fallback", make(FB), WallContactChanged(True), FB, MOVE, BACK, WALL_L),
    ("local-wall-repeated", make(AU, wall_contact=True), WallContactChanged(True), AU, None, None, None),
    *((f"local-wall-in-{m}", make(m), WallContactChanged(True), m, None, None, None) for m in NOT_MOVING),
    *((f"local-wall-clears-{m}", make(m, wall_contact=True), WallContactChanged(False), m, None, None, None)
      for m in Mode),
    # --- camera and drives
    *((f"camera-stale-{m}", make(m), CameraStale(), FT, HOLD, None, R.CAMERA_STALE) for m in ALL_BUT_ESTOP),
    ("camera-stale-estop", make(ES), CameraStale(), ES, None, None, None),
    *((f"drive-fault-{m}", make(m), EMCY, FT, QUICK_STOP, None, R.DRIVE_FAULT) for m in ALL_BUT_ESTOP),
    ("drive-fault-estop", make(ES), EMCY, ES, None, None, None),
    # --- the drives' actual position
    ("position-sync-idle", make(ID, position_synced=False), PositionSynced(HOME), ID, None, None, None),
    ("position-out-of-limits", make(ID), PositionSynced(Joints(0, 0, 41)), FT, HOLD, None, R.DRIVE_FAULT),
    ("position-nan", make(ID), PositionSynced(Joints(math.nan, 0, 0)), FT, HOLD, None, R.DRIVE_FAULT),
    *((f"position-sync-ignored-{m}", make(m), PositionSynced(Joints()), m, None, None, None)
      for m in (AU, FB, PA, FT, ES)),
]
# fmt: on


@pytest.mark.parametrize(
    ("start", "event", "mode", "kind", "action", "reason"),
    [row[1:] for row in TABLE],
    ids=[row[0] for row in TABLE],
)
def test_transition_table(
    start: SupervisorState,
    event: Event,
    mode: Mode,
    kind: CommandKind | None,
    action: Action | None,
    reason: FallbackReason | None,
) -> None:
    after, command = transition(start, event, SETTINGS)
    assert after.mode is mode
    if kind is None:
        assert command is None
        return
    assert command is not None
    assert (command.kind, command.action, command.reason, command.mode) == (kind, action, reason, mode)
    if kind is MOVE:
        assert action is not None
        assert command.requested == start.setpoint + delta(action, SETTINGS.kinematics)
        assert (command.target, command.clamped) == clamp(start.setpoint, command.requested, SETTINGS.kinematics)
        assert after.setpoint == command.target
    else:
        assert command.target == command.requested == after.setpoint == start.setpoint
    if reason is not None and kind is MOVE:
        assert after.last_reason is reason


def test_the_table_names_every_mode_event_and_reason() -> None:
    # Guards the table against silently losing a row family when the domain grows.
    assert {row[1].mode for row in TABLE} == set(Mode)
    assert {type(row[2]) for row in TABLE} >= {
        Control,
        StageChanged,
        BeginStep,
        DecisionArrived,
        RequestFailed,
        WallContactChanged,
        CameraStale,
        DriveFault,
        PositionSynced,
    }
    assert {row[6] for row in TABLE} >= set(FallbackReason)


# --- epochs and requests ----------------------------------------------------------------------------

BUMPS: list[tuple[str, SupervisorState, Event]] = [
    ("enable", make(ID), ENABLE),
    ("pause", make(AU), PAUSE),
    ("resume", make(PA), RESUME),
    ("estop", make(AU), ESTOP),
    ("reset", make(ES), RESET),
    ("stage-change", make(AU), StageChanged(Stage.LUMEN_TRAVERSAL)),
    ("request-failed", make(AU), failed()),
    ("model-wall-contact", make(AU), decision(Action.BACKWARD, WHOLE_IMAGE)),
    ("local-wall-contact", make(AU), WallContactChanged(True)),
    ("local-wall-contact-paused", make(PA), WallContactChanged(True)),
    ("exhausted", make(FB, fallback_steps=4), failed()),
    ("camera-stale", make(AU), CameraStale()),
    ("drive-fault", make(AU), DriveFault("roller A")),
]
NO_BUMPS: list[tuple[str, SupervisorState, Event]] = [
    ("begin-step", make(AU), BeginStep()),
    ("same-stage", make(AU), StageChanged(Stage.ENTRY_NAVIGATION)),
    ("refused-enable", make(FT), ENABLE),
    ("discarded-decision", make(AU), decision(Action.FORWARD, seq=SEQ - 1)),
    ("executed-decision", make(AU), decision(Action.RIGHT)),
    ("wall-contact-cleared", make(AU, wall_contact=True), WallContactChanged(False)),
]


@pytest.mark.parametrize(("start", "event"), [b[1:] for b in BUMPS], ids=[b[0] for b in BUMPS])
def test_epoch_bumps_invalidate_the_request_in_flight(start: SupervisorState, event: Event) -> None:
    after, _ = transition(start, event, SETTINGS)
    assert after.epoch == start.epoch + 1
    assert after.outstanding is None


@pytest.mark.parametrize(("start", "event"), [b[1:] for b in NO_BUMPS], ids=[b[0] for b in NO_BUMPS])
def test_epoch_kept(start: SupervisorState, event: Event) -> None:
    assert transition(start, event, SETTINGS)[0].epoch == start.epoch


def test_begin_step_allocates_the_outstanding_request() -> None:
    state = make(AU, outstanding=None)
    after, command = transition(state, BeginStep(), SETTINGS)
    assert command is None
    assert after.outstanding == (EPOCH, SEQ + 1)
    assert after.next_seq == SEQ + 2
    # AU second step supersedes the first: its reply can no longer act.
    again, _ = transition(after, BeginStep(), SETTINGS)
    assert again.outstanding == (EPOCH, SEQ + 2)
    late, command = transition(again, decision(Action.FORWARD, seq=SEQ + 1), SETTINGS)
    assert command is None
    assert late.counters.discarded == 1


def test_a_reply_is_consumed_once() -> None:
    after, first = transition(make(AU), decision(Action.RIGHT), SETTINGS)
    assert first is not None and first.kind is MOVE
    duplicate, second = transition(after, decision(Action.RIGHT), SETTINGS)
    assert second is None
    assert duplicate.setpoint == after.setpoint
    assert duplicate.counters.discarded == after.counters.discarded + 1


def test_a_discarded_reply_changes_nothing_but_the_count() -> None:
    start = make(AU)
    after, _ = transition(start, decision(Action.FORWARD, epoch=EPOCH - 1), SETTINGS)
    assert after == replace(start, counters=replace(start.counters, discarded=1))


def test_the_reply_in_flight_at_wall_contact_never_executes() -> None:
    state, retreat = transition(make(AU), WallContactChanged(True), SETTINGS)
    assert retreat is not None and retreat.action is Action.BACKWARD
    state, late = transition(state, decision(Action.FORWARD), SETTINGS)  # the request of epoch 3
    assert late is None
    assert state.setpoint == retreat.target


def test_the_reply_in_flight_at_a_stage_change_never_executes() -> None:
    state, _ = transition(make(AU), StageChanged(Stage.CALCULUS_LOCALISATION), SETTINGS)
    state, late = transition(state, decision(Action.FORWARD), SETTINGS)
    assert late is None and state.mode is AU


# --- fallback bounds and faults ---------------------------------------------------------------------


def step_and_fail(state: SupervisorState, reason: FallbackReason) -> tuple[SupervisorState, Command | None]:
    state, _ = transition(state, BeginStep(), SETTINGS)
    assert state.outstanding is not None
    return transition(state, RequestFailed(*state.outstanding, reason), SETTINGS)


def test_fallback_exhausts_after_max_retreats_with_an_operator_message() -> None:
    state = make(AU, outstanding=None)
    for n in range(1, 5):
        state, command = step_and_fail(state, R.DEADLINE_MISS)
        assert command is not None and command.kind is MOVE and command.action is Action.BACKWARD
        assert (state.mode, state.fallback_steps) == (FB, n)
    assert state.fallback_retreat_rad == pytest.approx(1.6)
    setpoint = state.setpoint
    state, command = step_and_fail(state, R.DEADLINE_MISS)
    assert command == Command(
        kind=HOLD, action=None, target=setpoint, requested=setpoint, clamped=False, reason=R.EXHAUSTED, mode=FT
    )
    assert state.mode is FT and state.setpoint == setpoint
    assert (
        state.fault == "fallback exhausted after 4 retreats (last: deadline_miss): check the model server, then reset"
    )
    assert state.last_reason is R.EXHAUSTED


def test_fallback_exhausted_by_distance_names_the_distance() -> None:
    after, _ = transition(make(FB, fallback_steps=1, fallback_retreat_rad=1.8), failed(), SETTINGS)
    assert after.fault == (
        "fallback exhausted after 1 retreat and 1.80 of 2.00 rad of insertion retreat "
        "(last: deadline_miss): check the model server, then reset"
    )


def test_wall_contact_exhaustion_points_at_the_endoscope() -> None:
    after, _ = transition(make(FB, fallback_steps=4), WallContactChanged(True), SETTINGS)
    assert "(last: wall_contact_local): check the endoscope's position against the wall, then reset" in after.fault


def test_a_retreat_that_meets_the_distance_bound_exactly_is_allowed() -> None:
    # 0.4 + 0.4 + 0.4 + 0.4 + 0.4 is 2.0000000000000004 in floats: that must not count as exceeding 2.0.
    exact = SupervisorSettings(supervisor=SupervisorConfig(max_fallback_steps=10, max_fallback_retreat_rad=2.0))
    state = make(AU, outstanding=None)
    for _ in range(5):
        state, command = transition(state, BeginStep(), exact)
        assert state.outstanding is not None
        state, command = transition(state, RequestFailed(*state.outstanding, R.NO_SERVER), exact)
        assert command is not None and command.kind is MOVE
    state, _ = transition(state, BeginStep(), exact)
    assert state.outstanding is not None
    state, command = transition(state, RequestFailed(*state.outstanding, R.NO_SERVER), exact)
    assert command is not None and command.reason is R.EXHAUSTED


def test_zero_allowed_retreats_fault_at_the_first_failure() -> None:
    none = SupervisorSettings(supervisor=SupervisorConfig(max_fallback_steps=0))
    after, command = transition(make(AU), failed(), none)
    assert command is not None and (command.kind, command.reason) == (HOLD, R.EXHAUSTED)
    assert after.mode is FT


def wall_contact(state: SupervisorState) -> tuple[SupervisorState, Command | None]:
    """One contact seen by the local detector, then cleared, then a good decision (ends the episode)."""
    state, command = transition(state, WallContactChanged(True), SETTINGS)
    if state.mode is FT:
        return state, command
    state, _ = transition(state, WallContactChanged(False), SETTINGS)
    state, _ = transition(state, BeginStep(), SETTINGS)
    assert state.outstanding is not None
    state, _ = transition(
        state, decision(Action.FORWARD, epoch=state.outstanding[0], seq=state.outstanding[1]), SETTINGS
    )
    return state, command


def test_wall_contacts_are_bounded_per_stage_not_only_in_a_row() -> None:
    """The weak model of the issue: 36 contacts in one 50-step trial, each followed by a good step, so
    that the consecutive-retreat bound never fires. The per-stage bound does, at contact WC + 1."""
    state = make(AU, outstanding=None)
    for n in range(1, WC + 1):
        state, command = wall_contact(state)
        assert command is not None and (command.kind, command.reason) == (MOVE, WALL_L)
        assert (state.mode, state.stage_wall_contacts, state.fallback_steps) == (AU, n, 0)
    setpoint = state.setpoint
    state, command = wall_contact(state)
    assert command == Command(
        kind=HOLD, action=None, target=setpoint, requested=setpoint, clamped=False, reason=WALL_LIMIT, mode=FT
    )
    assert state.mode is FT and state.last_reason is WALL_LIMIT
    assert state.fault == (
        f"wall contact limit: {WC} wall contacts in entry navigation already (at most {WC} per stage), and one "
        "more: the endoscope keeps hitting the wall; check its position and the model, then reset"
    )
    assert (state.counters.wall_contacts, state.counters.faults) == (WC, 1)


def test_the_wall_contact_count_restarts_with_a_stage_and_a_reset_only() -> None:
    state = make(AU, stage_wall_contacts=5)
    for event in (PAUSE, RESUME, decision(Action.LEFT), StageChanged(Stage.ENTRY_NAVIGATION)):
        state, _ = transition(state, event, SETTINGS)
        assert state.stage_wall_contacts == 5, event
    state, _ = transition(state, StageChanged(Stage.LUMEN_TRAVERSAL), SETTINGS)
    assert state.stage_wall_contacts == 0
    state, _ = transition(make(FT, stage_wall_contacts=WC), RESET, SETTINGS)
    assert (state.mode, state.stage_wall_contacts) == (ID, 0)
    # Model-reported contacts count as much as the local detector's.
    state, _ = transition(make(AU), decision(BACK, WHOLE_IMAGE), SETTINGS)
    assert state.stage_wall_contacts == 1


def test_zero_allowed_wall_contacts_fault_at_the_first() -> None:
    none = SupervisorSettings(supervisor=SupervisorConfig(max_wall_contacts_per_stage=0))
    after, command = transition(make(AU), WallContactChanged(True), none)
    assert command is not None and (command.kind, command.reason, after.mode) == (HOLD, WALL_LIMIT, FT)


def test_a_valid_decision_ends_the_fallback_episode() -> None:
    state, _ = transition(make(FB, fallback_steps=3, fallback_retreat_rad=1.2), decision(Action.LEFT), SETTINGS)
    assert (state.mode, state.fallback_steps, state.fallback_retreat_rad) == (AU, 0, 0.0)
    assert state.counters.executed == 1


def test_retreat_at_the_insertion_limit_is_clamped_and_still_counted() -> None:
    state = make(AU, setpoint=Joints(0.0, 0.0, SETTINGS.kinematics.theta_z_min_rad))
    after, command = transition(state, failed(), SETTINGS)
    assert command is not None and command.kind is MOVE and command.clamped
    assert command.target == state.setpoint
    assert (after.fallback_steps, after.fallback_retreat_rad, after.counters.clamped) == (1, 0.0, 1)


def test_a_move_at_the_joint_limit_is_clamped() -> None:
    state = make(AU, setpoint=Joints(1.18, 0.0, 0.0))
    after, command = transition(state, decision(Action.RIGHT_UP), SETTINGS)
    assert command is not None
    assert command.requested == Joints(1.18 + 0.06, 0.06, 0.0)
    assert command.target == Joints(1.2, 0.06, 0.0) and command.clamped
    assert after.setpoint == command.target and after.counters.clamped == 1


def test_a_latched_fault_needs_reset_position_sync_and_enable() -> None:
    state, _ = transition(make(AU), CameraStale("newest frame 0.53 s old"), SETTINGS)
    assert state.mode is FT
    assert state.fault.startswith("camera stale (newest frame 0.53 s old): no fresh endoscope frame")
    for event in (ENABLE, RESUME, PAUSE, BeginStep(), decision(Action.FORWARD), WallContactChanged(False)):
        state, command = transition(state, event, SETTINGS)
        assert state.mode is FT
        assert command is None or command.kind is not MOVE
    state, _ = transition(state, ENABLE, SETTINGS)
    assert state.refused.startswith("enable refused: fault latched (camera stale") and "reset first" in state.refused
    state, _ = transition(state, RESET, SETTINGS)
    assert (state.mode, state.fault, state.fallback_steps, state.last_reason) == (ID, "", 0, None)
    state, _ = transition(state, ENABLE, SETTINGS)
    assert state.mode is ID and "no drive position reported" in state.refused
    state, _ = transition(state, PositionSynced(Joints(0.0, 0.0, 2.0)), SETTINGS)
    state, _ = transition(state, ENABLE, SETTINGS)
    assert (state.mode, state.refused, state.setpoint) == (AU, "", Joints(0.0, 0.0, 2.0))


def test_the_first_fault_message_is_kept() -> None:
    state, _ = transition(make(AU), DriveFault("roller B: following error"), SETTINGS)
    state, command = transition(state, CameraStale(), SETTINGS)
    assert state.fault.startswith("drive fault: roller B: following error; check the drives")
    assert command is not None and command.kind is HOLD


def test_a_fault_during_estop_is_noted_and_estop_stays() -> None:
    state, command = transition(make(ES), DriveFault("bend Y: EMCY"), SETTINGS)
    assert command is None and state.mode is ES and state.fault.startswith("drive fault: bend Y")
    state, _ = transition(state, RESET, SETTINGS)
    assert (state.mode, state.fault) == (ID, "")


def test_refusals_say_why() -> None:
    cases = [
        (make(ID, stage=None), ENABLE, "enable refused: no stage set"),
        (make(ES), ENABLE, "enable refused: emergency stop; reset first"),
        (make(PA), ENABLE, "enable refused: paused; resume instead"),
        (make(AU), RESET, "reset ignored: no fault or estop to clear"),
        (make(ID), PAUSE, "pause ignored: the supervisor is idle"),
    ]
    for start, event, why in cases:
        after, _ = transition(start, event, SETTINGS)
        assert after.refused.startswith(why)
        assert after == replace(start, refused=after.refused, counters=replace(start.counters, refused=1))


def test_reset_keeps_the_stage_and_requires_a_new_position_sync() -> None:
    after, _ = transition(make(ES, fallback_steps=2, fallback_retreat_rad=0.8), RESET, SETTINGS)
    assert (after.stage, after.position_synced, after.fallback_retreat_rad) == (
        Stage.ENTRY_NAVIGATION,
        False,
        0.0,
    )


def test_unknown_events_are_a_type_error() -> None:
    with pytest.raises(TypeError, match="not a supervisor event"):
        transition(SupervisorState(), "estop", SETTINGS)  # type: ignore[arg-type]


# --- settings ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kinematics", "bounds", "message"),
    [
        (KinematicsConfig(max_step_rad=0.0), SupervisorConfig(), "max_step_rad must be positive"),
        (KinematicsConfig(insertion_step_rad=0.0), SupervisorConfig(), "backward must retreat"),
        (KinematicsConfig(bend_step_rad=-0.1), SupervisorConfig(), "bend_step_rad must not be negative"),
        (
            KinematicsConfig(theta_x_limit_rad=math.nan),
            SupervisorConfig(),
            "theta_x_limit_rad must be a finite",
        ),
        (KinematicsConfig(theta_z_min_rad=1.0), SupervisorConfig(), "must contain 0"),
        (
            KinematicsConfig(),
            SupervisorConfig(max_fallback_steps=-1),
            "max_fallback_steps must not be negative",
        ),
        (KinematicsConfig(), SupervisorConfig(max_fallback_retreat_rad=math.inf), "max_fallback_retreat_rad"),
        (KinematicsConfig(), SupervisorConfig(max_wall_contacts_per_stage=-1), "max_wall_contacts_per_stage"),
    ],
)
def test_settings_refuse_meaningless_bounds(
    kinematics: KinematicsConfig, bounds: SupervisorConfig, message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        SupervisorSettings(kinematics, bounds)


def test_settings_are_a_private_copy() -> None:
    kinematics = KinematicsConfig()
    frozen = SupervisorSettings(kinematics=kinematics)
    kinematics.max_step_rad = 100.0
    assert frozen.kinematics.max_step_rad == 0.5


# --- the shell --------------------------------------------------------------------------------------


def start_autonomy(supervisor: Supervisor) -> None:
    supervisor.handle(StageChanged(Stage.LUMEN_TRAVERSAL))
    supervisor.handle(PositionSynced(Joints()))
    supervisor.handle(ENABLE)
    assert supervisor.state.mode is AU


def test_shell_runs_the_core_and_tells_listeners_in_order() -> None:
    seen: list[Transition] = []
    supervisor = Supervisor(SETTINGS, listeners=[seen.append])
    start_autonomy(supervisor)
    request = supervisor.begin_step()
    assert request == supervisor.state.outstanding
    assert request is not None
    command = supervisor.handle(DecisionArrived(*request, Target.LUMEN, CENTRE, Action.FORWARD))
    assert command is not None and command.kind is MOVE
    assert supervisor.state.setpoint == command.target
    assert [type(t.event) for t in seen] == [
        StageChanged,
        PositionSynced,
        Control,
        BeginStep,
        DecisionArrived,
    ]
    assert seen[-1].command == command and seen[-1].after == supervisor.state
    assert all(a.after == b.before for a, b in itertools.pairwise(seen))


def test_begin_step_outside_autonomy_returns_none() -> None:
    assert Supervisor(SETTINGS).begin_step() is None


def test_a_failing_listener_does_not_stop_the_others() -> None:
    seen: list[Transition] = []

    def broken(_: Transition) -> None:
        raise OSError("recorder disk full")

    supervisor = Supervisor(SETTINGS, listeners=[broken, seen.append])
    assert supervisor.handle(ESTOP) is not None
    assert len(seen) == 1 and supervisor.listener_errors == 1


def test_a_listener_calling_back_is_refused_not_deadlocked() -> None:
    supervisor = Supervisor(SETTINGS)

    def calls_back(_: Transition) -> None:
        supervisor.handle(ESTOP)

    supervisor.add_listener(calls_back)
    supervisor.handle(StageChanged(Stage.LUMEN_TRAVERSAL))
    assert supervisor.listener_errors == 1
    assert supervisor.state.mode is ID  # the nested estop never ran: listeners only observe


@pytest.mark.timeout(20)
def test_no_move_reaches_a_listener_after_a_concurrent_estop() -> None:
    """Decisions, wall contact and an estop from different threads: the listener order, which is what
    a drive sink sends, never has a MOVE after the QUICK_STOP."""
    # Bounds wide enough that the hammering below never exhausts the fallback before the estop.
    roomy = SupervisorSettings(
        KinematicsConfig(theta_z_min_rad=-1e6),
        SupervisorConfig(max_fallback_steps=10**9, max_fallback_retreat_rad=1e9, max_wall_contacts_per_stage=10**9),
    )
    sent: list[Command] = []

    def drive_sink(record: Transition) -> None:
        if record.command is not None:
            sent.append(record.command)

    supervisor = Supervisor(roomy, listeners=[drive_sink])
    start_autonomy(supervisor)
    stop = threading.Event()

    def model_loop() -> None:
        while not stop.is_set():
            request = supervisor.begin_step()
            if request is not None:
                supervisor.handle(DecisionArrived(*request, Target.LUMEN, CENTRE, Action.RIGHT))
                supervisor.handle(DecisionArrived(*request, Target.LUMEN, CENTRE, Action.FORWARD))  # duplicate

    def camera_loop() -> None:
        contact = False
        while not stop.is_set():
            contact = not contact
            supervisor.handle(WallContactChanged(contact))

    threads = [threading.Thread(target=model_loop), threading.Thread(target=camera_loop)]
    for thread in threads:
        thread.start()
    give_up = time.monotonic() + 5.0
    while sum(c.kind is MOVE for c in sent) < 200 and time.monotonic() < give_up:
        time.sleep(0.001)
    supervisor.handle(ESTOP)
    time.sleep(0.05)  # both loops keep hammering the estopped supervisor
    stop.set()
    for thread in threads:
        thread.join(timeout=5)
    assert sum(c.kind is MOVE for c in sent) >= 200
    quick_stop = next(i for i, c in enumerate(sent) if c.kind is QUICK_STOP)
    assert all(c.kind is not MOVE for c in sent[quick_stop:])
    assert supervisor.state.mode is ES


# --- random event sequences -------------------------------------------------------------------------

settings_strategy = st.one_of(
    st.just(SETTINGS),
    # Tight limits and a rate limit below the bend step: clamping on most moves.
    st.just(
        SupervisorSettings(
            KinematicsConfig(
                bend_step_rad=0.06,
                insertion_step_rad=0.3,
                theta_x_limit_rad=0.1,
                theta_y_limit_rad=0.1,
                theta_z_min_rad=-0.5,
                theta_z_max_rad=1.0,
                max_step_rad=0.05,
            ),
            SupervisorConfig(max_fallback_steps=3, max_fallback_retreat_rad=0.7, max_wall_contacts_per_stage=2),
        )
    ),
    st.builds(
        SupervisorSettings,
        kinematics_configs,
        st.builds(
            SupervisorConfig,
            max_fallback_steps=st.integers(0, 6),
            max_fallback_retreat_rad=st.floats(0.0, 3.0),
            max_wall_contacts_per_stage=st.integers(0, 5),
        ),
    ),
)
boxes = st.one_of(
    st.sampled_from([WHOLE_IMAGE, NEAR_WHOLE, CENTRE, Box(0.5, 0.5, 0.0, 0.1), Box(math.nan, 0.0, 1.0, 1.0)]),
    st.builds(Box, st.floats(0, 0.5), st.floats(0, 0.5), st.floats(0.01, 0.5), st.floats(0.01, 0.5)),
)


def is_model_wall_contact(event: DecisionArrived) -> bool:
    return event.target is Target.WALL or is_wall_contact_label(event.box, event.action)


class SupervisorMachine(RuleBasedStateMachine):
    """Random sequences of every event, through the shell, with the safety invariants checked on
    every transition."""

    @initialize(chosen=settings_strategy)
    def start(self, chosen: SupervisorSettings) -> None:
        self.settings = chosen
        self.transitions: list[Transition] = []
        self.supervisor = Supervisor(chosen, listeners=[self.transitions.append])
        # Latched (fault or estop) and not yet followed by RESET then ENABLE.
        self.latched = False
        self.reset_since_latch = False
        self.consecutive_retreats = 0
        self.stage_contacts = 0

    # -- rules: every event, with random epochs and seqs. Rules are drawn about equally often, so the
    # faults share one rule and the model step has its own: runs spend most steps where things move.

    @rule(command=st.sampled_from(ControlCommand))
    def control(self, command: ControlCommand) -> None:
        self.apply(Control(command))

    @rule(stage=st.sampled_from(Stage))
    def stage(self, stage: Stage) -> None:
        self.apply(StageChanged(stage))

    @rule()
    def operator_starts(self) -> None:
        # The operator's path back to autonomy from any mode.
        self.apply(Control(ControlCommand.RESET))
        self.apply(StageChanged(Stage.ENTRY_NAVIGATION))
        self.apply(PositionSynced(self.supervisor.state.setpoint))
        self.apply(Control(ControlCommand.ENABLE))

    @rule()
    def begin_step(self) -> None:
        self.apply(BeginStep())

    @rule(data=st.data(), failure=st.none() | st.sampled_from(FallbackReason))
    def model_step(self, data: st.DataObject, failure: FallbackReason | None) -> None:
        """A step and its answer: mostly for the outstanding request, sometimes for another."""
        self.apply(BeginStep())
        self.reply(data, failure)

    @rule(data=st.data(), failure=st.none() | st.sampled_from(FallbackReason))
    def stray_reply(self, data: st.DataObject, failure: FallbackReason | None) -> None:
        self.reply(data, failure)

    @rule(in_contact=st.booleans())
    def wall_contact(self, in_contact: bool) -> None:
        self.apply(WallContactChanged(in_contact))

    @rule(data=st.data())
    def camera_drives_or_position(self, data: st.DataObject) -> None:
        k = self.settings.kinematics
        spans = (
            (-k.theta_x_limit_rad, k.theta_x_limit_rad),
            (-k.theta_y_limit_rad, k.theta_y_limit_rad),
            (k.theta_z_min_rad, k.theta_z_max_rad),
        )
        positions = st.one_of(
            st.builds(Joints, *(st.floats(low, high) for low, high in spans)),
            st.builds(Joints, *(st.floats(low - 1.0, high + 1.0) for low, high in spans)),
            st.just(Joints(math.nan, 0.0, 0.0)),
        )
        event: Event = data.draw(
            st.one_of(
                st.just(CameraStale()),
                st.builds(DriveFault, st.sampled_from(["bend X: EMCY", "roller A silent"])),
                st.builds(PositionSynced, positions),
            )
        )
        self.apply(event)

    def reply(self, data: st.DataObject, failure: FallbackReason | None) -> None:
        state = self.supervisor.state
        nearby = st.tuples(
            st.integers(state.epoch - 2, state.epoch + 1), st.integers(state.next_seq - 3, state.next_seq)
        )
        # Mostly the current request (where the rules matter), else a stale, future or foreign one.
        current = state.outstanding is not None and data.draw(st.sampled_from([True, True, True, False]))
        epoch, seq = state.outstanding if current and state.outstanding is not None else data.draw(nearby)
        if failure is not None:
            self.apply(RequestFailed(epoch, seq, failure))
            return
        category = data.draw(st.sampled_from(Target))
        box = data.draw(boxes)
        action = data.draw(st.sampled_from(Action))
        self.apply(DecisionArrived(epoch, seq, category, box, action))

    # -- the invariants, on every transition

    def apply(self, event: Event) -> None:
        before = self.supervisor.state
        command = self.supervisor.handle(event)
        after = self.supervisor.state
        assert self.transitions[-1] == Transition(before, event, after, command)
        self.check(before, event, after, command)

    def check(self, before: SupervisorState, event: Event, after: SupervisorState, command: Command | None) -> None:
        k, bounds = self.settings.kinematics, self.settings.supervisor
        moved = command is not None and command.kind is CommandKind.MOVE

        # In estop, paused, idle and fault nothing moves; only the three step events can move at all.
        if not before.mode.moves or isinstance(event, (Control, StageChanged, BeginStep)):
            assert not moved, (before.mode, event)
        # No MOVE from a reply or failure that is not the outstanding request's.
        if isinstance(event, (DecisionArrived, RequestFailed)) and (event.epoch, event.seq) != before.outstanding:
            assert command is None
            assert after == replace(before, counters=replace(before.counters, discarded=before.counters.discarded + 1))
        if isinstance(event, WallContactChanged) and moved:
            assert event.in_contact and not before.wall_contact
        # After a latched fault or estop nothing moves until RESET and then ENABLE.
        if self.latched:
            assert not moved
        if isinstance(event, Control) and event.command is ControlCommand.ESTOP:
            assert after.mode is Mode.ESTOP and command is not None and command.kind is CommandKind.QUICK_STOP

        if moved:
            assert command is not None and command.action is not None
            # Nothing moves forward while wall contact is reported, locally or by the model.
            model_contact = isinstance(event, DecisionArrived) and is_model_wall_contact(event)
            if before.wall_contact or after.wall_contact or model_contact:
                assert command.action is Action.BACKWARD
                assert command.target.theta_z <= before.setpoint.theta_z
            if command.reason is not None:
                assert command.action is Action.BACKWARD and after.mode is Mode.FALLBACK
            # Every MOVE target is the clamp of setpoint + Δθ(a): inside the limits, within the rate.
            assert command.requested == before.setpoint + delta(command.action, k)
            assert (command.target, command.clamped) == clamp(before.setpoint, command.requested, k)
            assert within_limits(command.target, k)
            for now, new in zip(before.setpoint.as_tuple(), command.target.as_tuple(), strict=True):
                assert abs(new - now) <= k.max_step_rad + 1e-12
            assert after.setpoint == command.target
        elif not isinstance(event, PositionSynced):
            assert after.setpoint == before.setpoint
        if command is not None and command.kind is not CommandKind.MOVE:
            assert command.target == command.requested == after.setpoint

        # Consecutive fallback retreats never exceed the bound, in count or distance.
        if moved and command is not None and command.reason is not None:
            self.consecutive_retreats += 1
        elif (isinstance(event, DecisionArrived) and after.counters.executed > before.counters.executed) or (
            isinstance(event, Control)
            and before.mode is not after.mode
            and after.mode in (Mode.IDLE, Mode.AUTONOMOUS)
            and before.mode is not Mode.PAUSED
        ):
            self.consecutive_retreats = 0
        assert self.consecutive_retreats == after.fallback_steps <= bounds.max_fallback_steps
        assert after.fallback_retreat_rad <= bounds.max_fallback_retreat_rad + 1e-9
        # Wall-contact retreats never exceed the bound of the stage, however they are spread out.
        if moved and command is not None and command.reason is not None and command.reason.is_wall_contact:
            self.stage_contacts += 1
        elif (isinstance(event, StageChanged) and event.stage is not before.stage) or (
            isinstance(event, Control) and event.command is ControlCommand.RESET and after.mode is Mode.IDLE
        ):
            self.stage_contacts = 0
        assert self.stage_contacts == after.stage_wall_contacts <= bounds.max_wall_contacts_per_stage
        # (RequestFailed with any reason is drawn too; only the supervisor's own latch is judged here.)
        if after.mode is Mode.FAULT and before.mode is not Mode.FAULT and after.last_reason is WALL_LIMIT:
            assert before.stage_wall_contacts == bounds.max_wall_contacts_per_stage

        # Bookkeeping for the latch invariant.
        if after.mode in (Mode.FAULT, Mode.ESTOP):
            self.latched, self.reset_since_latch = True, False
        elif self.latched and isinstance(event, Control):
            if event.command is ControlCommand.RESET and after.mode is Mode.IDLE:
                self.reset_since_latch = True
            if event.command is ControlCommand.ENABLE and self.reset_since_latch and after.mode is Mode.AUTONOMOUS:
                self.latched = False
        if self.latched and not self.reset_since_latch:
            assert after.mode in (Mode.FAULT, Mode.ESTOP)

    @invariant()
    def state_is_consistent(self) -> None:
        if not hasattr(self, "supervisor"):
            return
        state = self.supervisor.state
        if state.outstanding is not None:
            assert state.mode.moves
            assert state.outstanding[0] == state.epoch and state.outstanding[1] < state.next_seq
        assert (state.mode is Mode.FAULT) <= bool(state.fault)
        if state.mode is Mode.AUTONOMOUS:
            assert state.stage is not None


SupervisorMachine.TestCase.settings = settings(
    max_examples=150, stateful_step_count=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
TestSupervisorInvariants = SupervisorMachine.TestCase


def test_settings_objects_compare_by_value() -> None:
    # The state machine relies on it when it shrinks; a cheap guard.
    assert SupervisorSettings() == SupervisorSettings()
    assert dataclasses.replace(SETTINGS) == SETTINGS
