"""The socketcand gateway (sim.can_gateway): python-can's socketcand client on one side, a virtual bus
on the other. The safety tests that need the edge in a process of its own (kill -9, SIGSTOP, SIGCONT)
run through it in tests/test_drive_safety.py."""

from __future__ import annotations

import gc
import time
import uuid
import warnings
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from can.interfaces.virtual import VirtualBus

from edge_agent.config import CanConfig
from edge_agent.motors import CanopenMotorBus, MotorError
from services.cart import joints_to_counts
from services.domain import Joints
from sim.can_gateway import SocketcandGateway, frame_line, parse_send
from sim.drives import SimulatedCart
from tests.waiting import wait_for

REPO = Path(__file__).resolve().parents[1]
HEARTBEAT_S = 0.05


@pytest.fixture
def channel() -> str:
    return f"test-gateway-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def gateway(channel: str) -> Iterator[SocketcandGateway]:
    with SocketcandGateway(channel) as gateway:
        yield gateway


def recv_until(bus: can.BusABC, arbitration_id: int, timeout_s: float = 1.0) -> can.Message:
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=remaining)
        if msg is not None and msg.arbitration_id == arbitration_id:
            return msg
    pytest.fail(f"no frame 0x{arbitration_id:X} within {timeout_s} s")


def test_wire_format_round_trips() -> None:
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False, timestamp=12.5)
    assert frame_line(sync) == "< frame 080 12.500000  >"
    sdo = can.Message(
        arbitration_id=0x603, data=bytes([0x40, 0, 0x10, 0, 0, 0, 0, 0]), is_extended_id=False, timestamp=1.0000004
    )
    assert frame_line(sdo) == "< frame 603 1.000000 4000100000000000 >"
    sent = parse_send("18FF0001 3 a 0 ff")
    assert (sent.arbitration_id, sent.is_extended_id, bytes(sent.data)) == (0x18FF0001, True, b"\x0a\x00\xff")
    assert not parse_send("201 0").is_extended_id
    with pytest.raises(ValueError):
        parse_send("201 2 1")


@pytest.mark.timeout(10)
def test_frames_cross_the_gateway_both_ways(gateway: SocketcandGateway, channel: str) -> None:
    local = VirtualBus(channel=channel)  # where the simulated drives sit
    remote = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=gateway.port)
    try:
        request = can.Message(arbitration_id=0x603, data=bytes(range(8)), is_extended_id=False)
        remote.send(request)
        got = recv_until(local, 0x603)
        assert (bytes(got.data), got.is_extended_id) == (bytes(range(8)), False)

        local.send(can.Message(arbitration_id=0x583, data=b"\x60\x00\x10", is_extended_id=False))
        local.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))  # SYNC: no data
        local.send(can.Message(arbitration_id=0x18FF0001, data=b"\x01", is_extended_id=True))
        answer = recv_until(remote, 0x583)
        assert (bytes(answer.data), answer.is_extended_id) == (b"\x60\x00\x10", False)
        sync = recv_until(remote, 0x080)
        assert (bytes(sync.data), sync.is_extended_id) == (b"", False)
        assert recv_until(remote, 0x18FF0001).is_extended_id
    finally:
        remote.shutdown()
        local.shutdown()


@pytest.mark.timeout(10)
def test_clients_see_each_other_like_nodes_on_one_bus(gateway: SocketcandGateway, channel: str) -> None:
    local = VirtualBus(channel=channel)
    first = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=gateway.port)
    second = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=gateway.port)
    try:
        # A client's first frame ends its handshake grace; once the bus has it, the gateway knows.
        second.send(can.Message(arbitration_id=0x7E5, data=b"\x04", is_extended_id=False))
        recv_until(local, 0x7E5)
        first.send(can.Message(arbitration_id=0x123, data=b"\xaa", is_extended_id=False))
        assert bytes(recv_until(second, 0x123).data) == b"\xaa"
        assert bytes(recv_until(local, 0x123).data) == b"\xaa"
        # No echo of a client's own frames (a raw CAN socket gives none either).
        deadline = time.monotonic() + 0.1
        while (remaining := deadline - time.monotonic()) > 0:
            echoed = first.recv(timeout=remaining)
            assert echoed is None or echoed.arbitration_id != 0x123
    finally:
        first.shutdown()
        second.shutdown()
        local.shutdown()


@pytest.mark.timeout(10)
def test_a_wrong_channel_is_refused(gateway: SocketcandGateway) -> None:
    # python-can's client raises from __init__ without closing its socket: let it go quietly here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)
        with pytest.raises(can.CanError, match="no bus 'can7' here"):
            can.Bus(interface="socketcand", channel="can7", host="127.0.0.1", port=gateway.port)
        gc.collect()


@pytest.mark.timeout(10)
def test_no_gateway_is_a_clear_error_at_once(channel: str) -> None:
    with SocketcandGateway(channel) as gateway:
        port = gateway.port  # free again once the gateway is gone
    motors = CanopenMotorBus(CanConfig(interface="socketcand", channel=channel, socketcand_port=port))
    start = time.monotonic()
    with pytest.raises(MotorError, match=r"cannot reach socketcand at 127\.0\.0\.1"):
        motors.connect()
    assert time.monotonic() - start < 1.0


@pytest.mark.timeout(10)
def test_the_master_drives_the_cart_through_the_gateway(gateway: SocketcandGateway, channel: str) -> None:
    config = CanConfig(interface="socketcand", channel=channel, socketcand_port=gateway.port)
    with SimulatedCart(CanConfig(channel=channel)) as cart:
        motors = CanopenMotorBus(config)
        motors.connect()
        motors.enable()
        try:
            motors.send_setpoint(Joints(0.2, -0.1, 1.5))
            counts = joints_to_counts(Joints(0.2, -0.1, 1.5))
            wait_for(
                lambda: {i: d.position_counts for i, d in cart.drives.items()} == counts,
                1.0,
                "the drives to reach the set-point",
            )
            wait_for(lambda: motors.actual_joints() == cart.joints(), 0.5, "the positions to come back")
        finally:
            motors.close()
