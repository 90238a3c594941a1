"""The CANopen master (edge_agent.motors) against simulated CiA 402 drives (sim.drives).

Both sides run for real on python-can's virtual bus: SDO configuration, NMT, PDOs on SYNC,
heartbeats and EMCY all go over CAN frames. No mocks.
"""

from __future__ import annotations

import statistics
import time
import uuid
from collections.abc import Callable, Iterator

import can
import pytest
from can.interfaces.virtual import VirtualBus

from edge_agent.config import CanConfig
from edge_agent.motors import (
    CanopenMotorBus,
    DriveFaultError,
    DriveFaultKind,
    DriveNotRespondingError,
    MotorBusClosedError,
    MotorError,
)
from services.cart import joints_to_counts
from services.config import ConfigError
from services.domain import Joints
from sim.drives import EMCY_OVERCURRENT, PowerState, SimulatedCart
from tests.waiting import HOST_STALL_S, wait_for

# Every thread at the edge process's priority, as apps.edge.run_edge runs them.
pytestmark = pytest.mark.usefixtures("edge_threads")
HEARTBEAT_S = CanConfig.heartbeat_period_s  # the default, 100 ms


@pytest.fixture
def can_config() -> CanConfig:
    # A channel of its own per test: virtual buses of one process share channels by name.
    return CanConfig(
        interface="virtual",
        channel=f"test-motors-{uuid.uuid4().hex[:8]}",
        heartbeat_period_s=HEARTBEAT_S,
        connect_timeout_s=1.0,
    )


@pytest.fixture
def cart(can_config: CanConfig) -> Iterator[SimulatedCart]:
    with SimulatedCart(can_config) as cart:
        yield cart


@pytest.fixture
def motors(can_config: CanConfig, cart: SimulatedCart) -> Iterator[CanopenMotorBus]:
    bus = CanopenMotorBus(can_config)
    bus.connect()
    bus.enable()
    yield bus
    bus.close()


def moving(cart: SimulatedCart, node_id: int) -> Callable[[], bool]:
    start = cart.drives[node_id].position_counts
    return lambda: cart.drives[node_id].position_counts != start


@pytest.mark.timeout(10)
def test_connect_and_enable_four_drives_well_under_a_second(
    can_config: CanConfig, cart: SimulatedCart, record_testsuite_property: Callable[[str, object], None]
) -> None:
    motors = CanopenMotorBus(can_config)
    start = time.perf_counter()
    motors.connect()
    connected = time.perf_counter()
    motors.enable()
    enabled = time.perf_counter()
    try:
        record_testsuite_property("motors_connect_s", connected - start)
        record_testsuite_property("motors_enable_s", enabled - connected)
        assert enabled - start < 0.5
        assert motors.drive_states() == dict.fromkeys((1, 2, 3, 4), "OPERATION ENABLED")
        for drive in cart.drives.values():
            assert drive.state is PowerState.OPERATION_ENABLED
            assert drive.nmt_state == "OPERATIONAL"
            # The safety pair: watch node 127 for 3 × 100 ms, then quick stop and switch off (0x605A = 2).
            assert drive.read(0x1016, 1) == (127 << 16) | 300
            assert drive.read(0x6007) == 3
            assert drive.read(0x605A) == 2
            assert drive.read(0x6061) == 1
            assert drive.read(0x1017) == 100  # their heartbeat, which the master watches
        assert [s.quick_stop_option for s in motors.drive_status()] == [2, 2, 2, 2]
    finally:
        motors.close()


@pytest.mark.timeout(10)
def test_setpoints_move_the_drives_and_positions_come_back_over_tpdo(
    motors: CanopenMotorBus, cart: SimulatedCart
) -> None:
    target = Joints(0.3, -0.2, 1.0)
    motors.send_setpoint(target)

    def arrived() -> bool:
        actual = motors.actual_joints()
        return all(abs(a - t) < 1e-3 for a, t in zip(actual.as_tuple(), target.as_tuple(), strict=True))

    wait_for(arrived, 0.5, "the master to see the drives at the target")
    # The master's view (TPDOs) and the simulator's (the drives' positions) agree.
    assert motors.actual_joints() == cart.joints()
    counts = joints_to_counts(target)
    assert {i: d.position_counts for i, d in cart.drives.items()} == counts
    assert [r.target_counts for r in cart.setpoint_log] and {r.node_id for r in cart.setpoint_log} == {1, 2, 3, 4}


@pytest.mark.timeout(10)
def test_roller_b_turns_opposite_to_roller_a(motors: CanopenMotorBus, cart: SimulatedCart) -> None:
    motors.send_setpoint(Joints(theta_z=2.0))
    wait_for(lambda: abs(motors.actual_joints().theta_z - 2.0) < 1e-3, 0.5, "insertion to reach 2 rad")
    roller_a, roller_b = cart.drives[3].position_counts, cart.drives[4].position_counts
    assert roller_a > 0
    assert roller_b == -roller_a
    assert cart.drives[1].position_counts == cart.drives[2].position_counts == 0


@pytest.mark.timeout(10)
def test_one_step_target_is_reached_within_50_ms(motors: CanopenMotorBus, cart: SimulatedCart) -> None:
    # The largest step the supervisor lets through (max_step_rad = 0.5) on the insertion rollers.
    target = joints_to_counts(Joints(theta_z=0.5))
    motors.send_setpoint(Joints(theta_z=0.5))
    took = wait_for(
        lambda: all(cart.drives[i].position_counts == target[i] for i in (3, 4)), 0.5, "the rollers to arrive"
    )
    assert took <= 0.05 + 0.03  # 26 ms of travel at the profile velocity, plus a loaded machine


@pytest.mark.timeout(10)
def test_a_silent_node_is_named(can_config: CanConfig) -> None:
    can_config.connect_timeout_s = 0.3
    cart = SimulatedCart(can_config)
    cart.drives[3].silence()
    with cart:
        motors = CanopenMotorBus(can_config)
        start = time.monotonic()
        with pytest.raises(DriveNotRespondingError) as caught:
            motors.connect()
        took = time.monotonic() - start
    assert str(caught.value) == "node 3 (roller a) did not answer: check power and CAN wiring"
    assert isinstance(caught.value, TimeoutError)
    assert caught.value.labels == ("node 3 (roller a)",)
    assert took < 0.3 + 0.5  # the drives are probed at once, not one timeout after another


@pytest.mark.timeout(10)
def test_every_silent_node_is_named(can_config: CanConfig) -> None:
    can_config.connect_timeout_s = 0.2
    cart = SimulatedCart(can_config)
    cart.drives[3].silence()
    cart.drives[4].silence()
    with cart, pytest.raises(DriveNotRespondingError, match=r"^node 3 \(roller a\) and node 4 \(roller b\) did"):
        CanopenMotorBus(can_config).connect()


@pytest.mark.timeout(10)
def test_a_drive_that_falls_silent_latches_a_fault_with_no_setpoint_due(
    motors: CanopenMotorBus, cart: SimulatedCart
) -> None:
    heard: list[DriveFaultError] = []
    motors.add_fault_listener(heard.append)
    silenced = time.monotonic()
    cart.drives[2].silence()

    took = wait_for(lambda: bool(heard), 1.0, "the master to notice the silent drive")
    # Its consumer time is three heartbeat periods; the watch wakes at the deadline (plus this machine's
    # host stalls of up to ~0.1 s, docs/deploy.md).
    assert took <= 3 * HEARTBEAT_S + HOST_STALL_S, f"{took * 1000:.0f} ms after the drive fell silent"
    assert time.monotonic() - silenced >= 2 * HEARTBEAT_S  # not before a heartbeat could be missed
    (fault,) = heard
    assert (fault.node_id, fault.kind) == (2, DriveFaultKind.HEARTBEAT)
    assert str(fault).startswith("node 2 (bend y) is silent (no heartbeat for ")
    assert cart.setpoint_log == []  # nothing was due, and nothing was sent
    with pytest.raises(DriveFaultError, match=r"node 2 \(bend y\) is silent"):
        motors.send_setpoint(Joints(0.1, 0.1, 0.1))
    # Its position is unknown, never the last one it sent (nor 0).
    with pytest.raises(DriveNotRespondingError, match=r"node 2 \(bend y\)"):
        motors.actual_joints()
    status = {s.node_id: s for s in motors.drive_status()}
    assert status[2].position_counts is None and status[2].state is None
    assert status[1].position_counts == 0 and status[1].state is PowerState.OPERATION_ENABLED
    assert cart.setpoint_log == []


@pytest.mark.timeout(10)
def test_emcy_from_a_drive_reaches_the_master_as_a_drive_fault(motors: CanopenMotorBus, cart: SimulatedCart) -> None:
    heard: list[DriveFaultError] = []
    motors.add_fault_listener(heard.append)
    cart.drives[2].inject_fault(EMCY_OVERCURRENT)

    wait_for(lambda: bool(heard), 0.5, "the EMCY to reach the fault listener")
    fault = heard[0]
    assert motors.faults == (fault,)
    assert (fault.node_id, fault.code, fault.kind) == (2, 0x2310, DriveFaultKind.EMCY)
    assert str(fault).startswith("node 2 (bend y) reported fault 0x2310 (Current")
    assert "check the motor cable" in str(fault)
    with pytest.raises(DriveFaultError, match=r"node 2 \(bend y\)"):
        motors.send_setpoint(Joints(0.1, 0.0, 0.0))

    # The operator's reset: enable() resets the fault, the drive's EMCY "no error" clears it.
    motors.enable()
    assert cart.drives[2].state is PowerState.OPERATION_ENABLED
    wait_for(lambda: motors.faults == (), 0.5, "the fault to clear")
    motors.send_setpoint(Joints(0.1, 0.0, 0.0))


@pytest.mark.timeout(10)
def test_crashed_master_quick_stops_every_drive_within_three_heartbeats(
    motors: CanopenMotorBus, cart: SimulatedCart, record_testsuite_property: Callable[[str, object], None]
) -> None:
    far = Joints(theta_x=1.0, theta_y=1.0, theta_z=30.0)  # seconds of travel
    motors.send_setpoint(far)
    wait_for(moving(cart, 3), 0.5, "the rollers to move")

    crashed = time.monotonic()
    motors.crash()
    wait_for(lambda: all(cart.quick_stopped.values()), 1.0, "every drive to quick-stop")

    stopped_after = max(t for t in cart.quick_stop_times.values() if t is not None) - crashed
    record_testsuite_property("motors_quick_stop_after_crash_s", stopped_after)
    assert all(t is not None and t > crashed for t in cart.quick_stop_times.values())
    assert stopped_after <= 3 * HEARTBEAT_S + HOST_STALL_S
    # 0x605A = 2: the quick-stop ramp, then the power stage off.
    wait_for(lambda: set(cart.states().values()) == {PowerState.SWITCH_ON_DISABLED}, 0.5, "the drives to switch off")
    # Motion halted short of the target, and stays halted.
    frozen = {i: d.position_counts for i, d in cart.drives.items()}
    time.sleep(0.05)
    assert {i: d.position_counts for i, d in cart.drives.items()} == frozen
    assert frozen[3] < joints_to_counts(far)[3]
    with pytest.raises(MotorBusClosedError):
        motors.send_setpoint(far)


@pytest.mark.timeout(20)
def test_setpoint_frames_are_on_the_bus_within_a_few_ms(
    motors: CanopenMotorBus, can_config: CanConfig, record_testsuite_property: Callable[[str, object], None]
) -> None:
    # A second bus on the channel sees what the drives see; RPDOs (0x200 + node) only.
    listener = VirtualBus(channel=can_config.channel, can_filters=[{"can_id": 0x200, "can_mask": 0x780}])
    bus_latencies, call_durations = [], []
    try:
        for i in range(150):
            joints = Joints(theta_x=0.01 * (i % 2), theta_z=0.02 * i)
            counts = joints_to_counts(joints)
            while listener.recv(timeout=0) is not None:
                pass
            before = time.time()
            motors.send_setpoint(joints)
            call_durations.append(time.time() - before)
            arrived: dict[int, float] = {}
            while len(arrived) < 4:
                frame = listener.recv(timeout=0.5)
                assert frame is not None, "set-point frames missing on the bus"
                assert not frame.is_extended_id and frame.dlc == 6
                node_id = frame.arbitration_id - 0x200
                controlword = int.from_bytes(frame.data[0:2], "little")
                target = int.from_bytes(frame.data[2:6], "little", signed=True)
                if controlword & 0x10 and target == counts[node_id]:  # bit 4: the new set-point
                    arrived[node_id] = frame.timestamp
            bus_latencies.append(max(arrived.values()) - before)
            time.sleep(0.012)  # past the next SYNC, so the acknowledge handshake completes
    finally:
        listener.shutdown()

    def percentile(values: list[float], q: int) -> float:
        return statistics.quantiles(values, n=100)[q - 1]

    p50, p90, p99 = (percentile(bus_latencies, q) for q in (50, 90, 99))
    record_testsuite_property("motors_send_to_bus_p50_s", p50)
    record_testsuite_property("motors_send_to_bus_p99_s", p99)
    record_testsuite_property("motors_send_call_p99_s", percentile(call_durations, 99))
    assert p50 <= 0.001
    assert p90 <= 0.003
    # Even the slowest set-points are out before the next SYNC: nothing waits for one (on a loaded
    # machine, p99 is the scheduler's, not the code's).
    assert p99 < can_config.sync_period_s
    assert percentile(call_durations, 50) <= 0.001


@pytest.mark.timeout(10)
def test_impossible_setpoints_are_refused_before_the_bus(motors: CanopenMotorBus, cart: SimulatedCart) -> None:
    with pytest.raises(ValueError, match="position range"):
        motors.send_setpoint(Joints(theta_z=1e7))  # 2.6e10 counts: beyond a 32-bit target
    with pytest.raises(ValueError):
        motors.send_setpoint(Joints(theta_x=float("nan")))
    assert cart.setpoint_log == []


@pytest.mark.timeout(10)
def test_all_frames_use_11_bit_identifiers(motors: CanopenMotorBus, can_config: CanConfig) -> None:
    listener = VirtualBus(channel=can_config.channel)
    seen: set[int] = set()
    try:
        motors.send_setpoint(Joints(0.1, 0.1, 0.1))
        deadline = time.monotonic() + 3 * HEARTBEAT_S
        while time.monotonic() < deadline:
            frame = listener.recv(timeout=0.01)
            if frame is not None:
                assert not frame.is_extended_id, f"29-bit frame 0x{frame.arbitration_id:X}"
                seen.add(frame.arbitration_id)
    finally:
        listener.shutdown()
    # SYNC, master heartbeat, set-points, positions, drive heartbeats.
    assert {0x080, 0x77F, 0x201, 0x204, 0x181, 0x184, 0x701, 0x704} <= seen


@pytest.mark.timeout(10)
def test_drives_do_not_stop_while_the_master_is_alive(motors: CanopenMotorBus, cart: SimulatedCart) -> None:
    time.sleep(10 * HEARTBEAT_S)
    assert not any(cart.quick_stopped.values())
    motors.send_setpoint(Joints(theta_z=0.1))


@pytest.mark.timeout(10)
def test_hold_halts_mid_move_and_the_next_setpoint_releases_it(motors: CanopenMotorBus, cart: SimulatedCart) -> None:
    motors.send_setpoint(Joints(theta_z=30.0))
    wait_for(moving(cart, 3), 0.5, "the rollers to move")
    motors.hold()
    time.sleep(0.02)
    held = cart.drives[3].position_counts
    time.sleep(0.05)
    assert cart.drives[3].position_counts == held
    assert cart.drives[3].state is PowerState.OPERATION_ENABLED

    motors.send_setpoint(Joints(theta_z=0.2))
    wait_for(lambda: abs(motors.actual_joints().theta_z - 0.2) < 1e-3, 1.0, "the rollers to go to 0.2 rad")


@pytest.mark.timeout(10)
def test_quick_stop_then_enable_resumes(motors: CanopenMotorBus, cart: SimulatedCart) -> None:
    motors.send_setpoint(Joints(theta_z=30.0))
    wait_for(moving(cart, 4), 0.5, "the rollers to move")
    motors.quick_stop()
    wait_for(lambda: all(cart.quick_stopped.values()), 0.2, "quick stop")
    with pytest.raises(MotorError, match="not enabled"):
        motors.send_setpoint(Joints(theta_z=0.5))

    motors.enable()
    assert set(motors.drive_states().values()) == {"OPERATION ENABLED"}
    motors.send_setpoint(Joints(theta_z=0.5))
    wait_for(lambda: abs(motors.actual_joints().theta_z - 0.5) < 1e-3, 1.0, "the rollers to go to 0.5 rad")


@pytest.mark.timeout(10)
def test_close_disables_the_drives_and_stops_their_pdos(motors: CanopenMotorBus, cart: SimulatedCart) -> None:
    motors.close()
    for drive in cart.drives.values():
        assert drive.state in (PowerState.READY_TO_SWITCH_ON, PowerState.SWITCH_ON_DISABLED)
        assert drive.nmt_state == "PRE-OPERATIONAL"
    assert not any(cart.quick_stopped.values())
    motors.close()  # idempotent
    with pytest.raises(MotorBusClosedError):
        motors.actual_joints()
    with pytest.raises(MotorBusClosedError):
        motors.connect()


@pytest.mark.timeout(10)
def test_commands_before_connect_say_what_to_do(can_config: CanConfig) -> None:
    motors = CanopenMotorBus(can_config)
    with pytest.raises(MotorError, match=r"call connect\(\) first"):
        motors.send_setpoint(Joints())


def test_an_unknown_interface_gets_a_suggestion() -> None:
    with pytest.raises(ConfigError, match="Did you mean 'virtual'"):
        CanopenMotorBus(CanConfig(interface="virtul"))


@pytest.mark.timeout(10)
def test_a_given_bus_stays_the_callers(can_config: CanConfig, cart: SimulatedCart) -> None:
    bus = can.Bus(interface="virtual", channel=can_config.channel)
    try:
        motors = CanopenMotorBus(can_config, bus=bus)
        motors.connect()
        motors.enable()
        motors.close()
        bus.send(can.Message(arbitration_id=0x7E5, data=b"\x00", is_extended_id=False))  # still open
    finally:
        bus.shutdown()
