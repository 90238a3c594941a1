"""Composition of the edge process: real or simulated cart, wired to the same edge agent.

The edge agent cannot tell a simulated cart from a real one: with ``SimOptions`` the simulated CiA 402
drives sit on python-can's ``virtual`` bus exactly where real drives would sit on ``socketcan``, and
the phantom is rendered from the positions those drives report. The phantom's ground truth goes out
on the simulator's own key for the demo and the evaluation, never into the edge agent.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import zenoh
from prometheus_client import CollectorRegistry

from edge_agent.agent import EdgeAgent
from edge_agent.camera import CameraError, CameraSource, open_camera
from edge_agent.config import EdgeConfig
from edge_agent.metrics import MODE_VALUES, EdgeMetrics
from edge_agent.motors import CanopenMotorBus, DriveFaultError, DriveFaultKind, MotorError
from edge_agent.records import EdgeSubscriber, StepRecord
from edge_agent.supervisor import Supervisor
from edge_agent.telemetry import MetricsSubscriber, ZenohTelemetry
from protos import pb
from services import keys
from services.domain import Stage
from services.metrics import serve_metrics
from services.realtime import freeze_startup_objects, make_current_thread_realtime
from services.wire import TARGET_TO_PB, box_to_pb, joints_to_pb
from services.zenoh_session import ZenohConnectError, open_session

if TYPE_CHECKING:
    from edge_agent.recorder import FlightRecorder

log = logging.getLogger(__name__)


class EdgeStartError(RuntimeError):
    """The edge could not start: the message says which part and what to check."""


@dataclass
class EdgeProcess:
    agent: EdgeAgent
    registry: CollectorRegistry
    closers: list[Any] = field(default_factory=list)
    sim_cart: Any = None
    sim_camera: Any = None

    def close(self) -> None:
        self.agent.close()
        for closer in reversed(self.closers):
            try:
                closer()
            except Exception:
                log.exception("while closing")


class SimTruthPublisher:
    """Publishes the phantom's ground truth after every model step (simulator only)."""

    def __init__(self, session: zenoh.Session, cart_id: str, camera: Any) -> None:
        self.cart_id = cart_id
        self.camera = camera
        self._pub = session.declare_publisher(keys.sim_truth(cart_id))

    def on_step(self, record: StepRecord) -> None:
        truth = self.camera.truth
        if truth is None:
            return
        message = pb.SimTruth(
            cart_id=self.cart_id,
            seq=record.seq,
            wall_contact=truth.wall_contact,
            entry_reached=truth.entry_reached,
            calculus_discovered=truth.calculus_discovered,
            calculus_centred=truth.calculus_centred,
            depth_mm=float(getattr(truth, "depth_mm", 0.0)),
        )
        for target, box in truth.boxes.items():
            if box is not None:
                message.boxes.add(target=TARGET_TO_PB[target], bbox=box_to_pb(box))
        message.joints.CopyFrom(joints_to_pb(self.camera.pose()))
        self._pub.put(message.SerializeToString())


@dataclass(frozen=True, slots=True)
class SimOptions:
    """The simulated cart of ``bilivla edge --sim``: the phantom's seed and where its drives are homed."""

    # Seed of the phantom: anatomy, lighting, appearance.
    seed: int = 0
    # The task whose random start pose the drives' zero is placed at.
    start: Stage = Stage.ENTRY_NAVIGATION
    # Seed of that start pose; None: ``seed``.
    start_seed: int | None = None


def check_cart_devices(config: EdgeConfig) -> None:
    """A real cart names its camera and its CAN interface; nothing falls back to the simulator.
    Raises ``EdgeStartError`` naming the missing key, with an example."""
    if not config.camera.source:
        raise EdgeStartError(
            "camera.source is not set: the cart config must name the endoscope camera, e.g.\n"
            '  [camera]\n  source = "opencv"\n  device = "/dev/video0"\n'
            "(`bilivla edge --sim` runs the simulated phantom instead)"
        )
    if config.camera.source == "sim":
        raise EdgeStartError("camera.source = 'sim' is the simulated phantom: only `bilivla edge --sim` starts it")
    if not config.can.interface:
        raise EdgeStartError(
            "can.interface is not set: the cart config must name the drives' CAN bus, e.g.\n"
            '  [can]\n  interface = "socketcan"\n  channel = "can0"\n'
            "(`bilivla edge --sim` runs the simulated drives instead)"
        )


def count_drive_fault(metrics: EdgeMetrics, fault: DriveFaultError) -> None:
    """A fault listener of the motor bus: the fault in ``bilivla_edge_drive_faults_total`` (by node and
    kind) and in ``bilivla_edge_can_errors_total``."""
    metrics.drive_faults.labels(node=str(fault.node_id or "master"), kind=fault.kind.value).inc()
    metrics.can_errors.inc()


def build_edge(
    config: EdgeConfig,
    session: zenoh.Session,
    sim: SimOptions | None = None,
    registry: CollectorRegistry | None = None,
    subscribers: list[EdgeSubscriber] | None = None,
) -> EdgeProcess:
    """Build (not start) the edge agent: on the devices the config names, or with ``sim`` on the
    simulated cart. Raises ``EdgeStartError`` naming what is missing."""
    registry = registry if registry is not None else CollectorRegistry()
    metrics = EdgeMetrics(registry, config.decision_deadline_s)
    closers: list[Any] = []
    sim_cart: Any = None
    sim_camera: Any = None
    camera: CameraSource
    subs: list[EdgeSubscriber] = [MetricsSubscriber(metrics), *(subscribers or [])]
    if sim is not None:
        from sim.camera import SimCamera
        from sim.drives import SimulatedCart
        from sim.phantom import Phantom

        if config.can.interface not in ("", "virtual"):
            raise EdgeStartError("the simulated cart needs can.interface = 'virtual'")
        config = replace(config, can=replace(config.can, interface="virtual"))
        sim_cart = SimulatedCart(config.can)
        sim_cart.start()
        closers.append(sim_cart.stop)
        phantom = Phantom(sim.seed)
        sim_camera = SimCamera.for_cart(
            phantom,
            sim_cart,
            config.camera,
            seed=sim.seed,
            start=sim.start,
            start_seed=sim.seed if sim.start_seed is None else sim.start_seed,
        )
        camera = sim_camera
        subs.append(SimTruthPublisher(session, config.cart_id, sim_camera))
    else:
        check_cart_devices(config)
        try:
            camera = open_camera(config.camera)
        except CameraError as exc:
            raise EdgeStartError(str(exc)) from exc
    motors = CanopenMotorBus(config.can)
    metrics.expect_drive_faults(
        [*(str(d.node_id) for d in config.can.drives), "master"], [kind.value for kind in DriveFaultKind]
    )
    motors.add_fault_listener(lambda fault: count_drive_fault(metrics, fault))
    supervisor = Supervisor.from_config(config)
    # The mode gauge follows every transition, not only those that command the drives.
    supervisor.add_listener(lambda t: metrics.mode.set(MODE_VALUES[t.after.mode]))
    agent = EdgeAgent(config, session, camera, motors, supervisor, subs)
    telemetry = ZenohTelemetry(session, config.cart_id)
    telemetry.attach(agent)
    closers.append(telemetry.close)
    return EdgeProcess(agent, registry, closers, sim_cart, sim_camera)


def start_recorder(process: EdgeProcess, config: EdgeConfig) -> FlightRecorder:
    """Start the flight recorder (``edge_agent.recorder``) and subscribe it to the process's agent.
    Raises ``EdgeStartError`` when its packages are missing."""
    try:
        from edge_agent.recorder import FlightRecorder
    except ImportError as exc:
        raise EdgeStartError(
            f"the flight recorder needs {exc.name}: install bilivla-deploy[edge] (or set recorder.enabled = false "
            "to run unrecorded)"
        ) from exc

    run_info = {
        "pool": config.pool,
        "step_hz": str(config.step_hz),
        "decision_deadline_s": str(config.decision_deadline_s),
        "accept_models": ",".join(config.accept_models),
        "camera": config.camera.source,
        "can": config.can.interface,
    }
    recorder = FlightRecorder(
        config.recorder,
        config.cart_id,
        process.registry,
        run_info=run_info,
        jpeg_quality=config.jpeg_quality,
        capture_log=True,
    )
    recorder.start()
    recorder.attach(process.agent)
    return recorder


def run_edge(config: EdgeConfig, stop: threading.Event, sim: SimOptions | None = None) -> None:
    """Run the edge until ``stop`` is set. Raises ``EdgeStartError`` naming what failed."""
    if sim is None:
        check_cart_devices(config)  # before anything is opened
    # Before any thread starts: every thread of this process inherits it (services/realtime.py).
    make_current_thread_realtime(config.process_realtime_priority, "the edge process")
    try:
        session = open_session(config.zenoh)
    except ZenohConnectError as exc:
        raise EdgeStartError(str(exc)) from exc
    process: EdgeProcess | None = None
    http = None
    try:
        process = build_edge(config, session, sim)
        if config.recorder.enabled:  # the flight recorder: attached before the first step, closed after the agent
            process.closers.append(start_recorder(process, config).close)
        try:
            process.agent.start()
        except (MotorError, CameraError) as exc:
            raise EdgeStartError(str(exc)) from exc
        freeze_startup_objects()  # no collector pause over what start-up built (services/realtime.py)
        if config.metrics_port:
            http, _ = serve_metrics(process.registry, config.metrics_host, config.metrics_port)
        stop.wait()
    finally:
        if http is not None:
            http.shutdown()
        if process is not None:
            process.close()
        session.close()
