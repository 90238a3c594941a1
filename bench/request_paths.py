"""The request path's options measured side by side (issue 15): which hop costs the time, and which
Zenoh mechanism is at least as fast as the websocket baseline.

The edge's side runs in this process, everything else (routers, the model server's session, the
websocket servers) in one process of its own, as on a cart and a GPU box, so nothing but the edge's
code is timed here. Every option carries the same 640×480 JPEG in an Observation and gets a Decision
back from a server that answers at once; each is timed from the Observation to a checked answer:

* topologies: ``one_router`` (edge client → router ← server client, the demo's layout),
  ``two_routers`` (edge client → cart router → GPU router ← server client: the deployment's),
  ``peer`` (edge peer → server peer on one TCP link, no router), ``peer_beside_routers`` (each peer
  linked to its side's router, which stay for discovery and access control, and the edge's session also
  connected to an endpoint the server listens on);
* mechanisms: ``query`` (the production ``InferenceClient``: a querier, each reply verified by
  ``check_reply``, the wait read on to the query's end to count duplicates and conflicts),
  ``query_first`` (the same querier, the wait ended at the first valid decision) and ``pubsub`` (a
  prototype: the Observation put on the server's request key through a pre-declared express DROP
  publisher, the signed Decision put by the server on ``bilivla/reply/<pool>/<cart>``, read from a
  callback queue and verified by the same ``check_reply``);
* baselines: ``ws`` (websockets + msgpack, openpi's transport, unsigned: what the issue compares
  with) and ``ws_signed`` (websockets carrying our Observation and our signed Decision, checked by
  ``check_reply``: what our trust costs on the websocket's wire).

Options alternate in blocks of ``--block`` requests within each run; each run starts a fresh far side.
The ratios over ``ws`` at p50 and p99 are reported as the median over ``--runs`` runs with the spread,
and beside them the median ratios over ``ws_signed`` (``/wsS``: the same trust on both wires).
Also measured, once: what sealing and checking a decision costs, and ZBytes' copies of the payload.
Prints a table and writes JSON (``--out``) with the 1-minute load before and after.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import queue
import statistics
import sys
import threading
import time
from collections.abc import Callable
from enum import StrEnum
from functools import partial
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey  # noqa: E402
from websockets.sync.client import connect as ws_connect  # noqa: E402

from bench.stats import summary_ms, write_json  # noqa: E402
from bench.transport import answer_msgpack, ask_msgpack  # noqa: E402
from edge_agent.inference import InferenceClient, Replies, Request, check_reply  # noqa: E402
from protos import pb  # noqa: E402
from services import keys  # noqa: E402
from services.config import ZenohConfig  # noqa: E402
from services.domain import FallbackReason  # noqa: E402
from services.signing import observation_digest  # noqa: E402
from services.zenoh_session import open_session  # noqa: E402
from tests.trust import SERVER_KEY, seal, trust_for  # noqa: E402

POOL, SERVER, CART = "bench", "bench", "cart-1"
DEADLINE_S = 0.25


def reply_key(pool: str, cart: str) -> str:
    """The prototype's per-cart reply key (not in ``services.keys``: nothing in production uses it yet)."""
    return f"{keys.ROOT}/reply/{pool}/{cart}"


class Topology(StrEnum):
    ONE_ROUTER = "one_router"
    TWO_ROUTERS = "two_routers"
    PEER = "peer"
    PEER_BESIDE_ROUTERS = "peer_beside_routers"


def _endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _layout(topology: Topology, ports: list[int]) -> tuple[list[ZenohConfig], ZenohConfig, ZenohConfig]:
    """The routers (GPU box's first), the server's session and the edge's session of a topology."""
    gpu, cart, direct = (_endpoint(p) for p in ports)
    gpu_router = ZenohConfig(mode="router", listen=[gpu])
    cart_router = ZenohConfig(mode="router", listen=[cart], connect=[gpu])
    if topology is Topology.ONE_ROUTER:
        return [gpu_router], ZenohConfig(mode="client", connect=[gpu]), ZenohConfig(mode="client", connect=[gpu])
    if topology is Topology.TWO_ROUTERS:
        return (
            [gpu_router, cart_router],
            ZenohConfig(mode="client", connect=[gpu]),
            ZenohConfig(mode="client", connect=[cart]),
        )
    if topology is Topology.PEER:
        return [], ZenohConfig(mode="peer", listen=[direct]), ZenohConfig(mode="peer", connect=[direct])
    return (
        [gpu_router, cart_router],
        ZenohConfig(mode="peer", listen=[direct], connect=[gpu]),
        ZenohConfig(mode="peer", connect=[cart, direct]),
    )


class EchoServer:
    """A model server's session that answers at once, both ways: its queryable (read from the FIFO
    channel in a thread, as ``model_server.zenoh_frontend`` does) and a subscriber on the same request key
    whose Decisions go out on the cart's reply key through a pre-declared publisher. Both sign as the
    server does (the Observation's digest, Ed25519, with ``key``)."""

    def __init__(self, session: zenoh.Session, key: Ed25519PrivateKey) -> None:
        from tests.sim_harness import PoolServer, decision

        self._decision = decision
        self._key = key
        self.member = PoolServer(session, SERVER, pool=POOL)
        self.requests = session.declare_subscriber(keys.infer(POOL, SERVER))
        self.publisher = session.declare_publisher(
            reply_key(POOL, CART),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self.threads = [
            threading.Thread(target=self._answer_queries, daemon=True),
            threading.Thread(target=self._answer_samples, daemon=True),
        ]
        for thread in self.threads:
            thread.start()

    def _sealed(self, raw: bytes) -> bytes:
        return seal(self._decision(pb.Observation.FromString(raw)), raw, SERVER, self._key)

    def _answer_queries(self) -> None:
        channel = self.member.queryable.handler
        while True:
            try:
                query = channel.recv()
            except zenoh.ZError:
                return
            raw = query.payload.to_bytes() if query.payload is not None else b""
            query.reply(query.key_expr, self._sealed(raw), express=True)
            query.drop()

    def _answer_samples(self) -> None:
        channel = self.requests.handler
        while True:
            try:
                sample = channel.recv()
            except zenoh.ZError:
                return
            self.publisher.put(self._sealed(sample.payload.to_bytes()))

    def close(self) -> None:
        self.publisher.undeclare()
        self.requests.undeclare()
        self.member.close()


def _ws_signed(key: Ed25519PrivateKey, ws: Any) -> None:
    from tests.sim_harness import decision

    for message in ws:
        raw = bytes(message)
        ws.send(seal(decision(pb.Observation.FromString(raw)), raw, SERVER, key))


def far_side(conn: Connection, topologies: list[str], key_bytes: bytes) -> None:
    """Routers, servers and websocket servers, signing with the private key ``key_bytes`` (raw: this
    process has its own ``tests.trust.SERVER_KEY``); sends the edge's session configs and the
    websocket ports, then serves until told to stop."""
    from websockets.sync.server import serve as ws_serve

    from services.processes import free_port

    key = Ed25519PrivateKey.from_private_bytes(key_bytes)
    sessions: list[zenoh.Session] = []
    servers: list[EchoServer] = []
    edges: dict[str, dict[str, Any]] = {}
    for name in topologies:
        routers, server, edge = _layout(Topology(name), [free_port() for _ in range(3)])
        sessions += [open_session(r) for r in routers]
        session = open_session(server)
        sessions.append(session)
        servers.append(EchoServer(session, key))
        edges[name] = {"mode": edge.mode, "connect": edge.connect, "listen": edge.listen}
    ws_servers: dict[str, tuple[Any, int]] = {}
    handlers: dict[str, Callable[[Any], None]] = {"ws": answer_msgpack, "ws_signed": partial(_ws_signed, key)}
    for name, handler in handlers.items():
        port = free_port()
        ws_servers[name] = (ws_serve(handler, "127.0.0.1", port, compression=None, max_size=None), port)
        threading.Thread(target=ws_servers[name][0].serve_forever, daemon=True).start()
    conn.send({"zenoh": edges, "ws": {name: port for name, (_, port) in ws_servers.items()}})
    conn.recv()  # stop
    for ws_server, _ in ws_servers.values():
        ws_server.shutdown()
    for echo in servers:
        echo.close()
    for session in reversed(sessions):
        session.close()
    conn.send("closed")


class QueryPath:
    """The production client: ``InferenceClient`` on the edge's session."""

    def __init__(self, session: zenoh.Session) -> None:
        self.client = InferenceClient(session, POOL, CART, DEADLINE_S, trust_for([(SERVER, SERVER_KEY)]))
        self.duplicates = self.refused = 0
        end = time.monotonic() + 10
        while not self.client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)

    def request(self, obs: pb.Observation) -> bool:
        result = self.client.request(obs)
        self.duplicates += result.duplicates
        self.refused += sum(result.discarded.values())
        return result.decision is not None

    def close(self) -> None:
        self.client.close()


class QueryFirstPath:
    """A querier like the production one that ends the wait at the first valid decision instead of
    reading on until the query's end (what ``ReplyTally``'s duplicate and conflict counting costs)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.trust = trust_for([(SERVER, SERVER_KEY)])
        self.querier = session.declare_querier(
            keys.infer(POOL, SERVER),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=DEADLINE_S + 0.2,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self.duplicates = self.refused = 0

    def request(self, obs: pb.Observation) -> bool:
        start = time.monotonic()
        obs.deadline_s = DEADLINE_S
        payload = obs.SerializeToString()
        replies = Replies()
        self.querier.get(payload=payload, handler=replies.handler())
        request = Request(CART, obs.epoch, obs.seq, observation_digest(payload))
        while isinstance(reply := replies.next(start + DEADLINE_S), zenoh.Reply):
            if reply.ok is None:
                continue
            if check_reply(reply.ok.payload.to_bytes(), request, self.trust).decision is not None:
                return True
            self.refused += 1
        return False

    def close(self) -> None:
        self.querier.undeclare()


class PubSubPath:
    """The prototype: Observation on the server's request key, signed Decision back on the cart's reply
    key, matched to the outstanding request by ``check_reply`` (a stale one is counted and skipped),
    the wait on the edge's own clock."""

    def __init__(self, session: zenoh.Session) -> None:
        self.trust = trust_for([(SERVER, SERVER_KEY)])
        self.publisher = session.declare_publisher(
            keys.infer(POOL, SERVER),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self.replies: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
        self.subscriber = session.declare_subscriber(
            reply_key(POOL, CART), zenoh.handlers.Callback(self.replies.put, indirect=False)
        )
        self.duplicates = self.refused = 0
        end = time.monotonic() + 10
        while not self.publisher.matching_status and time.monotonic() < end:
            time.sleep(0.01)

    def request(self, obs: pb.Observation) -> bool:
        start = time.monotonic()
        obs.deadline_s = DEADLINE_S
        payload = obs.SerializeToString()
        self.publisher.put(payload)
        request = Request(CART, obs.epoch, obs.seq, observation_digest(payload))
        deadline = start + DEADLINE_S
        while (left := deadline - time.monotonic()) > 0:
            try:
                sample = self.replies.get(timeout=left)
            except queue.Empty:
                return False
            checked = check_reply(sample.payload.to_bytes(), request, self.trust)
            if checked.decision is not None:
                return True
            if checked.reason is FallbackReason.STALE:
                self.duplicates += 1  # an earlier request's answer, late or repeated
            else:
                self.refused += 1
        return False

    def close(self) -> None:
        self.subscriber.undeclare()
        self.publisher.undeclare()


class WsPath:
    """websockets + msgpack, unsigned (the baseline, ``bench.transport``'s)."""

    def __init__(self, port: int) -> None:
        self.ws = ws_connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None)
        self.duplicates = self.refused = 0

    def request(self, obs: pb.Observation) -> bool:
        reply = ask_msgpack(self.ws, obs.jpeg, obs.seq)
        bbox = reply["bbox"]
        return reply["seq"] == obs.seq and reply["action"] == "forward" and isinstance(bbox, list) and len(bbox) == 4

    def close(self) -> None:
        self.ws.close()


class WsSignedPath(WsPath):
    """websockets carrying our Observation and our signed Decision, judged by ``check_reply``."""

    trust = trust_for([(SERVER, SERVER_KEY)])

    def request(self, obs: pb.Observation) -> bool:
        obs.deadline_s = DEADLINE_S
        payload = obs.SerializeToString()
        self.ws.send(payload)
        request = Request(CART, obs.epoch, obs.seq, observation_digest(payload))
        reply = self.ws.recv()
        ok = isinstance(reply, bytes) and check_reply(reply, request, self.trust).decision is not None
        self.refused += not ok
        return ok


def observation(jpeg: bytes, seq: int) -> pb.Observation:
    return pb.Observation(
        cart_id=CART, epoch=1, seq=seq, stage=pb.STAGE_ENTRY_NAVIGATION, jpeg=jpeg, width=640, height=480
    )


def one_run(
    jpeg: bytes, topologies: list[str], count: int, block: int, key: Ed25519PrivateKey = SERVER_KEY
) -> dict[str, Any]:
    """A fresh far side (its servers signing with ``key``; the edge pins ``SERVER_KEY``), every option
    alternating in blocks; per option its summary, failures and duplicates (or stale answers)."""
    ctx = multiprocessing.get_context("spawn")
    ours, theirs = ctx.Pipe()
    process = ctx.Process(target=far_side, args=(theirs, topologies, key.private_bytes_raw()), daemon=True)
    process.start()
    if not ours.poll(120):
        process.kill()
        raise RuntimeError("the far side did not start within 120 s")
    spec = ours.recv()
    sessions: list[zenoh.Session] = []
    paths: dict[str, Any] = {"ws": WsPath(spec["ws"]["ws"]), "ws_signed": WsSignedPath(spec["ws"]["ws_signed"])}
    for name, edge in spec["zenoh"].items():
        session = open_session(ZenohConfig(**edge))
        sessions.append(session)
        paths[f"query/{name}"] = QueryPath(session)
        paths[f"query_first/{name}"] = QueryFirstPath(session)
        paths[f"pubsub/{name}"] = PubSubPath(session)
    times: dict[str, list[float]] = {name: [] for name in paths}
    failures = dict.fromkeys(paths, 0)
    seq = 0
    try:
        rounds = max(1, count // block) + 2
        for r in range(rounds):
            for name, path in paths.items():
                for _ in range(block):
                    seq += 1
                    obs = observation(jpeg, seq)
                    t0 = time.perf_counter()
                    ok = path.request(obs)
                    elapsed = time.perf_counter() - t0
                    if r < 2:  # two rounds of warm-up
                        continue
                    if ok:
                        times[name].append(elapsed)
                    else:
                        failures[name] += 1
    finally:
        for path in paths.values():
            path.close()
        for session in sessions:
            session.close()
        ours.send("stop")
        if ours.poll(30):
            ours.recv()
        process.join(timeout=10)
        if process.is_alive():
            process.kill()
    return {
        name: summary_ms(times[name])
        | {"failures": failures[name], "duplicates": paths[name].duplicates, "refused": paths[name].refused}
        for name in paths
    }


def _timed(fn: Callable[[], object], count: int) -> dict[str, float]:
    out = []
    for _ in range(count):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return summary_ms(out)


def costs(jpeg: bytes, count: int = 500) -> dict[str, Any]:
    """Sealing and checking one decision, and ZBytes' copies of an Observation's payload, on this thread."""
    from tests.sim_harness import decision

    obs = observation(jpeg, 1)
    payload = obs.SerializeToString()
    sealed = seal(decision(obs), payload, SERVER)
    request = Request(CART, 1, 1, observation_digest(payload))
    trust = trust_for([(SERVER, SERVER_KEY)])
    zbytes = zenoh.ZBytes(payload)
    return {
        "payload_bytes": len(payload),
        "seal": _timed(lambda: seal(decision(obs), payload, SERVER), count),
        "check_reply": _timed(lambda: check_reply(sealed, request, trust), count),
        "observation_digest": _timed(lambda: observation_digest(payload), count),
        "zbytes_from_bytes": _timed(lambda: zenoh.ZBytes(payload), count),
        "zbytes_to_bytes": _timed(zbytes.to_bytes, count),
        "serialize_observation": _timed(obs.SerializeToString, count),
    }


def ratio_summary(runs: list[dict[str, Any]], name: str, q: str, base: str = "ws") -> dict[str, Any]:
    """``name``'s percentile ``q`` over ``base``'s, run by run: the median and the spread."""
    each = [r[name][q] / r[base][q] for r in runs]
    return {
        "median": round(statistics.median(each), 3),
        "min": round(min(each), 3),
        "max": round(max(each), 3),
        "runs": [round(x, 3) for x in each],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=300, help="requests per option and run")
    parser.add_argument("--block", type=int, default=25, help="consecutive requests of one option")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--topologies", default=",".join(t.value for t in Topology))
    parser.add_argument("--out", type=Path, default=Path("artifacts/bench/request_paths.json"))
    args = parser.parse_args()
    from bench.loop_latency import endoscope_like_frame
    from services.codec import encode_jpeg

    jpeg = encode_jpeg(endoscope_like_frame(), 85)
    topologies = [Topology(t).value for t in args.topologies.split(",")]
    results: dict[str, Any] = {"machine": platform.platform(), "python": platform.python_version()}
    results["load_1min_before"] = os.getloadavg()[0]
    results["costs"] = costs(jpeg)
    runs = [one_run(jpeg, topologies, args.count, args.block) for _ in range(args.runs)]
    results["runs"] = runs
    results["load_1min_after"] = os.getloadavg()[0]
    print(f"{len(jpeg)} B JPEG; {args.runs} runs of {args.count} per option, blocks of {args.block}")
    columns = ("p50 ms", 9), ("p99 ms", 9), ("p50/ws", 18), ("p99/ws", 18), ("fail", 6), ("dup", 5), ("ref", 5)
    print(f"{'option':<34}" + "".join(f"{c:>{w}}" for c, w in columns) + f"{'/wsS p50':>9}{'p99':>6}")
    ratios: dict[str, Any] = {}
    for name in runs[0]:
        p50 = statistics.median(r[name]["p50_ms"] for r in runs)
        p99 = statistics.median(r[name]["p99_ms"] for r in runs)
        r50, r99 = ratio_summary(runs, name, "p50_ms"), ratio_summary(runs, name, "p99_ms")
        s50 = ratio_summary(runs, name, "p50_ms", "ws_signed")
        s99 = ratio_summary(runs, name, "p99_ms", "ws_signed")
        ratios[name] = {"p50": r50, "p99": r99, "p50_over_ws_signed": s50, "p99_over_ws_signed": s99}
        fails = sum(r[name]["failures"] for r in runs)
        dups = sum(r[name]["duplicates"] for r in runs)
        refused = sum(r[name]["refused"] for r in runs)
        span50 = f"{r50['median']:.2f} ({r50['min']:.2f}-{r50['max']:.2f})"
        span99 = f"{r99['median']:.2f} ({r99['min']:.2f}-{r99['max']:.2f})"
        counts = f"{fails:>6}{dups:>5}{refused:>5}"
        signed = f"{s50['median']:>9.2f}{s99['median']:>6.2f}"
        print(f"{name:<34}{p50:>9.3f}{p99:>9.3f}{span50:>18}{span99:>18}{counts}{signed}")
    results["ratios"] = ratios
    for name, stats in results["costs"].items():
        if isinstance(stats, dict):
            print(f"cost: {name:<28}{stats['p50_ms']:>9.3f}{stats['p99_ms']:>9.3f}")
    print(f"load (1 min) {results['load_1min_before']:.1f} before, {results['load_1min_after']:.1f} after")
    write_json(args.out, results)


if __name__ == "__main__":
    main()
