"""An edge agent on the simulated cart, in the test's own process, against a Zenoh router on loopback.

The simulated drives stay inspectable (set-points received, quick stops) because python-can's
virtual bus lives in this process; the model server can run as a real separate process. The edge is
``apps.edge.build_edge``'s, given the simulated camera instead of opening one (``bilivla edge --sim``
runs the simulator in a process of its own; these tests need its drives in theirs).
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from apps.edge import EdgeProcess, build_edge
from edge_agent.agent import EdgeAgent
from edge_agent.camera import CameraSource
from edge_agent.config import EdgeConfig
from edge_agent.records import StepRecord
from protos import pb
from services import keys
from services.config import load
from services.domain import Stage
from services.operator import CartLink
from services.zenoh_session import client_config, open_session
from sim.camera import SimCamera
from sim.drives import SimulatedCart
from sim.phantom import Phantom
from tests.trust import SCRIPTED, pinned, seal
from tests.waiting import edge_priority


class Recorder:
    """Keeps every StepRecord (a subscriber of the edge loop)."""

    def __init__(self) -> None:
        self.records: list[StepRecord] = []

    def on_step(self, record: StepRecord) -> None:
        self.records.append(record)


class StaticCamera(CameraSource):
    """One fixed 640×480 frame at the camera rate (a gradient unless given): a camera that costs no CPU."""

    def __init__(self, fps: float = 30.0, frame: np.ndarray | None = None) -> None:
        super().__init__(fps)
        x = np.linspace(40, 200, 640).astype(np.uint8)
        self.frame = np.dstack([np.tile(x, (480, 1))] * 3).copy() if frame is None else frame

    def _open(self) -> None:
        pass

    def _grab(self) -> np.ndarray:
        return self.frame


class SimEdge:
    """``servers``: the server ids whose decisions (signed with ``tests.trust.SERVER_KEY``) it executes;
    ``difficulty``: the phantom's preset (sim.difficulty; ``easy`` is the phantom these tests were written on);
    ``phantom``: False puts a ``StaticCamera`` in place of the rendered phantom, showing one view of its
    entry navigation, rendered once (for tests of the request path with several carts in one process, where
    rendering at the camera rate would starve the drives' heartbeats)."""

    def __init__(
        self,
        router_port: int,
        seed: int = 3,
        servers: tuple[str, ...] = (SCRIPTED,),
        difficulty: str = "easy",
        phantom: bool = True,
        **overrides: Any,
    ) -> None:
        self.cart_id = f"cart-{uuid.uuid4().hex[:6]}"
        settings: dict[str, Any] = {
            "cart_id": self.cart_id,
            "zenoh.mode": "client",
            "zenoh.connect": [f"tcp/127.0.0.1:{router_port}"],
            "can.interface": "virtual",
            "can.channel": f"test-{uuid.uuid4().hex}",
            "metrics_port": 0,
            "step_hz": 5.0,
            "decision_deadline_s": 0.15,
            # See apps.demo.SIM_CAN_ARGS: drives and master share this loaded process.
            "can.sdo_timeout_s": 1.0,
            # The phantom renders in 25-45 ms on one loaded core and shares it with the drives, the
            # router and the test runner: a 200 ms frame-age limit latched "camera stale" in CI.
            "camera.max_frame_age_s": 0.5,
            # Decisions signed by the scripted server's test key (tests.trust), as on a real cart.
            "trust.server_keys": pinned(servers),
        }
        settings.update(overrides)
        self.config = load(None, EdgeConfig, settings)
        # Unlike the edge process, this one also runs the simulator (renderer, drives) and the test:
        # its threads stay at normal priority. With the edge's threads at SCHED_FIFO here and the test's
        # own thread not, test_failover latched "camera stale" (950 ms) in 3 of 6 runs of the file at
        # load 2-4, and 0 of 4 with no real-time thread; the test thread at SCHED_FIFO as well made the
        # drives lose the heartbeat instead (4 of 8). The drive tests (conftest.edge_threads) keep it.
        with edge_priority(realtime=False):
            self.session = open_session(self.config.zenoh)
            self.recorder = Recorder()
            self.cart = SimulatedCart(self.config.can)
            self.cart.start()
            scene, rng = Phantom(seed, difficulty=difficulty), np.random.default_rng(seed)
            self.camera: CameraSource = (
                SimCamera.for_cart(scene, self.cart, self.config.camera, seed=seed)
                if phantom
                else StaticCamera(self.config.camera.fps, scene.render(scene.start_joints(Stage.ENTRY_NAVIGATION, rng)))
            )
            self.process: EdgeProcess = build_edge(
                self.config, self.session, subscribers=[self.recorder], camera=self.camera
            )
            self.process.closers.insert(0, self.cart.stop)  # closed last, after the master let go
            self.process.agent.start()
        self.operator_session = open_session(client_config(router_port))
        self.link = CartLink(self.operator_session, self.cart_id, operator_id="test")
        assert self.link.wait_alive(10), "the edge did not declare its liveliness token"

    @property
    def agent(self) -> EdgeAgent:
        return self.process.agent

    @property
    def mode(self) -> str:
        return self.agent.supervisor.state.mode.value

    def wait(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> float:
        """Poll ``predicate`` until true; returns when it became true (monotonic). Fails with ``what``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if predicate():
                return time.monotonic()
            time.sleep(0.005)
        raise AssertionError(
            f"timed out after {timeout_s} s waiting for {what}; mode {self.mode}, "
            f"fault {self.agent.supervisor.state.fault!r}"
        )

    def start_stage(self, stage_pb: int, enable: bool = True) -> None:
        from services.domain import ControlCommand
        from services.wire import PB_TO_STAGE

        self.link.send_stage(PB_TO_STAGE[stage_pb])
        self.wait(lambda: self.agent.supervisor.state.stage is PB_TO_STAGE[stage_pb], 5, "the stage")
        if enable:
            self.link.send_control(ControlCommand.ENABLE)
            self.wait(lambda: self.mode == "autonomous", 5, "autonomous mode")

    def control(self, command: str) -> None:
        from services.domain import ControlCommand

        self.link.send_control(ControlCommand(command))

    def model_steps(self) -> list[StepRecord]:
        return [r for r in self.recorder.records if r.source == "step"]

    def close(self) -> None:
        self.link.close()
        self.operator_session.close()
        self.process.close()
        self.session.close()


def roller_targets(cart: Any, since: float, node_id: int = 3) -> list[int]:
    return [r.target_counts for r in cart.setpoint_log if r.node_id == node_id and r.received_mono >= since]


def bends_changed(cart: Any, since: float) -> list[tuple[int, int]]:
    """Bend set-points after ``since`` that differ from the bend knobs' previous set-point."""
    last: dict[int, int] = {}
    changed = []
    for r in cart.setpoint_log:
        if r.node_id not in (1, 2):
            continue
        if r.received_mono >= since and r.node_id in last and r.target_counts != last[r.node_id]:
            changed.append((r.node_id, r.target_counts))
        last[r.node_id] = r.target_counts
    return changed


class PoolServer:
    """What a model server declares to take carts of a pool (``model_server.zenoh_frontend``): its own
    queryable ``bilivla/infer/<pool>/<server>`` (``handler``: a callback, or None for a FIFO channel read
    from ``queryable.handler``) and its liveliness tokens, the pool's last."""

    def __init__(
        self,
        session: zenoh.Session,
        server_id: str,
        handler: Callable[[zenoh.Query], None] | None = None,
        pool: str = "default",
    ) -> None:
        key = keys.infer(pool, server_id)
        self.queryable: zenoh.Queryable[Any] = (
            session.declare_queryable(key, complete=True)
            if handler is None
            else session.declare_queryable(key, handler, complete=True)
        )
        self.tokens = [
            session.liveliness().declare_token(keys.alive_server(server_id)),
            session.liveliness().declare_token(keys.pool_server(pool, server_id)),
        ]

    def close(self) -> None:
        for token in reversed(self.tokens):
            token.undeclare()
        self.queryable.undeclare()


class ScriptedServer:
    """A real queryable on the pool answering from a script: (delay_s, reply or None) per query. A
    Decision is sent as a model server sends it (signed with ``tests.trust.SERVER_KEY`` as server
    ``scripted``, naming the query's Observation); bytes are sent as they are."""

    def __init__(
        self,
        session: zenoh.Session,
        script: Callable[[pb.Observation, int], list[tuple[float, pb.Decision | bytes | None]]],
        server_id: str = SCRIPTED,
    ) -> None:
        import threading

        self._threading = threading
        self.script = script
        self.server_id = server_id
        self.count = 0
        self._member = PoolServer(session, server_id, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        obs = pb.Observation.FromString(raw)
        self.count += 1
        n = self.count
        key = query.key_expr

        def answer() -> None:
            try:
                for delay, reply in self.script(obs, n):
                    time.sleep(delay)
                    if isinstance(reply, pb.Decision):
                        query.reply(key, seal(reply, raw, self.server_id))
                    elif reply is not None:  # None: only hold the query open that long
                        query.reply(key, reply)
            finally:
                query.drop()

        self._threading.Thread(target=answer, daemon=True).start()

    def close(self) -> None:
        self._member.close()


def decision(obs: pb.Observation, action: pb.Action = pb.ACTION_FORWARD, **changes: Any) -> pb.Decision:
    """A valid Decision echoing ``obs``; ``changes`` override fields (messages are copied in)."""
    d = pb.Decision(
        cart_id=obs.cart_id,
        epoch=obs.epoch,
        seq=obs.seq,
        status=pb.DECISION_OK,
        target=pb.TARGET_PAPILLA,
        bbox=pb.BoundingBox(x=0.45, y=0.45, w=0.1, h=0.1),
        action=action,
        model=pb.ModelRef(name="scripted", version="1", digest="0"),
    )
    for key, value in changes.items():
        if isinstance(value, pb.BoundingBox | pb.ModelRef):
            getattr(d, key).CopyFrom(value)
        else:
            setattr(d, key, value)
    return d
