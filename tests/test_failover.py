"""A pool of two model servers: the one serving the cart is SIGKILLed mid-run and the cart moves to the other.

Real processes and real Zenoh on loopback: a router (the ``router_port`` fixture), two ``bilivla serve``
processes (reference backend) of pool ``default``, each on its own ``bilivla/infer/default/<id>``, the
cart assigned to one of them by ``edge_agent.pool``, and an edge agent
on the simulated cart (``tests.sim_harness.SimEdge``: in this process, so that the set-points the
simulated drives received over virtual CAN can be read back). What an observer of the cart sees comes
from its ExecutedDecision messages over Zenoh; what moved comes from the drives' own set-point log.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from protos import pb
from services import keys
from services.cart import joints_to_counts
from services.processes import ProcessGroup
from tests.sim_harness import SimEdge
from tests.trust import signing_args

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]

SERVERS = ("gpu-a", "gpu-b")
MISSES = (pb.FALLBACK_DEADLINE_MISS, pb.FALLBACK_NO_SERVER)


class ExecutedLog:
    """Every ExecutedDecision the cart publishes, with the time it was received here."""

    def __init__(self, session: zenoh.Session, cart_id: str) -> None:
        self._lock = threading.Lock()
        self.messages: list[tuple[float, pb.ExecutedDecision]] = []
        self._subscriber = session.declare_subscriber(keys.executed(cart_id), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        message = pb.ExecutedDecision.FromString(sample.payload.to_bytes())
        with self._lock:
            self.messages.append((time.monotonic(), message))

    def model_steps(self, requested_since: float = 0.0) -> list[pb.ExecutedDecision]:
        """ExecutedDecisions of model requests (a decision, or a request that failed) whose request went out
        at or after ``requested_since`` (the edge's monotonic clock: the edge runs in this process)."""
        with self._lock:
            return [
                m
                for _, m in self.messages
                if (m.HasField("decision") or m.decision_latency_s > 0)
                and m.sent_mono_ns / 1e9 - m.decision_latency_s >= requested_since
            ]

    def decided_by(self, server_id: str, requested_since: float = 0.0) -> list[pb.ExecutedDecision]:
        return [m for m in self.model_steps(requested_since) if m.decision.timings.server_id == server_id]

    def close(self) -> None:
        self._subscriber.undeclare()


@pytest.fixture
def edge(router_port: int) -> Iterator[SimEdge]:
    # 5 Hz as in the harness; the deadline just short of a step, so that a miss is the kill's, not the
    # load's (two servers, the router, the edge and the test share two cores in CI).
    harness = SimEdge(router_port, servers=SERVERS, decision_deadline_s=0.18)
    try:
        yield harness
    finally:
        harness.close()


@pytest.mark.parametrize("moment", ["between-requests", "mid-request"])
def test_killing_a_server_mid_run_moves_the_pool_to_the_other(
    router_port: int, edge: SimEdge, zsession: Callable[[], zenoh.Session], tmp_path: Path, moment: str
) -> None:
    endpoint = f"tcp/127.0.0.1:{router_port}"
    deadline = edge.config.decision_deadline_s
    # Mid-request: each server holds a request 30 ms before answering (its batch window), and the kill
    # lands inside that window, so the request in flight dies with the server.
    hold = ["--set", "batch_window_s=0.03"] if moment == "mid-request" else []
    log = ExecutedLog(zsession(), edge.cart_id)
    try:
        with ProcessGroup(tmp_path) as procs:
            for server_id in SERVERS:
                procs.start(
                    server_id, ["serve", "--connect", endpoint, "--server-id", server_id, *hold, *signing_args()]
                )
            assert edge.agent._client is not None
            client = edge.agent._client
            edge.wait(lambda: client.liveness.alive >= set(SERVERS), 60, "both servers' liveliness")
            edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
            edge.wait(lambda: len([m for m in log.model_steps() if m.HasField("decision")]) >= 5, 30, "5 decisions")

            # Kill the server that is answering now, so that the switch is visible.
            serving = log.model_steps()[-1].decision.timings.server_id
            assert serving in SERVERS
            (survivor,) = set(SERVERS) - {serving}
            if moment == "mid-request":
                answered = edge.agent.supervisor.state.outstanding
                edge.wait(lambda: edge.agent.supervisor.state.outstanding not in (None, answered), 5, "a new request")
                time.sleep(0.015)  # camera frame and JPEG done: the request waits in the server's window
            # Counters and clock read under the agent's lock: every command is either before or after.
            with edge.agent._act_lock:
                before = edge.agent.supervisor.state.counters
                in_flight = edge.agent.supervisor.state.outstanding
                killed = time.monotonic()
            procs.kill(serving)  # SIGKILL: no goodbye, the socket just closes
            dead = time.monotonic()  # a request made from here on cannot reach the killed server
            edge.wait(lambda: len(log.decided_by(survivor, dead)) >= 10, 30, f"10 decisions from {survivor}")
            with edge.agent._act_lock:
                after = edge.agent.supervisor.state.counters
                end = time.monotonic()
            final_mode = edge.mode
            # Paused before the servers stop: the pool's own teardown is no failover. (Without it, at load
            # 21-25 the cart went on stepping while the ProcessGroup stopped the survivor, and its
            # no_server retreats were counted as misses, then latched "fallback exhausted".)
            edge.control("pause")
            edge.wait(lambda: edge.mode == "paused", 5, "the pause")
            time.sleep(0.2)  # records are handed to subscribers just after the lock
            every_record = [r for r in edge.recorder.records if r.sent_mono <= end]
            records = [r for r in every_record if r.sent_mono >= killed]
            setpoints = [r for r in edge.cart.setpoint_log if dead <= r.received_mono <= end]
    finally:
        log.close()

    # The pool moved to the survivor: every request made after the kill was answered by it.
    steps_after = log.model_steps(dead)
    assert log.decided_by(serving, 0.0), f"{serving} never answered before it was killed"
    assert all(m.decision.timings.server_id == survivor for m in steps_after if m.HasField("decision"))

    # At most one decision deadline was missed around the kill, and the cart never faulted.
    misses = [m for m in log.model_steps(killed - deadline) if m.reason in MISSES]
    assert len(misses) <= 1, [(m.seq, pb.FallbackReason.Name(m.reason), m.decision_latency_s) for m in misses]
    assert final_mode in ("autonomous", "fallback"), final_mode
    if in_flight is not None:
        # The request the kill caught was a miss, answered by the server just before it died, or (the
        # query ended without any reply while enough of the deadline was left) asked once more and
        # answered by the survivor: then the retry is counted.
        (caught,) = [m for m in log.model_steps() if m.seq == in_flight[1]]
        answered_by = caught.decision.timings.server_id
        retries = edge.process.registry.get_sample_value("bilivla_edge_request_retries_total") or 0.0
        assert caught.reason in MISSES or answered_by == serving or (answered_by == survivor and retries >= 1)
    assert all(m.mode != pb.MODE_FAULT for _, m in log.messages)

    # Nothing moved on a stale decision: every executed model action echoes its own request,
    # arrived within the deadline, and requests only go forward.
    executed = [m for m in log.model_steps() if m.HasField("decision") and m.reason == pb.FALLBACK_NONE]
    for m in executed:
        assert (m.decision.cart_id, m.decision.epoch, m.decision.seq) == (m.cart_id, m.epoch, m.seq)
        assert m.decision_latency_s <= deadline + 0.005, f"seq {m.seq} executed {m.decision_latency_s:.3f} s late"
    steps = log.model_steps()
    assert all(b.seq > a.seq and b.epoch >= a.epoch for a, b in itertools.pairwise(steps))
    registry = edge.process.registry
    for reason in ("stale", "wrong_epoch"):
        assert not registry.get_sample_value("bilivla_edge_discarded_replies_total", {"reason": reason})

    # The supervisor's own account agrees with what was recorded since the kill: the decisions it
    # executed, the retreats it sent, and no decision or failure that was not for the outstanding request.
    model_records = [r for r in records if r.source == "step"]
    executed_since = [r for r in model_records if r.result and r.result.decision and r.command.reason is None]
    retreats_since = [r for r in records if r.command.reason is not None and r.command.kind.value == "move"]
    assert after.executed - before.executed == len(executed_since) > 0
    assert after.retreats - before.retreats == len(retreats_since)
    assert after.discarded == before.discarded

    # And so do the drives: every roller set-point they took after the kill is the target of a
    # command the supervisor produced.
    commanded = {joints_to_counts(r.command.target)[3] for r in every_record if r.command.kind.value == "move"}
    received = {s.target_counts for s in setpoints if s.node_id == 3}
    assert received <= commanded, f"set-points no command asked for: {sorted(received - commanded)}"
