"""Balanced pools: every cart computes the same assignment from the pool's liveliness (edge_agent.pool).

The assignment is checked as a table and over random memberships; then through real edges (the simulated
cart harness, ``tests.sim_harness.SimEdge``) against real ``bilivla serve`` processes on a router on
loopback, with what each server carried counted from its own /metrics
(``bilivla_server_requests_total``): 2 servers with 2 and with 4 carts, a server joining, one killed.
"""

from __future__ import annotations

import random
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from bench.pool_throughput import requests_counted
from edge_agent.pool import assign, server_for
from protos import pb
from services import keys
from services.processes import ProcessGroup, free_port
from tests.sim_harness import SimEdge
from tests.trust import signing_args

MISSES = ("deadline_miss", "no_server")


# ----------------------------------------------------------------------------- the assignment itself


@pytest.mark.parametrize("carts", range(0, 13))
@pytest.mark.parametrize("servers", range(1, 6))
def test_each_server_carries_the_floor_or_the_ceiling_of_its_share(carts: int, servers: int) -> None:
    rng = random.Random(carts * 31 + servers)
    cart_ids = [f"cart-{rng.randrange(10**6)}-{i}" for i in range(carts)]
    server_ids = [f"gpu-{rng.randrange(10**6)}-{i}" for i in range(servers)]
    assigned = assign(cart_ids, server_ids)
    assert set(assigned) == set(cart_ids)
    load = Counter(assigned.values())
    share = carts / servers
    assert all(int(share) <= load[s] <= -(-carts // servers) for s in server_ids), load
    # The same answer whatever order a cart learnt the membership in.
    assert assign(reversed(cart_ids), rng.sample(server_ids, servers)) == assigned


def test_the_table() -> None:
    assert assign([], ["gpu-a"]) == {}
    assert assign(["c1", "c2"], []) == {}
    assert assign(["c1", "c2"], ["gpu-a"]) == {"c1": "gpu-a", "c2": "gpu-a"}
    two = assign(["c1", "c2"], ["gpu-a", "gpu-b"])
    assert sorted(two.values()) == ["gpu-a", "gpu-b"]
    # A cart counts itself even before its own token comes back to it.
    assert server_for("c2", ["c1"], ["gpu-a", "gpu-b"]) == two["c2"]
    assert server_for("c1", ["c1"], []) is None


def test_a_lost_server_moves_only_its_own_carts_when_shares_allow() -> None:
    """Sticky: of 8 carts on 4 servers, losing one moves its own 2 carts and, to keep every share within
    one, a few others (over these 200 memberships: none in 79, one in 81, two in 38, three in 2)."""
    rng = random.Random(5)
    moved_others = []
    for _ in range(200):
        carts = [f"c{rng.randrange(10**6)}" for _ in range(8)]
        servers = [f"g{rng.randrange(10**6)}" for _ in range(4)]
        before = assign(carts, servers)
        lost = servers[0]
        after = assign(carts, servers[1:])
        assert all(after[c] != lost for c in carts)
        moved_others.append(sum(1 for c in carts if before[c] != lost and after[c] != before[c]))
    assert sum(moved_others) / len(moved_others) < 1.0 and max(moved_others) <= 3, Counter(moved_others)


# ----------------------------------------------------------------------------- through real edges


class Servers:
    """Real ``bilivla serve`` processes (reference backend) on the router, each with its own /metrics."""

    def __init__(self, procs: ProcessGroup, router_port: int) -> None:
        self.procs = procs
        self.endpoint = f"tcp/127.0.0.1:{router_port}"
        self.http: dict[str, int] = {}

    def start(self, server_id: str) -> None:
        port = free_port()
        self.http[server_id] = port
        args = ["serve", "--connect", self.endpoint, "--server-id", server_id, "--http-port", str(port)]
        self.procs.start(server_id, [*args, *signing_args()])

    def requests(self, server_id: str) -> float:
        """``bilivla_server_requests_total`` summed over outcomes, from the server's own /metrics."""
        return requests_counted(self.http[server_id])


class PoolWatch:
    """The test's own view of the pool's server tokens, with when each appeared (monotonic)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.seen: dict[str, float] = {}
        self._lock = threading.Lock()
        self._subscriber = session.liveliness().declare_subscriber(
            keys.pool_servers("default"), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self.seen.setdefault(keys.last_segment(str(sample.key_expr)), time.monotonic())

    def close(self) -> None:
        self._subscriber.undeclare()


@pytest.fixture
def pool(router_port: int, tmp_path: Path) -> Iterator[Servers]:
    with ProcessGroup(tmp_path) as procs:
        yield Servers(procs, router_port)


def _edges(router_port: int, count: int, servers: tuple[str, ...]) -> list[SimEdge]:
    edges: list[SimEdge] = []
    for seed in range(count):
        # A static camera: four carts' drives and masters share this one process. These tests are of the
        # request path, not of the drives' heartbeat watch (tests/test_drive_safety.py) or the fallback
        # budget: with the 0.1 s period the drives quick-stopped on a 1013 ms freeze of this process at
        # load 21, and at 5 Hz with a 0.18 s deadline four carts latched "fallback exhausted" on deadline
        # misses at load 17 (the servers, the router and the other helpers' jobs share two cores).
        edges.append(
            SimEdge(
                router_port,
                seed=seed + 3,
                servers=servers,
                phantom=False,
                step_hz=2.5,
                decision_deadline_s=0.35,
                **{  # type: ignore[arg-type]
                    "can.heartbeat_period_s": 0.5,
                    "supervisor.max_fallback_steps": 1000,
                    "supervisor.max_fallback_retreat_rad": 1e6,
                    "kinematics.theta_z_min_rad": -1e6,
                },
            )
        )
    return edges


def _decided_by(edge: SimEdge, since: float) -> Counter[str]:
    return Counter(
        r.result.decision.server_id
        for r in edge.model_steps()
        if r.result is not None and r.result.decision is not None and r.result.started_mono >= since
    )


def _steps(edge: SimEdge, since: float) -> int:
    return sum(1 for r in edge.model_steps() if r.result is not None and r.result.started_mono >= since)


def _misses(edge: SimEdge, since: float) -> list[str]:
    return [
        r.result.failure.value
        for r in edge.model_steps()
        if r.result is not None
        and r.result.failure is not None
        and r.result.started_mono >= since
        and r.result.failure.value in MISSES
    ]


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> float:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return time.monotonic()
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _settled(edges: list[SimEdge], servers: set[str]) -> Callable[[], bool]:
    carts = {e.cart_id for e in edges}

    def check() -> bool:
        return all(
            e.agent._client is not None
            and e.agent._client.liveness.alive == servers
            and e.agent._client.carts.members == carts
            for e in edges
        )

    return check


def _close(edges: list[SimEdge]) -> None:
    for edge in edges:
        edge.close()


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("carts", [2, 4])
def test_two_servers_share_the_carts_counted_from_their_own_metrics(
    router_port: int, pool: Servers, carts: int
) -> None:
    servers = ("gpu-a", "gpu-b")
    for server_id in servers:
        pool.start(server_id)
    edges = _edges(router_port, carts, servers)
    try:
        _wait(_settled(edges, set(servers)), 60, "every cart's view of both servers and every cart")
        for edge in edges:
            edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        # Requests that start while /metrics is read may be counted before or after: both ends kept.
        reading = time.monotonic()
        before = {s: pool.requests(s) for s in servers}
        since = time.monotonic()
        _wait(lambda: all(sum(_decided_by(e, since).values()) >= 10 for e in edges), 60, "10 decisions per cart")
        for edge in edges:
            edge.control("pause")
        time.sleep(0.5)  # the last requests answered
        carried = {s: pool.requests(s) - before[s] for s in servers}
        by_cart = {e.cart_id: _decided_by(e, since) for e in edges}
        asked = {e.cart_id: (_steps(e, since), _steps(e, reading)) for e in edges}
    finally:
        _close(edges)
    # Sticky: every cart was answered by one server only, the one the assignment names.
    expected = assign(by_cart, servers)
    assert {cart: set(counts) for cart, counts in by_cart.items()} == {c: {s} for c, s in expected.items()}
    # Balanced, counted by the servers themselves: each carries carts/2 carts, and the requests it counted
    # are those of its carts (give or take the step in flight at each end of the window).
    per_server = Counter(expected.values())
    assert per_server == {"gpu-a": carts // 2, "gpu-b": carts // 2}, per_server
    for server_id in servers:
        mine = [cart for cart in by_cart if expected[cart] == server_id]
        decided = sum(sum(by_cart[cart].values()) for cart in mine)
        least, most = (sum(asked[cart][i] for cart in mine) for i in (0, 1))
        assert decided >= 10 * len(mine)
        assert least - len(mine) <= carried[server_id] <= most + len(mine), (server_id, carried, least, most)
    print(f"{carts} carts: requests counted by each server's /metrics {carried}")


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_joining_server_takes_its_share_and_a_killed_ones_carts_move_within_a_step(
    router_port: int, pool: Servers, zsession: Callable[[], zenoh.Session]
) -> None:
    watch = PoolWatch(zsession())
    pool.start("gpu-a")
    edges = _edges(router_port, 2, ("gpu-a", "gpu-b"))
    try:
        _wait(_settled(edges, {"gpu-a"}), 60, "both carts on gpu-a")
        for edge in edges:
            edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        _wait(lambda: all(_decided_by(e, 0.0)["gpu-a"] >= 3 for e in edges), 30, "decisions from gpu-a")

        pool.start("gpu-b")
        _wait(lambda: "gpu-b" in watch.seen, 60, "gpu-b's pool token")
        joined = watch.seen["gpu-b"]
        took = _wait(lambda: any(_decided_by(e, joined)["gpu-b"] for e in edges), 10, "a decision from gpu-b")
        step = 1 / edges[0].config.step_hz
        _wait(lambda: all(sum(_decided_by(e, took + step).values()) >= 3 for e in edges), 30, "steps after the join")
        shares = {e.cart_id: set(_decided_by(e, took + step)) for e in edges}
        assert sorted(s for servers in shares.values() for s in servers) == ["gpu-a", "gpu-b"], shares
        print(f"gpu-b's first decision {(took - joined) * 1000:.0f} ms after its pool token was seen")
        assert took - joined <= 2 * step + edges[0].config.decision_deadline_s

        (moved,) = [e for e in edges if shares[e.cart_id] == {"gpu-b"}]
        killed = time.monotonic()
        pool.procs.kill("gpu-b")  # SIGKILL: the socket just closes
        _wait(lambda: sum(_decided_by(moved, killed).values()) >= 5, 30, "5 decisions after the kill")
        after = _decided_by(moved, killed)
        misses = _misses(moved, killed)
        others = [_misses(e, killed) for e in edges if e is not moved]
        modes = [e.mode for e in edges]
    finally:
        _close(edges)
        watch.close()
    # The killed server's cart moved to the survivor within one step: at most one missed deadline.
    assert set(after) == {"gpu-a"}, after
    assert len(misses) <= 1, misses
    # The survivor's own cart keeps its server; it too may miss one deadline while the moved cart's
    # requests join its server's queue (seen once at load 23).
    assert all(len(m) <= 1 for m in others), others
    assert all(m in ("autonomous", "fallback") for m in modes), modes
