"""A step decides on a frame that shows the last move (edge_agent.agent._wait_for_view_of_last_move).

A real edge agent on the simulated phantom and drives, with a scripted server that answers every request
at once with a bend: every step moves, so every step's view should be captured after the move before it.
The camera is slower than the step rate (10 frames a second, 20 steps a second): without the wait most
steps would decide on a frame that predates the previous move. When the camera is too slow for the wait,
the step still runs on the newest frame (its age is still judged), and that is counted and logged.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterator
from typing import Any

import pytest

from edge_agent.records import StepRecord
from edge_agent.supervisor import CommandKind
from protos import pb
from tests.sim_harness import ScriptedServer, SimEdge, decision

pytestmark = [pytest.mark.slow, pytest.mark.timeout(90)]

CAMERA_FPS = 10.0
STEP_HZ = 20.0


def bend_at_once(obs: pb.Observation, n: int) -> list[tuple[float, pb.Decision | bytes | None]]:
    """Left and right in turn, so that the tip swings about where it started (no wall, no limit)."""
    return [(0.0, decision(obs, pb.ACTION_LEFT if n % 2 else pb.ACTION_RIGHT))]


@pytest.fixture
def scripted(router_port: int) -> Iterator[ScriptedServer]:
    from services.zenoh_session import client_config, open_session

    session = open_session(client_config(router_port))
    server = ScriptedServer(session, bend_at_once)
    try:
        yield server
    finally:
        server.close()
        session.close()


def run_steps(edge: SimEdge, count: int) -> list[StepRecord]:
    edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 10, "the scripted server")
    edge.start_stage(pb.STAGE_LUMEN_TRAVERSAL)
    edge.wait(lambda: sum(1 for r in edge.model_steps() if r.result) >= count, 60, f"{count} model steps")
    edge.control("pause")
    edge.wait(lambda: edge.mode == "paused", 5, "paused")
    return [r for r in edge.model_steps() if r.result is not None]


def slow_camera_edge(router_port: int, wait_s: float) -> SimEdge:
    """An edge stepping at STEP_HZ on a CAMERA_FPS phantom camera that waits ``wait_s`` for a view."""
    settings: dict[str, Any] = {
        "camera.fps": CAMERA_FPS,
        "camera.view_after_move_wait_s": wait_s,
        "wall_detector.enabled": False,
    }
    return SimEdge(router_port, step_hz=STEP_HZ, decision_deadline_s=0.04, **settings)


def test_every_step_decides_on_a_frame_captured_after_the_last_move(router_port: int, scripted: ScriptedServer) -> None:
    # Long enough for a frame of the phantom rendered in this loaded process: 0.3 s was not at load 21
    # (a frame came 40 ms before the move it should show, the step counted as view_before_move).
    edge = slow_camera_edge(router_port, 2.0)
    try:
        steps = run_steps(edge, 12)
        moves = [r for r in steps if r.command.kind is CommandKind.MOVE]
        assert len(moves) >= 12, [r.command for r in steps]
        for before, after in itertools.pairwise(moves):
            assert after.frame is not None
            assert after.frame.captured_mono > before.sent_mono, (before.seq, after.seq)
        # Locked to the frames: one step per camera frame, never two on one frame.
        frame_ids = [r.frame.index for r in moves if r.frame is not None]
        assert len(set(frame_ids)) == len(frame_ids), frame_ids
        assert edge.agent.views_before_move == 0
        assert edge.process.registry.get_sample_value("bilivla_edge_views_before_move_total") == 0
        assert not any(r.view_before_move for r in steps)
    finally:
        edge.close()


def test_a_camera_too_slow_for_the_wait_is_counted_and_logged(
    router_port: int, scripted: ScriptedServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="edge_agent.agent")
    edge = slow_camera_edge(router_port, 0.01)
    try:
        steps = run_steps(edge, 12)
        late = [r for r in steps if r.view_before_move]
        assert late, "at 20 steps a second on a 10 fps camera, some step must decide on a view older than its last move"
        for r in late:  # what the record says is true: its frame predates the move before it
            previous = max(
                m.sent_mono
                for m in edge.recorder.records
                if m.sent_mono < r.sent_mono and m.command.kind is CommandKind.MOVE
            )
            assert r.frame is not None and r.frame.captured_mono <= previous
        assert edge.agent.views_before_move == len(late)
        assert edge.process.registry.get_sample_value("bilivla_edge_views_before_move_total") == len(late)
        assert any("before the last move went to the drives" in m for m in caplog.messages)
        # Nothing else changed: every step still moved as the model said (the rule only waits).
        assert all(r.command.kind is CommandKind.MOVE and r.command.reason is None for r in steps)
    finally:
        edge.close()
