"""The edge's text log of the supervisor (edge_agent/transition_log.py): one line per transition and
fallback onset, with its reason; rate-limited except estops (latched faults: EdgeAgent's own line)."""

from __future__ import annotations

import logging
import time

import pytest

from edge_agent.supervisor import (
    Control,
    DecisionArrived,
    PositionSynced,
    RequestFailed,
    StageChanged,
    Supervisor,
    SupervisorSettings,
)
from edge_agent.transition_log import RateLimiter, TransitionLog
from services.domain import Action, Box, ControlCommand, FallbackReason, Joints, Mode, Stage, Target

LOGGER = "edge_agent.supervisor"


def _autonomous(limiter: RateLimiter) -> Supervisor:
    supervisor = Supervisor(SupervisorSettings())  # at most 4 retreats, 2.0 rad
    supervisor.add_listener(TransitionLog(supervisor.settings, limiter))
    supervisor.handle(StageChanged(Stage.LUMEN_TRAVERSAL))
    supervisor.handle(PositionSynced(Joints()))
    supervisor.handle(Control(ControlCommand.ENABLE))
    assert supervisor.state.mode is Mode.AUTONOMOUS
    return supervisor


def _fail(supervisor: Supervisor, reason: FallbackReason) -> None:
    request = supervisor.begin_step()
    assert request is not None
    supervisor.handle(RequestFailed(*request, reason))


def _succeed(supervisor: Supervisor) -> None:
    request = supervisor.begin_step()
    assert request is not None
    supervisor.handle(DecisionArrived(*request, Target.LUMEN, Box(0.4, 0.4, 0.2, 0.2), Action.FORWARD))


def test_a_fallback_onset_is_one_line_with_its_reason_and_the_fault_is_left_to_the_agent(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.INFO, logger=LOGGER):
        supervisor = _autonomous(RateLimiter(0.0))
        for _ in range(5):  # four retreats, then the fault
            _fail(supervisor, FallbackReason.UNAUTHENTICATED)
    assert supervisor.state.mode is Mode.FAULT
    lines = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    onsets = [m for m in lines if m.startswith("fallback (unauthenticated)")]
    assert onsets == ["fallback (unauthenticated): backward, retreat 1 of at most 4 (0.40 of 2.00 rad)"], lines
    # The latched fault's line is the agent's (EdgeAgent._act), with its message: not a second one here.
    assert not any("fault" in m for m in lines if not m.startswith("fallback")), lines
    assert any(m.startswith("mode idle -> autonomous") for m in lines), lines


def test_an_oscillating_cart_cannot_flood_the_log_but_faults_and_estops_always_show(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.INFO, logger=LOGGER):
        supervisor = _autonomous(RateLimiter(60.0))
        for _ in range(20):  # autonomous -> fallback -> autonomous, every other step
            _fail(supervisor, FallbackReason.DEADLINE_MISS)
            _succeed(supervisor)
        supervisor.handle(Control(ControlCommand.ESTOP))
    lines = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    assert len([m for m in lines if m.startswith("fallback (deadline_miss)")]) == 1, lines
    assert len([m for m in lines if m.startswith("mode fallback -> autonomous")]) == 1, lines
    assert any(m.startswith("EMERGENCY STOP from autonomous") for m in lines), lines
    assert len(lines) < 8, lines


def test_the_rate_limiter_says_how_many_lines_it_held_back() -> None:
    limiter = RateLimiter(0.05)
    assert limiter.allow("a") == (True, 0)
    assert limiter.allow("a") == (False, 0)
    assert limiter.allow("a") == (False, 0)
    assert limiter.allow("b") == (True, 0)  # per key
    time.sleep(0.06)
    assert limiter.allow("a") == (True, 2)
    assert limiter.allow("a") == (False, 0)
