"""Drive-safety benchmark (``make bench``): how fast each safety cell of issue 12 ends in a stop.

The simulated drives run in this process behind ``sim.can_gateway``; the edge's CANopen master (with the
supervisor's shell) runs in a process of its own (``bench.drive_rig``), so nothing simulated shares a
process with the master being timed. Times are CLOCK_MONOTONIC, the same clock in both processes. Per
cell, ``--trials`` trials (at least 20), p50 / p99 / max:

1. drive self-stop → latched fault: a drive's own stop input fires (no EMCY); until the master's
   supervisor has latched DRIVE_FAULT naming it;
2. silent drive → latched fault: a drive's cable is cut; until the master latches it, with no set-point
   due (also from the drive's last heartbeat: the consumer time, three heartbeat periods);
3. edge killed → all drives quick-stopped: SIGKILL of the master's process; until the last of the four
   drives has quick-stopped on its own watchdog (target ≤ 3 heartbeat periods), and, what each drive's
   consumer time bounds, from the last heartbeat the drive read to its stop (the worst drive);
4. edge frozen (SIGSTOP for 1 s, SIGCONT) → latched: from SIGCONT, and how many drives were re-enabled and
   set-points taken after the freeze (must be 0);
5. set-point latency through the gateway: from the master's send to the drive taking it;
6. stops undone by a set-point in flight: the stop input fires while set-points go out at the loop's
   rate, with the quick stop option code 2 (the default) and 6 (QUICK STOP ACTIVE, where "enable
   operation" re-enables), 100 stops each (in one process: this one counts, it does not time).

Prints a table and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import signal
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.drive_rig import RigProcess, SetpointHammer  # noqa: E402
from bench.stats import summary_ms  # noqa: E402
from edge_agent.config import CanConfig, EdgeConfig  # noqa: E402
from edge_agent.motors import CanopenMotorBus  # noqa: E402
from services.realtime import make_current_thread_realtime  # noqa: E402
from sim.can_gateway import SocketcandGateway  # noqa: E402
from sim.drives import PowerState, SimulatedCart  # noqa: E402


def wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.001)


class Bench:
    def __init__(self, args: argparse.Namespace, gateway: SocketcandGateway, cart: SimulatedCart) -> None:
        self.args, self.gateway, self.cart = args, gateway, cart
        self.logs = Path(tempfile.mkdtemp(prefix="drive-safety-"))

    def rig(self, name: str) -> RigProcess:
        return RigProcess(
            "master",
            "--port",
            str(self.gateway.port),
            "--channel",
            self.gateway.channel,
            "--heartbeat",
            str(self.args.heartbeat),
            log=self.logs / f"{name}.log",
        )

    def in_stops(self) -> dict[str, Any]:
        """Cells 1, 2 and 5 on one master: stop input, cut cable, set-point latency; re-enable between."""
        self_stop, silent, since_heartbeat, setpoint = [], [], [], []
        with self.rig("stops") as edge:
            edge.expect("ready", 60)
            for trial in range(self.args.trials):
                node = 1 + trial % 4
                drive = self.cart.drives[node]
                # 5. a set-point through the gateway
                before = len(drive.setpoint_log)
                edge.send(f"move 0.0 0.0 {0.1 * (trial % 5):.1f}")
                sent = edge.expect("moved", 5)["t"]
                wait(lambda d=drive, b=before: len(d.setpoint_log) > b, 2, "the set-point")  # type: ignore[misc]
                setpoint.append(drive.setpoint_log[-1].received_mono - sent)
                time.sleep(random.uniform(0.0, self.args.heartbeat))
                # 1. the drive's own stop input
                drive.stop_input()
                self_stop.append(edge.expect("latched", 5)["t"] - drive.entered(PowerState.QUICK_STOP_ACTIVE)[-1])
                edge.send("enable")
                edge.expect("enabled", 10)
                time.sleep(random.uniform(0.0, self.args.heartbeat))
                # 2. its cable cut
                cut = time.monotonic()
                drive.disconnect()
                latched = edge.expect("latched", 5)
                if latched["kind"] != "heartbeat":
                    raise AssertionError(f"a cut cable latched {latched}")
                silent.append(latched["t"] - cut)
                assert drive.last_heartbeat_at is not None
                since_heartbeat.append(latched["t"] - drive.last_heartbeat_at)
                drive.reconnect()
                time.sleep(2 * self.args.heartbeat)
                edge.send("enable")
                edge.expect("enabled", 10)
        return {
            "drive_self_stop_to_latched": summary_ms(self_stop),
            "silent_drive_to_latched": summary_ms(silent),
            "silent_drive_last_heartbeat_to_latched": summary_ms(since_heartbeat),
            "setpoint_through_gateway": summary_ms(setpoint),
        }

    def edge_killed(self) -> dict[str, Any]:
        """Cell 3: SIGKILL of the master's process, a fresh one per trial."""
        stopped, watchdog, after = [], [], 0
        for trial in range(self.args.trials):
            with self.rig(f"kill-{trial}") as edge:
                edge.expect("ready", 60)
                edge.send("move 1.0 1.0 30.0")
                edge.expect("moved", 5)
                time.sleep(random.uniform(0.05, 0.05 + self.args.heartbeat))
                killed = edge.signal(signal.SIGKILL)
                wait(lambda: all(self.cart.quick_stopped.values()), 5, "every drive to quick-stop")
                stopped.append(max(t for t in self.cart.quick_stop_times.values() if t is not None) - killed)
                # What each drive's consumer time bounds: from the last heartbeat it read to its stop.
                watchdog.append(
                    max(
                        d.quick_stopped_at - d.master_heartbeat_seen_at
                        for d in self.cart.drives.values()
                        if d.quick_stopped_at is not None and d.master_heartbeat_seen_at is not None
                    )
                )
                after += sum(1 for r in self.cart.setpoint_log if r.received_mono > killed)
        target = 3 * self.args.heartbeat
        result = {
            "edge_killed_to_all_drives_quick_stopped": summary_ms(stopped),
            "last_heartbeat_read_to_quick_stop_worst_drive": summary_ms(watchdog),
        }
        result["edge_killed_to_all_drives_quick_stopped"] |= {
            "target_ms": round(target * 1000, 1),
            "met": bool(stopped) and max(stopped) <= target,
            "setpoints_taken_after_the_kill": after,
        }
        return result

    def edge_frozen(self) -> dict[str, Any]:
        """Cell 4: SIGSTOP for ``--freeze-s``, SIGCONT; the latch after it and what it did not do."""
        latched, reenabled, taken, kinds = [], 0, 0, set()
        trials = max(5, self.args.trials // 2)
        with self.rig("frozen") as edge:
            edge.expect("ready", 60)
            for _ in range(trials):
                edge.send("move 0.5 0.5 20.0")
                edge.expect("moved", 5)
                wait(lambda: time.monotonic() - self.cart.setpoint_log[-1].received_mono > 0.01, 2, "a quiet bus")
                frozen = edge.signal(signal.SIGSTOP)
                time.sleep(self.args.freeze_s)
                resumed = edge.signal(signal.SIGCONT)
                event = edge.expect("latched", 10)
                latched.append(event["t"] - resumed)
                kinds.add(event["kind"])
                time.sleep(0.2)
                drives = self.cart.drives.values()
                reenabled += sum(len(d.entered(PowerState.OPERATION_ENABLED, frozen)) for d in drives)
                taken += sum(1 for r in self.cart.setpoint_log if r.received_mono > frozen)
                edge.send("enable")
                edge.expect("enabled", 10)
        return {
            "edge_frozen_resumed_to_latched": dict(summary_ms(latched))
            | {"freeze_s": self.args.freeze_s, "kinds": sorted(kinds), "re_enabled": reenabled, "setpoints": taken}
        }


def undone_stops(option: int, stops: int, period_s: float) -> int:
    """Stops of drive 3's own stop input undone by a set-point (it re-entered OPERATION ENABLED)."""
    config = CanConfig(interface="virtual", channel=f"undone-{uuid.uuid4().hex[:8]}", quick_stop_option=option)
    undone = 0
    with SimulatedCart(config) as cart:
        motors = CanopenMotorBus(config)
        motors.connect()
        try:
            for _ in range(stops):
                motors.enable()
                with SetpointHammer(motors, period_s):
                    time.sleep(random.uniform(0.02, 0.02 + period_s))
                    cart.drives[3].stop_input()
                    stopped = cart.drives[3].entered(PowerState.QUICK_STOP_ACTIVE)[-1]
                    time.sleep(0.05)
                undone += bool(cart.drives[3].entered(PowerState.OPERATION_ENABLED, stopped))
        finally:
            motors.close()
    return undone


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--heartbeat", type=float, default=CanConfig.heartbeat_period_s)
    parser.add_argument("--freeze-s", type=float, default=1.0)
    parser.add_argument("--out", type=Path, default=ROOT / "artifacts/bench/drive_safety.json")
    args = parser.parse_args()
    if args.trials < 20:
        parser.error("--trials must be at least 20 (p99 over fewer says little)")
    # The drives' process (this one) as the edge's runs: no thread of it descheduled while holding the
    # interpreter lock that the simulated firmware needs (services/realtime.py).
    make_current_thread_realtime(EdgeConfig.process_realtime_priority, "the benchmark's simulated drives")
    started = time.time()
    load_before = os.getloadavg()
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    result: dict[str, Any] = {"heartbeat_period_s": args.heartbeat, "trials": args.trials}
    with SocketcandGateway(channel) as gateway, SimulatedCart(CanConfig(channel=channel)) as cart:
        bench = Bench(args, gateway, cart)
        result |= bench.in_stops()
        result |= bench.edge_killed()
        result |= bench.edge_frozen()
    result["stops_undone_by_a_setpoint_in_flight"] = {
        f"0x605A={option}, set-points every {period * 1000:.0f} ms": f"{undone_stops(option, 100, period)} of 100"
        for option in (2, 6)
        for period in (0.25, 0.01)
    }
    result["load_average_1m"] = [round(load_before[0], 2), round(os.getloadavg()[0], 2)]
    result["seconds"] = round(time.time() - started, 1)
    result["machine"] = f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"
    for key, value in result.items():
        print(f"{key:>42}: {value}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
