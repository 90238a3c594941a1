"""The motor boundary: the cart's four CiA 402 drives on CAN, behind one small interface.

``MotorBus`` is what the edge loop speaks: joint angles in (``send_setpoint``), joint angles out
(``actual_joints``), plus ``hold``, ``quick_stop`` and drive faults. ``CanopenMotorBus`` is its one real
implementation, a CANopen master built on ``canopen`` over python-can. Tests and the demo run it
unchanged against the simulated drives of ``sim.drives`` (python-can's ``virtual`` bus in-process, or
``sim.can_gateway`` over socketcand from another process); a cart uses ``socketcan``.

What the master sets up on every drive (CiA 301 / CiA 402), all with 11-bit identifiers:

- NMT: PRE-OPERATIONAL while it configures over SDO, OPERATIONAL once the PDOs are mapped;
- RPDO1 = controlword 0x6040 + target position 0x607A, event-driven (acted on at reception, not at the
  next SYNC); TPDO1 = statusword 0x6041 + position actual value 0x6064 on every SYNC; PDOs 2–4 off;
- SYNC every ``sync_period_s`` and the master's own heartbeat (0x700 + ``master_node_id``) every
  ``heartbeat_period_s``;
- the safety pair: consumer heartbeat 0x1016 watching the master with a 3× margin, abort connection
  option 0x6007 = quick stop, quick stop option 0x605A = stop and stay in QUICK STOP ACTIVE (holding).
  A master that dies, hangs up its bus or loses its cable stops every drive within three heartbeat
  periods without any help from this process;
- profile position mode (0x6060 = 1). A set-point is the CiA 402 handshake: controlword bit 4 (new
  set-point) with bit 5 (change set immediately) goes out at once, and bit 4 is cleared in the receive
  thread when statusword bit 12 (set-point acknowledge) comes back on the next TPDO, so the caller never
  waits for the drive.

Exceptions::

    MotorError                      anything the motor bus cannot do; the message says what to check
     ├── DriveNotRespondingError    (also a TimeoutError) drives that did not answer, named
     ├── DriveFaultError            a drive reported a fault (EMCY or statusword)
     └── MotorBusClosedError        the bus was closed (or crashed) and cannot be used again

canopen and python-can errors become these in one place, ``_translate``, always ``raise … from exc``.
Interfaces are chosen by name from ``BUS_FACTORIES`` (``virtual``, ``socketcan``, ``socketcand``) with
lazy imports.
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import logging
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from types import TracebackType
from typing import cast

import can
import canopen
from canopen import objectdictionary as od
from canopen.emcy import EmcyError
from canopen.network import PeriodicMessageTask
from canopen.pdo import PdoMap
from canopen.profiles.p402 import State402

from edge_agent.cia402 import (
    CW_CHANGE_IMMEDIATELY,
    CW_FAULT_RESET,
    CW_HALT,
    CW_NEW_SETPOINT,
    PROFILE_POSITION,
    SW_SETPOINT_ACK,
    od_record,
    od_variable,
)
from edge_agent.config import CanConfig
from services.cart import DriveSpec, counts_to_joints, joints_to_counts
from services.config import ConfigError
from services.domain import Joints

log = logging.getLogger(__name__)

ABORT_CONNECTION_QUICK_STOP = 3  # 0x6007: what a drive does when it loses the master
QUICK_STOP_AND_STAY = 6  # 0x605A: quick-stop ramp, then stay in QUICK STOP ACTIVE (position held)
CIA402_PROFILE = 402  # low 16 bits of 0x1000 on a CiA 402 drive
MASTER_NMT_OPERATIONAL = 0x05  # the state byte of the master's heartbeat

# How often the receive thread checks whether it should stop: bounds how long close() takes.
_NOTIFIER_CYCLE_S = 0.05
# SDO timeout once a drive has answered its first request.
_OPERATION_ENABLED = "OPERATION ENABLED"

# The controlword that moves a drive one step from each state towards OPERATION ENABLED (CiA 402
# state machine, transitions 2, 3, 4, 16 and 15). States missing here change on their own.
_TOWARDS_ENABLED: dict[str, int] = {
    "SWITCH ON DISABLED": State402.CW_SHUTDOWN,
    "READY TO SWITCH ON": State402.CW_SWITCH_ON,
    "SWITCHED ON": State402.CW_OPERATION_ENABLED,
    "QUICK STOP ACTIVE": State402.CW_OPERATION_ENABLED,
    "FAULT": CW_FAULT_RESET,
}


class MotorError(RuntimeError):
    """Base of every motor-bus failure; the message names the drive and says what to check."""


class DriveNotRespondingError(MotorError, TimeoutError):
    """Drives did not answer in time; ``labels`` names them (``"node 3 (roller a)"``)."""

    def __init__(self, labels: Sequence[str], detail: str = "did not answer") -> None:
        self.labels = tuple(labels)
        super().__init__(f"{_join(self.labels)} {detail}: check power and CAN wiring")


class DriveFaultError(MotorError):
    """A drive reported a fault: an EMCY (``code`` is its error code) or a FAULT statusword."""

    def __init__(self, message: str, *, node_id: int, code: int | None = None) -> None:
        self.node_id = node_id
        self.code = code
        super().__init__(message)

    @classmethod
    def from_emcy(cls, spec: DriveSpec, emcy: EmcyError) -> DriveFaultError:
        description = emcy.get_desc() or "manufacturer-specific"
        return cls(
            f"{spec.label} reported fault 0x{emcy.code:04X} ({description}, error register "
            f"0x{emcy.register:02X}): {_fault_hint(emcy.code)}",
            node_id=spec.node_id,
            code=emcy.code,
        )


class MotorBusClosedError(MotorError):
    """The motor bus was closed or crashed; make a new one to talk to the drives again."""


FaultListener = Callable[[DriveFaultError], None]


def _fault_hint(code: int) -> str:
    hints = {
        0x2: "check the motor cable and whether the mechanism is blocked",
        0x3: "check the drive's power supply",
        0x4: "let the drive cool down and check its ventilation",
        0x8: "check the CAN wiring and that the edge agent's heartbeat reaches the drive",
    }
    return hints.get(code >> 12, "read the drive's error history (0x1003) with its vendor tool")


def _join(labels: Sequence[str]) -> str:
    return labels[0] if len(labels) == 1 else f"{', '.join(labels[:-1])} and {labels[-1]}"


def _state_name(statusword: int) -> str:
    for name, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return name
    return "UNKNOWN"


class MotorBus(ABC):
    """The cart's drives as the edge loop sees them: joint angles (``Joints``, radians).

    Call ``connect()`` then ``enable()``; ``close()`` when done (or use it as a context manager,
    which connects on entry and closes on exit).

    Fault listeners run in the bus's receive thread. They may call ``hold``, ``quick_stop`` and
    ``send_setpoint``, but must not block and must not call ``enable()`` (nor wait for a lock held by
    a thread inside ``enable()``): ``enable()`` waits for reports that the receive thread delivers.
    """

    @abstractmethod
    def connect(self) -> None:
        """Find and configure every drive. Raises ``DriveNotRespondingError``, ``MotorError``."""

    @abstractmethod
    def enable(self) -> None:
        """Bring every drive to OPERATION ENABLED, resetting drive faults (the operator's reset).

        Raises ``DriveNotRespondingError``, ``DriveFaultError``, ``MotorError``, ``MotorBusClosedError``.
        """

    @abstractmethod
    def send_setpoint(self, joints: Joints) -> None:
        """Command the drives to ``joints`` now, without waiting for them.

        Raises ``DriveFaultError`` (an active fault), ``DriveNotRespondingError`` (a drive went
        silent), ``MotorError`` (not enabled, CAN failure), ``MotorBusClosedError``.
        """

    @abstractmethod
    def actual_joints(self) -> Joints:
        """Where the drives are, from their latest reports.

        Raises ``DriveNotRespondingError`` (a report is stale), ``MotorError``, ``MotorBusClosedError``.
        """

    @abstractmethod
    def hold(self) -> None:
        """Stop where the drives are and stay enabled. Raises ``MotorError``, ``MotorBusClosedError``."""

    @abstractmethod
    def quick_stop(self) -> None:
        """Quick-stop every drive (emergency stop); ``enable()`` again to resume.

        Never refused because of a fault. Raises ``MotorError`` (CAN failure), ``MotorBusClosedError``.
        """

    @abstractmethod
    def close(self) -> None:
        """Disable the drives under control and leave the bus quiet. Idempotent; never raises."""

    @property
    @abstractmethod
    def enabled(self) -> bool:
        """The drives were enabled and have not been quick-stopped or disabled since."""

    @property
    @abstractmethod
    def faults(self) -> tuple[DriveFaultError, ...]:
        """Drive faults reported since the last ``enable()`` and not yet reset."""

    @abstractmethod
    def add_fault_listener(self, listener: FaultListener) -> None:
        """Call ``listener`` with every new ``DriveFaultError`` (in the receive thread)."""

    def __enter__(self) -> MotorBus:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# --- python-can interfaces by name --------------------------------------------------------------


def _virtual_bus(config: CanConfig) -> can.BusABC:
    from can.interfaces.virtual import VirtualBus

    return VirtualBus(channel=config.channel)


def _socketcan_bus(config: CanConfig) -> can.BusABC:
    from can.interfaces.socketcan import SocketcanBus

    # The bitrate of a SocketCAN device belongs to the OS (ip link set can0 type can bitrate 1000000).
    return SocketcanBus(channel=config.channel)


def _socketcand_bus(config: CanConfig) -> can.BusABC:
    from can.interfaces.socketcand import SocketCanDaemonBus

    address = (config.socketcand_host, config.socketcand_port)
    # python-can's client retries a refused connection in a busy loop for 10 s; one plain connection
    # attempt first turns "nobody listens" into an error within connect_timeout_s.
    try:
        socket.create_connection(address, timeout=config.connect_timeout_s).close()
    except OSError as exc:
        raise MotorError(
            f"cannot reach socketcand at {address[0]}:{address[1]} ({exc}): is the CAN gateway running?"
        ) from exc
    return SocketCanDaemonBus(channel=config.channel, host=address[0], port=address[1], tcp_tune=True)


BUS_FACTORIES: dict[str, Callable[[CanConfig], can.BusABC]] = {
    "virtual": _virtual_bus,
    "socketcan": _socketcan_bus,
    "socketcand": _socketcand_bus,
}


@contextlib.contextmanager
def _translate(doing: str, spec: DriveSpec | None = None) -> Iterator[None]:
    """The one place where canopen and python-can errors become ``MotorError``s."""
    who = spec.label if spec is not None else "the CAN bus"
    try:
        yield
    except MotorError:
        raise
    except canopen.SdoCommunicationError as exc:
        raise DriveNotRespondingError([who]) from exc
    except canopen.SdoAbortedError as exc:
        raise MotorError(f"{who} refused {doing} ({exc}): check the drive's configuration") from exc
    except can.CanError as exc:
        raise MotorError(
            f"CAN error while {doing} ({exc}): check the CAN adapter, its bitrate and the bus termination"
        ) from exc
    except OSError as exc:  # socketcand's TCP connection and other OS-level failures
        raise MotorError(f"the CAN interface failed while {doing} ({exc}): check the CAN adapter") from exc


# --- what the master knows of a drive's object dictionary -----------------------------------------


def _pdo_objects(comm_index: int, map_index: int, label: str) -> tuple[od.ODRecord, od.ODRecord]:
    comm = od_record(
        comm_index,
        f"{label} communication parameter",
        [
            od_variable(comm_index, 1, "COB-ID", od.UNSIGNED32),
            od_variable(comm_index, 2, "Transmission type", od.UNSIGNED8),
            od_variable(comm_index, 3, "Inhibit time", od.UNSIGNED16),
            od_variable(comm_index, 5, "Event timer", od.UNSIGNED16),
        ],
    )
    entries = [od_variable(map_index, i, f"Mapped object {i}", od.UNSIGNED32) for i in range(1, 9)]
    return comm, od_record(map_index, f"{label} mapping parameter", entries, sub0_access="rw")


def drive_object_dictionary() -> od.ObjectDictionary:
    """The entries of a CiA 402 drive's object dictionary that this master reads or writes.

    They are the same on every CiA 402 drive, so no vendor EDS is needed; a drive that lacks one
    refuses the SDO and ``connect()`` names it.
    """
    dictionary = od.ObjectDictionary()
    for obj in (
        od_variable(0x1000, 0, "Device type", od.UNSIGNED32, "ro"),
        od_variable(0x1001, 0, "Error register", od.UNSIGNED8, "ro"),
        od_record(0x1016, "Consumer heartbeat time", [od_variable(0x1016, 1, "Consumer 1", od.UNSIGNED32)]),
        od_variable(0x1017, 0, "Producer heartbeat time", od.UNSIGNED16),
        od_variable(0x6007, 0, "Abort connection option code", od.INTEGER16),
        od_variable(0x6040, 0, "Controlword", od.UNSIGNED16),
        od_variable(0x6041, 0, "Statusword", od.UNSIGNED16, "ro"),
        od_variable(0x605A, 0, "Quick stop option code", od.INTEGER16),
        od_variable(0x6060, 0, "Modes of operation", od.INTEGER8),
        od_variable(0x6061, 0, "Modes of operation display", od.INTEGER8, "ro"),
        od_variable(0x6064, 0, "Position actual value", od.INTEGER32, "ro"),
        od_variable(0x607A, 0, "Target position", od.INTEGER32),
    ):
        dictionary.add_object(obj)
    for n in range(4):
        for obj in (
            *_pdo_objects(0x1400 + n, 0x1600 + n, f"RPDO{n + 1}"),
            *_pdo_objects(0x1800 + n, 0x1A00 + n, f"TPDO{n + 1}"),
        ):
            dictionary.add_object(obj)
    return dictionary


# --- the CANopen master ---------------------------------------------------------------------------


class _Drive:
    """Master-side state of one drive: its node, its newest TPDO and the set-point handshake.

    ``lock`` guards the RPDO buffer and the handshake: the caller's thread sends set-points, the
    receive thread clears bit 4 on the acknowledge.
    """

    def __init__(self, spec: DriveSpec, node: canopen.RemoteNode) -> None:
        self.spec = spec
        self.node = node
        self.rpdo: PdoMap = node.rpdo[1]
        self.tpdo: PdoMap = node.tpdo[1]
        self.lock = threading.Lock()
        self.controlword = 0
        self.target = 0
        self.awaiting_ack = False
        self.statusword: int | None = None
        self.position = 0
        self.received_at: float | None = None  # time.monotonic() of the newest TPDO

    @property
    def state(self) -> str:
        return "UNKNOWN" if self.statusword is None else _state_name(self.statusword)

    def transmit(self, controlword: int, target: int) -> None:
        """Put RPDO1 on the bus now (``lock`` held). Raises canopen / python-can errors."""
        self.rpdo[0x6040].raw = controlword
        self.rpdo[0x607A].raw = target
        self.rpdo.transmit()
        self.controlword = controlword
        self.target = target


class _ErrorFrameCounter(can.Listener):
    """Counts CAN error frames (bus errors, error passive, bus off) for metrics."""

    def __init__(self) -> None:
        self.count = 0

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.count += 1


class CanopenMotorBus(MotorBus):
    """CANopen CiA 402 master for the cart's drives (``config.drives``) on one CAN bus.

    ``bus``: an open python-can bus to use instead of creating one from ``config.interface``; it stays
    the caller's (``close()`` does not shut it down). Raises ``ConfigError`` for an unknown interface.
    """

    def __init__(self, config: CanConfig, bus: can.BusABC | None = None) -> None:
        if bus is None and config.interface not in BUS_FACTORIES:
            similar = difflib.get_close_matches(config.interface, list(BUS_FACTORIES), n=1)
            hint = f" Did you mean {similar[0]!r}?" if similar else ""
            names = ", ".join(BUS_FACTORIES)
            raise ConfigError(f"unknown CAN interface {config.interface!r}: expected one of {names}.{hint}")
        self._config = config
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._network: canopen.Network | None = None
        self._drives: list[_Drive] = []
        self._heartbeat: PeriodicMessageTask | None = None
        self._error_frames = _ErrorFrameCounter()
        # Notified on every TPDO: enable() waits on it for state changes.
        self._status = threading.Condition()
        self._faults_lock = threading.Lock()
        self._faults: list[DriveFaultError] = []
        self._fault_listeners: list[FaultListener] = []
        self._connected = False
        self._enabled = False
        self._enabling = False  # enable() resets faults: a FAULT statusword then is no news
        self._closed = False
        # A drive whose newest TPDO is older than this counts as gone: the drives give the master as long.
        self._stale_after_s = max(3 * config.heartbeat_period_s, 5 * config.sync_period_s)

    # -- lifecycle ---------------------------------------------------------------------------------

    def connect(self) -> None:
        """Open the bus, configure every drive over SDO, start SYNC and the heartbeat, NMT-start them.

        Afterwards ``actual_joints()`` works; the drives are not yet enabled. Raises
        ``DriveNotRespondingError`` naming every drive that did not answer within
        ``connect_timeout_s``, ``MotorError`` (a drive that is not CiA 402 or refuses a setting, a CAN
        interface that cannot be opened), ``MotorBusClosedError``.
        """
        self._require_open()
        if self._connected:
            return
        try:
            self._open_network()
            self._configure_drives()
            self._start_drives()
        except BaseException:
            self._teardown()
            raise
        self._connected = True

    def enable(self) -> None:
        """Bring every drive to OPERATION ENABLED in profile position mode, holding where it is.

        A drive in FAULT gets a fault reset (the operator's reset) and a drive in QUICK STOP ACTIVE is
        re-enabled. Raises ``DriveFaultError`` (a drive stays in FAULT), ``DriveNotRespondingError``
        (a drive stopped reporting), ``MotorError`` (a drive does not follow the state machine within
        ``connect_timeout_s``), ``MotorBusClosedError``.
        """
        self._require_connected()
        self._enabling = True
        try:
            self._walk_to_operation_enabled()
        finally:
            self._enabling = False
        self._enabled = True

    def _walk_to_operation_enabled(self) -> None:
        with self._faults_lock:
            self._faults.clear()
        for drive in self._drives:
            with drive.lock:
                # Never let an old target through: the drives hold their actual position when enabled.
                drive.target = drive.position
                drive.awaiting_ack = False
        started = time.monotonic()
        deadline = started + self._config.connect_timeout_s
        last_sent: dict[int, tuple[str, float]] = {}

        def reported_since_start(drive: _Drive) -> bool:
            # A statusword from before enable() may predate a fault or quick stop whose EMCY is here
            # already: judge every drive by a report of its own taken after we began.
            return drive.received_at is not None and drive.received_at > started

        while True:
            pending = [d for d in self._drives if not reported_since_start(d) or d.state != _OPERATION_ENABLED]
            if not pending:
                break
            now = time.monotonic()
            if now > deadline:
                raise self._enable_failure(pending)
            for drive in pending:
                if not reported_since_start(drive):
                    continue
                state = drive.state
                controlword = _TOWARDS_ENABLED.get(state)
                sent = last_sent.get(drive.spec.node_id)
                # Resend only when the state moved, or when the drive ignored us for a few SYNCs.
                if controlword is None or (
                    sent is not None and sent[0] == state and now - sent[1] < 3 * self._config.sync_period_s
                ):
                    continue
                with _translate(f"switching its CiA 402 state from {state}", drive.spec), drive.lock:
                    if controlword & CW_FAULT_RESET:
                        drive.transmit(0, drive.target)  # fault reset acts on a rising edge of bit 7
                    drive.transmit(controlword, drive.target)
                last_sent[drive.spec.node_id] = (state, now)
            with self._status:
                self._status.wait(timeout=self._config.sync_period_s)

    def close(self) -> None:
        """Shut down the enabled drives (to READY TO SWITCH ON: no torque), NMT pre-operational,
        then stop SYNC and the heartbeat.

        Drives in QUICK STOP ACTIVE or FAULT are left as they are: after an emergency stop the
        operator decides, not the shutdown path. Idempotent; never raises (failures are logged): the
        process may be on its way out.
        """
        if self._closed:
            return
        self._closed = True
        network = self._network
        if network is not None and self._connected:
            try:
                for drive in self._drives:
                    # Only drives under our control; QUICK STOP ACTIVE and FAULT are left as they are.
                    if drive.state in (_OPERATION_ENABLED, "SWITCHED ON"):
                        with drive.lock:
                            drive.awaiting_ack = False
                            drive.transmit(State402.CW_SHUTDOWN, drive.target)
                self._wait_until(lambda: all(d.state != _OPERATION_ENABLED for d in self._drives), 0.1)
                network.sync.stop()
                for drive in self._drives:
                    drive.node.nmt.state = "PRE-OPERATIONAL"
            except Exception as exc:  # a dying bus must not stop the rest of the cleanup
                log.warning("CAN: clean shutdown of the drives failed: %s", exc)
        self._teardown()

    def crash(self) -> None:
        """For tests: die like a killed process. Heartbeat, SYNC and all traffic stop at once; no NMT,
        no controlword, nothing sent. The drives' own watchdog must stop them. Never raises."""
        self._closed = True
        self._teardown()

    # -- commands ----------------------------------------------------------------------------------

    def send_setpoint(self, joints: Joints) -> None:
        """Send ``joints`` to every drive now (four RPDO frames); never waits for the drives.

        Each frame sets controlword bit 4 (new set-point) and bit 5 (change set immediately); bit 4 is
        cleared from the receive thread when the drive acknowledges (statusword bit 12). If a drive
        has not acknowledged the previous set-point yet, bit 4 is dropped and raised again in two
        back-to-back frames so that the newer target is a fresh rising edge. Raises
        ``DriveFaultError`` (an active fault), ``DriveNotRespondingError`` (a drive's reports are
        stale), ``MotorError`` (not enabled, CAN failure), ``MotorBusClosedError``; ``ValueError``
        for angles that are not finite or beyond the drives' 32-bit position range.
        """
        self._require_enabled()
        counts = joints_to_counts(joints, self._config.drives)  # ValueError for NaN
        if any(not -(2**31) <= c < 2**31 for c in counts.values()):
            raise ValueError(f"{joints} is beyond the drives' position range (32-bit encoder counts)")
        command = State402.CW_OPERATION_ENABLED | CW_CHANGE_IMMEDIATELY | CW_NEW_SETPOINT
        for drive in self._drives:
            with _translate("sending a set-point", drive.spec), drive.lock:
                if drive.controlword & CW_NEW_SETPOINT:
                    drive.transmit(drive.controlword & ~CW_NEW_SETPOINT, drive.target)
                drive.transmit(command, counts[drive.spec.node_id])
                drive.awaiting_ack = True

    def hold(self) -> None:
        """Halt every drive where it is (controlword bit 8), staying enabled; the next
        ``send_setpoint`` releases the halt. No effect while not enabled. Raises ``MotorError``
        (CAN failure), ``MotorBusClosedError``."""
        self._require_connected()
        if not self._enabled:
            return
        for drive in self._drives:
            with _translate("halting", drive.spec), drive.lock:
                drive.transmit(drive.controlword | CW_HALT, drive.target)

    def quick_stop(self) -> None:
        """Send the CiA 402 quick stop command to every drive now; returns without waiting.

        The drives stop on their quick-stop ramp and stay in QUICK STOP ACTIVE (0x605A), holding
        position; ``enable()`` resumes. Raises ``MotorError`` (CAN failure; every drive is still tried),
        ``MotorBusClosedError``.
        """
        self._require_connected()
        self._enabled = False
        failure: MotorError | None = None
        for drive in self._drives:
            try:
                with _translate("quick-stopping", drive.spec), drive.lock:
                    drive.awaiting_ack = False
                    drive.transmit(State402.CW_QUICK_STOP, drive.target)
            except MotorError as exc:
                failure = failure or exc
        if failure is not None:
            raise failure

    # -- state -------------------------------------------------------------------------------------

    def actual_joints(self) -> Joints:
        """Joint angles from the drives' newest TPDOs (at most one SYNC period old).

        Raises ``DriveNotRespondingError`` (a drive's reports are older than three heartbeat
        periods), ``MotorError`` (not connected), ``MotorBusClosedError``.
        """
        self._require_connected()
        self._check_fresh()
        return counts_to_joints({d.spec.node_id: d.position for d in self._drives}, self._config.drives)

    def drive_states(self) -> dict[int, str]:
        """CiA 402 state of every drive by node id, from its newest statusword (``"UNKNOWN"`` before)."""
        return {d.spec.node_id: d.state for d in self._drives}

    @property
    def faults(self) -> tuple[DriveFaultError, ...]:
        with self._faults_lock:
            return tuple(self._faults)

    @property
    def can_error_frames(self) -> int:
        """CAN error frames seen on the bus since ``connect()``."""
        return self._error_frames.count

    def add_fault_listener(self, listener: FaultListener) -> None:
        self._fault_listeners.append(listener)

    # -- connect() steps ---------------------------------------------------------------------------

    def _open_network(self) -> None:
        config = self._config
        with _translate("opening the CAN interface"):
            self._bus = self._given_bus or BUS_FACTORIES[config.interface](config)
        network = canopen.Network(self._bus)
        network.NOTIFIER_CYCLE = _NOTIFIER_CYCLE_S
        # python-can >= 4.5 allows one Notifier per bus and Network.connect() creates it: every
        # listener of ours must be in network.listeners before connecting.
        cast(list[can.Listener], network.listeners).append(self._error_frames)
        with _translate("starting to receive"):
            network.connect()
        self._network = network
        self._drives = []
        for spec in config.drives:
            node = canopen.RemoteNode(spec.node_id, drive_object_dictionary())
            network.add_node(node)
            drive = _Drive(spec, node)
            node.emcy.add_callback(functools.partial(self._on_emcy, drive))
            drive.tpdo.add_callback(functools.partial(self._on_tpdo, drive))
            self._drives.append(drive)
        # The master's heartbeat is on the bus before any drive is told to watch it.
        with _translate("starting the master heartbeat"):
            self._heartbeat = network.send_periodic(
                0x700 + config.master_node_id, bytes([MASTER_NMT_OPERATIONAL]), config.heartbeat_period_s
            )

    def _configure_drives(self) -> None:
        with _translate("sending NMT pre-operational"):
            for drive in self._drives:
                drive.node.nmt.state = "PRE-OPERATIONAL"  # PDOs may only be remapped there
        # All drives at once: a silent one costs connect_timeout_s once, and every silent one is named.
        with ThreadPoolExecutor(max_workers=len(self._drives), thread_name_prefix="canopen-config") as pool:
            outcomes = list(pool.map(self._configure_capturing, self._drives))
        silent = [e for e in outcomes if isinstance(e, DriveNotRespondingError)]
        if silent:
            raise DriveNotRespondingError([label for e in silent for label in e.labels]) from silent[0]
        for outcome in outcomes:
            if outcome is not None:
                raise outcome

    def _configure_capturing(self, drive: _Drive) -> MotorError | None:
        try:
            self._configure(drive)
        except MotorError as exc:
            return exc
        return None

    def _configure(self, drive: _Drive) -> None:
        config, spec, sdo = self._config, drive.spec, drive.node.sdo
        sdo.RESPONSE_TIMEOUT = config.connect_timeout_s  # a drive that just powered up may be slow
        with _translate("reading its device type (0x1000)", spec):
            device_type = sdo[0x1000].raw
        sdo.RESPONSE_TIMEOUT = config.sdo_timeout_s
        if device_type & 0xFFFF != CIA402_PROFILE:
            raise MotorError(
                f"{spec.label} is not a CiA 402 drive (device type 0x{device_type:08X}): check its node id"
            )
        heartbeat_ms = round(config.heartbeat_period_s * 1000)
        consumer_ms = 3 * heartbeat_ms
        if not 1 <= consumer_ms <= 0xFFFF:
            raise MotorError(f"heartbeat_period_s = {config.heartbeat_period_s} does not fit CiA 301 (1 ms .. 21 s)")
        self._write(drive, 0x1017, heartbeat_ms)
        # The safety pair, action first: what to do (quick stop, then hold), then arm the watchdog.
        self._write(drive, 0x6007, ABORT_CONNECTION_QUICK_STOP)
        self._write(drive, 0x605A, QUICK_STOP_AND_STAY)
        self._write(drive, 0x1016, (config.master_node_id << 16) | consumer_ms, subindex=1)
        self._write(drive, 0x6060, PROFILE_POSITION)
        with _translate("mapping its PDOs", spec):
            self._map_pdos(drive)
            mode = sdo[0x6061].raw
        if mode != PROFILE_POSITION:
            raise MotorError(f"{spec.label} did not switch to profile position mode (0x6061 = {mode})")

    def _write(self, drive: _Drive, index: int, value: int, subindex: int = 0) -> None:
        variable = drive.node.sdo[index] if subindex == 0 else drive.node.sdo[index][subindex]
        with _translate(f"0x{index:04X}:{subindex} ({variable.od.name}) = {value}", drive.spec):
            variable.raw = value

    @staticmethod
    def _map_pdos(drive: _Drive) -> None:
        node_id = drive.spec.node_id
        for pdo_map, objects, cob_id, transmission in (
            # Event-driven (255): the drive takes a set-point when it arrives, not at the next SYNC.
            (drive.rpdo, (0x6040, 0x607A), 0x200 + node_id, 255),
            # Synchronous (1): every drive reports on every SYNC.
            (drive.tpdo, (0x6041, 0x6064), 0x180 + node_id, 1),
        ):
            pdo_map.clear()
            for index in objects:
                pdo_map.add_variable(index)
            pdo_map.cob_id = cob_id
            pdo_map.trans_type = transmission
            pdo_map.enabled = True
            pdo_map.save()
        # Real drives ship with more PDOs enabled; switch them off so that only ours use the bus.
        for pdos in (drive.node.rpdo, drive.node.tpdo):
            for number in pdos:
                if number != 1:
                    pdo_map = pdos[number]
                    pdo_map.clear()
                    pdo_map.cob_id = pdo_map.predefined_cob_id
                    pdo_map.enabled = False
                    pdo_map.save()

    def _start_drives(self) -> None:
        network = self._network
        assert network is not None
        with _translate("starting SYNC and NMT"):
            network.sync.start(self._config.sync_period_s)
            for drive in self._drives:
                drive.node.nmt.state = "OPERATIONAL"
        if not self._wait_until(
            lambda: all(d.received_at is not None for d in self._drives), self._config.connect_timeout_s
        ):
            silent = [d.spec.label for d in self._drives if d.received_at is None]
            raise DriveNotRespondingError(silent, "sent no position (TPDO1) after NMT start")

    def _teardown(self) -> None:
        """Stop everything of ours on the bus, abruptly. Never raises."""
        self._enabled = False
        self._connected = False
        network, self._network = self._network, None
        heartbeat, self._heartbeat = self._heartbeat, None
        with contextlib.suppress(Exception):
            if heartbeat is not None:
                heartbeat.stop()
        if network is not None:
            with contextlib.suppress(Exception):
                network.sync.stop()
            if network.notifier is not None:
                with contextlib.suppress(Exception):
                    network.notifier.stop(timeout=2 * _NOTIFIER_CYCLE_S + 0.5)
        bus, self._bus = self._bus, None
        if bus is not None and bus is not self._given_bus:
            with contextlib.suppress(Exception):
                bus.shutdown()

    # -- receive thread ----------------------------------------------------------------------------

    def _on_tpdo(self, drive: _Drive, pdo_map: PdoMap) -> None:
        statusword = int(pdo_map[0x6041].raw)
        with drive.lock:
            drive.statusword = statusword
            drive.position = int(pdo_map[0x6064].raw)
            drive.received_at = time.monotonic()
            if drive.awaiting_ack and statusword & SW_SETPOINT_ACK:
                drive.awaiting_ack = False
                drive.transmit(drive.controlword & ~CW_NEW_SETPOINT, drive.target)
        faulted = _state_name(statusword) in ("FAULT", "FAULT REACTION ACTIVE")
        if faulted and not self._enabling and not any(f.node_id == drive.spec.node_id for f in self.faults):
            # The EMCY usually comes first; the statusword is the authority when it got lost.
            self._record_fault(
                DriveFaultError(
                    f"{drive.spec.label} is in FAULT (statusword 0x{statusword:04X}) without an EMCY: "
                    "read the drive's error history (0x1003) with its vendor tool",
                    node_id=drive.spec.node_id,
                )
            )
        with self._status:
            self._status.notify_all()

    def _on_emcy(self, drive: _Drive, emcy: EmcyError) -> None:
        if emcy.code & 0xFF00 == 0:  # "error reset / no error": the drive cleared its faults
            with self._faults_lock:
                self._faults = [f for f in self._faults if f.node_id != drive.spec.node_id]
            return
        self._record_fault(DriveFaultError.from_emcy(drive.spec, emcy))

    def _record_fault(self, fault: DriveFaultError) -> None:
        log.error("CAN: %s", fault)
        with self._faults_lock:
            self._faults.append(fault)
        for listener in list(self._fault_listeners):
            try:
                listener(fault)
            except Exception:  # one broken listener must not hide the fault from the others
                log.exception("fault listener %r failed", listener)

    # -- helpers -----------------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._closed:
            raise MotorBusClosedError("the motor bus is closed: create a new one to reconnect")

    def _require_connected(self) -> None:
        self._require_open()
        if not self._connected:
            raise MotorError("the motor bus is not connected: call connect() first")

    @property
    def enabled(self) -> bool:
        return self._enabled

    def _require_enabled(self) -> None:
        self._require_connected()
        faults = self.faults
        if faults:
            raise faults[0].with_traceback(None)
        if not self._enabled:
            raise MotorError("the drives are not enabled: call enable() (after a quick stop, that is the reset)")
        self._check_fresh()

    def _check_fresh(self) -> None:
        now = time.monotonic()
        stale = [
            d.spec.label for d in self._drives if d.received_at is None or now - d.received_at > self._stale_after_s
        ]
        if stale:
            raise DriveNotRespondingError(stale, f"sent no position for over {self._stale_after_s * 1000:.0f} ms")

    def _wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._status:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._status.wait(timeout=min(remaining, self._config.sync_period_s))
        return True

    def _enable_failure(self, pending: Sequence[_Drive]) -> MotorError:
        faulted = [d for d in pending if d.state in ("FAULT", "FAULT REACTION ACTIVE")]
        if faulted:
            drive = faulted[0]
            return DriveFaultError(
                f"{drive.spec.label} stays in FAULT after a fault reset: "
                "read the drive's error history (0x1003) and clear the cause",
                node_id=drive.spec.node_id,
            )
        try:
            self._check_fresh()
        except DriveNotRespondingError as exc:
            return exc
        stuck = ", ".join(f"{d.spec.label} in {d.state}" for d in pending)
        return MotorError(
            f"drives did not reach OPERATION ENABLED ({stuck}): check the power stage supply "
            "and the drives' enable / safe torque off inputs"
        )
