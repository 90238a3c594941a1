"""Request/reply transports measured side by side: our Zenoh querier vs websockets + msgpack
(the transport openpi's policy server uses). Both carry the same 640×480 JPEG and a Decision-sized
reply, both servers answer at once, both run on loopback in this process's threads.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import msgpack
import zenoh
from websockets.sync.client import ClientConnection
from websockets.sync.client import connect as ws_connect
from websockets.sync.server import ServerConnection
from websockets.sync.server import serve as ws_serve

from edge_agent.inference import InferenceClient
from protos import pb
from services.config import ZenohConfig
from services.processes import free_port
from services.zenoh_session import client_config, loopback_endpoint, open_session, router_config
from tests.sim_harness import PoolServer, decision
from tests.trust import SERVER_KEY, seal, trust_for


def time_calls(fn: Callable[[], object], count: int, warmup: int = 20) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(count):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


class ZenohPair:
    """A server session (a queryable answering a canned Decision, hashed and signed as the model server's
    front end does) and the edge's InferenceClient (verifying it): both clients of one router
    (``routers=1``, the demo's layout: two hops), each the client of its own side's router, the cart's
    linked to the GPU box's (``routers=2``, the deployment's layout: three hops), or two peers on one
    direct TCP link (``routers=0``, like the websocket baseline's single connection)."""

    def __init__(self, deadline_s: float = 0.25, routers: int = 1) -> None:
        port = free_port()
        self.routers: list[zenoh.Session] = []
        if routers == 0:
            endpoint = loopback_endpoint(port)
            self.server = open_session(ZenohConfig(mode="peer", listen=[endpoint]))
            self.edge = open_session(ZenohConfig(mode="peer", connect=[endpoint]))
        else:
            self.routers.append(open_session(router_config(port)))  # the GPU box's
            edge_port = port
            if routers == 2:
                edge_port = free_port()
                cart_router = router_config(edge_port)
                cart_router.connect = [loopback_endpoint(port)]
                self.routers.append(open_session(cart_router))
            self.server = open_session(client_config(port))
            self.edge = open_session(client_config(edge_port))
        # Served like model_server.zenoh_frontend: a thread reading the queryable's FIFO channel.
        self.member = PoolServer(self.server, "bench", pool="bench")
        self.channel = self.member.queryable.handler
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()
        self.client = InferenceClient(self.edge, "bench", "cart-1", deadline_s, trust_for([("bench", SERVER_KEY)]))
        end = time.monotonic() + 5
        while not self.client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)

    def _serve(self) -> None:
        while True:
            try:
                query = self.channel.recv()
            except zenoh.ZError:
                return
            self._answer(query)

    @staticmethod
    def _answer(query: zenoh.Query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        obs = pb.Observation.FromString(raw)
        query.reply(query.key_expr, seal(decision(obs), raw, "bench"), express=True)
        query.drop()

    def close(self) -> None:
        self.client.close()
        self.member.close()
        for s in (self.edge, self.server, *reversed(self.routers)):
            s.close()


def answer_msgpack(ws: ServerConnection) -> None:
    """The websocket baseline's server: each msgpack request answered at once with a msgpack decision."""
    for message in ws:
        req = msgpack.unpackb(message)
        ws.send(
            msgpack.packb(
                {
                    "cart_id": req["cart_id"],
                    "epoch": req["epoch"],
                    "seq": req["seq"],
                    "target": "papilla",
                    "bbox": [0.4, 0.4, 0.2, 0.2],
                    "action": "forward",
                    "model": {"name": "bench", "version": "1", "digest": "0"},
                }
            )
        )


def ask_msgpack(ws: ClientConnection, jpeg: bytes, seq: int) -> dict[str, object]:
    """The websocket baseline's request: the frame and its ids in msgpack, the decision back."""
    ws.send(
        msgpack.packb(
            {"cart_id": "cart-1", "epoch": 1, "seq": seq, "stage": "entry", "jpeg": jpeg, "width": 640, "height": 480}
        )
    )
    reply: dict[str, object] = msgpack.unpackb(ws.recv())
    return reply


class WebsocketPair:
    """A websockets server answering msgpack requests with a msgpack decision, and a client."""

    def __init__(self) -> None:
        port = free_port()
        self.server = ws_serve(answer_msgpack, "127.0.0.1", port, compression=None, max_size=None)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.ws = ws_connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None)

    def request(self, jpeg: bytes, seq: int) -> dict[str, object]:
        return ask_msgpack(self.ws, jpeg, seq)

    def close(self) -> None:
        self.ws.close()
        self.server.shutdown()
