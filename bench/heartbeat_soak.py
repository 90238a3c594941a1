"""False trips per hour of the drives' heartbeat watch, with no fault injected (issue 12).

Runs the CANopen master for ``--minutes`` on the simulated drives while an edge-like load runs in the
master's process: a camera at 30 FPS (``--camera still``: a 640×480 frame with noise, as a capture
device costs the edge; ``phantom``: the simulator rendering the phantom from the drives' positions, as
in the demo), the wall-contact detector on every frame, a JPEG and a set-point (small alternating bends)
every step. The process runs as the edge's does (``--process-realtime``, services/realtime.py). Every
time the cart would have stopped is counted: a drive that quick-stopped on a lost heartbeat, a fault the
master latched (a drive it thought silent, its own heartbeat gap beyond the drives' consumer time); the
master then re-enables and goes on. Also measured: every interval between two of the master's heartbeats.

Layouts: ``gateway`` (the drives in a process of their own behind sim.can_gateway, as on a cart where
they are firmware) and ``inproc`` (the drives in the master's process, as in ``bilivla demo`` today).
``--cpu-load N`` adds N busy processes for the whole run. Prints a summary and writes JSON (``--out``).

    python bench/heartbeat_soak.py --minutes 30 --heartbeat 0.1 --layout gateway --cpu-load 2
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import math
import multiprocessing
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.stats import summary_ms  # noqa: E402
from edge_agent.config import CanConfig, EdgeConfig, WallDetectorConfig  # noqa: E402
from edge_agent.motors import CanopenMotorBus, MotorError  # noqa: E402
from edge_agent.wall_contact import WallContactDetector  # noqa: E402
from services.codec import encode_jpeg  # noqa: E402
from services.domain import Joints  # noqa: E402
from services.realtime import freeze_startup_objects, make_current_thread_realtime  # noqa: E402
from services.stats import percentile  # noqa: E402


def _busy(stop_at: float) -> None:
    while time.time() < stop_at:
        pass


def serve_drives(channel: str) -> None:
    """The drives' process (layout gateway): cart + gateway; prints the port, then every trip."""
    from sim.can_gateway import SocketcandGateway
    from sim.drives import SimulatedCart

    make_current_thread_realtime(EdgeConfig.process_realtime_priority, "the soak's simulated drives")
    with SocketcandGateway(channel) as gateway, SimulatedCart(CanConfig(channel=channel)) as cart:
        print(json.dumps({"port": gateway.port}), flush=True)
        seen: dict[int, float | None] = dict.fromkeys(cart.drives)
        while True:
            for node, at in cart.quick_stop_times.items():
                if at is not None and at != seen[node]:
                    print(json.dumps({"trip": node, "t": at}), flush=True)
                seen[node] = at
            time.sleep(0.01)


class DriveTrips:
    """Quick stops of the drives the master did not command (both layouts)."""

    def __init__(self) -> None:
        self.times: list[tuple[int, float]] = []
        self._lock = threading.Lock()

    def add(self, node: int, at: float) -> None:
        with self._lock:
            self.times.append((node, at))

    def episodes(self, window_s: float = 1.0) -> int:
        """Trips within ``window_s`` of each other are one stop of the cart."""
        with self._lock:
            times = sorted(t for _, t in self.times)
        return sum(1 for i, t in enumerate(times) if i == 0 or t - times[i - 1] > window_s)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from edge_agent.camera import CameraSource
    from sim.camera import SimCamera
    from sim.phantom import Phantom

    # Every thread started from here on inherits it, as in apps.edge.run_edge.
    make_current_thread_realtime(args.process_realtime, "the soak's edge process")
    channel = f"soak-{uuid.uuid4().hex[:8]}"
    trips = DriveTrips()
    drives_process: subprocess.Popen[str] | None = None
    cart: Any = None
    if args.layout == "gateway":
        drives_process = subprocess.Popen(
            [sys.executable, __file__, "--serve-drives", channel],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        assert drives_process.stdout is not None
        port = json.loads(drives_process.stdout.readline())["port"]
        config = CanConfig(
            interface="socketcand", channel=channel, socketcand_port=port, heartbeat_period_s=args.heartbeat
        )

        def read_trips() -> None:
            assert drives_process is not None and drives_process.stdout is not None
            for line in drives_process.stdout:
                event = json.loads(line)
                trips.add(event["trip"], event["t"])

        threading.Thread(target=read_trips, daemon=True).start()
    else:
        from sim.drives import SimulatedCart

        config = CanConfig(interface="virtual", channel=channel, heartbeat_period_s=args.heartbeat)
        cart = SimulatedCart(config)
        cart.start()
    stop_at = time.time() + args.minutes * 60
    loaders = [multiprocessing.Process(target=_busy, args=(stop_at,), daemon=True) for _ in range(args.cpu_load)]
    for loader in loaders:
        loader.start()

    motors = CanopenMotorBus(config)
    gaps: list[float] = []
    motors.heartbeat_observer = gaps.append
    motors.connect()
    motors.enable()

    def pose() -> Joints:
        try:
            return motors.actual_joints()
        except MotorError:
            return Joints()

    camera: CameraSource
    if args.camera == "phantom":
        camera = SimCamera(Phantom(args.seed), pose, fps=30.0)
    else:
        from bench.drive_rig import StillCamera

        camera = StillCamera(fps=30.0, width=640, height=480)
    detector = WallContactDetector(WallDetectorConfig())
    contacts = collections.Counter[bool]()
    camera.add_listener(lambda frame: contacts.update([bool(detector(frame.image))]))
    camera.start()
    camera.wait_first_frame(30.0)
    freeze_startup_objects()  # as apps.edge.run_edge does
    faults: collections.Counter[str] = collections.Counter()
    messages: list[str] = []
    loads: list[tuple[float, float, float]] = [os.getloadavg()]
    step, n, resets = 1.0 / args.step_hz, 0, 0
    seen_faults = 0
    next_load = time.time() + 60
    try:
        while time.time() < stop_at:
            n += 1
            encode_jpeg(camera.read_latest(10.0).image, 85)
            with contextlib.suppress(MotorError):
                motors.send_setpoint(Joints(theta_x=0.06 * (n % 2)))
            if cart is not None:
                for node, at in cart.quick_stop_times.items():
                    if at is not None and (node, at) not in trips.times:
                        trips.add(node, at)
            new = motors.faults[seen_faults:]
            if new or not motors.enabled:
                for fault in new:
                    faults[fault.kind.value] += 1
                    messages.append(f"{time.strftime('%H:%M:%S')} {fault}")
                time.sleep(0.5)  # the drives finish their stop; the operator resets
                motors.enable()
                resets += 1
                seen_faults = 0
            if time.time() > next_load:
                loads.append(os.getloadavg())
                next_load += 60
            time.sleep(step)
    finally:
        camera.stop()
        motors.close()
        if cart is not None:
            cart.stop()
        if drives_process is not None:
            drives_process.kill()
            drives_process.wait()
        for loader in loaders:
            loader.terminate()
    consumer = 3 * args.heartbeat
    hours = args.minutes / 60
    intervals = summary_ms(gaps)
    stops = max(trips.episodes(), resets)
    return {
        "layout": args.layout,
        "heartbeat_period_s": args.heartbeat,
        "consumer_time_s": consumer,
        "minutes": args.minutes,
        "cpu_load_processes": args.cpu_load,
        "process_realtime_priority": args.process_realtime,
        "camera": args.camera,
        "load_average_1m": [round(load[0], 2) for load in loads],
        "heartbeats": len(gaps),
        "heartbeat_interval_p50_ms": intervals["p50_ms"],
        "heartbeat_interval_p99_ms": intervals["p99_ms"],
        "heartbeat_interval_p9999_ms": round(percentile([1000 * g for g in gaps], 99.99) or math.nan, 3),
        "heartbeat_interval_max_ms": intervals["max_ms"],
        "heartbeat_intervals_over_consumer_time": sum(1 for g in gaps if g > consumer),
        "margin_ms": round(1000 * consumer - intervals["max_ms"], 1),
        "drive_trips": len(trips.times),
        "master_faults_by_kind": dict(faults),
        "cart_stops": stops,
        "false_trips_per_hour": round(stops / hours, 2),
        "fault_messages": messages[:20],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--heartbeat", type=float, default=CanConfig.heartbeat_period_s)
    parser.add_argument("--layout", choices=["gateway", "inproc"], default="gateway")
    parser.add_argument("--cpu-load", type=int, default=0, help="busy processes alongside")
    parser.add_argument("--step-hz", type=float, default=4.0)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument(
        "--process-realtime",
        type=int,
        default=EdgeConfig.process_realtime_priority,
        help="SCHED_FIFO priority of the master's whole process, as the edge's (0: off)",
    )
    parser.add_argument(
        "--camera",
        choices=["still", "phantom"],
        default="still",
        help="still: a grey frame with noise, as a capture device costs; phantom: the simulator's renderer",
    )
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--serve-drives", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve_drives:
        serve_drives(args.serve_drives)
        return
    result = run(args)
    for key, value in result.items():
        if key != "fault_messages":
            print(f"{key:>42}: {value}")
    for message in result["fault_messages"]:
        print("   ", message)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
