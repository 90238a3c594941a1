"""The edge's safety reactions timed with the edge in a process of its own: wall contact → backward, and
deadline miss → fallback, each until the drive accepted the set-point.

**The world** (``EdgeWorld``, the benchmark's process): a Zenoh router, a scripted model server
(``tests.sim_harness.ScriptedServer``: it signs as a model server does), the simulated drives
(``sim.drives.SimulatedCart``) behind the socketcand gateway (``sim.can_gateway``), and a camera that
writes a shared-memory frame ring at 30 fps (``edge_agent.frame_ring``): normal frames, or a wall-contact
frame while ``contact`` is set.

**The edge** (``EdgeProcess``: ``python -m bench.reaction_rig``, a process of its own): the product's
``EdgeAgent`` built as ``apps.edge.run_edge`` builds it, with a cart's interfaces — CAN over socketcand,
the camera from the frame ring (``camera.source = "shm"``, as ``bilivla edge --sim`` and ``bilivla
capture`` feed it), Zenoh as a client of the router — every thread under SCHED_FIFO at
``EdgeConfig.process_realtime_priority`` and the start-up objects frozen out of the collector. Nothing
simulated runs in it (it says which modules of sim/ or tests/ it imported: none). It reports what each
step recorded.

Both processes read CLOCK_MONOTONIC, one clock for the whole machine on Linux: a set-point in the drives'
log (here) and a step the edge recorded (there) are compared directly.

Until stop 21 these benchmarks ran the router, the scripted server and the simulated drives in the edge's
own process (``bench/loop_latency.py``'s ``_agent``): their threads competed with the edge for its
interpreter lock, which is not the edge a cart runs.
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from bench.drive_rig import RigProcess, close_in_order, say, until_quit
from protos import pb

ROOT = Path(__file__).resolve().parents[1]
# What the scripted server does with a query: (delay_s, reply or None: never answer).
Script = Callable[[pb.Observation, int], list[tuple[float, Any]]]


@dataclass(frozen=True)
class StepRow:
    """What the edge recorded of one step, in plain values (it crosses the process boundary)."""

    source: str
    command: str  # the command's kind: move, hold, quick_stop
    sent_mono: float
    frame_captured_mono: float | None
    started_mono: float | None  # the request's start; None: no request
    latency_s: float | None
    failure: str | None


class RingCamera:
    """Writes the world's camera frames into a shared-memory ring at ``fps``, the contact frame while
    ``contact`` is set; each frame stamped at its write (its capture), on CLOCK_MONOTONIC."""

    def __init__(self, name: str, normal: np.ndarray, contact: np.ndarray, fps: float = 30.0) -> None:
        from edge_agent.frame_ring import FrameRingWriter

        self.name, self.normal, self.contact_image, self.period_s = name, normal, contact, 1.0 / fps
        height, width = normal.shape[:2]
        self._writer = FrameRingWriter.create(name, width=width, height=height)
        self.contact = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="world-camera", daemon=True)
        self._writer.write(normal)
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self._writer.write(self.contact_image if self.contact else self.normal)
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._writer.close()


class EdgeWorld:
    """Everything the edge talks to, in this process (see the module's doc)."""

    def __init__(self, script: Script, normal: np.ndarray, contact: np.ndarray) -> None:
        from edge_agent.config import CanConfig
        from services.processes import free_port
        from services.zenoh_session import client_config, open_session, router_config
        from sim.can_gateway import SocketcandGateway
        from sim.drives import SimulatedCart
        from tests.sim_harness import ScriptedServer

        self.port = free_port()
        self.channel = f"rig-{uuid.uuid4().hex[:8]}"
        self._router = open_session(router_config(self.port))
        self._server_session = open_session(client_config(self.port))
        self.server = ScriptedServer(self._server_session, script)
        self.cart = SimulatedCart(CanConfig(interface="virtual", channel=self.channel), step_period_s=0.005)
        self.cart.start()
        self.gateway = SocketcandGateway(self.channel)
        self.gateway.start()
        self.camera = RingCamera(f"bilivla-rig-{uuid.uuid4().hex[:8]}", normal, contact)

    def edge_settings(self, deadline_s: float, step_hz: float) -> dict[str, Any]:
        """The edge's configuration for this world (a cart's interfaces, the bench's limits)."""
        from tests.trust import pinned

        return {
            "cart_id": "rig",
            "zenoh.mode": "client",
            "zenoh.connect": [f"tcp/127.0.0.1:{self.port}"],
            "camera.source": "shm",
            "camera.ring": self.camera.name,
            "can.interface": "socketcand",
            "can.channel": self.channel,
            "can.socketcand_port": self.gateway.port,
            "can.heartbeat_period_s": 0.1,  # see apps.demo.SIM_CAN_ARGS
            "metrics_port": 0,
            "recorder.enabled": False,
            "step_hz": step_hz,
            "decision_deadline_s": deadline_s,
            # The benches run many fallbacks in a row: the supervisor's bounds would latch a fault.
            "supervisor.max_fallback_steps": 100000,
            "supervisor.max_fallback_retreat_rad": 1e9,
            "supervisor.max_wall_contacts_per_stage": 100000,
            "kinematics.theta_z_min_rad": -1e6,
            "trust.server_keys": pinned(),  # the scripted server signs as a model server does
        }

    def accepted_after(self, sent_mono: float, node_id: int = 3) -> float | None:
        """When the drive ``node_id`` accepted the first set-point sent at or after ``sent_mono``."""
        return next(
            (
                p.received_mono
                for p in self.cart.setpoint_log
                if p.node_id == node_id and p.received_mono >= sent_mono - 0.001
            ),
            None,
        )

    def close(self) -> None:
        self.camera.close()
        self.gateway.stop()
        self.cart.stop()
        self.server.close()
        self._server_session.close()
        self._router.close()

    def __enter__(self) -> EdgeWorld:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


class EdgeProcess:
    """``python -m bench.reaction_rig SETTINGS_JSON``: the edge in a process of its own, a
    ``bench.drive_rig.RigProcess`` (started as ``subprocess`` starts the product's processes, not forked
    from this one; its stderr in a log file). It says ``{"event": "ready"}`` once autonomous; ``finish``
    tells it to stop and reads what it recorded."""

    def __init__(self, settings: dict[str, Any], timeout_s: float = 60.0) -> None:
        self.timeout_s = timeout_s
        self._logs = tempfile.TemporaryDirectory(prefix="bilivla-rig-edge-")
        log = Path(self._logs.name) / "edge.log"
        self._rig = RigProcess(json.dumps(settings), log=log, module="bench.reaction_rig")

    def wait_ready(self) -> None:
        self._rig.expect("ready", self.timeout_s)

    def finish(self) -> dict[str, Any]:
        """Stop the edge; what it recorded: ``steps`` (StepRow values), ``sched_fifo``, and
        ``simulated_modules`` (any module of sim/ or tests/ the edge's process imported: none)."""
        self._rig.send("quit")
        try:
            result = self._rig.expect("result", self.timeout_s)
        finally:
            self._rig.close()
            self._logs.cleanup()
        return result | {"steps": [StepRow(**row) for row in result["steps"]]}


def _run_edge(settings: dict[str, Any]) -> None:
    """The edge process: the agent with a cart's interfaces, enabled in entry navigation, stepping until
    ``quit`` on stdin; then says what each step recorded."""
    from edge_agent.agent import EdgeAgent
    from edge_agent.camera import open_camera
    from edge_agent.config import EdgeConfig
    from edge_agent.motors import CanopenMotorBus
    from edge_agent.records import StepSource
    from edge_agent.supervisor import Control, StageChanged, Supervisor
    from edge_agent.telemetry import ZenohTelemetry
    from services.config import load
    from services.domain import ControlCommand, Stage
    from services.realtime import freeze_startup_objects, make_current_thread_realtime
    from services.zenoh_session import open_session

    # As apps.edge.run_edge does: every thread of the edge's process at the lowest real-time priority.
    realtime = make_current_thread_realtime(EdgeConfig.process_realtime_priority, "the rig's edge")
    config: EdgeConfig = load(None, EdgeConfig, settings)
    session = open_session(config.zenoh)
    agent = EdgeAgent(
        config, session, open_camera(config.camera), CanopenMotorBus(config.can), Supervisor.from_config(config)
    )
    telemetry = ZenohTelemetry(session, config.cart_id)  # as the edge process publishes
    telemetry.attach(agent)
    records: list[Any] = []

    class Keep:
        def on_step(self, record: Any) -> None:
            records.append(record)

    agent.subscribers.append(Keep())
    agent.start()
    try:
        client = agent._client
        assert client is not None  # the agent has started
        end = time.monotonic() + 10
        while not client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)
        agent._act(StageChanged(Stage.ENTRY_NAVIGATION), StepSource.OPERATOR)
        agent._act(Control(ControlCommand.ENABLE), StepSource.OPERATOR)
        if agent.supervisor.state.mode.value != "autonomous":
            raise RuntimeError(f"the edge refused autonomy: {agent.supervisor.state.refused}")
        freeze_startup_objects()  # as apps.edge.run_edge does
        say("ready")
        until_quit()
    finally:
        close_in_order(agent, telemetry, session)
    rows = [
        StepRow(
            source=str(getattr(r.source, "value", r.source)),
            command=r.command.kind.value,
            sent_mono=r.sent_mono,
            frame_captured_mono=None if r.frame is None else r.frame.captured_mono,
            started_mono=None if r.result is None else r.result.started_mono,
            latency_s=None if r.result is None else r.result.latency_s,
            failure=None if r.result is None or r.result.failure is None else r.result.failure.value,
        )
        for r in records
    ]
    simulated = sorted(m for m in sys.modules if m == "sim" or m.startswith(("sim.", "tests")))
    say("result", steps=[asdict(row) for row in rows], sched_fifo=realtime, simulated_modules=simulated)


def main() -> None:
    try:
        _run_edge(json.loads(sys.argv[1]))
    except Exception as exc:  # the bench's RigError ends with this process's stderr
        say("error", error=f"{type(exc).__name__}: {exc}")  # the traceback follows on stderr, in the log
        raise


if __name__ == "__main__":
    main()
