"""Fault injection on the whole loop: real Zenoh on loopback, real virtual CAN, simulated phantom.

Time bounds are generous for a loaded 2-core machine; ``bench/loop_latency.py`` measures the times
against their targets.
"""

from __future__ import annotations

import itertools
import os
import time

import pytest

from protos import pb
from services.processes import ProcessGroup
from tests.sim_harness import ScriptedServer, SimEdge, bends_changed, decision, roller_targets
from tests.trust import signing_args

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

STEP = 0.2  # 5 Hz in the harness
DEADLINE = 0.15


@pytest.fixture
def edge(router_port: int):  # type: ignore[no-untyped-def]
    harness = SimEdge(router_port, servers=("scripted", "gpu-a", "gpu-b"))
    try:
        yield harness
    finally:
        harness.close()


def test_server_killed_mid_run_falls_back_then_latches(router_port: int, edge: SimEdge, tmp_path) -> None:  # type: ignore[no-untyped-def]
    endpoint = f"tcp/127.0.0.1:{router_port}"
    with ProcessGroup(tmp_path) as procs:
        procs.start("server", ["serve", "--connect", endpoint, "--server-id", "gpu-a", *signing_args()])
        edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 30, "the server")
        edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        edge.wait(
            lambda: sum(1 for r in edge.model_steps() if r.result and r.result.decision) >= 3,
            20,
            "three model decisions",
        )
        killed = time.monotonic()
        procs.kill("server")
        # Fallback within the deadline of the next step: no server is known at once (liveliness).
        fell_back = edge.wait(lambda: edge.mode in ("fallback", "fault"), STEP + DEADLINE + 2.0, "fallback")
        assert fell_back - killed < STEP + DEADLINE + 2.0
        faulted = edge.wait(lambda: edge.mode == "fault", 10 * STEP + 5, "the latched fault")
        # A decision that was already on its way when the server died may still execute; from the
        # first fallback on, only retreats reach the drives.
        fallbacks_at = [r.sent_mono for r in edge.recorder.records if r.command.reason is not None]
        # Before the kill a loaded host can miss a deadline (the server's first, cold answer took 161 ms
        # of 150 at load 19): that step fell back and the next good decision resumed autonomy.
        early = [r.command.reason.value for r in edge.recorder.records if r.command.reason and r.sent_mono < killed]
        assert set(early) <= {"deadline_miss"}, early
        first_fallback = min(t for t in fallbacks_at if t >= killed)
        retreats = roller_targets(edge.cart, first_fallback - 0.001)
        assert retreats, "the drives received no fallback set-point"
        assert all(b < a for a, b in itertools.pairwise(retreats)), f"not all backward: {retreats}"
        assert len(retreats) == edge.config.supervisor.max_fallback_steps
        assert not bends_changed(edge.cart, first_fallback - 0.001), "a fallback must not bend"
        assert "exhausted" in edge.agent.supervisor.state.fault
        fault_reasons = {r.command.reason.value for r in edge.recorder.records if r.command.reason}
        assert fault_reasons & {"no_server", "deadline_miss"}
        # The same story in the edge's metrics.
        registry = edge.process.registry
        fallbacks = sum(
            registry.get_sample_value("bilivla_edge_fallback_total", {"reason": r}) or 0
            for r in ("no_server", "deadline_miss")
        )
        assert fallbacks == len(retreats) + len(early)
        assert (registry.get_sample_value("bilivla_edge_decision_latency_seconds_count") or 0) >= 3
        backward = registry.get_sample_value("bilivla_edge_actions_total", {"action": "backward"})
        assert backward == len(retreats) + len(early)
        assert registry.get_sample_value("bilivla_edge_mode") == 4  # fault, per the gauge's help text

        # The server comes back: still nothing moves until an operator resets and enables.
        procs.start("server2", ["serve", "--connect", endpoint, "--server-id", "gpu-b", *signing_args()])
        edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 30, "the new server")
        time.sleep(1.0)
        assert edge.mode == "fault"
        assert len(edge.cart.setpoint_log) == len(
            [r for r in edge.cart.setpoint_log if r.received_mono < faulted + 0.05]
        )
        edge.control("reset")
        edge.wait(lambda: edge.mode == "idle", 5, "idle after reset")
        time.sleep(3 * STEP)
        before = len(edge.cart.setpoint_log)
        assert before == len(edge.cart.setpoint_log)
        edge.control("enable")
        edge.wait(lambda: edge.mode == "autonomous", 5, "autonomous after enable")
        edge.wait(lambda: len(edge.cart.setpoint_log) > before, 10, "motion after reset and enable")


BAD_REPLIES = {
    "late": lambda obs, n: [(DEADLINE + 0.1, decision(obs))],
    "duplicate-stale": lambda obs, n: [(0.0, decision(obs, seq=obs.seq - 1 if obs.seq else 1))] * 2,
    "wrong-epoch": lambda obs, n: [(0.0, decision(obs, epoch=obs.epoch + 1))],
    "random-bytes": lambda obs, n: [(0.0, os.urandom(32 + n))],
    "malformed": lambda obs, n: [(0.0, decision(obs, action=pb.ACTION_UNSPECIFIED))],
}


@pytest.mark.parametrize("kind", sorted(BAD_REPLIES))
def test_bad_replies_never_move_except_by_fallback(router_port: int, edge: SimEdge, zsession, kind: str) -> None:  # type: ignore[no-untyped-def]
    server = ScriptedServer(zsession(), BAD_REPLIES[kind])
    try:
        edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 10, "the server")
        start = time.monotonic()
        edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        edge.wait(lambda: edge.mode == "fault", 20 * STEP + 5, "the latched fault")
        retreats = roller_targets(edge.cart, start)
        assert 1 <= len(retreats) <= edge.config.supervisor.max_fallback_steps
        assert all(b < a for a, b in itertools.pairwise(retreats))
        assert retreats[0] < 0, "the first command must be a retreat from the start pose"
        assert not bends_changed(edge.cart, start)
        executed = [r for r in edge.recorder.records if r.command.kind.value == "move"]
        assert all(r.command.action is not None and r.command.action.value == "backward" for r in executed)
        assert all(r.command.reason is not None for r in executed)
    finally:
        server.close()


def test_wall_contact_backs_off_within_a_frame_with_a_slow_server(router_port: int, edge: SimEdge, zsession) -> None:  # type: ignore[no-untyped-def]
    # A deliberately slow server that always says "forward, centred": the tip is driven into the
    # papilla / wall until the local detector sees contact.
    server = ScriptedServer(zsession(), lambda obs, n: [(0.1, decision(obs))])
    try:
        edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 10, "the server")
        edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)

        def contact_records():  # type: ignore[no-untyped-def]
            return [r for r in edge.recorder.records if r.source == "wall_contact" and r.command.kind.value == "move"]

        edge.wait(lambda: bool(contact_records()), 40 * STEP + 10, "a wall contact reaction")
        record = contact_records()[0]
        assert record.command.action is not None and record.command.action.value == "backward"
        assert record.command.reason is not None and record.command.reason.value == "wall_contact_local"
        assert record.frame is not None
        frame_period = 1.0 / edge.config.camera.fps
        reaction = record.sent_mono - record.frame.captured_mono
        assert reaction < frame_period + 0.05, f"backward {reaction * 1000:.1f} ms after the contact frame"
        # The set-point reached the drives over CAN.
        edge.wait(
            lambda: any(r.node_id == 3 and r.received_mono >= record.sent_mono - 0.001 for r in edge.cart.setpoint_log),
            1.0,
            "the backward set-point on the bus",
        )
        # Nothing went forward while the contact was reported.
        later = [r for r in edge.recorder.records if r.sent_mono > record.sent_mono and r.command.kind.value == "move"]
        in_contact = [r for r in later if edge.agent.supervisor.state.wall_contact]
        assert all(r.command.action is not None and r.command.action.value != "forward" for r in in_contact)
    finally:
        server.close()


def _steady_server(zsession):  # type: ignore[no-untyped-def]
    """Always a valid, harmless decision: stop."""
    return ScriptedServer(zsession(), lambda obs, n: [(0.0, decision(obs, action=pb.ACTION_STOP))])


def test_camera_lost_mid_run_holds_and_latches(router_port: int, edge: SimEdge, zsession) -> None:  # type: ignore[no-untyped-def]
    server = _steady_server(zsession)
    try:
        edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 10, "the server")
        edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        edge.wait(lambda: len(edge.model_steps()) >= 2, 10, "two model steps")
        lost = time.monotonic()
        edge.camera.stop()  # the cable is pulled: no more frames
        edge.wait(lambda: edge.mode == "fault", edge.config.camera.max_frame_age_s + 2 * STEP + 2, "the fault")
        assert edge.agent.supervisor.state.last_reason is not None
        assert edge.agent.supervisor.state.last_reason.value == "camera_stale"
        assert not roller_targets(edge.cart, lost + 0.01) and not bends_changed(edge.cart, lost + 0.01)
    finally:
        server.close()


def test_drive_emcy_quick_stops_and_latches(router_port: int, edge: SimEdge, zsession) -> None:  # type: ignore[no-untyped-def]
    server = _steady_server(zsession)
    try:
        edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 10, "the server")
        edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        edge.wait(lambda: len(edge.model_steps()) >= 2, 10, "two model steps")
        edge.cart.drives[3].inject_fault()
        edge.wait(lambda: edge.mode == "fault", 5, "the drive fault")
        state = edge.agent.supervisor.state
        assert state.last_reason is not None and state.last_reason.value == "drive_fault"
        assert "node 3" in state.fault
        # The supervisor's state changes before the agent records the step it took (same lock, a few
        # lines apart): under load the test can read "fault" first (CI: no record yet), so wait for it.
        edge.wait(
            lambda: "quick_stop" in [r.command.kind.value for r in edge.recorder.records if r.source == "drive"],
            2,
            "the drive's quick stop in the edge's record",
        )
    finally:
        server.close()


def test_after_estop_and_reset_enable_moves_the_cart_again(router_port: int, edge: SimEdge, zsession) -> None:  # type: ignore[no-untyped-def]
    """Estop quick-stops the drives; reset and enable must bring them back to OPERATION ENABLED (not
    latch "the drives are not enabled" on the first move)."""
    server = ScriptedServer(zsession(), lambda obs, n: [(0.0, decision(obs, action=pb.ACTION_FORWARD))])
    try:
        edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 10, "the server")
        edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        edge.wait(lambda: len(edge.model_steps()) >= 2, 10, "two model steps")
        edge.control("estop")
        edge.wait(lambda: edge.mode == "estop", 5, "estop")
        edge.wait(lambda: not edge.agent.motors.enabled, 5, "the quick stop")
        edge.control("reset")
        edge.wait(lambda: edge.mode == "idle", 5, "idle after the reset")
        assert not edge.agent.motors.enabled  # a reset alone moves nothing and enables nothing
        steps = len(edge.model_steps())
        since = time.monotonic()
        edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        edge.wait(lambda: len(edge.model_steps()) >= steps + 3, 10, "three model steps after enable")
        assert edge.mode == "autonomous", edge.agent.supervisor.state.fault
        assert edge.agent.motors.enabled
        assert roller_targets(edge.cart, since), "no set-point reached the drives after enable"
    finally:
        server.close()
