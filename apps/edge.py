"""Composition of the edge process: the one assembly every run uses, on a real cart or the simulator.

The edge agent cannot tell a simulated cart from a real one, because nothing of the simulator is in
its process: ``bilivla edge --sim`` starts ``bilivla sim`` (``apps.sim``) as a child process
(``Simulator``) and then runs exactly what a cart runs, with the camera on the simulator's shared-memory
frame ring (``camera.source = "shm"``, as behind ``bilivla capture`` on a cart) and the drives over
socketcand (``can.interface = "socketcand"``, the simulator's gateway on loopback). The phantom's
ground truth is the simulator's to publish. At start the edge logs which of our packages it has
loaded (``loaded_packages``): ``sim`` is never among them.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import zenoh
from prometheus_client import CollectorRegistry

from edge_agent.agent import EdgeAgent
from edge_agent.camera import CameraError, CameraSource, open_camera
from edge_agent.config import EdgeConfig
from edge_agent.inference import DecisionTrust
from edge_agent.metrics import MODE_VALUES, EdgeMetrics
from edge_agent.motors import CanopenMotorBus, DriveFaultError, DriveFaultKind, MotorError
from edge_agent.records import EdgeSubscriber
from edge_agent.supervisor import Supervisor
from edge_agent.telemetry import MetricsSubscriber, ZenohTelemetry
from edge_agent.transition_log import TransitionLog
from services.config import ConfigError
from services.domain import Stage
from services.metrics import serve_metrics
from services.processes import ProcessGroup, free_port, wait_port
from services.realtime import freeze_startup_objects, make_current_thread_realtime
from services.zenoh_session import ZenohConnectError, open_session

if TYPE_CHECKING:
    from edge_agent.recorder import FlightRecorder

log = logging.getLogger(__name__)

# Our top-level packages, for the start-up line that says which of them this process has loaded.
OUR_PACKAGES = ("apps", "edge_agent", "evaluation", "model_server", "protos", "services", "sim", "training")


class EdgeStartError(RuntimeError):
    """The edge could not start: the message says which part and what to check."""


@dataclass
class EdgeProcess:
    agent: EdgeAgent
    registry: CollectorRegistry
    closers: list[Any] = field(default_factory=list)

    def close(self) -> None:
        self.agent.close()
        for closer in reversed(self.closers):
            try:
                closer()
            except Exception:
                log.exception("while closing")


@dataclass(frozen=True, slots=True)
class SimOptions:
    """The simulated cart of ``bilivla edge --sim``: the phantom's seed and where its drives are homed."""

    # Seed of the phantom: anatomy, lighting, appearance.
    seed: int = 0
    # The task whose random start pose the drives' zero is placed at.
    start: Stage = Stage.ENTRY_NAVIGATION
    # Seed of that start pose; None: ``seed``.
    start_seed: int | None = None
    # Phantom difficulty preset (sim.difficulty): easy, default (the evaluation's) or hard.
    difficulty: str = "default"

    def argv(self) -> list[str]:
        """These options as ``bilivla sim`` arguments (a new phantom setting adds its option here)."""
        args = ["--seed", str(self.seed), "--start", self.start.value, "--difficulty", self.difficulty]
        return args if self.start_seed is None else [*args, "--start-seed", str(self.start_seed)]


def loaded_packages() -> list[str]:
    """Which of our top-level packages this process has imported (the edge logs it at start)."""
    return sorted({name.split(".")[0] for name in sys.modules} & set(OUR_PACKAGES))


class Simulator:
    """``bilivla sim`` as a child of this edge process (``services.processes.ProcessGroup``: its own
    process group, SIGINT then SIGKILL on ``stop``; it also stops by itself when this process is gone).
    ``start`` returns the edge config that reaches it like a cart: frame ring and socketcand."""

    def __init__(self, options: SimOptions, config: EdgeConfig) -> None:
        self.options = options
        self.config = config
        self.ring = f"bilivla-sim-{config.cart_id}-{os.getpid()}"
        self.port = free_port()
        self._group = ProcessGroup(inherit_output=True)  # its log lines go where the edge's go
        self.pid: int | None = None

    def argv(self) -> list[str]:
        camera, zconf = self.config.camera, self.config.zenoh
        args = ["sim", *self.options.argv(), "--cart-id", self.config.cart_id, "--ring", self.ring]
        args += ["--fps", str(camera.fps), "--width", str(camera.width), "--height", str(camera.height)]
        args += ["--can-channel", self.config.can.channel, "--can-port", str(self.port)]
        if zconf.tls.root_ca_certificate:
            # An mTLS network (the deployment) has no identity for the simulator: its ground truth stays
            # in its own peer session (scouting off) instead of failing to join (seen in make deploy-check).
            return [*args, "--parent-pid", str(os.getpid()), "--mode", "peer"]
        args += ["--parent-pid", str(os.getpid()), "--mode", zconf.mode if zconf.mode != "router" else "peer"]
        return args + [arg for endpoint in zconf.connect for arg in ("--connect", endpoint)]

    def start(self, timeout_s: float) -> EdgeConfig:
        """Start it and wait until it serves (its gateway's port). Raises ``EdgeStartError``."""
        process = self._group.start("sim", self.argv())
        self.pid = process.pid
        log.info("simulator started (pid %d): frame ring %r, CAN gateway 127.0.0.1:%d", process.pid, self.ring,
                 self.port)  # fmt: skip
        try:
            wait_port(self.port, timeout_s, process)
        except (RuntimeError, TimeoutError) as exc:
            self.stop()
            raise EdgeStartError(f"the simulator did not come up ({exc}): see its lines in this log") from exc
        camera = replace(self.config.camera, source="shm", ring=self.ring)
        can = replace(self.config.can, interface="socketcand", socketcand_host="127.0.0.1", socketcand_port=self.port)
        return replace(self.config, camera=camera, can=can)

    def stop(self) -> None:
        self._group.stop_all()


def check_cart_devices(config: EdgeConfig) -> None:
    """A real cart names its camera and its CAN interface; nothing falls back to the simulator.
    Raises ``EdgeStartError`` naming the missing key, with an example."""
    if not config.camera.source:
        raise EdgeStartError(
            "camera.source is not set: the cart config must name the endoscope camera, e.g.\n"
            '  [camera]\n  source = "shm"\n  ring = "bilivla-cart-1"\n'
            "(with `bilivla capture --device /dev/video0 --ring bilivla-cart-1` running; `bilivla edge --sim` "
            "runs the simulated phantom instead)"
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
    registry: CollectorRegistry | None = None,
    subscribers: list[EdgeSubscriber] | None = None,
    camera: CameraSource | None = None,
) -> EdgeProcess:
    """Build (not start) the edge agent on the devices the config names (``camera``: a source built by
    the caller instead, as the in-process test harness does). Raises ``EdgeStartError`` naming what is
    missing (a device, or the pinned server keys of ``trust``)."""
    try:
        trust = DecisionTrust.from_config(config)
    except ConfigError as exc:
        raise EdgeStartError(str(exc)) from exc
    registry = registry if registry is not None else CollectorRegistry()
    metrics = EdgeMetrics(registry, config.decision_deadline_s)
    metrics.decision_verification.set(1 if trust.verifier.verify else 0)
    closers: list[Any] = []
    subs: list[EdgeSubscriber] = [MetricsSubscriber(metrics), *(subscribers or [])]
    if camera is None:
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
    supervisor.add_listener(TransitionLog(supervisor.settings))  # the text log: docker logs tells what happened
    agent = EdgeAgent(config, session, camera, motors, supervisor, subs, trust=trust)
    telemetry = ZenohTelemetry(session, config.cart_id, preview_fps=config.telemetry.preview_fps)
    telemetry.attach(agent)
    closers.append(telemetry.close)
    return EdgeProcess(agent, registry, closers)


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
    """Run the edge until ``stop`` is set; with ``sim``, on ``bilivla sim`` started as a child. Raises
    ``EdgeStartError`` naming what failed."""
    simulator: Simulator | None = None
    if sim is not None:
        # Before any Zenoh session is open (never fork after opening one), and before this process is
        # made real-time: the simulator (its renderer above all) runs at normal priority; its CAN threads
        # raise themselves (sim/drives.py, sim/can_gateway.py).
        simulator = Simulator(sim, config)
        config = simulator.start(timeout_s=config.camera.first_frame_timeout_s + 20.0)
    # Before any thread starts: every thread of this process inherits it (services/realtime.py).
    make_current_thread_realtime(config.process_realtime_priority, "the edge process")
    try:
        check_cart_devices(config)  # before anything is opened
        try:
            session = open_session(config.zenoh)
        except ZenohConnectError as exc:
            raise EdgeStartError(str(exc)) from exc
        try:
            _run_edge_session(config, session, stop)
        finally:
            session.close()
    finally:
        if simulator is not None:
            simulator.stop()


def _run_edge_session(config: EdgeConfig, session: zenoh.Session, stop: threading.Event) -> None:
    process: EdgeProcess | None = None
    http = None
    try:
        process = build_edge(config, session)
        if config.recorder.enabled:  # the flight recorder: attached before the first step, closed after the agent
            process.closers.append(start_recorder(process, config).close)
        try:
            process.agent.start()
        except (MotorError, CameraError) as exc:
            raise EdgeStartError(str(exc)) from exc
        freeze_startup_objects()  # no collector pause over what start-up built (services/realtime.py)
        log.info(
            "edge packages loaded: %s (camera %s, CAN %s)",
            ", ".join(loaded_packages()),
            config.camera.source,
            config.can.interface,
        )
        if config.metrics_port:
            http, _ = serve_metrics(process.registry, config.metrics_host, config.metrics_port)
        stop.wait()
    finally:
        if http is not None:
            http.shutdown()
        if process is not None:
            process.close()
            # Again on the way out: nothing of the run (steps, faults, stopping) imported more.
            log.info("edge packages loaded at exit: %s", ", ".join(loaded_packages()))
