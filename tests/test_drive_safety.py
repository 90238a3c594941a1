"""Safety at the drives (issue 12): every CiA 402 state acted on, drive heartbeats consumed, a frozen or
killed edge, each as a fault would meet it. Every test asserts what the drives did not do (no set-point
taken, no return to OPERATION ENABLED, no count moved) as well as the fault the master latched, and that
it was logged and counted.

In-process cases run the master on the simulated drives over python-can's virtual bus. Cases that involve
the edge's own process (kill -9, SIGSTOP, SIGCONT) run the edge in a process of its own
(``bench.drive_rig``), the drives in this one behind ``sim.can_gateway`` (socketcand on loopback).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from prometheus_client import CollectorRegistry

from apps.cart_watch import state_json
from apps.edge import count_drive_fault
from apps.status import render
from bench.console_estop import NodeScript, browser_missing
from bench.drive_rig import RigProcess, SetpointHammer
from edge_agent.cia402 import CW_COMMAND_MASK, CW_ENABLE_OPERATION
from edge_agent.config import CanConfig, KinematicsConfig, RecorderConfig
from edge_agent.metrics import EdgeMetrics
from edge_agent.motors import (
    CanopenMotorBus,
    DriveFaultError,
    DriveFaultKind,
    DriveNotRespondingError,
    MotorError,
)
from edge_agent.recorder import FlightRecorder, RecordingReader
from protos import pb
from services import keys
from services.domain import Joints
from sim.can_gateway import SocketcandGateway
from sim.drives import EMCY_OVERCURRENT, PowerState, SimulatedCart, SimulatedDrive
from tests.sim_harness import ScriptedServer, SimEdge, decision
from tests.test_console import console_service  # noqa: F401 - the fixture, by name
from tests.trust import SCRIPTED, server_keys_file
from tests.waiting import HOST_STALL_S, wait_for

ROOT = Path(__file__).resolve().parents[1]
# Every thread at the edge process's priority, as apps.edge.run_edge runs them.
pytestmark = pytest.mark.usefixtures("edge_threads")
HEARTBEAT_S = CanConfig.heartbeat_period_s
MOVED = Joints(0.1, -0.1, 1.0)
SELF_STOP_MESSAGE = "node 3 (roller a) is in QUICK STOP ACTIVE (its stop input or watchdog): check it, then reset"


class Watched:
    """The master, the fault listener and the metrics the edge counts them in, on one simulated cart."""

    def __init__(self, motors: CanopenMotorBus, cart: SimulatedCart) -> None:
        self.motors, self.cart = motors, cart
        self.faults: list[DriveFaultError] = []
        self.metrics = EdgeMetrics(CollectorRegistry(), deadline_s=0.25)
        motors.add_fault_listener(self.faults.append)
        motors.add_fault_listener(lambda fault: count_drive_fault(self.metrics, fault))

    def counted(self, node: int | None, kind: DriveFaultKind) -> float:
        labels = {"node": str(node or "master"), "kind": kind.value}
        return self.metrics.registry.get_sample_value("bilivla_edge_drive_faults_total", labels) or 0.0

    def moved_since(self, since: float) -> list[object]:
        return [r for r in self.cart.setpoint_log if r.received_mono > since]


def at(motors: CanopenMotorBus, target: Joints) -> Callable[[], bool]:
    """The drives report ``target`` (to the encoder's resolution)."""

    def arrived() -> bool:
        actual = motors.actual_joints().as_tuple()
        return all(abs(a - t) < 1e-3 for a, t in zip(actual, target.as_tuple(), strict=True))

    return arrived


def enable_operation_while_stopped(drive: SimulatedDrive, since: float) -> list[int]:
    """Controlwords carrying "enable operation" that reached ``drive`` outside OPERATION ENABLED."""
    return [
        r.controlword
        for r in drive.controlword_log
        if r.received_mono > since
        and r.state is not PowerState.OPERATION_ENABLED
        and r.controlword & CW_COMMAND_MASK == CW_ENABLE_OPERATION
    ]


@pytest.fixture(params=[2, 6], ids=["0x605A=2", "0x605A=6"])
def quick_stop_option(request: pytest.FixtureRequest) -> int:
    """2 switches a quick-stopped drive off (the default); 6 keeps it in QUICK STOP ACTIVE, where one
    "enable operation" would re-enable it (CiA 402 transition 16): the master must be safe under both."""
    return int(request.param)


@pytest.fixture
def watched(quick_stop_option: int) -> Iterator[Watched]:
    config = CanConfig(
        interface="virtual", channel=f"safety-{uuid.uuid4().hex[:8]}", quick_stop_option=quick_stop_option
    )
    with SimulatedCart(config) as cart:
        motors = CanopenMotorBus(config)
        watched = Watched(motors, cart)
        motors.connect()
        motors.enable()
        try:
            yield watched
        finally:
            motors.close()


# --------------------------------------------------------------------------- the reproduction


@pytest.mark.timeout(20)
def test_a_drive_that_quick_stops_on_its_own_stays_stopped(
    watched: Watched, quick_stop_option: int, caplog: pytest.LogCaptureFixture
) -> None:
    """Connect, enable, a set-point; drive 3 quick-stops from its own stop input (no EMCY); then
    send_setpoint, hold, another set-point: drive 3 stays stopped, 0 counts moved, DRIVE_FAULT names it."""
    motors, cart = watched.motors, watched.cart
    motors.send_setpoint(MOVED)
    wait_for(at(motors, MOVED), 1.0, "the first set-point to arrive")
    roller = cart.drives[3]
    before = roller.position_counts
    stopped = time.monotonic()
    roller.stop_input()

    wait_for(lambda: bool(watched.faults), 1.0, "the master to see the stop")
    for command in (lambda: motors.send_setpoint(Joints(0.2, 0.0, 3.0)), motors.hold):
        with pytest.raises(DriveFaultError, match=r"node 3 \(roller a\)"):
            command()
    time.sleep(0.1)
    with pytest.raises(DriveFaultError, match=r"node 3 \(roller a\)"):
        motors.send_setpoint(Joints(0.3, 0.0, 5.0))
    time.sleep(0.1)

    held = PowerState.QUICK_STOP_ACTIVE if quick_stop_option == 6 else PowerState.SWITCH_ON_DISABLED
    assert roller.state is held
    assert roller.position_counts == before, "drive 3 moved after its stop"
    assert not roller.entered(PowerState.OPERATION_ENABLED, stopped)
    assert not enable_operation_while_stopped(roller, stopped)
    assert not watched.moved_since(stopped), "a drive took a set-point after the stop"
    (fault,) = watched.faults
    assert (fault.node_id, fault.kind, fault.state) == (3, DriveFaultKind.STATE, PowerState.QUICK_STOP_ACTIVE)
    assert str(fault) == SELF_STOP_MESSAGE
    assert watched.counted(3, DriveFaultKind.STATE) == 1
    assert SELF_STOP_MESSAGE in caplog.text


@pytest.mark.timeout(20)
def test_set_points_racing_a_stop_input_never_re_enable_the_drive() -> None:
    """Set-points at 500 a second while drive 3's stop input fires, 30 times. With 0x605A = 2 (the
    default) a quick-stopped drive ignores "enable operation", so even a set-point that left before its
    statusword said so cannot undo the stop. (With 5–8 it can: bench/drive_safety.py measures how often.)"""
    config = CanConfig(interface="virtual", channel=f"race-{uuid.uuid4().hex[:8]}")
    with SimulatedCart(config) as cart:
        motors = CanopenMotorBus(config)
        motors.connect()
        try:
            for trial in range(30):
                motors.enable()
                with SetpointHammer(motors, period_s=0.002):
                    time.sleep(0.02 + 0.001 * trial)
                    cart.drives[3].stop_input()
                    # When the drive took the stop: a set-point it took just before is no fault.
                    (stopped,) = cart.drives[3].entered(PowerState.QUICK_STOP_ACTIVE)[-1:]
                    time.sleep(0.05)
                assert not cart.drives[3].entered(PowerState.OPERATION_ENABLED, stopped), f"trial {trial}"
                assert not [r for r in cart.setpoint_log if r.node_id == 3 and r.received_mono > stopped]
        finally:
            motors.close()


# ------------------------------------------------------------------- every state a drive can leave to


PS = PowerState
# What happens at the drive's side → the states the master may see first (a fault reaction is short).
DRIVE_SIDE: dict[str, tuple[Callable[[SimulatedDrive], None], set[PowerState]]] = {
    "stop-input": (lambda d: d.stop_input(), {PS.QUICK_STOP_ACTIVE}),
    "safe-torque-off": (lambda d: d.safe_torque_off(), {PS.SWITCH_ON_DISABLED}),
    "another-master-shutdown": (lambda d: d.force_state(PS.READY_TO_SWITCH_ON), {PS.READY_TO_SWITCH_ON}),
    "another-master-disable": (lambda d: d.force_state(PS.SWITCHED_ON), {PS.SWITCHED_ON}),
    "not-ready": (lambda d: d.force_state(PS.NOT_READY_TO_SWITCH_ON), {PS.NOT_READY_TO_SWITCH_ON}),
    "fault-without-emcy": (
        lambda d: d.inject_fault(EMCY_OVERCURRENT, emcy=False),
        {PS.FAULT_REACTION_ACTIVE, PS.FAULT},
    ),
}


@pytest.mark.timeout(20)
@pytest.mark.parametrize("quick_stop_option", [6], indirect=True, ids=["0x605A=6"])
@pytest.mark.parametrize("cause", sorted(DRIVE_SIDE))
def test_every_state_outside_operation_enabled_latches_naming_node_and_state(
    watched: Watched, cause: str, caplog: pytest.LogCaptureFixture
) -> None:
    motors, cart = watched.motors, watched.cart
    act, states = DRIVE_SIDE[cause]
    drive = cart.drives[2]
    since = time.monotonic()
    act(drive)
    wait_for(lambda: bool(watched.faults), 1.0, f"the master to see {cause}")
    fault = watched.faults[0]
    assert (fault.node_id, fault.kind) == (2, DriveFaultKind.STATE)
    state = fault.state
    assert state in states
    assert str(fault) == f"node 2 (bend y) is in {state.label} ({state.why}): check it, then reset"
    with pytest.raises(DriveFaultError, match=r"node 2 \(bend y\)"):
        motors.send_setpoint(MOVED)
    time.sleep(0.05)
    assert not watched.moved_since(since)
    assert not drive.entered(PowerState.OPERATION_ENABLED, since)
    assert not enable_operation_while_stopped(drive, since)
    assert watched.counted(2, DriveFaultKind.STATE) == 1
    assert str(fault) in caplog.text
    # Only the operator's enable brings it back (here: the sim's FAULT needs the reset it includes).
    wait_for(lambda: drive.state is not PowerState.FAULT_REACTION_ACTIVE, 1.0, "the fault reaction to end")
    if state is not PS.NOT_READY_TO_SWITCH_ON:  # a drive forced there never becomes ready
        motors.enable()
        motors.send_setpoint(MOVED)
        wait_for(at(motors, MOVED), 1.0, "motion after the operator's enable")


@pytest.mark.timeout(20)
def test_a_reboot_is_a_fault_and_is_not_re_enabled(watched: Watched) -> None:
    cart, motors = watched.cart, watched.motors
    since = time.monotonic()
    cart.drives[4].reboot()
    wait_for(lambda: bool(watched.faults), 1.0, "the master to notice")
    (fault,) = watched.faults
    assert (fault.node_id, fault.kind) == (4, DriveFaultKind.NMT)
    assert str(fault) == (
        "node 4 (roller b) rebooted (boot-up message: a power loss or a reset) and lost its configuration: "
        "check its power, then restart the edge agent"
    )
    assert watched.counted(4, DriveFaultKind.NMT) == 1
    with pytest.raises(DriveFaultError, match="rebooted"):
        motors.send_setpoint(MOVED)
    assert not watched.moved_since(since)
    assert not cart.drives[4].entered(PowerState.OPERATION_ENABLED, since)


@pytest.mark.timeout(20)
@pytest.mark.parametrize("quick_stop_option", [2], indirect=True, ids=["0x605A=2"])
def test_a_drive_that_stops_reporting_latches_and_its_position_is_unknown(watched: Watched) -> None:
    motors, cart = watched.motors, watched.cart
    since = time.monotonic()
    cart.drives[1].stop_reporting()
    took = wait_for(lambda: bool(watched.faults), 2.0, "the master to notice the missing statusword")
    assert took <= motors.fresh_within_s + HOST_STALL_S  # its heartbeat since proves it alive
    (fault,) = watched.faults
    assert (fault.node_id, fault.kind) == (1, DriveFaultKind.NO_STATUS)
    assert str(fault).startswith("node 1 (bend x) sends heartbeats but no status or position (TPDO1)")
    with pytest.raises(DriveNotRespondingError, match=r"node 1 \(bend x\)"):
        motors.actual_joints()
    assert motors.drive_status()[0].position_counts is None
    assert not watched.moved_since(since)


# ------------------------------------------------------------------------------- silent drives


@pytest.mark.timeout(20)
@pytest.mark.parametrize("quick_stop_option", [2], indirect=True, ids=["0x605A=2"])
def test_a_silent_drive_latches_within_three_heartbeats_with_no_set_point_due(
    watched: Watched, caplog: pytest.LogCaptureFixture
) -> None:
    """Its cable is cut: the drive runs on and its own watchdog stops it; the master, which sends it
    nothing in the meantime, names it within its consumer time of three heartbeat periods."""
    motors, cart = watched.motors, watched.cart
    drive = cart.drives[3]
    cut = time.monotonic()
    drive.disconnect()
    took = wait_for(lambda: bool(watched.faults), 1.0, "the master to notice the silent drive")
    # The watch wakes at the deadline; the margin is this shared machine's (its host stalls ~0.1 s).
    assert took <= 3 * HEARTBEAT_S + HOST_STALL_S, f"{took * 1000:.0f} ms after the cut"
    (fault,) = watched.faults
    assert (fault.node_id, fault.kind) == (3, DriveFaultKind.HEARTBEAT)
    assert str(fault).startswith("node 3 (roller a) is silent (no heartbeat for ")
    assert str(fault).endswith("check its power and CAN wiring, then reset")
    assert watched.counted(3, DriveFaultKind.HEARTBEAT) == 1
    assert str(fault) in caplog.text
    status = {s.node_id: s for s in motors.drive_status()}
    assert (status[3].position_counts, status[3].state) == (None, None)
    with pytest.raises(DriveNotRespondingError):
        motors.actual_joints()
    # The drive stopped on its own, and nothing was sent to any drive meanwhile.
    wait_for(lambda: drive.quick_stopped, 1.0, "the cut-off drive's own watchdog")
    assert not watched.moved_since(cut)
    drive.reconnect()
    time.sleep(2 * HEARTBEAT_S)
    with pytest.raises(DriveFaultError, match="is silent"):  # latched until the operator's enable
        motors.send_setpoint(MOVED)
    motors.enable()
    motors.send_setpoint(MOVED)
    wait_for(at(motors, MOVED), 1.0, "motion after the operator's enable")


@pytest.mark.timeout(20)
def test_a_drive_that_keeps_another_quick_stop_option_is_refused_at_connect() -> None:
    config = CanConfig(interface="virtual", channel=f"qso-{uuid.uuid4().hex[:8]}", connect_timeout_s=1.0)
    cart = SimulatedCart(config)
    cart.drives[2].fixed_quick_stop_option = 6
    with (
        cart,
        pytest.raises(MotorError, match=r"node 2 \(bend y\) keeps quick stop option code 6 after being set to 2"),
    ):
        CanopenMotorBus(config).connect()


# ----------------------------------------------------------------------- the edge's own process


@pytest.fixture
def gateway_cart(quick_stop_option: int) -> Iterator[tuple[SocketcandGateway, SimulatedCart]]:
    channel = f"rig-{uuid.uuid4().hex[:8]}"
    with SocketcandGateway(channel) as gateway, SimulatedCart(CanConfig(channel=channel)) as cart:
        yield gateway, cart


def rig(kind: str, gateway: SocketcandGateway, quick_stop_option: int, tmp_path: Path, *extra: str) -> RigProcess:
    return RigProcess(
        kind,
        "--port",
        str(gateway.port),
        "--channel",
        gateway.channel,
        "--quick-stop-option",
        str(quick_stop_option),
        *extra,
        log=tmp_path / f"{kind}.log",
    )


@pytest.mark.slow
@pytest.mark.timeout(60)
@pytest.mark.parametrize("quick_stop_option", [2], indirect=True, ids=["0x605A=2"])
def test_kill_9_of_the_edge_quick_stops_every_drive_and_nothing_follows(
    gateway_cart: tuple[SocketcandGateway, SimulatedCart],
    quick_stop_option: int,
    tmp_path: Path,
    record_testsuite_property: Callable[[str, object], None],
) -> None:
    gateway, cart = gateway_cart
    with rig("master", gateway, quick_stop_option, tmp_path) as edge:
        edge.expect("ready", 30)
        edge.send("move 1.0 1.0 30.0")  # seconds of travel
        edge.expect("moved", 5)
        wait_for(lambda: cart.drives[3].position_counts > 0, 1.0, "the rollers to move")
        killed = edge.signal(signal.SIGKILL)
        wait_for(lambda: all(cart.quick_stopped.values()), 2.0, "every drive to quick-stop")
    stopped_after = max(t for t in cart.quick_stop_times.values() if t is not None) - killed
    record_testsuite_property("safety_quick_stop_after_sigkill_s", stopped_after)
    assert all(t is not None and t > killed for t in cart.quick_stop_times.values())
    # Three heartbeat periods, plus this shared machine's host stalls (~0.1 s, docs/deploy.md).
    assert stopped_after <= 3 * HEARTBEAT_S + HOST_STALL_S
    frozen = {i: d.position_counts for i, d in cart.drives.items()}
    time.sleep(0.05)
    assert {i: d.position_counts for i, d in cart.drives.items()} == frozen
    assert not [r for r in cart.setpoint_log if r.received_mono > killed]
    wait_for(lambda: set(cart.states().values()) == {PowerState.SWITCH_ON_DISABLED}, 1.0, "the drives switched off")


def _no_enable_after(cart: SimulatedCart, since: float) -> None:
    for node, drive in cart.drives.items():
        assert not drive.entered(PowerState.OPERATION_ENABLED, since), f"node {node} was re-enabled"
        assert not enable_operation_while_stopped(drive, since), f"node {node} got 'enable operation'"
    assert not [r for r in cart.setpoint_log if r.received_mono > since], "a set-point was taken after the stop"


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_a_frozen_master_resumes_into_the_heartbeat_fault_and_re_enables_nothing(
    gateway_cart: tuple[SocketcandGateway, SimulatedCart], quick_stop_option: int, tmp_path: Path
) -> None:
    gateway, cart = gateway_cart
    with rig("master", gateway, quick_stop_option, tmp_path) as edge:
        edge.expect("ready", 30)
        edge.send("move 0.5 0.5 20.0")
        edge.expect("moved", 5)
        wait_for(lambda: len(cart.setpoint_log) == 4, 1.0, "the set-point to reach all four drives")
        frozen = edge.signal(signal.SIGSTOP)
        time.sleep(1.0)
        assert all(cart.quick_stopped.values()), "the drives did not stop on the lost heartbeat"
        resumed = edge.signal(signal.SIGCONT)
        latched = edge.expect("latched", 5)
        edge.send("move 0.0 0.0 1.0")
        refused = edge.expect("refused", 5)
        time.sleep(0.3)
    assert latched["t"] >= resumed
    assert latched["kind"] == DriveFaultKind.EMCY.value and "0x8130" in latched["message"]
    assert "node " in latched["message"] and "heartbeat" in latched["message"]
    assert "heartbeat" in refused["message"]
    _no_enable_after(cart, frozen)
    held = PowerState.QUICK_STOP_ACTIVE if quick_stop_option == 6 else PowerState.SWITCH_ON_DISABLED
    assert set(cart.states().values()) == {held}


@pytest.fixture
def edge_watch(zsession: Callable[[], zenoh.Session]) -> Callable[[str], list[pb.EdgeState]]:
    def watch(cart_id: str) -> list[pb.EdgeState]:
        states: list[pb.EdgeState] = []
        zsession().declare_subscriber(
            keys.state(cart_id), lambda s: states.append(pb.EdgeState.FromString(s.payload.to_bytes()))
        )
        return states

    return watch


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("quick_stop_option", [6], indirect=True, ids=["0x605A=6"])
def test_a_frozen_edge_agent_latches_the_lost_heartbeat_not_a_stale_camera(
    gateway_cart: tuple[SocketcandGateway, SimulatedCart],
    quick_stop_option: int,
    tmp_path: Path,
    router_port: int,
    zsession: Callable[[], zenoh.Session],
    edge_watch: Callable[[str], list[pb.EdgeState]],
) -> None:
    """The issue's second case, with the whole edge agent (loop, camera, supervisor) in the frozen
    process and the drives on 0x605A = 6, where one HOLD after SIGCONT would re-enable them."""
    gateway, cart = gateway_cart
    cart_id = f"frozen-{uuid.uuid4().hex[:6]}"
    bends = [pb.ACTION_LEFT, pb.ACTION_RIGHT]
    server = ScriptedServer(zsession(), lambda obs, n: [(0.0, decision(obs, action=bends[n % 2]))])
    states = edge_watch(cart_id)
    endpoint = f"tcp/127.0.0.1:{router_port}"
    try:
        agent = ["--connect", endpoint, "--cart-id", cart_id, "--server-keys-file", str(server_keys_file([SCRIPTED]))]
        with rig("agent", gateway, quick_stop_option, tmp_path, *agent) as edge:
            edge.expect("ready", 60)
            from services.domain import ControlCommand, Stage
            from services.operator import CartLink

            link = CartLink(zsession(), cart_id, operator_id="test")
            assert link.wait_alive(10)
            link.send_stage(Stage.ENTRY_NAVIGATION)
            wait_for(lambda: bool(states) and states[-1].stage == pb.STAGE_ENTRY_NAVIGATION, 10, "the stage")
            wait_for(lambda: states[-1].server_alive, 20, "the edge to see the model server")
            link.send_control(ControlCommand.ENABLE)
            wait_for(lambda: states[-1].mode == pb.MODE_AUTONOMOUS, 10, "autonomy")
            wait_for(lambda: len(cart.setpoint_log) >= 8, 20, f"set-points flowing ({states[-1].fault})")
            # Frozen between two steps, not with a set-point on its way through the gateway.
            wait_for(lambda: time.monotonic() - cart.setpoint_log[-1].received_mono > 0.02, 2, "a quiet moment")
            frozen = edge.signal(signal.SIGSTOP)
            time.sleep(1.0)
            assert all(cart.quick_stopped.values()), "the drives did not stop on the lost heartbeat"
            seen = len(states)
            edge.signal(signal.SIGCONT)
            wait_for(lambda: any(s.mode == pb.MODE_FAULT for s in states[seen:]), 10, "the latched fault")
            time.sleep(1.0)  # the loop, the camera and the server go on: still nothing may move
            link.close()
    finally:
        server.close()
    fault = next(s for s in states[seen:] if s.mode == pb.MODE_FAULT)
    assert fault.last_fallback == pb.FALLBACK_DRIVE_FAULT, fault
    assert "heartbeat" in fault.fault and "node " in fault.fault, fault.fault
    assert "camera stale" not in fault.fault
    _no_enable_after(cart, frozen)
    assert set(cart.states().values()) == {PowerState.QUICK_STOP_ACTIVE}
    # Each drive's state is in EdgeState: quick-stopped, not "enabled", and no position invented.
    last = states[-1]
    assert {d.state for d in last.drives} == {pb.DRIVE_STATE_QUICK_STOP_ACTIVE}
    assert last.joints_actual_known and all(d.position_known for d in last.drives)


# --------------------------------------------------------------------------------- priorities


def test_a_refused_real_time_priority_is_logged_not_fatal() -> None:
    """As an unprivileged user (no CAP_SYS_NICE, rtprio limit 0) the request is refused and logged."""
    drop = "os.setgroups([]); os.setgid(65534); os.setuid(65534); " if os.geteuid() == 0 else ""
    script = (
        "import logging, os, resource, sys; logging.basicConfig(level=logging.INFO, stream=sys.stdout); "
        "from services.realtime import make_current_thread_realtime as rt; "
        "os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)); "  # not what this test runs at
        f"resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0)); {drop}"
        "print('result', rt(20, 'the test thread'), os.sched_getscheduler(0))"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=30, check=True
    ).stdout
    assert "the test thread runs at normal priority: SCHED_FIFO 20 refused" in out
    assert "grant CAP_SYS_NICE or an rtprio limit of at least 20" in out
    assert out.strip().endswith(f"result False {os.SCHED_OTHER}")


def _may_be_real_time() -> bool:
    """Whether this process may use SCHED_FIFO 20 (root or CAP_SYS_NICE; else an rtprio limit)."""
    import resource

    if resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 20:
        return True
    probe = subprocess.run(
        [sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))"],
        capture_output=True,
        timeout=30,
    )
    return probe.returncode == 0


def test_the_master_threads_run_real_time_where_permitted(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="services.realtime")
    config = CanConfig(interface="virtual", channel=f"rt-{uuid.uuid4().hex[:8]}")
    permitted = _may_be_real_time()
    with SimulatedCart(config):
        motors = CanopenMotorBus(config)
        motors.connect()
        try:
            watch = next(t.native_id for t in threading.enumerate() if t.name == "canopen-watch")
            assert watch is not None
            policy = os.sched_getscheduler(watch)
        finally:
            motors.close()
    if permitted:
        assert policy == os.SCHED_FIFO
        assert "the CANopen master's heartbeat thread runs under SCHED_FIFO priority 20" in caplog.text
        assert "the CANopen master's receive thread runs under SCHED_FIFO priority 20" in caplog.text
    else:
        assert policy == os.SCHED_OTHER
        assert "the CANopen master's heartbeat thread runs at normal priority" in caplog.text


# ------------------------------------------------------- the whole edge: supervisor, metrics, displays


@pytest.fixture
def sim_edge(router_port: int) -> Iterator[SimEdge]:
    harness = SimEdge(router_port)
    try:
        yield harness
    finally:
        harness.close()


def _bends(zsession: Callable[[], zenoh.Session]) -> ScriptedServer:
    actions = [pb.ACTION_LEFT, pb.ACTION_RIGHT]
    return ScriptedServer(zsession(), lambda obs, n: [(0.0, decision(obs, action=actions[n % 2]))])


def _sample(edge: SimEdge, name: str, **labels: str) -> float:
    return edge.process.registry.get_sample_value(name, labels) or 0.0


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_self_stop_in_autonomy_latches_drive_fault_counted_logged_and_shown(
    sim_edge: SimEdge, zsession: Callable[[], zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    server = _bends(zsession)
    try:
        sim_edge.wait(lambda: bool(sim_edge.agent._client and sim_edge.agent._client.liveness.alive), 10, "server")
        sim_edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        sim_edge.wait(lambda: len(sim_edge.model_steps()) >= 2, 10, "two model steps")
        roller = sim_edge.cart.drives[3]
        roller.stop_input()
        (stopped,) = roller.entered(PowerState.QUICK_STOP_ACTIVE)[-1:]
        sim_edge.wait(lambda: sim_edge.mode == "fault", 5, "the latched fault")
        latched = time.monotonic()
        time.sleep(3 * 0.2)  # more steps are due: nothing may move
    finally:
        server.close()
    state = sim_edge.agent.supervisor.state
    assert state.last_reason is not None and state.last_reason.value == "drive_fault"
    assert state.fault == f"drive fault: {SELF_STOP_MESSAGE}"
    # The stop input is asynchronous to the edge: a step's set-points already on the bus when drive 3 stopped
    # may still reach the other drives (one each, before the master can have read drive 3's statusword).
    # Drive 3 takes none, and nothing is taken once the fault is latched.
    after = [r for r in sim_edge.cart.setpoint_log if r.received_mono > stopped]
    assert not [r for r in after if r.node_id == 3 or r.received_mono > latched], after
    assert len({r.node_id for r in after}) == len(after) <= 3, after
    assert all(not d.entered(PowerState.OPERATION_ENABLED, stopped) for d in sim_edge.cart.drives.values())
    assert _sample(sim_edge, "bilivla_edge_drive_faults_total", node="3", kind="state") == 1
    assert _sample(sim_edge, "bilivla_edge_fallback_total", reason="drive_fault") >= 1
    assert f"fault latched (drive_fault): drive fault: {SELF_STOP_MESSAGE}" in caplog.text
    shown = state_json(sim_edge.agent.edge_state())
    assert shown["drives"][2]["state"] in ("QUICK STOP ACTIVE", "SWITCH ON DISABLED")
    assert shown["actual"] is not None  # the stopped drives still report where they are


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_silent_drive_is_unknown_in_edge_state_status_and_recording(
    sim_edge: SimEdge, zsession: Callable[[], zenoh.Session], tmp_path: Path
) -> None:
    server = _bends(zsession)
    try:
        sim_edge.wait(lambda: bool(sim_edge.agent._client and sim_edge.agent._client.liveness.alive), 10, "server")
        sim_edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        sim_edge.wait(lambda: len(sim_edge.model_steps()) >= 2, 10, "two model steps")
        cut = time.monotonic()
        sim_edge.cart.drives[2].disconnect()
        sim_edge.wait(lambda: sim_edge.mode == "fault", 3, "the latched fault")
        latched = time.monotonic()
        message = sim_edge.agent.edge_state()
    finally:
        server.close()
    period = sim_edge.config.can.heartbeat_period_s
    assert latched - cut <= 3 * period + HOST_STALL_S  # the consumer time, plus this host's stalls
    assert "node 2 (bend y) is silent" in message.fault
    assert _sample(sim_edge, "bilivla_edge_drive_faults_total", node="2", kind="heartbeat") == 1
    # Until its consumer time is up nobody knows it is silent; from the latch on nothing moves.
    assert not [r for r in sim_edge.cart.setpoint_log if r.received_mono > latched]
    assert not [r for r in sim_edge.cart.setpoint_log if r.node_id == 2 and r.received_mono > cut]
    # Unknown on the wire, in the status table and the console's JSON: never 0.000.
    assert not message.joints_actual_known and not message.HasField("joints_actual")
    bend_y = message.drives[1]
    assert (bend_y.state, bend_y.position_known) == (pb.DRIVE_STATE_UNKNOWN, False)
    shown = state_json(message)
    assert shown["actual"] is None and shown["drives"][1]["state"] is None
    table = _render_status(shown, sim_edge.config.kinematics)
    assert table.count("unknown") >= 3 and "+0.000" not in table.split("motor angles")[1].split("\n")[3]
    # ... and in the recording: the state as it was, and no can/actual sample.
    config = RecorderConfig(directory=str(tmp_path), min_free_bytes=0, flush_period_s=0.1)
    recorder = FlightRecorder(config, sim_edge.cart_id)
    recorder.start()
    recorder.on_message(message)
    recorder.close()
    recorded = list(RecordingReader(next(tmp_path.glob("*.mcap"))).messages())
    names = [r.name for r in recorded]
    assert "state" in names and "can/actual" not in names
    (state,) = [r.message for r in recorded if r.name == "state"]
    assert not state.joints_actual_known


def _render_status(shown: dict[str, Any], limits: KinematicsConfig) -> str:
    from rich.console import Console

    snap: dict[str, Any] = {
        "cart_id": "c",
        "edge": {"lost": False, "reason": "", "state_age_s": 0.1},
        "state": shown,
        "servers": [],
        "latency": {"p50_ms": None, "p99_ms": None, "n": 0, "deadline_ms": None, "samples_ms": []},
        "step": None,
        "fallbacks": {},
        "watching_s": 1.0,
        "limits": {
            "theta_x": (-limits.theta_x_limit_rad, limits.theta_x_limit_rad),
            "theta_y": (-limits.theta_y_limit_rad, limits.theta_y_limit_rad),
            "theta_z": (limits.theta_z_min_rad, limits.theta_z_max_rad),
        },
    }
    console = Console(width=160, record=True)
    console.print(render(snap))
    return console.export_text()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_wall_contact_limit_latches_counts_and_logs(
    router_port: int, zsession: Callable[[], zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    """The weak model of the issue: wall contact every other step, a good step between, so that the
    consecutive-retreat bound never fires. The per-stage bound does."""
    edge = SimEdge(router_port, **{"supervisor.max_wall_contacts_per_stage": 5})
    wall = pb.BoundingBox(x=0.0, y=0.0, w=1.0, h=1.0)

    def script(obs: pb.Observation, n: int) -> list[tuple[float, pb.Decision | bytes | None]]:
        answer = decision(obs, action=pb.ACTION_BACKWARD, bbox=wall) if n % 2 else decision(obs, pb.ACTION_LEFT)
        return [(0.0, answer)]  # sealed as a model server sends it

    server = ScriptedServer(zsession(), script)
    try:
        edge.wait(lambda: bool(edge.agent._client and edge.agent._client.liveness.alive), 10, "the server")
        edge.start_stage(pb.STAGE_ENTRY_NAVIGATION)
        edge.wait(lambda: edge.mode == "fault", 30, "the wall-contact limit")
        latched = time.monotonic()
        time.sleep(0.5)
        state = edge.agent.supervisor.state
        assert state.last_reason is not None and state.last_reason.value == "wall_contact_limit"
        assert state.fault.startswith("wall contact limit: 5 wall contacts in entry navigation already")
        assert state.counters.wall_contacts == 5 and state.fallback_steps <= 1
        assert _sample(edge, "bilivla_edge_fallback_total", reason="wall_contact_limit") == 1
        assert _sample(edge, "bilivla_edge_fallback_total", reason="wall_contact_model") == 5
        assert "fault latched (wall_contact_limit): wall contact limit: 5 wall contacts" in caplog.text
        assert not [r for r in edge.cart.setpoint_log if r.received_mono > latched]
    finally:
        server.close()
        edge.close()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_console_shows_an_unknown_position_as_unknown(request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """The fake edge's EdgeState knows no actual position (``joints_actual_known`` false, as when a
    drive is not fresh): in Chromium every joint row says so, and none shows an actual number or marker."""
    missing = browser_missing()
    if missing:
        pytest.fail(f"the console's browser check cannot run: {missing}")
    host, _ = request.getfixturevalue("console_service")  # tests/test_console.py's: service + fake edge
    page = ROOT / "tests/console/unknown_position.mjs"
    script = NodeScript(page, {"CONSOLE_URL": f"http://{host}/"}, tmp_path / "node.log")
    try:
        event = script.wait_end(60, ends=("result", "error", "exit"))
    finally:
        script.close()
    assert event["event"] == "result" and len(event["rows"]) == 3 and not event["errors"], event
    for row in event["rows"]:
        assert "actual UNKNOWN" in row["text"] and row["unknown"] and row["marker"] == "none", row
        assert "actual 0.00" not in row["text"]
