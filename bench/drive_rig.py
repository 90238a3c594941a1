"""The edge side of the drive-safety rig: the CANopen master, or the whole edge agent, in a process of
its own, on the simulated drives of another process behind ``sim.can_gateway`` (socketcand on loopback).

    python -m bench.drive_rig master --port P --channel C [--heartbeat S] [--quick-stop-option N]
    python -m bench.drive_rig agent --port P --channel C --connect tcp/127.0.0.1:7447 --cart-id X [...]

``master`` runs ``CanopenMotorBus`` with the supervisor's shell: every drive fault is handed to the
supervisor (``DriveFault``) and the quick stop it answers with is sent, as the edge agent does. ``agent``
runs ``EdgeAgent`` itself (a still camera, Zenoh telemetry: EdgeState on ``bilivla/cart/<id>/state``),
for the cases where the edge's whole process is what is frozen or killed.

Both print one JSON object per line on stdout, times on CLOCK_MONOTONIC (system-wide on Linux, so the
driver in the other process compares them with its own): ``{"event": "ready"}``, ``{"event": "latched",
"t": …, "kind": …, "node": …, "message": …}`` (master), ``{"event": "enabled"}``, ``{"event": "moved"}``
or ``{"event": "refused", "message": …}``. Commands on stdin, one per line (master): ``enable`` (the
operator's reset and new enable), ``move X Y Z`` (a set-point, radians), ``quit``.

The driver's side (the test or the benchmark, with the simulated drives in its own process) uses
``RigProcess`` to start one and read what it says.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from edge_agent.camera import CameraSource
from edge_agent.config import CanConfig, EdgeConfig
from edge_agent.motors import CanopenMotorBus, DriveFaultError, MotorError
from edge_agent.supervisor import CommandKind, Control, DriveFault, PositionSynced, StageChanged, Supervisor
from services.domain import ControlCommand, Joints, Mode, Stage
from services.realtime import freeze_startup_objects, make_current_thread_realtime

ROOT = Path(__file__).resolve().parents[1]


class RigError(AssertionError):
    """The rig process did not say what was expected in time; the message carries its stderr's tail."""


class RigProcess:
    """A rig process (``python -m MODULE ROLE …``, ``bench.drive_rig`` by default) started by the driver;
    ``expect`` reads its events in order."""

    def __init__(self, role: str, *arguments: str, log: Path, module: str = "bench.drive_rig") -> None:
        self.log = log
        self._stderr: IO[str] = log.open("w")
        self.process = subprocess.Popen(
            [sys.executable, "-m", module, role, *arguments],
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
        )
        self._events: queue.SimpleQueue[dict[str, Any] | None] = queue.SimpleQueue()
        threading.Thread(target=self._read, name="rig-reader", daemon=True).start()

    @property
    def pid(self) -> int:
        return self.process.pid

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.startswith("{"):
                self._events.put(json.loads(line))
        self._events.put(None)

    def expect(self, event: str, timeout_s: float) -> dict[str, Any]:
        """The next event named ``event`` (others before it are dropped). Raises ``RigError``."""
        end = time.monotonic() + timeout_s
        while (remaining := end - time.monotonic()) > 0:
            try:
                got = self._events.get(timeout=remaining)
            except queue.Empty:
                break
            if got is None:
                raise RigError(f"the rig exited before {event!r}: {self.stderr_tail()}")
            if got["event"] == event:
                return got
        raise RigError(f"no {event!r} from the rig within {timeout_s} s: {self.stderr_tail()}")

    def send(self, line: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(line + "\n")
        self.process.stdin.flush()

    def signal(self, sig: signal.Signals) -> float:
        """Send ``sig``; returns when (CLOCK_MONOTONIC) it was sent."""
        sent = time.monotonic()
        os.kill(self.process.pid, sig)
        return sent

    def stderr_tail(self, lines: int = 15) -> str:
        self._stderr.flush()
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])

    def close(self) -> None:
        if self.process.poll() is None:
            with_stdin = self.process.stdin
            try:
                os.kill(self.process.pid, signal.SIGCONT)  # a stopped rig cannot read "quit"
                if with_stdin is not None:
                    with_stdin.write("quit\n")
                    with_stdin.flush()
                self.process.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait(timeout=5)
        for stream in (self.process.stdin, self.process.stdout):
            if stream is not None:
                stream.close()
        self._stderr.close()

    def __enter__(self) -> RigProcess:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class SetpointHammer:
    """Sends small set-points to ``motors`` every ``period_s`` from a thread of its own, refusals
    ignored, while the ``with`` block runs: set-points in flight whenever something happens."""

    def __init__(self, motors: CanopenMotorBus, period_s: float) -> None:
        self.motors, self.period_s = motors, period_s
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="setpoint-hammer", daemon=True)

    def _run(self) -> None:
        i = 0
        while not self._stop.is_set():
            try:
                self.motors.send_setpoint(Joints(theta_z=0.001 * (i % 100)))
                self.sent += 1
            except MotorError:
                pass
            i += 1
            self._stop.wait(self.period_s)

    def __enter__(self) -> SetpointHammer:
        self._thread.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def until_quit() -> None:
    """Read stdin until a ``quit`` line (or its end): the driver's word to stop."""
    for line in sys.stdin:
        if line.strip() == "quit":
            return


def close_in_order(*parts: Any) -> None:
    """Close the agent, then its telemetry, then their Zenoh session (each has ``close()``)."""
    for part in parts:
        part.close()


_SAYING = threading.Lock()


def say(event: str, **fields: Any) -> None:
    """One event as one JSON line on stdout. Safe from any thread: ``print`` writes the text and its newline
    apart, so two threads (a drive fault's callback and the main loop) could put two events on one line."""
    line = json.dumps({"event": event, **fields}) + "\n"
    with _SAYING:
        sys.stdout.write(line)
        sys.stdout.flush()


class StillCamera(CameraSource):
    """A grey scene with sensor noise at ``fps``: frames for the loop, nothing for the wall detector."""

    def __init__(self, fps: float = 30.0, width: int = 320, height: int = 240) -> None:
        super().__init__(fps)
        self._shape = (height, width, 3)
        self._rng = np.random.default_rng(0)

    def _open(self) -> None:
        pass

    def _grab(self) -> np.ndarray:
        return np.clip(self._rng.normal(110.0, 2.0, self._shape), 0, 255).astype(np.uint8)


def can_config(args: argparse.Namespace) -> CanConfig:
    return CanConfig(
        interface="socketcand",
        channel=args.channel,
        socketcand_port=args.port,
        heartbeat_period_s=args.heartbeat,
        quick_stop_option=args.quick_stop_option,
        connect_timeout_s=5.0,
        sdo_timeout_s=1.0,
    )


def run_master(args: argparse.Namespace) -> None:
    motors = CanopenMotorBus(can_config(args))
    supervisor = Supervisor.from_config(EdgeConfig())
    faults: queue.SimpleQueue[DriveFaultError] = queue.SimpleQueue()
    motors.add_fault_listener(faults.put)
    motors.connect()

    def operator_enable() -> None:
        for event in (Control(ControlCommand.RESET), StageChanged(Stage.ENTRY_NAVIGATION)):
            supervisor.handle(event)
        motors.enable()
        supervisor.handle(PositionSynced(motors.actual_joints()))
        supervisor.handle(Control(ControlCommand.ENABLE))
        assert supervisor.state.mode is Mode.AUTONOMOUS, supervisor.state.refused

    def latch() -> None:
        while True:
            fault = faults.get()
            command = supervisor.handle(DriveFault(str(fault)))
            latched = time.monotonic()
            if command is not None and command.kind is CommandKind.QUICK_STOP:
                motors.quick_stop()
            say("latched", t=latched, node=fault.node_id, kind=fault.kind.value, message=supervisor.state.fault)

    operator_enable()
    threading.Thread(target=latch, name="latch", daemon=True).start()
    freeze_startup_objects()  # as apps.edge.run_edge does
    say("ready")
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        if words[0] == "quit":
            break
        try:
            if words[0] == "enable":
                operator_enable()
                say("enabled", t=time.monotonic())
            elif words[0] == "move":
                motors.send_setpoint(Joints(*(float(w) for w in words[1:4])))
                say("moved", t=time.monotonic())
        except (MotorError, AssertionError) as exc:
            say("refused", t=time.monotonic(), message=str(exc))
    motors.close()


def run_agent(args: argparse.Namespace) -> None:
    from edge_agent.agent import EdgeAgent
    from edge_agent.telemetry import ZenohTelemetry
    from services.config import load
    from services.zenoh_session import open_session

    settings: dict[str, Any] = {
        "cart_id": args.cart_id,
        "zenoh.mode": "client",
        "zenoh.connect": [args.connect],
        "step_hz": args.step_hz,
        "decision_deadline_s": min(0.15, 0.5 / args.step_hz),
        "metrics_port": 0,
        "wall_detector.enabled": False,
        "camera.max_frame_age_s": 0.5,
        "recorder.enabled": False,
        # The decision keys the agent pins (the server answering it signs as a model server does).
        "trust.server_keys_file": args.server_keys_file,
    }
    config = load(None, EdgeConfig, settings)
    config.can = can_config(args)
    session = open_session(config.zenoh)
    motors = CanopenMotorBus(config.can)
    agent = EdgeAgent(config, session, StillCamera(), motors, Supervisor.from_config(config))
    telemetry = ZenohTelemetry(session, config.cart_id)
    telemetry.attach(agent)
    agent.start()
    freeze_startup_objects()  # as apps.edge.run_edge does
    say("ready")
    try:
        until_quit()
    finally:
        close_in_order(agent, telemetry, session)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("role", choices=["master", "agent"])
    parser.add_argument("--port", type=int, required=True, help="the gateway's socketcand port")
    parser.add_argument("--channel", required=True, help="the gateway's channel")
    parser.add_argument("--heartbeat", type=float, default=CanConfig.heartbeat_period_s)
    parser.add_argument("--quick-stop-option", type=int, default=CanConfig.quick_stop_option)
    parser.add_argument("--connect", default="", help="agent: the Zenoh router")
    parser.add_argument("--cart-id", default="rig-cart", help="agent: the cart's id")
    parser.add_argument("--step-hz", type=float, default=5.0, help="agent: model steps per second")
    parser.add_argument("--server-keys-file", default="", help="agent: trust.server_keys_file, the pinned server keys")
    args = parser.parse_args()
    # As apps.edge.run_edge does: every thread of the edge's process at the lowest real-time priority.
    make_current_thread_realtime(EdgeConfig.process_realtime_priority, "the edge process")
    (run_master if args.role == "master" else run_agent)(args)


if __name__ == "__main__":
    main()
